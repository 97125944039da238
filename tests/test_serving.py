"""Serving (`patient_jax.serve`, `patient_jax.exported`, the CLI's compilation cache), in
subprocesses as a user runs them: `predict-all` killed with SIGKILL and resumed against an
uninterrupted run, a truncated last line redone, bad frames reported, 2 devices and 2
`jax.distributed` processes against one, the persistent cache's hits (JAX's own hit log) and a
disabled cache that writes nothing, and the exported `predict` against the records in a
process that never imports the model code.

The frames: a folder of RGB and 16-bit depth PNG pairs made here (a mattress plane with a
raised patient-sized blob at a different place in each), predicted with a tiny untrained
bundle (every run compiles in seconds); its numbers mean nothing, only their equality does.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.slow  # about 2-3 minutes of subprocesses, each compiling the tiny bundle or loading it

ROOT = Path(__file__).resolve().parent.parent
H, W, N = 160, 128, 12
K = np.array([[150.0, 0, 64.0], [0, 150.0, 80.0], [0, 0, 1]])


def _frames(folder: Path) -> None:
    rng = np.random.default_rng(0)
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    yy, xx = np.mgrid[:H, :W]
    for i in range(N):
        cy, cx = rng.uniform(50, 110), rng.uniform(40, 88)
        blob = np.clip(1 - ((yy - cy) / 55) ** 2 - ((xx - cx) / 22) ** 2, 0, None)
        depth = 2.0 - 0.25 * np.sqrt(blob)
        cv2.imwrite(str(folder / "depth" / f"f{i:02d}.png"), np.round(depth * 1000).astype(np.uint16))
        rgb = (rng.uniform(60, 200, (H, W, 3)) * (0.5 + 0.5 * blob[..., None])).astype(np.uint8)
        cv2.imwrite(str(folder / "rgb" / f"f{i:02d}.png"), rgb)
    (folder / "rgb" / "g_corrupt.png").write_bytes(b"not a png")  # a corrupt RGB ...
    cv2.imwrite(str(folder / "depth" / "g_corrupt.png"), np.full((H, W), 2000, np.uint16))
    cv2.imwrite(str(folder / "rgb" / "h_nodepth.png"), np.zeros((H, W, 3), np.uint8))  # ... and a missing depth
    np.savetxt(folder / "intrinsics.txt", K)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    import jax

    from patient_jax.infer.bundles import save_bundle
    from patient_jax.infer.networks import init_params
    from patient_jax.infer.types import PredictConfig

    tmp = tmp_path_factory.mktemp("serving")
    _frames(tmp / "frames")
    cfg = PredictConfig(input_size=32, rgb_arch="micro", depth_arch="micro", fusion_dim=16, fusion_heads=2,
                        fusion_grid=4, fusion_hidden=16, regressor_arch="tiny", regressor_heatmap_size=32,
                        regressor_sigma=1.0, passes=1)
    save_bundle(init_params(jax.random.PRNGKey(0), cfg), tmp / "tiny.npz", "float32")
    return tmp


def _env(cache, **extra):
    # the CLI's own cache folder, not the suite's shared JAX cache (conftest)
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    env.update(PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", PATIENT_JAX_CACHE_DIR=str(cache), **extra)
    return env


def _cmd(setup, out, *extra):
    return [sys.executable, "-m", "patient_jax.app.cli", "predict-all", "--folder", str(setup / "frames"),
            "--weights", str(setup / "tiny.npz"), "--batch", "2", "--out", str(out), "--no-progress", *extra]


def _run(setup, out, *extra, env=None):
    r = subprocess.run(_cmd(setup, out, *extra), env=env or _env(setup / "cache"), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


def _records(path):
    out = []
    for line in Path(path).read_text().splitlines():
        r = json.loads(line)
        r.pop("timing_s")
        out.append(r)
    return out


@pytest.fixture(scope="module")
def reference(setup):
    """One uninterrupted run (it fills the module's compilation cache)."""
    r = _run(setup, setup / "ref")
    return _records(setup / "ref" / "predictions.jsonl"), r


def test_bad_frames_are_reported_and_the_rest_predicted(setup, reference):
    recs, _ = reference
    assert [r["frame"] for r in recs] == [f"f{i:02d}" for i in range(N)]
    assert [r["index"] for r in recs] == list(range(N))
    s = json.loads((setup / "ref" / "summary.json").read_text())
    assert s["predicted"] == N and s["complete"] and s["frames"] == N + 2
    why = {f["frame"]: f["reason"] for f in s["failed"]}
    assert set(why) == {"g_corrupt", "h_nodepth"}
    assert "cannot read the RGB image" in why["g_corrupt"] and "no depth for h_nodepth" in why["h_nodepth"]
    assert len((setup / "ref" / "failed.jsonl").read_text().splitlines()) == 2
    assert np.shape(recs[0]["keypoints_px"]) == (14, 2) and np.shape(recs[0]["pose_axis_angle"]) == (24, 3)


def test_a_second_process_loads_the_compiled_predict_from_the_cache(setup, reference):
    assert any(p.name.startswith("jit__predict_frames") for p in (setup / "cache").iterdir())
    # JAX logs its cache hits at WARNING with log_compiles (a flag outside the cache key)
    r = _run(setup, setup / "again", env=_env(setup / "cache", JAX_LOG_COMPILES="true"))
    assert "Persistent compilation cache hit for 'jit__predict_frames'" in r.stderr, r.stderr[-2000:]
    assert _records(setup / "again" / "predictions.jsonl") == reference[0]


def test_the_cache_folder_from_the_environment(tmp_path, monkeypatch):
    """(A run with --no-cache writing nothing: the two-device run below.)"""
    from patient_jax.xla import default_cache_dir

    # the environment's switch and folders, by hand
    for off in ("off", "0", "none", ""):
        monkeypatch.setenv("PATIENT_JAX_CACHE_DIR", off)
        assert default_cache_dir() is None
    monkeypatch.setenv("PATIENT_JAX_CACHE_DIR", str(tmp_path / "c"))
    assert default_cache_dir() == tmp_path / "c"
    monkeypatch.delenv("PATIENT_JAX_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert default_cache_dir() == tmp_path / "xdg" / "patient-jax" / "xla"


def test_a_run_killed_with_sigkill_resumes_to_the_uninterrupted_records(setup, reference):
    for attempt in range(3):
        out = setup / f"killed{attempt}"
        p = subprocess.Popen(_cmd(setup, out), env=_env(setup / "cache"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE)
        f = out / "predictions.jsonl"
        while p.poll() is None:
            if f.is_file() and f.read_bytes().count(b"\n") >= 2:
                os.kill(p.pid, signal.SIGKILL)
                break
            time.sleep(0.002)
        p.wait(timeout=600)
        if p.returncode == -signal.SIGKILL:
            break
    assert p.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    n_before = f.read_bytes().count(b"\n")
    assert 2 <= n_before < N
    _run(setup, out)
    assert _records(f) == reference[0]  # record for record, none lost, none twice
    s = json.loads((out / "summary.json").read_text())
    assert s["skipped_done"] >= 2 and s["predicted"] == N


def test_a_truncated_last_line_is_redone(setup, reference):
    out = setup / "truncated"
    out.mkdir()
    lines = (setup / "ref" / "predictions.jsonl").read_text().splitlines(keepends=True)
    (out / "predictions.jsonl").write_text("".join(lines[:5]) + lines[5][: len(lines[5]) // 2])
    _run(setup, out)
    assert _records(out / "predictions.jsonl") == reference[0]
    assert json.loads((out / "summary.json").read_text())["skipped_done"] == 5


def _close(a, b):
    """Records equal to float tolerance (another device layout may round the last digit differently)."""
    assert [r["frame"] for r in a] == [r["frame"] for r in b]
    for x, y in zip(a, b):
        for k, v in x.items():
            if isinstance(v, (list, float)):
                np.testing.assert_allclose(np.asarray(v, float), np.asarray(y[k], float), rtol=1e-4, atol=2e-3,
                                           err_msg=k)
            else:
                assert v == y[k], k


def test_two_devices_and_two_processes_equal_one(setup, reference):
    # with --no-cache (this run compiles from scratch anyway: two devices): nothing written, in the
    # default folder under this HOME either. (`predict-all --refine`: test_experiments_keypoints, in
    # the process that compiled the quickstart's refine)
    home = setup / "home"
    env = _env("x", HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"),
               XLA_FLAGS="--xla_force_host_platform_device_count=2")
    del env["PATIENT_JAX_CACHE_DIR"]
    _run(setup, setup / "dev2", "--no-cache", env=env)
    assert not (home / ".cache" / "patient-jax").exists()
    assert not any(p.name.endswith("-cache") for p in home.rglob("*")) if home.exists() else True
    assert json.loads((setup / "dev2" / "summary.json").read_text())["devices"] == 2
    _close(_records(setup / "dev2" / "predictions.jsonl"), reference[0])
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = setup / "proc2"
    procs = [subprocess.Popen(_cmd(setup, out, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
                                   "--process-id", str(i)), env=_env(setup / "cache"), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    assert sorted(x.name for x in out.glob("predictions.part*")) == ["predictions.part0-of-2.jsonl",
                                                                      "predictions.part1-of-2.jsonl"]
    r = subprocess.run([*_cmd(setup, out), "--merge"], env=_env(setup / "cache"), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    _close(_records(out / "predictions.jsonl"), reference[0])
    s = json.loads((out / "summary.json").read_text())
    assert s["processes"] == 2 and s["predicted"] == N and len(s["failed"]) == 2


EXPORTED_CHILD = r"""
import json, sys
import numpy as np
import patient_jax
from patient_jax.data.frames import read_rgbd
run = patient_jax.load_exported(sys.argv[1])
folder = sys.argv[2]
xs, Ks = zip(*[read_rgbd(f"{folder}/rgb/f{i:02d}.png", f"{folder}/depth/f{i:02d}.png", f"{folder}/intrinsics.txt")
               for i in (0, 1)])
out = run(np.stack(xs), np.stack(Ks))
try:
    run(np.stack(xs)[:1], np.stack(Ks)[:1])
    refusal = ""
except ValueError as e:
    refusal = str(e)
assert "patient_jax.models" not in sys.modules and "flax" not in sys.modules, sorted(sys.modules)
np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in out.items()})
print(json.dumps({"refusal": refusal, "meta": run.meta["inputs"]["rgbd"]["shape"]}))
"""


def test_the_exported_predict_equals_the_records_without_the_model_code(setup, reference, tmp_path):
    path = tmp_path / "predict.jaxexport"
    r = subprocess.run([sys.executable, "-m", "patient_jax.app.cli", "export", "--weights", str(setup / "tiny.npz"),
                        "--batch", "2", "--height", str(H), "--width", str(W), "--out", str(path)],
                       env=_env(setup / "cache"), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    child = subprocess.run([sys.executable, "-c", EXPORTED_CHILD, str(path), str(setup / "frames"),
                            str(tmp_path / "out.npz")], env=_env(setup / "cache"), capture_output=True, text=True,
                           timeout=600)
    assert child.returncode == 0, child.stderr[-3000:]
    info = json.loads(child.stdout.strip().splitlines()[-1])
    assert info["meta"] == [2, H, W, 4]
    assert "(1, 160, 128, 4)" in info["refusal"] and "(2, 160, 128, 4)" in info["refusal"]
    got = np.load(tmp_path / "out.npz")
    recs = reference[0][:2]
    for key, field in (("keypoints", "keypoints_px"), ("keypoints3d", "keypoints3d_m"), ("betas", "betas"),
                       ("score", "score_rgb_more_reliable"), ("pose", "pose_axis_angle")):
        np.testing.assert_allclose(got[key], np.array([x[field] for x in recs]), rtol=1e-4, atol=2e-3, err_msg=key)
    # a corrupt file: a clear error
    from patient_jax.exported import load_exported

    (tmp_path / "junk.jaxexport").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a patient-jax exported predict"):
        load_exported(tmp_path / "junk.jaxexport")
    with pytest.raises(FileNotFoundError, match="patient-jax export"):
        load_exported(tmp_path / "none.jaxexport")

"""The training loop: exact resume after SIGKILL, half-written checkpoints, config mismatch,
the NaN guard, data parallelism over 2 devices and 2 processes, optimizer details, --set."""

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import tiny_task
from patient_jax import training
from patient_jax.train.config import TrainConfig, apply_overrides

HERE = Path(__file__).resolve().parent
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(HERE.parent)}


def losses(workdir):
    rows = [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in rows}


def final_params(workdir):
    with np.load(Path(workdir) / "final_params.npz") as z:
        return {k: z[k] for k in z.files}


def run_tiny(workdir, *sets, env=ENV, **kw):
    return subprocess.run([sys.executable, str(HERE / "tiny_task.py"), str(workdir), *sets], env=env,
                          capture_output=True, text=True, timeout=240, **kw)


def complete(ckpt: Path) -> bool:
    return (ckpt / "_CHECKPOINT_METADATA").exists()


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_sigkill_then_resume_matches_an_uninterrupted_run(tmp_path):
    sets = ("steps=30", "checkpoint_every=5", "sleep_s=0.05")
    ref = run_tiny(tmp_path / "ref", *sets)
    assert ref.returncode == 0, ref.stderr
    work = tmp_path / "killed"
    p = subprocess.Popen([sys.executable, str(HERE / "tiny_task.py"), str(work), *sets], env=ENV,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 200
    while time.time() < deadline and not complete(work / "checkpoints" / "last" / "5"):
        time.sleep(0.02)
    time.sleep(0.12)  # a little past the first checkpoint, at an arbitrary point
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert complete(work / "checkpoints" / "last" / "5"), "the run never wrote its first checkpoint"
    assert not (work / "final_params.npz").exists(), "the run ended before it was killed"
    again = run_tiny(work, *sets)
    assert again.returncode == 0, again.stderr
    assert "resumed from step" in again.stdout
    a, b = losses(tmp_path / "ref"), losses(work)
    assert sorted(a) == sorted(b) == list(range(1, 31))
    assert a == b  # every per-step loss, bit for bit
    pa, pb = final_params(tmp_path / "ref"), final_params(work)
    assert pa.keys() == pb.keys()
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)


def _train(cfg, workdir, **kw):
    return training.train(tiny_task.make_task(cfg), cfg, workdir, progress=False, **kw)


def _params(out):
    return jax.tree.leaves(jax.device_get(out["state"].params))


def test_half_written_and_corrupt_checkpoints_fall_back_to_the_previous_one(tmp_path):
    cfg = tiny_task.TinyConfig(steps=12, checkpoint_every=4, keep=3)
    ref = _train(cfg, tmp_path / "ref")
    work = tmp_path / "run"
    part = _train(cfg, work, max_steps=8)  # checkpoints 4 and 8, "killed" after step 8
    assert part["steps"] == 8
    last = work / "checkpoints" / "last"
    assert sorted(int(p.name) for p in last.iterdir()) == [4, 8]
    # a kill during the save of step 12 leaves orbax's temporary folder ...
    tmp = last / "12.orbax-checkpoint-tmp-1765000000"
    (tmp / "state").mkdir(parents=True)
    (tmp / "state" / "partial").write_bytes(b"\0" * 10)
    # ... and the newest complete-looking checkpoint is damaged
    for f in (last / "8" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.warns(RuntimeWarning) as rec:
        out = _train(cfg, work)
    msgs = " ".join(str(w.message) for w in rec)
    assert "half-written" in msgs and "12.orbax-checkpoint-tmp" in msgs
    assert "unreadable" in msgs and "/8" in msgs
    assert out["start"] == "resumed from step 4"
    for x, y in zip(_params(ref), _params(out)):
        np.testing.assert_array_equal(x, y)
    assert losses(tmp_path / "ref") == losses(work)


def test_a_kill_between_the_best_and_the_periodic_save_resumes_from_the_best(tmp_path):
    """At an eval step the loop saves `best`, then `last`. Killed in between (or during the
    periodic save), the run resumes from `best` at that step, not a whole checkpoint_every
    back, and ends as an uninterrupted run does."""
    import shutil

    cfg = tiny_task.TinyConfig(steps=12, checkpoint_every=4, eval_every=4, keep=3)
    ref = _train(cfg, tmp_path / "ref")
    work = tmp_path / "run"
    _train(cfg, work, max_steps=8)
    ck = work / "checkpoints"
    assert sorted(int(p.name) for p in (ck / "best").iterdir()) == [8], "the eval at 8 is not the best"
    shutil.rmtree(ck / "last" / "8")  # the periodic save of step 8 never happened
    out = _train(cfg, work)
    assert out["start"] == "resumed from step 8 (checkpoints/best)"
    for x, y in zip(_params(ref), _params(out), strict=True):
        np.testing.assert_array_equal(x, y)
    assert losses(tmp_path / "ref") == losses(work)
    # with the periodic checkpoint at the same step, it is the one read
    shutil.rmtree(work)
    _train(cfg, work, max_steps=8)
    assert _train(cfg, work)["start"] == "resumed from step 8"


def test_a_checkpoint_of_another_config_is_refused(tmp_path):
    _train(tiny_task.TinyConfig(steps=4, checkpoint_every=2), tmp_path)
    with pytest.raises(ValueError, match=r"another config.*width: 16 -> 32"):
        _train(tiny_task.TinyConfig(steps=4, checkpoint_every=2, width=32), tmp_path)
    with pytest.raises(ValueError, match=r"lr: 0.01 -> 0.02"):
        _train(tiny_task.TinyConfig(steps=4, checkpoint_every=2, lr=0.02), tmp_path)
    # run-control fields may change: this resumes (and has nothing left to do)
    out = _train(tiny_task.TinyConfig(steps=4, checkpoint_every=1, log_every=2), tmp_path)
    assert out["start"] == "resumed from step 4"


def test_an_architecture_change_outside_the_config_is_refused(tmp_path):
    cfg = tiny_task.TinyConfig(steps=2, checkpoint_every=2)
    _train(cfg, tmp_path)
    task = tiny_task.make_task(cfg)
    wide = tiny_task.MLP(24)
    task.init = lambda key, batch: wide.init({"params": key}, batch["x"])
    with pytest.raises(ValueError, match=r"another architecture.*Dense_0.*kernel"):
        training.train(task, cfg, tmp_path, progress=False)


def test_nan_guard_stops_names_the_step_and_saves_the_last_good_state(tmp_path):
    cfg = tiny_task.TinyConfig(steps=12, checkpoint_every=4, nan_at=6)
    with pytest.raises(training.NonFiniteError, match=r"step 6: non-finite .*loss.*last good state \(step 6\)"):
        _train(cfg, tmp_path)
    steps = sorted(int(p.name) for p in (tmp_path / "checkpoints" / "last").iterdir())
    assert steps == [4, 6]
    v, meta = training.load_checkpoint(tmp_path, "last")
    assert meta["step"] == 6
    for leaf in jax.tree.leaves(v):
        assert np.all(np.isfinite(leaf))
    # the logged steps stop before the bad one
    assert max(losses(tmp_path)) == 6


_TWO_DEVICES = r"""
import json, sys, jax
import tiny_task  # tests/ is on the subprocess's PYTHONPATH
from patient_jax import training
assert jax.device_count() == 2, jax.devices()
out = {}
for n in (1, 2):
    cfg = tiny_task.TinyConfig(steps=6, checkpoint_every=3)
    training.train(tiny_task.make_task(cfg), cfg, f"{sys.argv[1]}/d{n}",
                   mesh=training.make_mesh(jax.devices()[:n]), progress=False)
print(json.dumps("ok"))
"""


def test_two_devices_match_one_device(tmp_path):
    env = {**ENV, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "PYTHONPATH": f"{HERE}{os.pathsep}{ENV['PYTHONPATH']}"}
    r = subprocess.run([sys.executable, "-c", _TWO_DEVICES, str(tmp_path)], env=env,
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    a, b = losses(tmp_path / "d1"), losses(tmp_path / "d2")
    assert sorted(a) == sorted(b) == list(range(1, 7))
    for s in a:
        assert abs(a[s] - b[s]) <= 1e-5 * abs(a[s]), (s, a[s], b[s])
    assert json.loads((tmp_path / "d2" / "summary.json").read_text())["devices"] == 2


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_two_processes_match_one_device(tmp_path):
    sets = ("steps=6", "checkpoint_every=3")
    port = _free_port()
    procs = [subprocess.Popen([sys.executable, str(HERE / "tiny_task.py"), str(tmp_path / "multi"), *sets,
                               f"distributed=127.0.0.1:{port},2,{i}"], env=ENV, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    for p, (o, e) in zip(procs, outs):
        assert p.returncode == 0, e
    single = run_tiny(tmp_path / "single", *sets)
    assert single.returncode == 0, single.stderr
    a, b = losses(tmp_path / "single"), losses(tmp_path / "multi")
    assert sorted(a) == sorted(b) == list(range(1, 7))
    for s in a:
        assert abs(a[s] - b[s]) <= 1e-5 * abs(a[s]), (s, a[s], b[s])
    summ = json.loads((tmp_path / "multi" / "summary.json").read_text())
    assert summ["processes"] == 2 and summ["devices"] == 2


def test_batch_must_divide_by_the_devices(tmp_path):
    cfg = tiny_task.TinyConfig(batch_size=3)
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1] * 1), ("data",))
    training.local_range(cfg, mesh)  # one device: fine

    class Fake:
        devices = np.zeros(2)
    with pytest.raises(ValueError, match="global batch size 3 must divide by the device count 2"):
        training.local_range(cfg, Fake())


def test_optimizer_skips_decay_on_biases_and_norms_and_follows_the_schedule():
    params = {"Dense_0": {"kernel": jnp.ones((3, 2)), "bias": jnp.ones(2)},
              "BatchNorm_0": {"scale": jnp.ones(2), "bias": jnp.ones(2)}}
    zeros = jax.tree.map(jnp.zeros_like, params)
    for opt in ("sgd", "adamw", "adam"):
        cfg = TrainConfig(optimizer=opt, lr=0.1, weight_decay=0.5, momentum=0.0, schedule="constant", steps=10)
        tx = training.make_optimizer(cfg)
        upd, _ = tx.update(zeros, tx.init(params), params)
        # with zero gradients only weight decay moves anything: kernels, never 1-D parameters
        assert float(jnp.abs(upd["Dense_0"]["kernel"]).min()) > 0, opt
        for k in (("Dense_0", "bias"), ("BatchNorm_0", "scale"), ("BatchNorm_0", "bias")):
            assert float(jnp.abs(upd[k[0]][k[1]]).max()) == 0, (opt, k)
    # SGD with decay: update = -lr * wd * w, hand-derived
    cfg = TrainConfig(optimizer="sgd", lr=0.1, weight_decay=0.5, momentum=0.0, schedule="constant", steps=10)
    tx = training.make_optimizer(cfg)
    upd, _ = tx.update(zeros, tx.init(params), params)
    np.testing.assert_allclose(upd["Dense_0"]["kernel"], -0.05, rtol=1e-6)
    # warm-up then cosine: 0 at step 0, lr at the end of the warm-up, lr * alpha at the end
    sched = training.make_schedule(TrainConfig(lr=1.0, warmup_steps=10, steps=110, min_lr_ratio=0.1))
    assert float(sched(0)) == 0.0
    np.testing.assert_allclose(float(sched(5)), 0.5, rtol=1e-6)
    np.testing.assert_allclose(float(sched(10)), 1.0, rtol=1e-6)
    np.testing.assert_allclose(float(sched(60)), 0.1 + 0.9 * 0.5, rtol=1e-5)  # half-way through the cosine
    np.testing.assert_allclose(float(sched(110)), 0.1, rtol=1e-5)
    # clipping bounds the global norm
    cfg = TrainConfig(optimizer="sgd", lr=1.0, momentum=0.0, clip_norm=1.0, schedule="constant")
    tx = training.make_optimizer(cfg)
    g = jax.tree.map(lambda p: 10 * jnp.ones_like(p), params)
    upd, _ = tx.update(g, tx.init(params), params)
    np.testing.assert_allclose(float(optax.tree.norm(upd)), 1.0, rtol=1e-5)


def test_set_overrides_and_their_errors():
    cfg = tiny_task.TinyConfig()
    new = apply_overrides(cfg, ["steps=7", "lr=0.5", "optimizer=sgd", "nan_at=-1"])
    assert (new.steps, new.lr, new.optimizer) == (7, 0.5, "sgd")
    with pytest.raises(ValueError, match=r"unknown key 'stepz'.*valid keys: .*batch_size.*steps"):
        apply_overrides(cfg, ["stepz=3"])
    with pytest.raises(ValueError, match=r"--set steps: expected an integer, got 'many'"):
        apply_overrides(cfg, ["steps=many"])
    with pytest.raises(ValueError, match=r"key=value"):
        apply_overrides(cfg, ["steps"])
    with pytest.raises(ValueError, match=r"optimizer must be 'sgd', 'adam' or 'adamw'"):
        apply_overrides(cfg, ["optimizer=lion"])
    with pytest.raises(ValueError, match=r"steps must be >= 1"):
        apply_overrides(cfg, ["steps=0"])


def test_epoch_order_visits_each_example_once_an_epoch_and_shards_agree():
    from patient_jax.data.pipeline import ArraySource, EpochOrder

    order = EpochOrder(10, 3, seed=4)  # 3 steps an epoch, one example dropped each epoch
    assert order.position(0) == {"epoch": 0, "example": 0} and order.position(4) == {"epoch": 1, "example": 3}
    for e in range(3):
        seen = np.concatenate([order.indices(e * 3 + b) for b in range(3)])
        assert len(set(seen.tolist())) == 9 and set(seen.tolist()) <= set(range(10))
        np.testing.assert_array_equal(seen, np.asarray(jax.random.permutation(
            jax.random.fold_in(jax.random.PRNGKey(4), e), 10))[:9])  # the documented order, derived here
    assert not np.array_equal(order.permutation(0), order.permutation(1))
    # a shard [lo, hi) is that slice of the whole batch, keys included
    np.testing.assert_array_equal(np.concatenate([order.indices(7, 0, 1), order.indices(7, 1, 3)]), order.indices(7))
    ke = jax.random.fold_in(jax.random.PRNGKey(4), 2)
    np.testing.assert_array_equal(order.keys(7, 1, 3), np.stack([jax.random.fold_in(ke, p) for p in (4, 5)]))
    np.testing.assert_array_equal(EpochOrder(10, 3, seed=4, shuffle=False).indices(4), [3, 4, 5])
    with pytest.raises(ValueError, match="batch_size 11 is larger than the 10 frames"):
        EpochOrder(10, 11, what="frames")
    with pytest.raises(ValueError, match=r"rows \[2, 5\) are not inside a batch of 3"):
        order.indices(0, 2, 5)
    src = ArraySource({"a": np.arange(10), "b": np.arange(10) * 2}, 3, seed=4)
    got = src.batch(7, 0, 3)
    np.testing.assert_array_equal(got["a"], order.indices(7))
    np.testing.assert_array_equal(got["b"], 2 * got["a"])
    with pytest.raises(ValueError, match="one common first dimension"):
        ArraySource({"a": np.arange(10), "b": np.arange(9)}, 3)


def _recording_task(cfg, poison_grad_at=-1):
    """The tiny task, its loss also returning the key it was given (two uint32 words); at step
    `poison_grad_at` (a batch flag) a term of value 0 whose gradient is infinite."""
    task = tiny_task.make_task(cfg)
    inner, source = task.loss, task.data

    @jax.custom_vjp
    def zero_with_inf_grad(x):
        return 0.0 * x

    zero_with_inf_grad.defvjp(lambda x: (0.0 * x, None), lambda _, g: (jnp.where(g != 0, jnp.inf, 0.0),))

    def loss(params, bs, batch, key):
        total, terms, new_bs = inner(params, bs, batch, key)
        w = jax.tree.leaves(params)[0]
        bad = batch["poison"][0] * zero_with_inf_grad(jnp.sum(w))
        words = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
        return total + bad, {**terms, "key0": words[0], "key1": words[1]}, new_bs

    class Source:
        position = source.position

        def batch(self, step, lo, hi):
            b = source.batch(step, lo, hi)
            return {**b, "poison": np.full(hi - lo, float(step == poison_grad_at), np.float32)}

    return dataclasses.replace(task, loss=loss, data=Source(), evaluate=None)


def test_step_keys_and_logged_lr_against_values_derived_by_hand(tmp_path):
    cfg = tiny_task.TinyConfig(steps=6, warmup_steps=2, lr=0.01, min_lr_ratio=0.1, log_every=1, checkpoint_every=0,
                               seed=5)
    training.train(_recording_task(cfg), cfg, tmp_path / "run", progress=False)
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(1, 7))
    # the key of step t: fold_in(the state's rng, t), the rng the second half of split(PRNGKey(seed))
    # (split with the classic threefry, as the initial state is made)
    with jax.threefry_partitionable(False):
        rng = jax.random.split(jax.random.PRNGKey(cfg.seed))[1]
    for t, r in enumerate(rows):
        want = np.asarray(jax.random.fold_in(rng, t))
        assert [r["key0"], r["key1"]] == want.tolist(), t
    assert len({(r["key0"], r["key1"]) for r in rows}) == len(rows)  # a new key every step
    # the logged lr is the one of the update at that step: linear warm-up over 2, then a cosine to 0.1 lr
    for t, r in enumerate(rows):
        if t < 2:
            want = 0.01 * t / 2
        else:
            want = 0.01 * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * (t - 2) / (6 - 2))))
        assert r["lr"] == pytest.approx(want, rel=1e-5, abs=1e-9), t


def test_nan_guard_catches_a_finite_loss_with_a_non_finite_gradient(tmp_path):
    cfg = tiny_task.TinyConfig(steps=5, checkpoint_every=0, log_every=1)
    with pytest.raises(training.NonFiniteError, match=r"step 2: non-finite grad_norm") as e:
        training.train(_recording_task(cfg, poison_grad_at=2), cfg, tmp_path / "run", progress=False)
    assert "loss=nan" not in str(e.value)  # the loss itself was finite
    # the state saved is the last good one: two updates, not three
    _, meta = training.load_checkpoint(tmp_path / "run", "last")
    assert meta["step"] == 2

"""`patient-jax predict-all`: `predict` (and `refine`) over every frame of a dataset, in
batches, resumable, losing nothing.

    run_dataset(source, "synthetic-small", "out/all", batch=8)   # -> summary dict
    merge_parts("out/all", source)                               # after a multi-process run

**Records.** One JSON line per frame in `OUT/predictions.jsonl` (`record` lists the fields:
the frame's id and index, keypoints, confidence, the fusion score, the box, presence, betas,
pose, translation, 3D keypoints, the pelvis, the timing, and with `refine` the refined fit).
Each line is written whole and flushed before the next frame's, so a run killed at any moment
loses at most the line it was writing; the file is fsynced after every batch (a power loss
costs at most that batch).

**Resume.** A run starts by reading the file: every complete line is a finished frame and is
skipped; a last line without its newline, or one that does not parse, is cut off and its
frame predicted again. Frames are grouped into batches by their position in the source (batch
k holds this process's frames k*B .. k*B+B-1, the last padded with its own last frame), so a
resumed batch holds exactly the frames it held before and its outputs equal the first run's
bit for bit.

**Bad frames.** A frame that cannot be read (a missing file, a corrupt PNG, a wrong size) is
reported in `OUT/failed.jsonl` and the summary, with the reason, and the run goes on; it is
retried on the next run. A batch computes only on the frames that loaded.

**Reading ahead.** A thread reads the next batch's files while the device computes. Frames
reach the device as read (`source.load_raw`: uint8 RGB, depth in its file's units) and are
converted there with the readers' own float32 operations (`rgb / 255`, `depth / divisor`), so
the host does no float pass over them and `predict` sees the same inputs as from `load`.

**Devices and processes.** A batch is sharded over this process's devices (a 1-D `data`
mesh: the batch must divide by their count). With several `jax.distributed` processes, each
takes every P-th frame (process p the frames p, p+P, ...) and writes its own part files,
`predictions.part{p}-of-{P}.jsonl` and `summary.part{p}-of-{P}.json`; `merge_parts` (or
`predict-all --merge`) checks that every part finished and writes `predictions.jsonl` in the
source's order and `summary.json`.

**Summary.** `OUT/summary.json`: counts (frames, predicted, this run's, skipped as done,
failed with reasons), frames per second, devices and processes. With ground truth in the
source (an SLP tree with labels), `OUT/metrics.json` and `OUT/REPORT.md`: the quickstart's
tables (`evaluate.frames.evaluate_predictions`), per cover.

Letters: B batch, K = 14 keypoints, J = 24 joints.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P
from tqdm import tqdm

import smpl
from data_synth.slp_layout import KEYPOINT_NAMES
from patient_jax.devices import make_mesh
from patient_jax.evaluate.frames import evaluate_predictions
from patient_jax.evaluate.report import md_table, write_markdown
from patient_jax.geometry.table import TablePlane
from patient_jax.infer.bundles import load_pretrained
from patient_jax.infer.fitting import RefineConfig, refine
from patient_jax.infer.pipeline import predict_core
from patient_jax.infer.types import PredictParams
from patient_jax.version import __version__
from patient_jax.xla import jit

__all__ = ["run_dataset", "merge_parts", "read_records", "record", "part_name", "FLOAT_DIGITS"]


# decimals kept in the records, per quantity: px to a thousandth, metres to 10 microns
FLOAT_DIGITS = {"px": 3, "m": 5, "rad": 5, "unit": 4}


def part_name(kind: str, process: int, processes: int, ext: str) -> str:
    """`predictions.jsonl` for one process, else `predictions.part0-of-2.jsonl` (and likewise for `kind`)."""
    return f"{kind}.{ext}" if processes == 1 else f"{kind}.part{process}-of-{processes}.{ext}"


def read_records(path, repair: bool = False) -> list[dict]:
    """The complete records of a `predictions*.jsonl` (module docstring). A last line without
    its newline, or a line that does not parse, ends the good part; with `repair`, the file is
    cut there (the frames after it are predicted again)."""
    path = Path(path)
    if not path.is_file():
        return []
    data = path.read_bytes()
    out, good = [], 0
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break  # a half-written last line
        try:
            rec = json.loads(data[pos:nl])
            if not isinstance(rec, dict) or "frame" not in rec or "index" not in rec:
                raise ValueError("not a record")
        except ValueError:
            break
        out.append(rec)
        pos = good = nl + 1
    if repair and good < len(data):
        with open(path, "r+b") as f:
            f.truncate(good)
    return out


def _r(a, digits: int):
    return np.round(np.asarray(a, np.float64), digits).tolist()


def record(frame_id: str, index: int, pred: dict, timing: dict, refined: dict | None = None) -> dict:
    """One frame's record from `predict`'s outputs for that frame (`Prediction` fields, numpy)."""
    px, m, rad, u = (FLOAT_DIGITS[k] for k in ("px", "m", "rad", "unit"))
    rec = {"frame": frame_id, "index": int(index),
           "keypoints_px": _r(pred["keypoints"], px), "confidence": _r(pred["confidence"], u),
           "keypoints_rgb_px": _r(pred["keypoints_rgb"], px), "keypoints_depth_px": _r(pred["keypoints_depth"], px),
           "score_rgb_more_reliable": _r(pred["score"], u), "box_x0_y0_side_px": _r(pred["box"], px),
           "presence": _r(pred["presence"], u), "betas": _r(pred["betas"], u), "pose_axis_angle": _r(pred["pose"], rad),
           "transl_m": _r(pred["transl"], m), "keypoints3d_m": _r(pred["keypoints3d"], m),
           "pelvis_m": _r(pred["joints3d"][0], m)}
    if refined is not None:
        rec["refined"] = {"betas": _r(refined["betas"], u), "pose_axis_angle": _r(refined["pose"], rad),
                          "transl_m": _r(refined["transl"], m), "keypoints3d_m": _r(refined["keypoints3d"], m),
                          "pelvis_m": _r(refined["joints3d"][0], m), "fit_quality": _r(refined["quality"], u),
                          "hypothesis": int(refined["hypothesis"])}
    rec["timing_s"] = {k: round(float(v), 4) for k, v in timing.items()}
    return rec


class _Writer:
    """Appends lines to a file, each flushed to the OS before the call returns (a killed process
    loses nothing written); `sync` (after each batch) fsyncs them to the disk as well."""

    def __init__(self, path: Path):
        self.f = open(path, "ab")

    def write(self, rec: dict) -> None:
        self.f.write((json.dumps(rec, separators=(",", ":")) + "\n").encode())
        self.f.flush()

    def sync(self) -> None:
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.sync()
        self.f.close()


def _reader(source, groups, out_q: queue.Queue, stop: threading.Event) -> None:
    """The read-ahead thread: each group's frames loaded (or their errors) onto `out_q`."""
    try:
        for g in groups:
            if stop.is_set():
                return
            frames, errors, t0 = [], [], time.perf_counter()
            for i in g:
                try:
                    rgb, depth, div, K = source.load_raw(i)
                    frames.append((i, (rgb, depth, div), K))
                except (OSError, ValueError) as e:
                    errors.append((i, f"{type(e).__name__}: {e}"))
            out_q.put((g, frames, errors, time.perf_counter() - t0))
    except Exception as e:  # noqa: BLE001 - anything else ends the run in the main thread, not silently here
        out_q.put(e)
        return
    out_q.put(None)


def _fixed_shape(frames, shape_of_first):
    """Frames whose size differs from the run's first are failures (one compile a shape), as are
    frames `predict` would refuse (`_check_raw`)."""
    good, bad = [], []
    for i, raw, K in frames:
        if raw[0].shape[:2] != shape_of_first:
            bad.append((i, f"ValueError: the frame is {raw[0].shape[:2]}, the run's frame size {shape_of_first}"))
            continue
        why = _check_raw(*raw, K)
        if why:
            bad.append((i, f"ValueError: {why}"))
        else:
            good.append((i, raw, K))
    return good, bad


def _check_raw(rgb, depth, div, K) -> str:
    """`predict`'s input rules (`infer.types.check_input`) on one frame before its conversion:
    the reason it would be refused, or ''."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[-1] != 3 or depth.shape != rgb.shape[:2]:
        return f"expected RGB [H, W, 3] uint8 and depth [H, W], got {rgb.shape} {rgb.dtype} and {depth.shape}"
    if min(depth.shape) < 32:
        return f"the frame must be at least 32 x 32 px, got {depth.shape}"
    if np.issubdtype(depth.dtype, np.floating) and (not np.all(np.isfinite(depth)) or np.any(depth < 0)):
        return "depth has non-finite or negative values (mark missing depth with 0)"
    if not np.any(depth > 0):
        return "all depth is missing (0)"
    K = np.asarray(K)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"intrinsics must be a finite 3 x 3 matrix with positive focal lengths, got {K.shape}"
    return ""


def _predict_frames(params, rgb, depth, div, K):
    """`predict_core` on frames before their conversion: `rgb [B, H, W, 3]` uint8, `depth [B, H, W]`
    (metres x `div`); the same float32 operations as the readers' (`rgb / 255`, `depth / div`)."""
    x = jnp.concatenate([rgb.astype(jnp.float32) / 255.0, (depth.astype(jnp.float32) / div)[..., None]], -1)
    return predict_core(params, x, K)


_predict_raw = jit(_predict_frames)


def run_dataset(source, weights, out, batch: int = 8, refine_cfg: RefineConfig | None = None,
                table: TablePlane | None = None, meshes: bool = False, progress: bool = True,
                process: tuple[int, int] | None = None, devices=None) -> dict:
    """Predict every frame of `source` (`serve.sources`) with `weights` (a name, a bundle path or
    `PredictParams`) into `out` (module docstring). `refine_cfg`: also `refine` each frame
    (with `table`, a calibration, for every frame, else each frame's own fit). `meshes`: write
    `meshes/<id>.ply` too. `process`: `(index, count)` (default `jax.process_index()`,
    `jax.process_count()`). `devices`: this process's devices (default its local devices).
    Returns this process's summary (also written)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if int(batch) != batch or batch < 1:
        raise ValueError(f"predict-all: batch must be a whole number >= 1, got {batch}")
    p, n_proc = process if process is not None else (jax.process_index(), jax.process_count())
    if not 0 <= p < n_proc:
        raise ValueError(f"predict-all: process {p} of {n_proc}")
    devs = list(devices) if devices is not None else jax.local_devices()
    if batch % len(devs):
        raise ValueError(f"predict-all: the batch ({batch}) must divide by this process's device count ({len(devs)})")
    if table is not None and not isinstance(table, TablePlane):
        raise ValueError(f"predict-all: table must be a geometry.TablePlane (a calibration), got {type(table).__name__}")
    params = weights if isinstance(weights, PredictParams) else load_pretrained(weights)
    mesh = make_mesh(devs)
    shard, repl = NamedSharding(mesh, P("data")), NamedSharding(mesh, P())
    params_d = jax.device_put(params, repl)
    run = _predict_raw

    pred_path = out / part_name("predictions", p, n_proc, "jsonl")
    fail_path = out / part_name("failed", p, n_proc, "jsonl")
    done = {r["index"] for r in read_records(pred_path, repair=True)}
    fail_path.unlink(missing_ok=True)  # failures are retried; this run's are written anew
    mine = list(range(p, len(source), n_proc))
    groups = [mine[k:k + batch] for k in range(0, len(mine), batch)]
    todo_groups = [g for g in groups if any(i not in done for i in g)]
    skipped = sum(1 for i in mine if i in done)
    if meshes:
        (out / "meshes").mkdir(exist_ok=True)
    body = params.body

    writer, fails = _Writer(pred_path), _Writer(fail_path)
    q: queue.Queue = queue.Queue(maxsize=2)
    stop = threading.Event()
    th = threading.Thread(target=_reader, args=(source, todo_groups, q, stop), daemon=True)
    failed, new, compute_s, read_s, shape = [], 0, 0.0, 0.0, None
    t_start = time.perf_counter()
    bar = tqdm(total=len(mine), initial=skipped, desc="predict-all", unit="frame", disable=not progress,
               dynamic_ncols=True)
    th.start()
    try:
        while True:
            item = q.get()
            if item is None:
                break
            if isinstance(item, Exception):
                raise item
            g, frames, errors, t_read = item
            pre_done = sum(1 for i in g if i in done)
            read_s += t_read
            if frames and shape is None:
                shape = frames[0][1][0].shape[:2]
            if frames:
                frames, wrong = _fixed_shape(frames, shape)
                errors = errors + wrong
            for i, why in errors:
                failed.append({"frame": source.ids[i], "index": i, "reason": why})
                fails.write(failed[-1])
            if frames:
                t0 = time.perf_counter()
                full = frames + [frames[-1]] * (batch - len(frames))
                rgb = np.stack([f[1][0] for f in full])
                divs = {f[1][2] for f in full}
                dtypes = {f[1][1].dtype for f in full}
                if len(divs) == 1 and len(dtypes) == 1:  # as read: the conversion runs on the device
                    depth, div = np.stack([f[1][1] for f in full]), np.float32(divs.pop())
                else:
                    depth = np.stack([f[1][1].astype(np.float32) / np.float32(f[1][2]) for f in full])
                    div = np.float32(1.0)
                K = np.stack([np.asarray(f[2], np.float32) for f in full])
                args = (rgb, depth, div, K)
                if len(devs) > 1:
                    args = (jax.device_put(rgb, shard), jax.device_put(depth, shard), div, jax.device_put(K, shard))
                pr = run(params_d, *args)
                pr_np = jax.tree.map(np.asarray, jax.device_get(pr))
                ref_np = None
                if refine_cfg is not None:
                    # on the host's arrays: refine runs on the default device, whatever the batch's sharding
                    x = np.concatenate([rgb.astype(np.float32) / np.float32(255.0),
                                        (depth.astype(np.float32) / div)[..., None]], -1)
                    r, aux = refine(body, pr_np, x, K, refine_cfg,
                                    None if table is None else [table] * batch)
                    ref_np = {**{k: np.asarray(getattr(r, k)) for k in ("betas", "pose", "transl", "keypoints3d",
                                                                         "joints3d", "vertices")},
                              "quality": np.asarray(aux["quality"]), "hypothesis": np.asarray(aux["hypothesis"])}
                dt = time.perf_counter() - t0
                compute_s += dt
                per = {"read": t_read / max(len(frames), 1), "compute": dt / len(frames)}
                for j, (i, _, _) in enumerate(frames):
                    if i in done:
                        continue
                    one = {k: getattr(pr_np, k)[j] for k in ("keypoints", "confidence", "keypoints_rgb",
                                                              "keypoints_depth", "score", "box", "presence", "betas",
                                                              "pose", "transl", "keypoints3d", "joints3d")}
                    refd = None if ref_np is None else {k: v[j] for k, v in ref_np.items()}
                    if meshes:
                        v = (refd or {}).get("vertices", pr_np.vertices[j])
                        smpl.save_mesh(out / "meshes" / f"{source.ids[i].replace('/', '_')}.ply", v, body)
                    writer.write(record(source.ids[i], i, one, per, refd))
                    done.add(i)
                    new += 1
            writer.sync()  # once a batch: a machine that loses power loses at most this batch's records
            bar.update(len(g) - pre_done)
            bar.set_postfix(fps=f"{new / max(time.perf_counter() - t_start, 1e-9):.2f}")
    finally:
        stop.set()
        bar.close()
        writer.close()
        fails.close()
    wall = time.perf_counter() - t_start
    summary = {"source": source.description, "frames": len(source), "this_process_frames": len(mine),
               "predicted": len(done & set(mine)), "new": new, "skipped_done": skipped, "failed": failed,
               "wall_s": round(wall, 2), "compute_s": round(compute_s, 2), "read_s": round(read_s, 2),
               "frames_per_s": round(new / wall, 3) if new else 0.0, "batch": batch, "devices": len(devs),
               "process": p, "processes": n_proc, "weights": str(weights) if not isinstance(weights, PredictParams)
               else "PredictParams", "refine": refine_cfg is not None, "version": __version__,
               "complete": len(done & set(mine)) + len(failed) == len(mine),
               "note": "trained on synthetic data only; not validated on patients; not a medical device"}
    (out / part_name("summary", p, n_proc, "json")).write_text(json.dumps(summary, indent=1))
    if n_proc == 1:
        _metrics(source, read_records(pred_path), body, out)
    return summary


def merge_parts(out, source=None, body: smpl.BodyModel | None = None) -> dict:
    """After a run over P processes: every part checked complete, `predictions.jsonl` written in
    the source's order (atomically), the summaries combined into `summary.json`, and with
    `source` (for its ground truth) the metrics. Returns the merged summary."""
    out = Path(out)
    parts = sorted(out.glob("summary.part*-of-*.json"))
    if not parts:
        raise FileNotFoundError(f"predict-all --merge: no summary.part*-of-*.json under {out}")
    sums = [json.loads(pth.read_text()) for pth in parts]
    n_proc = sums[0]["processes"]
    have = sorted(s["process"] for s in sums)
    if have != list(range(n_proc)) or any(s["processes"] != n_proc for s in sums):
        raise ValueError(f"predict-all --merge: parts of processes {have} under {out}, expected 0..{n_proc - 1}")
    unfinished = [s["process"] for s in sums if not s["complete"]]
    if unfinished:
        raise ValueError(f"predict-all --merge: processes {unfinished} did not finish; run them again (they resume)")
    recs = []
    for k in range(n_proc):
        recs += read_records(out / part_name("predictions", k, n_proc, "jsonl"))
    recs.sort(key=lambda r: r["index"])
    tmp = out / "predictions.jsonl.tmp"
    with open(tmp, "w") as f:
        for r in recs:
            f.write(json.dumps(r, separators=(",", ":")) + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out / "predictions.jsonl")
    failed = sorted((x for s in sums for x in s["failed"]), key=lambda x: x["index"])
    with open(out / "failed.jsonl", "w") as f:
        f.writelines(json.dumps(x) + "\n" for x in failed)
    wall = max(s["wall_s"] for s in sums)
    new = sum(s["new"] for s in sums)
    summary = {**{k: sums[0][k] for k in ("source", "frames", "batch", "weights", "refine", "version", "note")},
               "predicted": len(recs), "new": new, "skipped_done": sum(s["skipped_done"] for s in sums),
               "failed": failed, "wall_s": wall, "frames_per_s": round(new / wall, 3) if new and wall else 0.0,
               "devices": sum(s["devices"] for s in sums), "processes": n_proc, "complete": True,
               "parts": [p.name for p in parts]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if source is not None:
        _metrics(source, recs, body if body is not None else load_pretrained("synthetic-small").body, out)
    return summary


def _metrics(source, recs: list[dict], body, out: Path) -> dict | None:
    """`metrics.json` and `REPORT.md` from the records and the source's truth (None without any)."""
    if not recs:
        return None
    rows = [source.truth(r["index"]) for r in recs]
    if any(r is None for r in rows):
        return None
    f = lambda k: np.array([r[k] for r in recs], np.float32)  # noqa: E731
    pred = SimpleNamespace(keypoints=f("keypoints_px"), keypoints_rgb=f("keypoints_rgb_px"),
                           keypoints_depth=f("keypoints_depth_px"), keypoints3d=f("keypoints3d_m"),
                           betas=f("betas"), score=f("score_rgb_more_reliable"))
    res = evaluate_predictions(pred, rows, body)
    (out / "metrics.json").write_text(json.dumps({"frames": len(recs), "per_cover": res,
                                                  "keypoints": list(KEYPOINT_NAMES)}, indent=1, default=float))
    cols = [k for k in res["all"] if k != "frames"]
    lines = ["# predict-all: metrics against the source's ground truth", "",
             f"{source.description}; {len(recs)} frames. 2D errors in depth-frame px, PCK@0.3 in % (14 joints; "
             "`_12_`: the paper's Table 4 limb joints), the mesh in mm where the frames carry 3D truth "
             "(synthetic scenes).", ""]
    lines += md_table(["cover", "frames", *cols], [[c, r["frames"], *[f"{r[k]:.2f}" for k in cols]]
                                                    for c, r in res.items()])
    write_markdown(out / "REPORT.md", lines)
    return res

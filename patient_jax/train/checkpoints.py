"""Checkpoints (orbax `CheckpointManager`) in `WORKDIR/checkpoints/last` (every
`checkpoint_every` steps and at the end; the last `keep`) and `WORKDIR/checkpoints/best`
(the best by the task's eval metric). Each holds the state and a JSON part: the data
position, the config, the best metric so far. Half-written or unreadable ones are set aside
(`checkpoints/unusable/`) with a warning. `infer.runs.load_checkpoint` reads them back
without a model.
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import jax

from patient_jax.infer.runs import load_checkpoint, warn

__all__ = ["checkpoint_managers", "save_checkpoint", "restore_newest", "latest_variables"]

_TMP = re.compile(r".*orbax-checkpoint-tmp.*")


def checkpoint_managers(workdir: Path, keep: int):
    """Orbax managers `(last, best)` under `workdir/checkpoints/{last,best}` (synchronous saves;
    `last` keeps `keep`, `best` keeps one)."""
    import orbax.checkpoint as ocp  # heavy: loaded when the loop first checkpoints

    root = workdir / "checkpoints"
    opts = dict(create=True, enable_async_checkpointing=False)
    last = ocp.CheckpointManager((root / "last").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=keep,
                                                                                                 **opts))
    best = ocp.CheckpointManager((root / "best").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=1,
                                                                                                 **opts))
    return last, best


def save_checkpoint(mngr, state, meta: dict) -> int:
    """Save `state` with the JSON `meta` at its step (once: a step already saved is kept)."""
    import orbax.checkpoint as ocp  # heavy: loaded when the loop first checkpoints

    step = int(jax.device_get(state.step))
    if step in mngr.all_steps():
        return step
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
              force=True)
    mngr.wait_until_finished()
    return step


def _incomplete(root: Path) -> list[Path]:
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if _TMP.match(p.name) or (p.is_dir() and p.name.isdigit()
                                                                      and not (p / "_CHECKPOINT_METADATA").exists()))


def _set_aside(path: Path, why: str):
    """Move a checkpoint folder that cannot be used to `checkpoints/unusable/` (kept for a look)."""
    dest = path.parent.parent / "unusable" / f"{path.parent.name}-{path.name}-{int(time.time() * 1000)}"
    warn(f"skipping {why} checkpoint {path}; moved to {dest}")
    if jax.process_index() == 0:
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(path), str(dest))


def restore_newest(mngr, abstract, root: Path):
    """Yields `(step, meta, restore)` for the checkpoints, newest first. Half-written ones (an
    orbax temporary folder, or a step folder without its commit metadata) and unreadable ones
    are set aside with a warning, so the run falls back to the previous one."""
    import orbax.checkpoint as ocp  # heavy: loaded when the loop first checkpoints

    for p in _incomplete(root):
        _set_aside(p, "a half-written (interrupted)")
    mngr.reload()
    for step in sorted(mngr.all_steps(), reverse=True):
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # noqa: BLE001 - any failure means this checkpoint is unusable
            _set_aside(root / str(step), f"an unreadable ({type(e).__name__}: {str(e)[:200]})")
            mngr.reload()
            continue

        def restore(s=step):
            try:
                return mngr.restore(s, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
            except Exception as e:  # noqa: BLE001
                _set_aside(root / str(s), f"an unreadable ({type(e).__name__}: {str(e)[:200]})")
                mngr.reload()
                return None
        yield step, meta, restore


def latest_variables(workdir) -> dict:
    return load_checkpoint(workdir, "last")[0]

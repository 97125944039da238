"""The training loop: state, optimizer, one jitted step, checkpoints with exact resume,
data parallelism over a device mesh (and over processes), logging and a NaN guard.

Shaped after big_vision's `train.py` (see `shared/design/training-loop.md`), as a
library: an experiment describes itself as a `Task` (model init, loss, data source,
evaluator) and calls `train(task, cfg, workdir)`.

Letters: B global batch, b a process's part of it (B / processes).

- `TrainState`: a pytree of `step`, `params`, `batch_stats`, `opt_state` and `rng` (a
  raw `PRNGKey`). The step's key is `fold_in(rng, step)`, so a resumed run draws the same
  keys.
- `make_optimizer(cfg)`: optax SGD with momentum, Adam or AdamW, a linear warm-up and a
  cosine (or constant) schedule, gradient clipping; weight decay skips every 1-D
  parameter (batch norm, layer norm, biases).
- Data: a `DataSource` gives the examples `lo:hi` of the global batch of any step,
  deterministically (`batch(step, lo, hi)`), and the data position of a step
  (`position(step) -> {"epoch", "example"}`). Each process builds only its own part
  and `jax.make_array_from_process_local_data` assembles the global batch, sharded
  along the mesh's `data` axis; the state is replicated.
- Checkpoints (orbax `CheckpointManager`) in `WORKDIR/checkpoints/last` (every
  `checkpoint_every` steps and at the end; the last `keep`) and
  `WORKDIR/checkpoints/best` (the best by the task's eval metric). Each holds the state
  and a JSON part: the data position, the config, the best metric so far. Running again
  on the same workdir resumes from the newest complete checkpoint; half-written or
  unreadable ones are skipped with a warning. A checkpoint of another config is refused.
- Logging: `metrics.jsonl` (a line per `log_every` steps: step, loss, each loss term,
  lr, gradient/parameter/update norms, examples_per_s, and the eval metrics at eval
  steps), a tqdm bar, `curves.png` (rewritten at each eval), `config.json`,
  `summary.json` and a one-line summary.
- NaN guard: a step whose loss or gradients are not finite leaves the state unchanged
  (inside the jitted step); the loop saves that last good state and raises
  `NonFiniteError` naming the step and the loss terms.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import queue
import re
import shutil
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm import tqdm

from patient_jax.config import TrainConfig, config_diff, config_to_dict
from patient_jax.xla import jit

__all__ = ["TrainState", "Task", "DataSource", "NonFiniteError", "make_optimizer", "make_schedule",
           "decay_mask", "make_mesh", "create_train_state", "make_train_step", "global_batch", "train",
           "load_checkpoint", "latest_variables", "initialize_distributed", "Prefetcher", "local_range",
           "checkpoint_managers", "save_checkpoint", "restore_newest"]

log = logging.getLogger("patient_jax.training")

# sharded random numbers identical for any sharding (already the default in recent jax)
jax.config.update("jax_threefry_partitionable", True)


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: the number of updates applied
    params: Any
    batch_stats: Any  # {} for models without batch norm
    opt_state: Any
    rng: jax.Array  # raw PRNGKey (uint32 [2])

    @property
    def variables(self) -> dict:
        v = {"params": self.params}
        if self.batch_stats:
            v["batch_stats"] = self.batch_stats
        return v


class DataSource(Protocol):
    """Deterministic data: the same step always gives the same batch."""

    def batch(self, step: int, lo: int, hi: int) -> dict:
        """Examples `lo:hi` of step `step`'s global batch: a dict of arrays `[hi - lo, ...]`."""

    def position(self, step: int) -> dict:
        """Where the data stands before step `step`: `{"epoch": e, "example": i}`."""


@dataclasses.dataclass
class Task:
    """What an experiment gives the loop.

    init(key, batch) -> variables `{"params": ..., "batch_stats": ...}` (batch_stats optional).
    loss(params, batch_stats, batch, key) -> (loss, terms: dict of scalars, new_batch_stats).
    data: a `DataSource`.
    evaluate(variables) -> dict of floats (means of per-example metrics), or None.
    best_metric / best_mode: the eval metric that picks the best checkpoint ("min" or "max").
    init_from(variables) -> variables: the `init=` start (weights from another run), or None.
    on_end(state, workdir): called once at the end (e.g. export a backbone), or None.
    describe: a short name for the logs.
    """

    init: Callable
    loss: Callable
    data: DataSource
    evaluate: Callable | None = None
    best_metric: str | None = None
    best_mode: str = "min"
    init_from: Callable | None = None
    on_end: Callable | None = None
    describe: str = "train"


class NonFiniteError(FloatingPointError):
    """A step's loss or gradients were not finite; the last good state was saved."""


# --------------------------------------------------------------------------- optimizer

def make_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up from 0 over `warmup_steps`, then cosine decay to `lr * min_lr_ratio`
    at `steps` (or constant)."""
    warm = min(cfg.warmup_steps, cfg.steps)
    if cfg.schedule == "cosine":
        main = optax.cosine_decay_schedule(cfg.lr, max(cfg.steps - warm, 1), alpha=cfg.min_lr_ratio)
    else:
        main = optax.constant_schedule(cfg.lr)
    if warm == 0:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, cfg.lr, warm), main], [warm])


def decay_mask(params) -> Any:
    """True for the leaves weight decay applies to: every parameter with ndim > 1 (kernels);
    biases and batch/layer-norm scales and offsets (1-D) are excluded."""
    return jax.tree.map(lambda p: jnp.ndim(p) > 1, params)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    sched = make_schedule(cfg)
    parts = []
    if cfg.clip_norm > 0:
        parts.append(optax.clip_by_global_norm(cfg.clip_norm))
    if cfg.optimizer == "sgd":
        if cfg.weight_decay:
            parts.append(optax.add_decayed_weights(cfg.weight_decay, mask=decay_mask))
        parts.append(optax.sgd(sched, momentum=cfg.momentum or None))
    elif cfg.optimizer == "adam":
        if cfg.weight_decay:  # coupled L2, as torch's Adam(weight_decay=)
            parts.append(optax.add_decayed_weights(cfg.weight_decay, mask=decay_mask))
        parts.append(optax.adam(sched))
    else:
        parts.append(optax.adamw(sched, weight_decay=cfg.weight_decay, mask=decay_mask))
    return optax.chain(*parts)


# --------------------------------------------------------------------------- devices

def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> bool:
    """`jax.distributed.initialize` from the arguments or the environment
    (`JAX_COORDINATOR_ADDRESS`, `JAX_NUM_PROCESSES`, `JAX_PROCESS_ID`; or whatever jax
    detects itself, e.g. SLURM, when only `PATIENT_JAX_DISTRIBUTED=1` is set). Returns
    whether it initialised. On the CPU the collectives go through gloo."""
    coordinator = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and os.environ.get("JAX_NUM_PROCESSES"):
        num_processes = int(os.environ["JAX_NUM_PROCESSES"])
    if process_id is None and os.environ.get("JAX_PROCESS_ID"):
        process_id = int(os.environ["JAX_PROCESS_ID"])
    auto = os.environ.get("PATIENT_JAX_DISTRIBUTED") == "1"
    if coordinator is None and not auto:
        return False
    if coordinator is not None and (num_processes is None or process_id is None):
        raise ValueError("distributed training needs the coordinator address, the process count and this "
                         "process's id (--coordinator, --num-processes, --process-id, or JAX_COORDINATOR_ADDRESS, "
                         "JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    if num_processes is not None and not 0 <= (process_id or 0) < num_processes:
        raise ValueError(f"process id {process_id} must be in [0, {num_processes})")
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # noqa: BLE001 - option absent in some jax builds; GPUs do not need it
        pass
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                               process_id=process_id)
    return True


def make_mesh(devices=None) -> Mesh:
    """A 1-D mesh with axis `data` over `devices` (default: every device of every process)."""
    devs = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devs.reshape(-1), ("data",))


def local_range(cfg: TrainConfig, mesh: Mesh) -> tuple[int, int]:
    """The rows `[lo, hi)` of the global batch this process makes (checks the batch divides)."""
    n = mesh.devices.size
    if cfg.batch_size % n:
        raise ValueError(f"the global batch size {cfg.batch_size} must divide by the device count {n}")
    procs = jax.process_count()
    if cfg.batch_size % procs:
        raise ValueError(f"the global batch size {cfg.batch_size} must divide by the process count {procs}")
    b = cfg.batch_size // procs
    return jax.process_index() * b, (jax.process_index() + 1) * b


def global_batch(local: dict, mesh: Mesh, global_size: int) -> dict:
    """This process's part of a batch -> global arrays sharded along `data`."""
    sh = NamedSharding(mesh, P("data"))

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_process_local_data(sh, x, (global_size,) + x.shape[1:])
    return jax.tree.map(put, local)


class Prefetcher:
    """Builds `source.batch(step, lo, hi)` for steps `start..stop-1` on a thread, `depth` ahead.
    Iterating gives `(step, batch, seconds the consumer waited)`."""

    def __init__(self, source: DataSource, start: int, stop: int, lo: int, hi: int, depth: int = 2):
        self._q: queue.Queue = queue.Queue(maxsize=max(depth, 1))
        self._stop = threading.Event()
        self._steps = range(start, stop)

        def work():
            try:
                for s in self._steps:
                    if self._stop.is_set():
                        return
                    item = (s, source.batch(s, lo, hi))
                    while not self._stop.is_set():
                        try:
                            self._q.put(item, timeout=0.1)
                            break
                        except queue.Full:
                            continue
            except BaseException as e:  # noqa: BLE001 - re-raised in the consumer
                self._q.put(("error", e))
        self._thread = threading.Thread(target=work, daemon=True, name="prefetch")
        self._thread.start()

    def __iter__(self) -> Iterator[tuple[int, dict, float]]:
        for _ in self._steps:
            t0 = time.perf_counter()
            item = self._q.get()
            if item[0] == "error":
                raise item[1]
            yield item[0], item[1], time.perf_counter() - t0

    def close(self):
        self._stop.set()
        try:
            while True:
                self._q.get_nowait()
        except queue.Empty:
            pass


# --------------------------------------------------------------------------- state and step

def create_train_state(task: Task, cfg: TrainConfig, tx: optax.GradientTransformation, mesh: Mesh,
                       example_batch: dict):
    """The initial state, created by shape first and then directly replicated on the mesh.
    Returns `(state, abstract_state)`; `example_batch` only gives shapes."""
    repl = NamedSharding(mesh, P())
    key = jax.random.PRNGKey(cfg.seed)
    shapes = jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), example_batch)

    def init(key):
        k_init, k_train = jax.random.split(key)
        # zeros of the example's shapes: a concrete batch closed over would become a constant
        v = task.init(k_init, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes))
        if "params" not in v:
            raise ValueError("Task.init must return a dict with 'params'")
        params = v["params"]
        bs = v.get("batch_stats", {})
        return TrainState(step=jnp.zeros((), jnp.int32), params=params, batch_stats=bs,
                          opt_state=tx.init(params), rng=k_train)

    # The initial parameters draw their random numbers with the classic (non-partitionable)
    # threefry: the state is made replicated, so nothing is lost, and its lowering of the many
    # small initialiser draws compiles about 3x faster on the CPU (7.4 s -> 2.5 s, HRNet-micro).
    with jax.threefry_partitionable(False):
        abstract = jax.eval_shape(init, key)
        state = jit(init, out_shardings=repl)(key)
    abstract = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=repl), abstract)
    return state, abstract


def _norm(tree) -> jax.Array:
    return optax.tree.norm(tree) if jax.tree.leaves(tree) else jnp.zeros(())


def make_train_step(task: Task, tx: optax.GradientTransformation, schedule: optax.Schedule, mesh: Mesh):
    """`train_step(state, batch) -> (state, metrics)`, jitted with the state donated, the batch
    sharded along `data` and the state replicated. A non-finite loss or gradient leaves the
    state as it was (metrics["finite"] is False)."""
    repl = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))

    def step_fn(state: TrainState, batch):
        key = jax.random.fold_in(state.rng, state.step)

        def loss_fn(params):
            loss, terms, new_bs = task.loss(params, state.batch_stats, batch, key)
            return loss, (terms, new_bs)

        (loss, (terms, new_bs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        gnorm = _norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        new = TrainState(step=state.step + 1, params=params, batch_stats=new_bs, opt_state=opt_state, rng=state.rng)
        new = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, state)
        metrics = {"loss": loss, **{k: v for k, v in terms.items()}, "grad_norm": gnorm,
                   "param_norm": _norm(params), "update_norm": _norm(updates),
                   "lr": jnp.asarray(schedule(state.step), jnp.float32), "finite": finite}
        return new, metrics

    return jit(step_fn, donate_argnums=(0,), in_shardings=(repl, data), out_shardings=(repl, repl))


# --------------------------------------------------------------------------- checkpoints

_TMP = re.compile(r".*orbax-checkpoint-tmp.*")


def checkpoint_managers(workdir: Path, keep: int):
    """Orbax managers `(last, best)` under `workdir/checkpoints/{last,best}` (synchronous saves;
    `last` keeps `keep`, `best` keeps one)."""
    import orbax.checkpoint as ocp

    root = workdir / "checkpoints"
    opts = dict(create=True, enable_async_checkpointing=False)
    last = ocp.CheckpointManager((root / "last").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=keep,
                                                                                                 **opts))
    best = ocp.CheckpointManager((root / "best").absolute(), options=ocp.CheckpointManagerOptions(max_to_keep=1,
                                                                                                 **opts))
    return last, best


def save_checkpoint(mngr, state: TrainState, meta: dict) -> int:
    """Save `state` with the JSON `meta` at its step (once: a step already saved is kept)."""
    import orbax.checkpoint as ocp

    step = int(jax.device_get(state.step))
    if step in mngr.all_steps():
        return step
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)),
              force=True)
    mngr.wait_until_finished()
    return step


def _warn(msg: str):
    warnings.warn(msg, RuntimeWarning, stacklevel=3)
    print(f"warning: {msg}", file=sys.stderr)


def _incomplete(root: Path) -> list[Path]:
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if _TMP.match(p.name) or (p.is_dir() and p.name.isdigit()
                                                                      and not (p / "_CHECKPOINT_METADATA").exists()))


def _set_aside(path: Path, why: str):
    """Move a checkpoint folder that cannot be used to `checkpoints/unusable/` (kept for a look)."""
    dest = path.parent.parent / "unusable" / f"{path.parent.name}-{path.name}-{int(time.time() * 1000)}"
    _warn(f"skipping {why} checkpoint {path}; moved to {dest}")
    if jax.process_index() == 0:
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(path), str(dest))


def restore_newest(mngr, abstract, root: Path):
    """Yields `(step, meta, restore)` for the checkpoints, newest first. Half-written ones (an
    orbax temporary folder, or a step folder without its commit metadata) and unreadable ones
    are set aside with a warning, so the run falls back to the previous one."""
    import orbax.checkpoint as ocp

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


def _tree_signature(tree) -> dict:
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(k): [list(np.shape(v)), str(np.asarray(v).dtype) if not hasattr(v, "dtype")
                                      else str(v.dtype)] for k, v in flat}


def _check_config(meta_cfg: dict, cfg_dict: dict, where: Path):
    diff = config_diff(meta_cfg, cfg_dict)
    if diff:
        raise ValueError(f"the checkpoint in {where} was written by another config; differences (checkpoint -> now): "
                         f"{'; '.join(diff)}. Use another --workdir, or the checkpoint's settings.")


def _check_shapes(meta_sig: dict | None, sig: dict, where: Path):
    if meta_sig is None:
        return
    diff = [f"{k}: {meta_sig.get(k)} -> {sig.get(k)}" for k in sorted(set(meta_sig) | set(sig))
            if meta_sig.get(k) != sig.get(k)]
    if diff:
        more = f" (and {len(diff) - 8} more)" if len(diff) > 8 else ""
        raise ValueError(f"the checkpoint in {where} holds another architecture; parameters that differ "
                         f"(checkpoint -> now): {'; '.join(diff[:8])}{more}")


def load_checkpoint(workdir, which: str = "best") -> tuple[dict, dict]:
    """`(variables, meta)` of a run's checkpoint, read as plain numpy trees (no model needed).
    `which`: "best" (falls back to "last" when the run had no evaluator) or "last"."""
    import orbax.checkpoint as ocp

    workdir = Path(workdir)
    if which not in ("best", "last"):
        raise ValueError(f"which must be 'best' or 'last', got {which!r}")
    order = ["best", "last"] if which == "best" else ["last"]
    for name in order:
        root = workdir / "checkpoints" / name
        if not root.is_dir():
            continue
        mngr = ocp.CheckpointManager(root.absolute(), options=ocp.CheckpointManagerOptions(create=False))
        for step in sorted(mngr.all_steps(), reverse=True):
            try:
                r = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(),
                                                               meta=ocp.args.JsonRestore()))
            except Exception as e:  # noqa: BLE001
                _warn(f"skipping unreadable checkpoint {root / str(step)}: {type(e).__name__}: {e}")
                continue
            st = r["state"]
            v = {"params": jax.tree.map(np.asarray, st["params"])}
            if st.get("batch_stats"):
                v["batch_stats"] = jax.tree.map(np.asarray, st["batch_stats"])
            return v, r["meta"]
    raise FileNotFoundError(f"no checkpoint under {workdir / 'checkpoints'} (train a run there first)")


def latest_variables(workdir) -> dict:
    return load_checkpoint(workdir, "last")[0]


# --------------------------------------------------------------------------- logging

def _to_py(v):
    v = np.asarray(v)
    return v.item() if v.ndim == 0 else v.tolist()


def _truncate_metrics(path: Path, last_step: int):
    """Drop lines past `last_step` (written after the checkpoint a resumed run starts from)."""
    if not path.is_file():
        return
    keep = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line).get("step", 0) <= last_step:
                keep.append(line)
        except ValueError:
            continue  # a line cut by a kill
    path.write_text("".join(x + "\n" for x in keep))


def _unit(key: str) -> str:
    for suffix, unit in (("_px", "px"), ("_mm", "mm"), ("_m", "m")):
        if key.endswith(suffix):
            return unit
    return "score"


def write_curves(metrics_path: Path, out: Path, eval_keys=()):
    """`curves.png`: the loss terms (log scale when they span decades), the learning rate, and
    the headline eval metrics against the step, one panel per unit (px, mm, scores). Per-group
    breakdowns (`eval/x/cover1`) stay in metrics.jsonl only."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(x) for x in metrics_path.read_text().splitlines() if x.strip()] if metrics_path.is_file() else []
    if not rows:
        return
    skip = {"step", "lr", "examples_per_s", "grad_norm", "param_norm", "update_norm", "wait_s", "time_s", "epoch",
            "example"}
    train_keys = [k for k in rows[-1] if k not in skip and not k.startswith("eval/")]
    ev = sorted({k for r in rows for k in r if k.startswith("eval/") and "/" not in k[5:]})
    units = sorted({_unit(k) for k in ev}, key=["px", "mm", "m", "score"].index)
    fig, axes = plt.subplots(1, 2 + len(units), figsize=(5 * (2 + len(units)), 4), squeeze=False)
    axes = axes[0]
    lo_hi = []
    for k in train_keys:
        pts = [(r["step"], r[k]) for r in rows if k in r and isinstance(r[k], (int, float))]
        if pts:
            axes[0].plot(*zip(*pts), label=k, lw=1)
            lo_hi += [v for _, v in pts]
    pos = [v for v in lo_hi if v > 0]
    if pos and len(pos) == len(lo_hi) and max(pos) / min(pos) > 100:
        axes[0].set_yscale("log")
    axes[0].set_xlabel("step")
    axes[0].set_title("training loss terms")
    axes[0].legend(fontsize=7, loc="upper right", framealpha=0.6)
    pts = [(r["step"], r["lr"]) for r in rows if "lr" in r]
    if pts:
        axes[1].plot(*zip(*pts))
    axes[1].set_title("learning rate")
    axes[1].set_xlabel("step")
    for ax, unit in zip(axes[2:], units):
        for k in ev:
            if _unit(k) != unit:
                continue
            pts = [(r["step"], r[k]) for r in rows if k in r and isinstance(r[k], (int, float))]
            if pts:
                ax.plot(*zip(*pts), "o-", label=k[5:], ms=3)
        ax.set_title(f"eval ({unit})" if unit != "score" else "eval (scores)")
        ax.set_xlabel("step")
        ax.legend(fontsize=7, loc="best", framealpha=0.6)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


# --------------------------------------------------------------------------- the loop

def _is_better(value, best, mode):
    if best is None:
        return True
    return value < best if mode == "min" else value > best


def train(task: Task, cfg: TrainConfig, workdir, *, mesh: Mesh | None = None, progress: bool = True,
          max_steps: int | None = None, step_fn=None) -> dict:
    """Train `task` with `cfg` in `workdir` (resuming from its newest checkpoint). Returns the
    summary dict (also `summary.json`). `max_steps` stops early (for tests and benchmarks)
    as if killed after that step, without the end-of-run work. `step_fn`: a step already
    built by `make_train_step` for this task, config and mesh (benchmarks reuse its compile)."""
    workdir = Path(workdir)
    lead = jax.process_index() == 0
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = mesh or make_mesh()
    lo, hi = local_range(cfg, mesh)
    cfg_dict = config_to_dict(cfg)
    cfg_dict["_config_class"] = type(cfg).__name__
    tx = make_optimizer(cfg)
    schedule = make_schedule(cfg)
    if lead:
        print(f"{task.describe}: process {jax.process_index()}/{jax.process_count()}, "
              f"{mesh.devices.size} device(s) ({jax.devices()[0].platform}), global batch {cfg.batch_size}, "
              f"{cfg.steps} steps -> {workdir}", file=sys.stderr)

    # shapes first: one example batch (this process's part) for init
    example = task.data.batch(0, lo, hi)
    gex = global_batch(example, mesh, cfg.batch_size)
    t0 = time.perf_counter()
    state, abstract = create_train_state(task, cfg, tx, mesh, gex)
    sig = _tree_signature({"params": abstract.params, "batch_stats": abstract.batch_stats})
    last_mngr, best_mngr = checkpoint_managers(workdir, cfg.keep)
    best_value, start = None, "scratch"
    for step, meta, restore in restore_newest(last_mngr, abstract, workdir / "checkpoints" / "last"):
        _check_config(meta.get("config", {}), cfg_dict, workdir / "checkpoints" / "last" / str(step))
        _check_shapes(meta.get("signature"), sig, workdir / "checkpoints" / "last" / str(step))
        restored = restore()
        if restored is None:
            continue
        state = restored
        best_value = meta.get("best_value")
        start = f"resumed from step {step}"
        break
    else:
        if task.init_from is not None:
            v = task.init_from(state.variables)
            state = state.replace(params=v["params"], batch_stats=v.get("batch_stats", state.batch_stats))
            state = state.replace(opt_state=tx.init(state.params))
            state = jax.device_put(state, NamedSharding(mesh, P()))
            start = "initialised from another run (init=)"
    first = int(jax.device_get(state.step))
    if lead:
        (workdir / "config.json").write_text(json.dumps(cfg_dict, indent=2))
        _truncate_metrics(workdir / "metrics.jsonl", first)
        print(f"{task.describe}: {start}; starting at step {first} "
              f"({json.dumps(task.data.position(first))})", file=sys.stderr)
    step_fn = step_fn or make_train_step(task, tx, schedule, mesh)

    def meta_for(st: TrainState):
        s = int(jax.device_get(st.step))
        return {"step": s, **task.data.position(s), "config": cfg_dict, "signature": sig, "best_value": best_value,
                "best_metric": task.best_metric}

    timing = {"compile_s": None, "save_s": [], "eval_s": [], "restore_s": time.perf_counter() - t0}
    metrics_f = open(workdir / "metrics.jsonl", "a") if lead else None
    stop = cfg.steps if max_steps is None else min(cfg.steps, max_steps)
    bar = tqdm(total=cfg.steps, initial=first, desc=task.describe, disable=not (progress and lead),
               dynamic_ncols=True)
    pf = Prefetcher(task.data, first, stop, lo, hi, cfg.prefetch)
    last_eval, last_metrics = {}, {}
    t_mark, n_mark, wait = time.perf_counter(), 0, 0.0
    steady_t, steady_n = 0.0, 0
    try:
        for step, local, waited in pf:
            batch = global_batch(local, mesh, cfg.batch_size)
            wait += waited
            ts = time.perf_counter()
            state, m = step_fn(state, batch)
            m = jax.device_get(m)
            dt = time.perf_counter() - ts
            if timing["compile_s"] is None:
                timing["compile_s"] = dt
            else:
                steady_t += dt + waited
                steady_n += 1
            done = step + 1
            n_mark += 1
            if not bool(m["finite"]):
                bad = [k for k, v in m.items() if k not in ("finite",) and not np.all(np.isfinite(v))]
                terms = ", ".join(f"{k}={float(m[k]):.4g}" for k in m if k not in ("finite",))
                saved = save_checkpoint(last_mngr, state, meta_for(state))
                raise NonFiniteError(f"step {step}: non-finite {', '.join(bad) or 'values'} ({terms}); the state "
                                     f"was not updated and the last good state (step {saved}) is saved in "
                                     f"{workdir / 'checkpoints' / 'last' / str(saved)}")
            record = None
            if done % cfg.log_every == 0 or done == cfg.steps:
                now = time.perf_counter()
                eps = n_mark * cfg.batch_size / max(now - t_mark, 1e-9)
                record = {"step": done, **{k: _to_py(v) for k, v in m.items() if k != "finite"},
                          "examples_per_s": eps, "wait_s": wait, **task.data.position(done)}
                t_mark, n_mark, wait = now, 0, 0.0
                bar.set_postfix(loss=f"{float(m['loss']):.4g}", ex_s=f"{eps:.1f}")
            bar.update(1)
            last_metrics = m
            is_eval = task.evaluate is not None and (done == cfg.steps or (cfg.eval_every and
                                                                            done % cfg.eval_every == 0))
            if is_eval:
                te = time.perf_counter()
                ev = {f"eval/{k}": float(v) for k, v in task.evaluate(state.variables).items()}
                timing["eval_s"].append(time.perf_counter() - te)
                last_eval = ev
                record = {**(record or {"step": done}), **ev}
                bm = f"eval/{task.best_metric}" if task.best_metric else None
                if bm and bm in ev and _is_better(ev[bm], best_value, task.best_mode):
                    best_value = ev[bm]
                    save_checkpoint(best_mngr, state, meta_for(state))
            if record is not None and lead:
                metrics_f.write(json.dumps(record) + "\n")
                metrics_f.flush()
            if is_eval and lead:
                write_curves(workdir / "metrics.jsonl", workdir / "curves.png")
            if (cfg.checkpoint_every and done % cfg.checkpoint_every == 0) or done == cfg.steps:
                tsv = time.perf_counter()
                save_checkpoint(last_mngr, state, meta_for(state))
                timing["save_s"].append(time.perf_counter() - tsv)
    finally:
        pf.close()
        bar.close()
        if metrics_f:
            metrics_f.close()
    final = int(jax.device_get(state.step))
    summary = {"task": task.describe, "steps": final, "start": start, "workdir": str(workdir),
               "final": {k: _to_py(v) for k, v in last_metrics.items() if k != "finite"}, "eval": last_eval,
               "best_metric": task.best_metric, "best_value": best_value,
               "examples_per_s": steady_n * cfg.batch_size / steady_t if steady_t else None,
               "compile_s": timing["compile_s"], "save_s": float(np.mean(timing["save_s"])) if timing["save_s"] else None,
               "eval_s": float(np.sum(timing["eval_s"])) if timing["eval_s"] else None,
               "start_s": timing["restore_s"], "devices": int(mesh.devices.size), "processes": jax.process_count()}
    if final < cfg.steps:  # stopped early on purpose (max_steps)
        summary["state"] = state
        return summary
    if lead:
        if not (workdir / "curves.png").exists() or task.evaluate is None:
            write_curves(workdir / "metrics.jsonl", workdir / "curves.png")
    if task.on_end is not None:
        task.on_end(state, workdir)
    if lead:
        (workdir / "summary.json").write_text(json.dumps({k: v for k, v in summary.items()}, indent=2, default=str))
        ev = ", ".join(f"{k[5:]}={v:.4g}" for k, v in last_eval.items())
        eps = summary["examples_per_s"] or 0.0
        print(f"{task.describe}: {final} steps, loss {float(last_metrics.get('loss', float('nan'))):.4g}"
              f"{', ' + ev if ev else ''}, {eps:.1f} examples/s, {start}", file=sys.stderr)
    summary["state"] = state
    return summary

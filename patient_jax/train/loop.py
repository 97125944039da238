"""The training loop: state, optimizer, one jitted step, exact resume, data parallelism
over a device mesh (and over processes), logging and a NaN guard.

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
  along the mesh's `data` axis; the state is replicated (`train.distributed`).
- Checkpoints: `train.checkpoints`. Running again on the same workdir resumes from the
  newest complete checkpoint, periodic (`last`) or best (`best`: a kill between the two
  saves of one step loses nothing). A checkpoint of another config is refused.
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
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
from tqdm import tqdm

from patient_jax.train.checkpoints import checkpoint_managers, restore_newest, save_checkpoint
from patient_jax.train.config import TrainConfig, config_diff, config_to_dict
from patient_jax.train.curves import write_curves
from patient_jax.train.distributed import global_batch, local_range, make_mesh
from patient_jax.xla import jit

__all__ = ["TrainState", "Task", "DataSource", "NonFiniteError", "make_optimizer", "make_schedule",
           "decay_mask", "create_train_state", "make_train_step", "train", "Prefetcher"]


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


def _is_better(value, best, mode):
    if best is None:
        return True
    return value < best if mode == "min" else value > best


# --------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class _Run:
    """What the loop's named steps share: the fixed parts of one `train` call."""

    task: Task
    cfg: TrainConfig
    workdir: Path
    mesh: Mesh
    lo: int
    hi: int
    cfg_dict: dict
    signature: dict
    lead: bool
    last_mngr: Any
    best_mngr: Any
    best_value: float | None = None

    def meta(self, state: TrainState) -> dict:
        """A checkpoint's JSON part for `state`."""
        s = int(jax.device_get(state.step))
        return {"step": s, **self.task.data.position(s), "config": self.cfg_dict, "signature": self.signature,
                "best_value": self.best_value, "best_metric": self.task.best_metric}


def _newest_checkpoints(run: _Run, abstract):
    """`(step, meta, restore, folder)` of the usable checkpoints in `checkpoints/last` and
    `checkpoints/best`, newest step first (`last` first at a tie). The best one holds the whole
    state at its step too: a kill between its save and the periodic one at the same step (or
    during that save) would otherwise send the run back a whole `checkpoint_every`, or to step 0."""
    found = []
    for order, (name, mngr) in enumerate((("last", run.last_mngr), ("best", run.best_mngr))):
        root = run.workdir / "checkpoints" / name
        found += [(step, order, meta, restore, root / str(step)) for step, meta, restore in
                  restore_newest(mngr, abstract, root)]
    for step, _, meta, restore, where in sorted(found, key=lambda t: (-t[0], t[1])):
        yield step, meta, restore, where


def _restore_or_init(run: _Run, tx, example: dict) -> tuple[TrainState, str]:
    """The newest usable checkpoint of `run.workdir` (checked against the config and the
    architecture), else a fresh state (or the task's `init_from`). Returns `(state, how)`."""
    state, abstract = create_train_state(run.task, run.cfg, tx, run.mesh, example)
    run.signature = _tree_signature({"params": abstract.params, "batch_stats": abstract.batch_stats})
    for step, meta, restore, where in _newest_checkpoints(run, abstract):
        _check_config(meta.get("config", {}), run.cfg_dict, where)
        _check_shapes(meta.get("signature"), run.signature, where)
        restored = restore()
        if restored is None:
            continue
        run.best_value = meta.get("best_value")
        return restored, f"resumed from step {step}" + (" (checkpoints/best)" if where.parent.name == "best" else "")
    if run.task.init_from is None:
        return state, "scratch"
    v = run.task.init_from(state.variables)
    state = state.replace(params=v["params"], batch_stats=v.get("batch_stats", state.batch_stats))
    state = state.replace(opt_state=tx.init(state.params))
    return jax.device_put(state, NamedSharding(run.mesh, P())), "initialised from another run (init=)"


def _check_finite(run: _Run, state: TrainState, step: int, m: dict) -> None:
    """The NaN guard's end: save the (unchanged) last good state and raise `NonFiniteError`."""
    bad = [k for k, v in m.items() if k != "finite" and not np.all(np.isfinite(v))]
    terms = ", ".join(f"{k}={float(m[k]):.4g}" for k in m if k != "finite")
    saved = save_checkpoint(run.last_mngr, state, run.meta(state))
    raise NonFiniteError(f"step {step}: non-finite {', '.join(bad) or 'values'} ({terms}); the state was not "
                         f"updated and the last good state (step {saved}) is saved in "
                         f"{run.workdir / 'checkpoints' / 'last' / str(saved)}")


def _after_step(run: _Run, state: TrainState, done: int, m: dict, record: dict | None, timing: dict,
                metrics_f) -> dict:
    """The log, eval and checkpoint block after step `done`: the eval (and the best
    checkpoint), the `metrics.jsonl` line, the curves, the periodic checkpoint. Returns the
    eval metrics (`{}` when there was no eval)."""
    cfg, task = run.cfg, run.task
    ev = {}
    is_eval = task.evaluate is not None and (done == cfg.steps or (cfg.eval_every and done % cfg.eval_every == 0))
    if is_eval:
        te = time.perf_counter()
        ev = {f"eval/{k}": float(v) for k, v in task.evaluate(state.variables).items()}
        timing["eval_s"].append(time.perf_counter() - te)
        record = {**(record or {"step": done}), **ev}
        bm = f"eval/{task.best_metric}" if task.best_metric else None
        if bm and bm in ev and _is_better(ev[bm], run.best_value, task.best_mode):
            run.best_value = ev[bm]
            save_checkpoint(run.best_mngr, state, run.meta(state))
    if record is not None and run.lead:
        metrics_f.write(json.dumps(record) + "\n")
        metrics_f.flush()
    if is_eval and run.lead:
        write_curves(run.workdir / "metrics.jsonl", run.workdir / "curves.png")
    if (cfg.checkpoint_every and done % cfg.checkpoint_every == 0) or done == cfg.steps:
        tsv = time.perf_counter()
        save_checkpoint(run.last_mngr, state, run.meta(state))
        timing["save_s"].append(time.perf_counter() - tsv)
    return ev


def _step_loop(run: _Run, state: TrainState, step_fn, first: int, stop: int, progress: bool, timing: dict):
    """Steps `first..stop-1`: the prefetched batch, the jitted step, the NaN guard, the log
    line, then `_after_step`. Returns `(state, last metrics, last eval)`."""
    cfg, task = run.cfg, run.task
    metrics_f = open(run.workdir / "metrics.jsonl", "a") if run.lead else None
    bar = tqdm(total=cfg.steps, initial=first, desc=task.describe, disable=not (progress and run.lead),
               dynamic_ncols=True)
    pf = Prefetcher(task.data, first, stop, run.lo, run.hi, cfg.prefetch)
    last_eval, last_metrics = {}, {}
    t_mark, n_mark, wait = time.perf_counter(), 0, 0.0
    try:
        for step, local, waited in pf:
            batch = global_batch(local, run.mesh, cfg.batch_size)
            wait += waited
            ts = time.perf_counter()
            state, m = step_fn(state, batch)
            m = jax.device_get(m)
            dt = time.perf_counter() - ts
            if timing["compile_s"] is None:
                timing["compile_s"] = dt
            else:
                timing["steady_s"] += dt + waited
                timing["steady_n"] += 1
            done = step + 1
            n_mark += 1
            if not bool(m["finite"]):
                _check_finite(run, state, step, m)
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
            last_eval = _after_step(run, state, done, m, record, timing, metrics_f) or last_eval
    finally:
        pf.close()
        bar.close()
        if metrics_f:
            metrics_f.close()
    return state, last_metrics, last_eval


def _summary(run: _Run, state: TrainState, start: str, last_metrics: dict, last_eval: dict, timing: dict) -> dict:
    """The run's summary dict (`summary.json`'s content)."""
    cfg = run.cfg
    return {"task": run.task.describe, "steps": int(jax.device_get(state.step)), "start": start,
            "workdir": str(run.workdir), "final": {k: _to_py(v) for k, v in last_metrics.items() if k != "finite"},
            "eval": last_eval, "best_metric": run.task.best_metric, "best_value": run.best_value,
            "examples_per_s": timing["steady_n"] * cfg.batch_size / timing["steady_s"] if timing["steady_s"] else None,
            "compile_s": timing["compile_s"],
            "save_s": float(np.mean(timing["save_s"])) if timing["save_s"] else None,
            "eval_s": float(np.sum(timing["eval_s"])) if timing["eval_s"] else None,
            "start_s": timing["restore_s"], "devices": int(run.mesh.devices.size), "processes": jax.process_count()}


def _finish(run: _Run, state: TrainState, summary: dict, last_metrics: dict, last_eval: dict) -> None:
    """The end of a complete run: the curves, the task's `on_end`, `summary.json`, one line."""
    if run.lead and (not (run.workdir / "curves.png").exists() or run.task.evaluate is None):
        write_curves(run.workdir / "metrics.jsonl", run.workdir / "curves.png")
    if run.task.on_end is not None:
        run.task.on_end(state, run.workdir)
    if run.lead:
        (run.workdir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        ev = ", ".join(f"{k[5:]}={v:.4g}" for k, v in last_eval.items())
        eps = summary["examples_per_s"] or 0.0
        print(f"{run.task.describe}: {summary['steps']} steps, loss {float(last_metrics.get('loss', float('nan'))):.4g}"
              f"{', ' + ev if ev else ''}, {eps:.1f} examples/s, {summary['start']}", file=sys.stderr)


def train(task: Task, cfg: TrainConfig, workdir, *, mesh: Mesh | None = None, progress: bool = True,
          max_steps: int | None = None, step_fn=None) -> dict:
    """Train `task` with `cfg` in `workdir` (resuming from its newest checkpoint). Returns the
    summary dict (also `summary.json`), with the final `state`. `max_steps` stops early (for
    tests and benchmarks) as if killed after that step, without the end-of-run work.
    `step_fn`: a step already built by `make_train_step` for this task, config and mesh
    (benchmarks reuse its compile)."""
    jax.config.update("jax_threefry_partitionable", True)  # sharded random numbers identical for any sharding
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    mesh = mesh or make_mesh()
    lo, hi = local_range(cfg, mesh)
    tx, schedule = make_optimizer(cfg), make_schedule(cfg)
    run = _Run(task, cfg, workdir, mesh, lo, hi, {**config_to_dict(cfg), "_config_class": type(cfg).__name__}, {},
               jax.process_index() == 0, *checkpoint_managers(workdir, cfg.keep))
    if run.lead:
        print(f"{task.describe}: process {jax.process_index()}/{jax.process_count()}, "
              f"{mesh.devices.size} device(s) ({jax.devices()[0].platform}), global batch {cfg.batch_size}, "
              f"{cfg.steps} steps -> {workdir}", file=sys.stderr)
    t0 = time.perf_counter()
    # shapes first: one example batch (this process's part) for init
    state, start = _restore_or_init(run, tx, global_batch(task.data.batch(0, lo, hi), mesh, cfg.batch_size))
    first = int(jax.device_get(state.step))
    if run.lead:
        (workdir / "config.json").write_text(json.dumps(run.cfg_dict, indent=2))
        _truncate_metrics(workdir / "metrics.jsonl", first)
        print(f"{task.describe}: {start}; starting at step {first} ({json.dumps(task.data.position(first))})",
              file=sys.stderr)
    step_fn = step_fn or make_train_step(task, tx, schedule, mesh)
    timing = {"compile_s": None, "save_s": [], "eval_s": [], "restore_s": time.perf_counter() - t0,
              "steady_s": 0.0, "steady_n": 0}
    stop = cfg.steps if max_steps is None else min(cfg.steps, max_steps)
    state, last_metrics, last_eval = _step_loop(run, state, step_fn, first, stop, progress, timing)
    summary = _summary(run, state, start, last_metrics, last_eval, timing)
    if summary["steps"] >= cfg.steps:  # not stopped early on purpose (max_steps)
        _finish(run, state, summary, last_metrics, last_eval)
    summary["state"] = state
    return summary

"""Compilation settings for patient-jax's jitted functions on the CPU.

`jit(fun, **kw)` is `jax.jit` plus, when the default backend is the CPU,
per-computation XLA options (they do not touch `XLA_FLAGS` or any other
computation in the process):

- `xla_cpu_experimental_ynn_fusion_type=""`: convolutions go to XLA's Eigen
  kernels, which use every core, instead of the YNNPACK fusions that run
  HRNet-sized convolutions on one core (2x slower at 64 x 64 x 32) and the
  weight gradient of a 7x7 stride-2 stem 4.5x slower;
- `xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_COMPILE`: the default preset
  duplicates the elementwise residual sums of a deep network into every later
  fusion (HRNet-W32 at batch 1: 120 ms instead of 86 ms), and compiles 5x slower.

`experiments/benchmarks/bench_models.py --xla-options default` measures the
difference. `compiler_options()` returns the dict for a given backend.

**A persistent compilation cache** (`enable_compilation_cache`): compiled executables are
kept on disk, so that a second run of the same command on the same machine loads them instead
of compiling again (`patient-jax predict` on one frame: README, "Warm start"). The `patient-jax`
CLI turns it on for every command; library callers call `patient_jax.enable_compilation_cache()`
(or set JAX's own `jax_compilation_cache_dir`, which is then left alone). The folder is
`$PATIENT_JAX_CACHE_DIR`, else `$XDG_CACHE_HOME/patient-jax/xla`, else
`~/.cache/patient-jax/xla`; `PATIENT_JAX_CACHE_DIR=off` (or `--no-cache`) disables it, and then
nothing is written.

**The host allocator** (`tune_host_allocator`): XLA's CPU runtime takes each call's outputs and
temporaries in fresh blocks of tens of MB. glibc serves blocks above its mmap threshold (at most
32 MB, adjusted dynamically) with `mmap` and unmaps them when freed, so every call page-faults all
of its memory in again, which on the 2-core machine costs more than the arithmetic: writing a
59 MB batch of heatmaps took 37 ms fresh and 5 ms into reused memory. `tune_host_allocator()`
raises the threshold to 1 GiB, stops trimming and keeps one arena for every thread (`mallopt`;
with per-thread arenas, blocks freed by XLA's worker threads were still unmapped), so freed
blocks are reused; the process keeps its peak memory instead of returning it to the system.
Call it early, before JAX starts its threads. The CLI, the experiment
scripts and the benchmarks call it (the benchmarks before both implementations run, so a peer
measured in the same process gets it too); `PATIENT_JAX_MALLOC=off` leaves the allocator alone.
Outside glibc (macOS, musl) it does nothing and returns False.

**Roofline** (`matmul_ops`, `time_matmul_ops`): the matrix products and convolutions of a
computation, each with its FLOPs (XLA's cost analysis of the op alone), how often one run of the
computation executes it, and its time when run alone with the options above.
`experiments/benchmarks/bench_roofline.py` sets the FLOPs against the machine's matmul peak for
the networks behind the performance floors.

`init_variables(model, rngs, *args)` is `model.init` under one such jit, with the
initialisers' random numbers drawn by the classic (non-partitionable) threefry:
Flax's many small draws lower to a graph that otherwise compiles 3-4x slower
(HRNet-tiny: 22 s jitted, 31 s eager, 6.9 s this way). The values differ from the
partitionable stream's, and are as random.
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import jax
import jax.extend

__all__ = ["CPU_COMPILER_OPTIONS", "compiler_options", "init_variables", "jit", "enable_compilation_cache",
           "default_cache_dir", "CACHE_ENV", "MALLOC_ENV", "tune_host_allocator", "MatmulOp", "matmul_ops",
           "time_matmul_ops"]

CACHE_ENV = "PATIENT_JAX_CACHE_DIR"
MALLOC_ENV = "PATIENT_JAX_MALLOC"
_OFF = ("off", "0", "none", "false", "no")

CPU_COMPILER_OPTIONS: dict[str, Any] = {
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE",
}


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8  # glibc's mallopt parameters (malloc.h)
_allocator_tuned: bool | None = None


def tune_host_allocator(mmap_threshold: int = 1 << 30) -> bool:
    """Lets glibc's malloc reuse freed blocks below `mmap_threshold` bytes instead of unmapping
    them (module docstring). Idempotent; returns whether the setting is in effect (False
    outside glibc, when `PATIENT_JAX_MALLOC=off`, or when glibc refused it)."""
    global _allocator_tuned
    if not 0 < mmap_threshold < 2 ** 31:
        raise ValueError(f"mmap_threshold must be in (0, 2**31) bytes, got {mmap_threshold}")
    if _allocator_tuned is not None:
        return _allocator_tuned
    _allocator_tuned = False
    if os.environ.get(MALLOC_ENV, "").strip().lower() in _OFF:
        return False
    try:
        import ctypes
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _allocator_tuned = (bool(mallopt(_M_MMAP_THRESHOLD, mmap_threshold))
                        and bool(mallopt(_M_TRIM_THRESHOLD, 2 ** 31 - 1)) and bool(mallopt(_M_ARENA_MAX, 1)))
    return _allocator_tuned


def default_cache_dir() -> Path | None:
    """The cache folder from the environment (module docstring); None when it is switched off."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return None if env.strip().lower() in _OFF or not env.strip() else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "patient-jax" / "xla"


def enable_compilation_cache(path=None, enabled: bool = True, min_compile_s: float = 0.0) -> Path | None:
    """Turn on JAX's persistent compilation cache in `path` (default `default_cache_dir()`) for
    every computation that takes at least `min_compile_s` to compile. Returns the folder, or
    None when disabled (`enabled=False` or the environment says off: nothing is written then).
    A folder the user set in JAX's own `jax_compilation_cache_dir` is kept."""
    if not enabled:
        return None
    current = jax.config.jax_compilation_cache_dir
    if current and path is None:
        return Path(current)
    folder = Path(path).expanduser() if path is not None else default_cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(e.errno, f"cannot create the compilation cache folder (set {CACHE_ENV} to move it, or "
                      f"to 'off'): {e.strerror}", str(folder)) from None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def compiler_options(backend: str | None = None) -> dict[str, Any] | None:
    """The options `jit` adds for `backend` (default: JAX's default backend); None off the CPU."""
    backend = backend or jax.default_backend()
    return dict(CPU_COMPILER_OPTIONS) if backend == "cpu" else None


class _Jitted:
    """`jax.jit(fun, **kwargs)` made at the first call (or attribute access, e.g. `.lower`), so
    that a module-level `jit(...)` does not start JAX's backend at import time
    (`jax.distributed.initialize` must come first). Called on tracers (under `jax.grad` or an
    outer jit) it is a plain `jax.jit`: compiler options are for the top level only."""

    def __init__(self, fun: Callable, kwargs: dict):
        self._fun, self._kwargs, self._jitted, self._nested = fun, kwargs, None, None
        self.__wrapped__ = fun
        self.__name__ = getattr(fun, "__name__", "jitted")
        self.__doc__ = getattr(fun, "__doc__", None)

    def _get(self):
        if self._jitted is None:
            kw = dict(self._kwargs)
            opts = compiler_options()
            if opts:
                kw["compiler_options"] = {**opts, **(kw.get("compiler_options") or {})}
            self._jitted = jax.jit(self._fun, **kw)
        return self._jitted

    def __call__(self, *args, **kwargs):
        try:
            return self._get()(*args, **kwargs)
        except ValueError as e:
            if "compiler_options" not in str(e) or "top-level" not in str(e):
                raise
        # inside a staging transformation (jax.grad, an outer jit): JAX takes compiler options only
        # at the top level, so the nested call is a plain jax.jit
        if self._nested is None:
            self._nested = jax.jit(self._fun, **self._kwargs)
        return self._nested(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fun: Callable, **kwargs) -> Callable:
    """`jax.jit(fun, **kwargs)` with `compiler_options()` merged under any given ones (made
    when first called)."""
    return _Jitted(fun, kwargs)


def init_variables(model, rngs, *args, **kwargs) -> dict:
    """`model.init(rngs, *args, **kwargs)`, jitted once, with the classic threefry (see above).
    `rngs`: a key or a dict of keys (`{"params": k, "dropout": k2}`); `args` are arrays (traced),
    `kwargs` are static."""
    with jax.threefry_partitionable(False):
        return jit(lambda r, a: model.init(r, *a, **kwargs))(rngs, args)


# ---------------------------------------------------------------- roofline

MATMUL_PRIMITIVES = ("dot_general", "conv_general_dilated")


class MatmulOp(NamedTuple):
    """One distinct matrix product or convolution of a computation.

    primitive: "dot_general" or "conv_general_dilated"; `avals`: its operands' abstract
    values (shape, dtype); `params`: the primitive's parameters; `count`: how many times one
    run of the computation executes it (a `lax.scan` body counts its length); `flops`: per
    execution, from XLA's cost analysis of the op compiled alone (2 per multiply-add; padding
    and dilation zeros not counted)."""

    primitive: str
    avals: tuple
    params: dict
    count: int
    flops: float

    def fn(self) -> Callable:
        """The op alone, as a function of its two operands."""
        return _bind_by_name(self)


def _sub_jaxprs(value):
    """The jaxprs inside an equation's parameter (a ClosedJaxpr, a Jaxpr, or tuples of them)."""
    if isinstance(value, jax.extend.core.ClosedJaxpr):
        yield value.jaxpr
    elif isinstance(value, jax.extend.core.Jaxpr):
        yield value
    elif isinstance(value, (tuple, list)):
        for v in value:
            yield from _sub_jaxprs(v)


def _collect(jaxpr, mult: int, found: dict, key_order: list) -> None:
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name in MATMUL_PRIMITIVES:
            avals = tuple(jax.ShapeDtypeStruct(v.aval.shape, v.aval.dtype) for v in eqn.invars)
            key = (name, tuple((a.shape, str(a.dtype)) for a in avals), repr(sorted(eqn.params.items())))
            if key not in found:
                found[key] = [name, avals, dict(eqn.params), 0]
                key_order.append(key)
            found[key][3] += mult
            continue
        if name == "while":
            if any(e.primitive.name in MATMUL_PRIMITIVES for j in _sub_jaxprs(eqn.params["body_jaxpr"])
                   for e in j.eqns):
                raise ValueError("matmul_ops: a while loop runs matrix products an unknown number of times; "
                                 "count a computation without one (or with lax.scan)")
        if name == "cond":
            branches = [j for j in _sub_jaxprs(eqn.params["branches"])]
            if any(e.primitive.name in MATMUL_PRIMITIVES for j in branches for e in j.eqns):
                raise ValueError("matmul_ops: a lax.cond branch holds matrix products; which runs is data-dependent")
            continue
        inner = mult * int(eqn.params["length"]) if name == "scan" else mult
        for v in eqn.params.values():
            for j in _sub_jaxprs(v):
                _collect(j, inner, found, key_order)


def _cost_flops(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float((ca or {}).get("flops", float("nan")))


def matmul_ops(fun: Callable, *args, **kwargs) -> list[MatmulOp]:
    """The distinct matrix products and convolutions that one call `fun(*args, **kwargs)` runs
    (traced with `jax.make_jaxpr`, through jit, custom_vjp/jvp and scan bodies), in first-use
    order, each with its count and FLOPs (`MatmulOp`). Raises ValueError for a while loop or a
    cond branch that holds one (their counts depend on the data)."""
    jaxpr = jax.make_jaxpr(fun)(*args, **kwargs)
    found, order = {}, []
    _collect(jaxpr.jaxpr, 1, found, order)
    out = []
    for key in order:
        _, avals, params, count = found[key]
        op = MatmulOp(key[0], avals, params, count, float("nan"))
        out.append(op._replace(flops=_cost_flops(jax.jit(_bind_by_name(op)).lower(*avals).compile())))
    return out


def time_matmul_ops(ops: list[MatmulOp], min_time_s: float = 0.2, min_reps: int = 3,
                    key: jax.Array | None = None) -> list[float]:
    """Seconds per execution of each op run alone (jitted with `jit`'s options, on uniform random
    operands, after a warm-up; the median over at least `min_reps` runs and `min_time_s`)."""
    key = jax.random.PRNGKey(0) if key is None else key
    out = []
    for i, op in enumerate(ops):
        ks = jax.random.split(jax.random.fold_in(key, i), len(op.avals))
        xs = [jax.random.uniform(k, a.shape, a.dtype) for k, a in zip(ks, op.avals)]
        f = jit(_bind_by_name(op))
        jax.block_until_ready(f(*xs))
        ts, t_all = [], time.perf_counter()
        while len(ts) < min_reps or time.perf_counter() - t_all < min_time_s:
            t0 = time.perf_counter()
            jax.block_until_ready(f(*xs))
            ts.append(time.perf_counter() - t0)
        out.append(statistics.median(ts))
    return out


def _bind_by_name(op: MatmulOp):
    from jax import lax  # the two primitives' public wrappers, by name

    if op.primitive == "dot_general":
        p = op.params
        return lambda a, b: lax.dot_general(a, b, p["dimension_numbers"], precision=p.get("precision"),
                                            preferred_element_type=p.get("preferred_element_type"))
    p = op.params
    return lambda a, b: lax.conv_general_dilated(
        a, b, p["window_strides"], p["padding"], p["lhs_dilation"], p["rhs_dilation"], p["dimension_numbers"],
        p["feature_group_count"], p["batch_group_count"], precision=p.get("precision"),
        preferred_element_type=p.get("preferred_element_type"))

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

`init_variables(model, rngs, *args)` is `model.init` under one such jit, with the
initialisers' random numbers drawn by the classic (non-partitionable) threefry:
Flax's many small draws lower to a graph that otherwise compiles 3-4x slower
(HRNet-tiny: 22 s jitted, 31 s eager, 6.9 s this way). The values differ from the
partitionable stream's, and are as random.
"""

from __future__ import annotations

from typing import Any, Callable

import jax

__all__ = ["CPU_COMPILER_OPTIONS", "compiler_options", "init_variables", "jit"]

CPU_COMPILER_OPTIONS: dict[str, Any] = {
    "xla_cpu_experimental_ynn_fusion_type": "",
    "xla_cpu_opt_preset": "CPU_OPT_PRESET_FAST_COMPILE",
}


def compiler_options(backend: str | None = None) -> dict[str, Any] | None:
    """The options `jit` adds for `backend` (default: JAX's default backend); None off the CPU."""
    backend = backend or jax.default_backend()
    return dict(CPU_COMPILER_OPTIONS) if backend == "cpu" else None


class _Jitted:
    """`jax.jit(fun, **kwargs)` made at the first call (or attribute access, e.g. `.lower`), so
    that a module-level `jit(...)` does not start JAX's backend at import time
    (`jax.distributed.initialize` must come first)."""

    def __init__(self, fun: Callable, kwargs: dict):
        self._fun, self._kwargs, self._jitted = fun, kwargs, None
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
        return self._get()(*args, **kwargs)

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

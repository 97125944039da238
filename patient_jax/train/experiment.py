"""The command line every experiment script shares:

    python experiments/<name>.py --config smoke|cpu|paper --workdir DIR [--set key=value ...]
        [--coordinator HOST:PORT --num-processes N --process-id I] [--no-progress]
    python -m patient_jax.train <task> ...           the same, from an installed package

`run(get_config, build_task, argv)` parses, applies the overrides, initialises
`jax.distributed` when asked (flags or JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES /
JAX_PROCESS_ID), builds the task and trains. Bad arguments, configs or data folders exit
with status 2 and a message; a non-finite step exits with status 3.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable

from patient_jax.train.config import apply_overrides
from patient_jax.train.distributed import initialize_distributed
from patient_jax.train.loop import NonFiniteError, train
from patient_jax.xla import tune_host_allocator

__all__ = ["run", "parser", "main", "task_module", "TASKS"]

# the paper's four training stages: name -> the module with `get_config`, `build_task` and `DESCRIPTION`
TASKS = {"simsiam": "patient_jax.train.tasks.simsiam", "keypoints": "patient_jax.train.tasks.keypoints",
         "fusion": "patient_jax.train.tasks.fusion", "regressor": "patient_jax.train.tasks.regressor",
         "surface": "patient_jax.train.tasks.surface",  # and refine's surface head
         "facing": "patient_jax.train.tasks.facing"}  # and its facing head


def parser(description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--config", default="cpu", help="config variant: smoke, cpu or paper")
    p.add_argument("--workdir", required=True, help="run folder (checkpoints, metrics.jsonl, curves.png); "
                                                    "running again resumes")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    p.add_argument("--coordinator", default=None, help="multi-host: coordinator address host:port")
    p.add_argument("--num-processes", type=int, default=None, help="multi-host: number of processes")
    p.add_argument("--process-id", type=int, default=None, help="multi-host: this process's id")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    return p


def run(get_config: Callable, build_task: Callable, argv=None, description: str = "") -> int:
    args = parser(description).parse_args(argv)
    name = description.split(":")[0] or "experiment"
    tune_host_allocator()  # freed blocks reused, not page-faulted in again (patient_jax.xla)
    try:
        cfg = apply_overrides(get_config(args.config), args.set)
        initialize_distributed(args.coordinator, args.num_processes, args.process_id)
        task = build_task(cfg, args.workdir)
        train(task, cfg, args.workdir, progress=not args.no_progress)
    except NonFiniteError as e:
        print(f"{name}: stopped: {e}", file=sys.stderr)
        return 3
    except (ValueError, FileNotFoundError) as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 2
    return 0


def task_module(name: str):
    """A training task's module by name (`TASKS`), loaded by module name (big_vision's way)."""
    if name not in TASKS:
        raise ValueError(f"unknown training task {name!r}; choose one of {sorted(TASKS)}")
    return importlib.import_module(TASKS[name])


def main(name: str, argv=None) -> int:
    """`python experiments/<script>.py ...` and `python -m patient_jax.train <name> ...`: the
    task's config and task through `run`."""
    mod = task_module(name)
    return run(mod.get_config, mod.build_task, argv, description=mod.DESCRIPTION)

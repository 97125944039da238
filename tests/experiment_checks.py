"""Helpers of the experiment tests (test_experiments_*.py): the library module behind an
experiment script, read metrics.jsonl, check a run's outputs, check that a loss falls."""

import importlib
import json
from pathlib import Path

import numpy as np

from patient_jax.train import experiment

# experiments/<script>.py -> its training task (patient_jax.train.tasks) or library module
TASKS = {"pretrain_simsiam": "simsiam", "train_keypoints": "keypoints", "train_fusion": "fusion",
         "train_regressor": "regressor"}
LIBRARY = {"evaluate": "patient_jax.evaluate.paper", "reproduce": "patient_jax.app.reproduce"}


class _Task:
    """A training task's module, and `main(argv)`: what `experiments/<script>.py` runs."""

    def __init__(self, name):
        self._name, self._mod = name, experiment.task_module(name)

    def __getattr__(self, key):
        return getattr(self._mod, key)

    def main(self, argv=None):
        return experiment.main(self._name, argv)


def script(name):
    """What `experiments/<name>.py` calls, by module name (nothing is loaded by path)."""
    return _Task(TASKS[name]) if name in TASKS else importlib.import_module(LIBRARY[name])


def rows(workdir):
    return [json.loads(x) for x in (Path(workdir) / "metrics.jsonl").read_text().splitlines()]


def check_run(workdir, steps, eval_keys=()):
    workdir = Path(workdir)
    r = rows(workdir)
    assert [x["step"] for x in r] == list(range(1, steps + 1))
    for x in r:
        for k in ("loss", "lr", "examples_per_s", "epoch", "example"):
            assert k in x
    assert (workdir / "curves.png").stat().st_size > 1000
    assert (workdir / "config.json").is_file() and (workdir / "summary.json").is_file()
    assert str(steps) in {p.name for p in (workdir / "checkpoints" / "last").iterdir()}
    ev = [x for x in r if any(k.startswith("eval/") for k in x)]
    assert ev, "no eval line"
    for k in eval_keys:
        assert np.isfinite(ev[-1][f"eval/{k}"])
    loss = np.array([x["loss"] for x in r])
    return loss


def falls(loss, factor):
    head, tail = loss[:10].mean(), loss[-10:].mean()
    assert tail < head - factor * abs(head), (head, tail)


LONG_STEPS = 80  # long enough for the smoke losses to fall, short enough for CI
LONG = ["--set", f"steps={LONG_STEPS}", "--set", "checkpoint_every=40", "--set", "eval_every=40", "--no-progress"]

"""Helpers of the experiment tests (test_experiments_*.py): load a script as a module,
read metrics.jsonl, check a run's outputs, check that a loss falls."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np

EXP = Path(__file__).resolve().parent.parent / "experiments"


def script(name):
    spec = importlib.util.spec_from_file_location(f"exp_{name}", EXP / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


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

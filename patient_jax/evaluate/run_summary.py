"""A Markdown table of training runs (`python experiments/summarize_runs.py out/runs [--json OUT]`).

For every run folder (a `summary.json` from the training loop) it prints the steps, the
throughput, the final training loss and the last and best eval metrics, read from the
run's own files.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main", "summarize_runs"]


def summarize_runs(root) -> list[dict]:
    """One row per finished run folder under `root` (its `summary.json` and `metrics.jsonl`):
    steps, throughput, the final loss, the last eval, the best metric and a few health
    figures. A FileNotFoundError when there is none."""
    root = Path(root)
    runs = sorted(d for d in root.iterdir() if (d / "summary.json").is_file()) if root.is_dir() else []
    if not runs:
        raise FileNotFoundError(f"no finished runs (summary.json) under {root}")
    table = []
    for d in runs:
        s = json.loads((d / "summary.json").read_text())
        rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines() if x.strip()]
        evals = [r for r in rows if any(k.startswith("eval/") for k in r)]
        table.append({"run": d.name, "task": s["task"], "steps": s["steps"], "examples_per_s": s["examples_per_s"],
                      "compile_s": s["compile_s"], "final_loss": s["final"].get("loss"),
                      "eval": {k[5:]: v for k, v in (evals[-1] if evals else {}).items() if k.startswith("eval/")},
                      "best": {s["best_metric"]: s["best_value"]} if s.get("best_metric") else {},
                      "extra": {k: s["final"][k] for k in ("z_std", "z_std_healthy", "accuracy") if k in s["final"]}})
    return table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", help="a folder of run folders")
    p.add_argument("--json", default=None, help="also write the table as JSON here")
    a = p.parse_args(argv)
    try:
        table = summarize_runs(a.runs)
    except FileNotFoundError as e:
        print(e, file=sys.stderr)
        return 2
    for t in table:
        ev = ", ".join(f"{k} {v:.4g}" for k, v in t["eval"].items())
        ex = ", ".join(f"{k} {v:.4g}" for k, v in t["extra"].items())
        print(f"| {t['run']} | {t['steps']} | {t['examples_per_s']:.1f} | {t['final_loss']:.4g} | "
              f"{ev or '-'} | {ex or '-'} |")
    if a.json:
        Path(a.json).write_text(json.dumps(table, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

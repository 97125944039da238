"""`curves.png`: a run's `metrics.jsonl` as pictures (matplotlib, Agg)."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["write_curves"]


def _unit(key: str) -> str:
    for suffix, unit in (("_px", "px"), ("_mm", "mm"), ("_m", "m")):
        if key.endswith(suffix):
            return unit
    return "score"


def write_curves(metrics_path: Path, out: Path, eval_keys=()):
    """`curves.png`: the loss terms (log scale when they span decades), the learning rate, and
    the headline eval metrics against the step, one panel per unit (px, mm, scores). Per-group
    breakdowns (`eval/x/cover1`) stay in metrics.jsonl only."""
    import matplotlib  # heavy: loaded when the first curves are drawn
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after the backend is chosen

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

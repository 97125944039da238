"""Experiment configs: frozen dataclasses with `smoke`, `cpu` and `paper` variants, and
`--set key=value` overrides checked against the fields.

Every experiment's config subclasses `TrainConfig` (the loop's fields) and adds its own.
`apply_overrides(cfg, ["steps=100", "lr=0.1"])` returns a new config; a key that is not a
field, or a value that does not parse as the field's type, is a `ValueError` that lists
the valid keys.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any, Sequence

__all__ = ["TrainConfig", "apply_overrides", "config_to_dict", "config_diff", "RUN_CONTROL_FIELDS"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """The fields every training run has. Experiments subclass this."""

    steps: int = 100
    batch_size: int = 32  # global batch (over every device and process)
    seed: int = 0
    # optimizer
    optimizer: str = "adam"  # "sgd" (with momentum), "adam", "adamw"
    lr: float = 1e-3
    momentum: float = 0.9  # sgd only
    weight_decay: float = 0.0  # never applied to batch-norm, layer-norm and bias parameters
    schedule: str = "cosine"  # "cosine" or "constant", after a linear warm-up
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0  # the cosine decays to lr * min_lr_ratio
    clip_norm: float = 0.0  # global gradient-norm clipping; 0 = off
    # loop
    log_every: int = 1  # metrics.jsonl lines (and the tqdm bar) every N steps
    eval_every: int = 0  # 0 = only at the end
    checkpoint_every: int = 50
    keep: int = 2  # last checkpoints kept (plus the best by the eval metric)
    prefetch: int = 2  # batches prepared ahead on a thread

    def __post_init__(self):
        def bad(msg):
            raise ValueError(f"{type(self).__name__}: {msg}")
        if self.steps < 1:
            bad(f"steps must be >= 1, got {self.steps}")
        if self.batch_size < 1:
            bad(f"batch_size must be >= 1, got {self.batch_size}")
        if self.optimizer not in ("sgd", "adam", "adamw"):
            bad(f"optimizer must be 'sgd', 'adam' or 'adamw', got {self.optimizer!r}")
        if self.schedule not in ("cosine", "constant"):
            bad(f"schedule must be 'cosine' or 'constant', got {self.schedule!r}")
        if not self.lr > 0:
            bad(f"lr must be > 0, got {self.lr}")
        for name in ("weight_decay", "clip_norm", "warmup_steps", "min_lr_ratio", "eval_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                bad(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("log_every", "keep", "prefetch"):
            if getattr(self, name) < 1:
                bad(f"{name} must be >= 1, got {getattr(self, name)}")


# fields that may change between a run and its resume (they do not change what is computed)
RUN_CONTROL_FIELDS = frozenset({"log_every", "eval_every", "checkpoint_every", "keep", "prefetch"})


def config_to_dict(cfg) -> dict:
    """A JSON-ready dict of a config dataclass (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def config_diff(a: dict, b: dict, ignore=RUN_CONTROL_FIELDS) -> list[str]:
    """Human-readable differences between two config dicts, e.g. `["width: 18 -> 32"]`."""
    keys = sorted((set(a) | set(b)) - set(ignore))
    return [f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}" for k in keys if a.get(k) != b.get(k)]


def _parse(text: str, default: Any, hint: Any, key: str):
    origin = typing.get_origin(hint)
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    t = text.strip()
    if t.lower() == "none" and (default is None or type(None) in typing.get_args(hint)):
        return None
    if default is None and args:  # Optional[X]
        hint, default = args[0], None
        origin = typing.get_origin(hint)
    if hint is bool or isinstance(default, bool):
        if t.lower() in ("1", "true", "yes", "on"):
            return True
        if t.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"--set {key}: expected a boolean (true/false), got {text!r}")
    if hint is int or (isinstance(default, int) and hint is not float):
        try:
            return int(t)
        except ValueError:
            raise ValueError(f"--set {key}: expected an integer, got {text!r}") from None
    if hint is float or isinstance(default, float):
        try:
            return float(t)
        except ValueError:
            raise ValueError(f"--set {key}: expected a number, got {text!r}") from None
    if origin is tuple or isinstance(default, tuple):
        parts = [p for p in t.strip("()[]").split(",") if p.strip()]
        elem = type(default[0]) if default else str
        targs = typing.get_args(hint)
        if targs and targs[0] in (int, float, str):
            elem = targs[0]
        try:
            return tuple(elem(p.strip()) for p in parts)
        except ValueError:
            raise ValueError(f"--set {key}: expected comma-separated {elem.__name__} values, got {text!r}") from None
    return t


def apply_overrides(cfg, overrides: Sequence[str]):
    """`cfg` with `key=value` overrides applied (types from the fields). Raises ValueError on a
    malformed item, an unknown key (listing the valid ones) or an unparsable value."""
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    hints = typing.get_type_hints(type(cfg))
    changes = {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip()
        if key not in fields:
            raise ValueError(f"--set: unknown key {key!r} for {type(cfg).__name__}; valid keys: "
                             f"{', '.join(sorted(fields))}")
        changes[key] = _parse(value, getattr(cfg, key), hints.get(key), key)
    return dataclasses.replace(cfg, **changes)

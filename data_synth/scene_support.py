"""The support gap (`data_synth.support`) of sampled scenes, per lying class.

    python experiments/measure_scene_support.py --n 512 --out out/scene_support

`measure_support` samples scenes with `data_synth.scene.sample_scenes` and summarises the gap per
lying class: the median, the 90th percentile, the fractions above 3 and 10 cm, and which body
part is lowest in the scenes whose trunk floats more than 10 cm. `--pose-tries 1` measures
the scenes as they were before `sample_scene` drew poses until they rest. Letters: N scenes.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import smpl
from data_synth import scene as S
from data_synth.poses import LYING
from data_synth.support import TRUNK_JOINTS, dominant_joint, vertex_support_gap
from smpl.model import SMPL_JOINT_NAMES

__all__ = ["measure_support", "main"]


def _gap_and_lowest(model: smpl.BodyModel, betas, pose):
    """One forward pass: the support gaps `[N]` and each body's lowest vertex `[N]`."""
    v = smpl.forward(model, betas, pose).vertices
    return vertex_support_gap(model, v), jnp.argmin(v[..., 1], -1)


def measure_support(key: jax.Array, model: smpl.BodyModel, cfg: S.SceneConfig = S.SceneConfig(), n: int = 512,
                    batch: int = 128) -> dict:
    """The support gap of `n` scenes sampled from `cfg` (the keys `jax.random.split(key, n)`),
    summarised per lying class and overall (the module docstring). Also returns `per_scene`
    (one dict per scene: its lying class, gap in cm, and lowest part)."""
    if n < 1 or batch < 1:
        raise ValueError(f"measure_support: n and batch must be >= 1, got n={n}, batch={batch}")
    keys = jax.random.split(key, n)
    gap_fn = jax.jit(lambda b, p: _gap_and_lowest(model, b, p))
    dom = dominant_joint(model)
    gaps, parts, lying = [], [], []
    for i in range(0, n, batch):
        sc = S.sample_scenes(keys[i:i + batch], model, cfg)
        g, lp = gap_fn(sc["betas"], sc["pose"])
        gaps.append(np.asarray(g))
        parts.append(dom[np.asarray(lp)])
        lying.append(np.asarray(sc["lying"]))
    gaps, parts, lying = np.concatenate(gaps), np.concatenate(parts), np.concatenate(lying)
    out: dict = {"n": n, "trunk_joints": list(TRUNK_JOINTS), "classes": {}}
    for name, sel in [("all", np.ones(n, bool))] + [(c, lying == i) for i, c in enumerate(LYING)]:
        g = gaps[sel] * 100
        row = {"n": int(sel.sum())}
        if sel.any():
            floating = sel & (gaps > 0.10)
            counts = np.bincount(parts[floating], minlength=len(SMPL_JOINT_NAMES))
            row.update(median_cm=float(np.median(g)), p90_cm=float(np.percentile(g, 90)),
                       frac_above_3cm=float((g > 3).mean()), frac_above_10cm=float((g > 10).mean()),
                       lowest_part_when_floating={SMPL_JOINT_NAMES[j]: int(counts[j])
                                                  for j in np.argsort(-counts) if counts[j]})
        out["classes"][name] = row
    out["per_scene"] = [{"lying": LYING[int(lying[i])], "gap_cm": float(gaps[i] * 100),
                         "lowest_part": SMPL_JOINT_NAMES[int(parts[i])]} for i in range(n)]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=512, help="scenes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lab", default="", help=f"a fixed lab of data_synth.scene.LAB_CONFIGS ({', '.join(S.LAB_CONFIGS)}); "
                                             "default: the randomised training domain")
    p.add_argument("--model", default="open", help="'open' (the shipped body model) or an SMPL file")
    p.add_argument("--pose-tries", type=int, default=None,
                   help="SceneConfig.pose_tries (default: the config's; 1: the first pose drawn, as before)")
    p.add_argument("--out", type=Path, default=Path("out/scene_support"))
    a = p.parse_args(argv)
    try:
        cfg = S.lab_config(a.lab) if a.lab else S.SceneConfig()
        if a.pose_tries is not None:
            cfg = dataclasses.replace(cfg, pose_tries=a.pose_tries)
        res = measure_support(jax.random.key(a.seed), smpl.load(a.model), cfg, a.n)
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))
    a.out.mkdir(parents=True, exist_ok=True)
    per_scene = res.pop("per_scene")
    res.update(seed=a.seed, lab=a.lab or "randomised", model=a.model, pose_tries=cfg.pose_tries,
               max_support_gap=list(cfg.max_support_gap))
    (a.out / "support.json").write_text(json.dumps(res, indent=1))
    with open(a.out / "scenes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["lying", "gap_cm", "lowest_part"])
        w.writeheader()
        w.writerows(per_scene)
    print(f"trunk support gap, {a.n} scenes ({res['lab']}, seed {a.seed}, pose_tries {cfg.pose_tries}):")
    print(f"{'lying':<14} {'n':>5} {'median cm':>10} {'p90 cm':>8} {'> 3 cm':>7} {'> 10 cm':>8}  lowest part when > 10 cm")
    for name, r in res["classes"].items():
        if r["n"]:
            top = ", ".join(f"{k} {v}" for k, v in list(r["lowest_part_when_floating"].items())[:3])
            print(f"{name:<14} {r['n']:>5} {r['median_cm']:>10.1f} {r['p90_cm']:>8.1f} {r['frac_above_3cm']:>7.2f} "
                  f"{r['frac_above_10cm']:>8.2f}  {top}")
    print(f"-> {a.out / 'support.json'}, {a.out / 'scenes.csv'}")
    return 0

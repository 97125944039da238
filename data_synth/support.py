"""How a synthetic patient rests on the mattress: the trunk's support gap.

`sample_scene` puts the body's lowest vertex on the mattress. A lying patient rests on the
trunk (the back, the front, or the side), so when that lowest vertex is a hand under the body
or the toes of a prone patient, the trunk floats above the mattress. Refine's table contact and
the isocentering study both assume the trunk lies on it.

The *support gap* of a posed body is the height of the trunk's lowest vertex above the body's
lowest vertex, along the table's vertical (+Y), in metres. The trunk is every vertex whose
dominant skinning joint is the pelvis or one of the three spine joints. A body resting on its
trunk has a gap of 0. A lateral patient rests partly on the shoulder, so its gap is a few
centimetres.

    python experiments/measure_scene_support.py --n 512 --out out/scene_support

`measure_support` samples scenes with `sample_scenes` and summarises the gap per lying class:
the median, the 90th percentile, the fractions above 3 and 10 cm, and which body part is lowest
in the scenes whose trunk floats more than 10 cm. Letters: V vertices, J joints, N scenes.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import smpl
from data_synth import scene as S
from data_synth.poses import LYING
from smpl.model import SMPL_JOINT_NAMES

__all__ = ["TRUNK_JOINTS", "trunk_vertices", "support_gap", "measure_support", "main"]

TRUNK_JOINTS = ("Pelvis", "Spine1", "Spine2", "Spine3")


def _dominant_joint(model: smpl.BodyModel):
    """`[V]` each vertex's dominant skinning joint: in numpy for a concrete model (a jit that closes
    over the model would otherwise constant-fold the argmax, seconds of compile), else traced."""
    w = model.lbs_weights
    if w.ndim != 2 or w.shape[1] != len(SMPL_JOINT_NAMES):
        raise ValueError(f"the model's lbs_weights must be [V, {len(SMPL_JOINT_NAMES)}] (SMPL's joints), "
                         f"got {tuple(w.shape)}")
    if isinstance(w, jax.core.Tracer):
        return jnp.argmax(w, 1)
    return np.asarray(w).argmax(1)


def trunk_vertices(model: smpl.BodyModel):
    """`[V]` bool: the vertices whose dominant skinning joint is one of `TRUNK_JOINTS` (numpy for a
    concrete model, traced otherwise)."""
    ids = [SMPL_JOINT_NAMES.index(n) for n in TRUNK_JOINTS]
    dom = _dominant_joint(model)
    return np.isin(dom, ids) if isinstance(dom, np.ndarray) else jnp.isin(dom, jnp.asarray(ids))


def support_gap(model: smpl.BodyModel, betas: ArrayLike, pose: ArrayLike) -> jax.Array:
    """The trunk's support gap, metres, of bodies `betas [..., S]`, `pose [..., J, 3]` posed in
    the table frame (Y up): `[...]`. Translation-invariant."""
    v = smpl.forward(model, betas, pose).vertices[..., 1]  # [..., V] heights
    trunk = jnp.asarray(trunk_vertices(model))
    return jnp.min(jnp.where(trunk, v, jnp.inf), -1) - jnp.min(v, -1)


def _lowest_part(model: smpl.BodyModel, betas, pose) -> jax.Array:
    v = smpl.forward(model, betas, pose).vertices[..., 1]
    return jnp.asarray(_dominant_joint(model))[jnp.argmin(v, -1)]


def measure_support(key: jax.Array, model: smpl.BodyModel, cfg: S.SceneConfig = S.SceneConfig(), n: int = 512,
                    batch: int = 128) -> dict:
    """The support gap of `n` scenes sampled from `cfg` (the keys `jax.random.split(key, n)`),
    summarised per lying class and overall (the module docstring). Also returns `per_scene`
    (one dict per scene: its lying class, gap in cm, and lowest part)."""
    if n < 1 or batch < 1:
        raise ValueError(f"measure_support: n and batch must be >= 1, got n={n}, batch={batch}")
    keys = jax.random.split(key, n)
    gap_fn = jax.jit(lambda b, p: (support_gap(model, b, p), _lowest_part(model, b, p)))
    gaps, parts, lying = [], [], []
    for i in range(0, n, batch):
        sc = S.sample_scenes(keys[i:i + batch], model, cfg)
        g, lp = gap_fn(sc["betas"], sc["pose"])
        gaps.append(np.asarray(g))
        parts.append(np.asarray(lp))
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
    p.add_argument("--out", type=Path, default=Path("out/scene_support"))
    a = p.parse_args(argv)
    cfg = S.lab_config(a.lab) if a.lab else S.SceneConfig()
    res = measure_support(jax.random.key(a.seed), smpl.load(a.model), cfg, a.n)
    a.out.mkdir(parents=True, exist_ok=True)
    per_scene = res.pop("per_scene")
    res.update(seed=a.seed, lab=a.lab or "randomised", model=a.model)
    (a.out / "support.json").write_text(json.dumps(res, indent=1))
    with open(a.out / "scenes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["lying", "gap_cm", "lowest_part"])
        w.writeheader()
        w.writerows(per_scene)
    print(f"trunk support gap, {a.n} scenes ({res['lab']}, seed {a.seed}):")
    print(f"{'lying':<14} {'n':>5} {'median cm':>10} {'p90 cm':>8} {'> 3 cm':>7} {'> 10 cm':>8}  lowest part when > 10 cm")
    for name, r in res["classes"].items():
        if r["n"]:
            top = ", ".join(f"{k} {v}" for k, v in list(r["lowest_part_when_floating"].items())[:3])
            print(f"{name:<14} {r['n']:>5} {r['median_cm']:>10.1f} {r['p90_cm']:>8.1f} {r['frac_above_3cm']:>7.2f} "
                  f"{r['frac_above_10cm']:>8.2f}  {top}")
    print(f"-> {a.out / 'support.json'}, {a.out / 'scenes.csv'}")
    return 0

"""A tiny fake MPFB2 asset folder in the real layout, for testing the open-model build.

A stick-figure 'body': a small box of vertices around each bone of the real
game_engine bone names, joint cubes at the bone ends, weights to the nearest
bone, and small random macro targets. Not a body, but every file the
builder reads, in the format it reads.
"""

import gzip
import itertools
import json
from pathlib import Path

import numpy as np

from smpl.open_model.build import FINGERS

# (bone, parent, head, tail) in the Blender frame (Z up, facing -Y, metres); left = +x.
_SPINE = [("Root", "", (0, 0.03, -0.82), (0, -0.03, -0.82)),
          ("pelvis", "Root", (0, 0, 0.05), (0, 0, 0.14)),
          ("spine_01", "pelvis", (0, 0, 0.14), (0, 0, 0.22)),
          ("spine_02", "spine_01", (0, 0, 0.22), (0, 0, 0.32)),
          ("spine_03", "spine_02", (0, 0, 0.32), (0, 0, 0.52)),
          ("neck_01", "spine_03", (0, 0, 0.6), (0, 0, 0.7)),
          ("head", "neck_01", (0, 0, 0.7), (0, 0, 0.85))]


def _side(s):
    x = 1 if s == "l" else -1
    bones = [
        (f"thigh_{s}", "pelvis", (0.1 * x, 0, 0.05), (0.12 * x, 0, -0.35)),
        (f"calf_{s}", f"thigh_{s}", (0.12 * x, 0, -0.35), (0.13 * x, 0.02, -0.75)),
        (f"foot_{s}", f"calf_{s}", (0.13 * x, 0.02, -0.75), (0.14 * x, -0.1, -0.8)),
        (f"ball_{s}", f"foot_{s}", (0.14 * x, -0.1, -0.8), (0.14 * x, -0.16, -0.8)),
        (f"clavicle_{s}", "spine_03", (0.02 * x, 0, 0.5), (0.15 * x, 0, 0.5)),
        (f"upperarm_{s}", f"clavicle_{s}", (0.17 * x, 0, 0.5), (0.33 * x, 0, 0.32)),
        (f"lowerarm_{s}", f"upperarm_{s}", (0.33 * x, 0, 0.32), (0.45 * x, -0.1, 0.2)),
        (f"hand_{s}", f"lowerarm_{s}", (0.45 * x, -0.1, 0.2), (0.47 * x, -0.12, 0.17)),
    ]
    for i, f in enumerate(FINGERS):
        prev = f"hand_{s}"
        base = np.array([0.48 * x, -0.12 - 0.01 * i, 0.16])
        for k in (1, 2, 3):
            h = base + np.array([0.015 * x, 0, -0.015]) * (k - 1)
            t = h + np.array([0.015 * x, 0, -0.015])
            bones.append((f"{f}_0{k}_{s}", prev, tuple(h), tuple(t)))
            prev = f"{f}_0{k}_{s}"
    return bones


def make_fake_mpfb2(root: Path, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    bones = _SPINE + _side("l") + _side("r")
    # body vertices: 6 around each bone's midpoint (not for Root)
    body, owner = [], []
    for bi, (name, _, h, t) in enumerate(bones):
        if name == "Root":
            continue
        h, t = np.array(h), np.array(t)
        for a in np.linspace(0, 2 * np.pi, 6, endpoint=False):
            for u in (0.25, 0.75):
                p = h + u * (t - h) + 0.03 * np.array([np.cos(a), np.sin(a), 0.5 * np.sin(2 * a)])
                body.append(p)
                owner.append(bi)
    body = np.array(body)
    nb = len(body)
    # joint cubes: 8 vertices around every distinct bone end
    ends = {}
    for name, _, h, t in bones:
        for tag, p in (("h", h), ("t", t)):
            ends.setdefault(tuple(np.round(p, 6)), f"joint-{len(ends)}")
    verts, groups = [body], {"body": [[0, nb - 1]]}
    n = nb
    for p, g in ends.items():
        c = np.array(p) + 0.005 * np.array(list(itertools.product((-1, 1), repeat=3)))
        verts.append(c)
        groups[g] = [[n, n + 7]]
        n += 8
    verts = np.concatenate(verts)
    # OBJ frame (Y up, decimetres): (x, z, -y) * 10
    obj = np.stack([verts[:, 0], verts[:, 2], -verts[:, 1]], 1) * 10
    tri = np.array([[i, i + 1, i + 2] for i in range(0, nb - 2, 2)])
    lines = ["# fake MakeHuman base mesh"] + [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in obj]
    lines += ["g body"] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in tri] + ["g joint-cubes", "f 1 2 3"]
    (root / "3dobjs").mkdir(parents=True)
    (root / "3dobjs/base.obj").write_text("\n".join(lines) + "\n")
    (root / "mesh_metadata").mkdir()
    (root / "mesh_metadata/basemesh_vertex_groups.json").write_text(json.dumps(groups))
    rig = {}
    for name, parent, h, t in bones:
        if name == "Root":
            spec_h = {"strategy": "MEAN", "vertex_indices": [groups[ends[tuple(np.round(h, 6))]][0][0]]}
            spec_t = {"strategy": "MEAN", "vertex_indices": [groups[ends[tuple(np.round(t, 6))]][0][0]]}
        else:
            spec_h = {"strategy": "CUBE", "cube_name": ends[tuple(np.round(h, 6))]}
            spec_t = {"strategy": "CUBE", "cube_name": ends[tuple(np.round(t, 6))]}
        rig[name] = {"head": spec_h, "tail": spec_t, "parent": parent, "roll": float(rng.uniform(-1, 1))}
    (root / "rigs/standard").mkdir(parents=True)
    (root / "rigs/standard/rig.game_engine.json").write_text(json.dumps(rig))
    weights = {name: [] for name, *_ in bones}
    for v, bi in enumerate(owner):
        weights[bones[bi][0]].append([v, 1.0])
    (root / "rigs/standard/weights.game_engine.json").write_text(json.dumps({"weights": weights}))
    (root / "poses/game_engine_fk").mkdir(parents=True)
    (root / "poses/game_engine_fk/t-pose.json").write_text(json.dumps({"bone_rotations": {
        "upperarm_l": [0, 0, 0.5], "upperarm_r": [0, 0, -0.5], "lowerarm_l": [-0.3, 0, 0],
        "lowerarm_r": [-0.3, 0, 0]}}))
    macro = {"macrotargets": {
        "gender": {"parts": [{"lowest": -0.01, "highest": 1.01, "low": "female", "high": "male"}]},
        "age": {"parts": [{"lowest": -0.01, "highest": 0.1874998, "low": "baby", "high": "child"},
                          {"lowest": 0.1874999, "highest": 0.49998, "low": "child", "high": "young"},
                          {"lowest": 0.49999, "highest": 1.01, "low": "young", "high": "old"}]},
        "muscle": {"parts": [{"lowest": -0.01, "highest": 0.49998, "low": "minmuscle", "high": "averagemuscle"},
                             {"lowest": 0.49999, "highest": 1.01, "low": "averagemuscle", "high": "maxmuscle"}]},
        "weight": {"parts": [{"lowest": -0.01, "highest": 0.49998, "low": "minweight", "high": "averageweight"},
                             {"lowest": 0.49999, "highest": 1.01, "low": "averageweight", "high": "maxweight"}]},
        "proportions": {"parts": [{"lowest": -0.01, "highest": 0.4999, "low": "uncommonproportions", "high": ""},
                                  {"lowest": 0.5, "highest": 1.01, "low": "", "high": "idealproportions"}]},
        "height": {"parts": [{"lowest": -0.01, "highest": 0.49, "low": "minheight", "high": ""},
                             {"lowest": 0.51, "highest": 1.01, "low": "", "high": "maxheight"}]}}}
    md = root / "targets/macrodetails"
    (md / "height").mkdir(parents=True)
    (md / "proportions").mkdir()
    (md / "macro.json").write_text(json.dumps(macro))
    G, A = ("female", "male"), ("baby", "child", "young", "old")
    M, W = ("minmuscle", "averagemuscle", "maxmuscle"), ("minweight", "averageweight", "maxweight")
    names = [f"{r}-{g}-{a}" for r in ("african", "asian", "caucasian") for g in G for a in A]
    for g, a, m, w in itertools.product(G, A, M, W):
        names.append(f"universal-{g}-{a}-{m}-{w}")
        names += [f"height/{g}-{a}-{m}-{w}-{h}" for h in ("minheight", "maxheight")]
        names += [f"proportions/{g}-{a}-{m}-{w}-{p}" for p in ("uncommonproportions", "idealproportions")]
    scale = {"height": 0.3}
    for name in names:
        s = scale.get(name.split("/")[0], 0.05)
        idx = np.arange(0, len(obj), 3)
        d = rng.normal(size=(len(idx), 3)) * s
        if name.startswith("height/"):  # stretch along Y (OBJ up)
            d = np.zeros((len(obj), 3))
            d[:, 1] = obj[:, 1] * (0.08 if "max" in name else -0.08)
            idx = np.arange(len(obj))
        txt = "\n".join(f"{i} {x:.4f} {y:.4f} {z:.4f}" for i, (x, y, z) in zip(idx, d))
        (md / f"{name}.target.gz").write_bytes(gzip.compress(txt.encode(), mtime=0))
    return root

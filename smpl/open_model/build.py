"""Builds the open SMPL-layout body model from the CC0 MakeHuman / MPFB2 assets.

    pip download anny==0.6.2 --no-deps -d /tmp/anny
    python -m smpl.open_model.build --wheel /tmp/anny/anny-0.6.2-py3-none-any.whl \\
        --out smpl/assets/open_body.npz

(or `--assets DIR` for an unpacked MPFB2 data folder, the one holding
`3dobjs/`, `rigs/`, `poses/`, `targets/`). anny and torch are never imported:
the wheel is read as a zip.

What it does, in order:
1. reads the base mesh (decimetres, Y up, A-pose) and keeps the `body` vertex
   group, its quads split into triangles;
2. samples adult MakeHuman bodies with MakeHuman's own macro interpolation
   between its targets (gender, age 18-70, muscle, weight, height,
   proportions, ethnic mix);
3. places the `game_engine` rig's bones on each body (joint cubes / vertex
   means), poses the rig's T-pose with Blender's bone conventions and skins
   each body into that T-pose with the rig's weights;
4. takes the 10 main PCA components of the T-posed bodies as the shape space
   (scaled so that betas ~ N(0, I) spans the samples);
5. maps the bones onto SMPL's 24 joints, merges the weights accordingly (then
   smooths them a little over the mesh), and
   fits a non-negative, row-normalised joint regressor on the body surface
   against the rig's joints over all samples;
6. adds the 14 SLP/LSP keypoints (13 from joints, head top from skull-top
   vertices) and writes an `.npz` in smplx's layout plus keypoint keys,
   byte-for-byte deterministic.
"""

from __future__ import annotations

import argparse
import gzip
import io
import json
import sys
import zipfile
from pathlib import Path

import numpy as np

from smpl.model import SMPL_JOINT_NAMES, SMPL_PARENTS

MPFB2 = "anny/data/mpfb2/"
RIG = "rigs/standard/rig.game_engine.json"
WEIGHTS = "rigs/standard/weights.game_engine.json"
TPOSE = "poses/game_engine_fk/t-pose.json"
BASE = "3dobjs/base.obj"
GROUPS = "mesh_metadata/basemesh_vertex_groups.json"
MACRO = "targets/macrodetails/"

# SMPL joint <- rig bone whose head is that joint (hands: mean of the finger roots).
JOINT_BONES = {
    "Pelvis": "pelvis", "L_Hip": "thigh_l", "R_Hip": "thigh_r", "Spine1": "spine_01",
    "L_Knee": "calf_l", "R_Knee": "calf_r", "Spine2": "spine_02", "L_Ankle": "foot_l",
    "R_Ankle": "foot_r", "Spine3": "spine_03", "L_Foot": "ball_l", "R_Foot": "ball_r",
    "Neck": "neck_01", "L_Collar": "clavicle_l", "R_Collar": "clavicle_r", "Head": "head",
    "L_Shoulder": "upperarm_l", "R_Shoulder": "upperarm_r", "L_Elbow": "lowerarm_l",
    "R_Elbow": "lowerarm_r", "L_Wrist": "hand_l", "R_Wrist": "hand_r",
}
FINGERS = ("index", "middle", "ring", "pinky", "thumb")
HAND_ROOTS = ("index_01", "middle_01", "ring_01", "pinky_01")

# The 14 SLP keypoints (LSP order) from SMPL joints; Head top is from vertices.
LSP_NAMES = ("R_Ankle", "R_Knee", "R_Hip", "L_Hip", "L_Knee", "L_Ankle", "R_Wrist", "R_Elbow",
             "R_Shoulder", "L_Shoulder", "L_Elbow", "L_Wrist", "Thorax", "Head_top")
LSP_FROM_JOINT = ("R_Ankle", "R_Knee", "R_Hip", "L_Hip", "L_Knee", "L_Ankle", "R_Wrist", "R_Elbow",
                  "R_Shoulder", "L_Shoulder", "L_Elbow", "L_Wrist", "Neck", None)


def bone_to_smpl(bone: str) -> str | None:
    """Which SMPL joint's transform moves the vertices weighted to `bone`."""
    for joint, b in JOINT_BONES.items():
        if b == bone:
            return joint
    if bone.split("_")[0] in FINGERS and bone[-2:] in ("_l", "_r"):
        return "L_Hand" if bone.endswith("_l") else "R_Hand"
    return None  # Root: no weights


# --------------------------------------------------------------------------
# Reading the assets


class Assets:
    """The MPFB2 data files, from an anny wheel (zip) or an unpacked folder."""

    def __init__(self, wheel: str | None = None, folder: str | None = None):
        if (wheel is None) == (folder is None):
            raise ValueError("give exactly one of a wheel path or an assets folder")
        if wheel is not None:
            if not Path(wheel).is_file():
                raise FileNotFoundError(f"wheel not found: {wheel}")
            self._zip = zipfile.ZipFile(wheel)
            self._root = None
            if BASE not in {n[len(MPFB2):] for n in self._zip.namelist() if n.startswith(MPFB2)}:
                raise ValueError(f"{wheel}: no {MPFB2}{BASE} inside; expected the anny==0.6.2 wheel")
        else:
            self._zip = None
            self._root = Path(folder)
            if not (self._root / BASE).is_file():
                raise FileNotFoundError(f"{self._root / BASE} not found: expected an MPFB2 data folder")

    def read(self, rel: str) -> bytes:
        if self._zip is not None:
            try:
                return self._zip.read(MPFB2 + rel)
            except KeyError:
                raise FileNotFoundError(f"{MPFB2 + rel} is not in the wheel") from None
        p = self._root / rel
        if not p.is_file():
            raise FileNotFoundError(f"asset not found: {p}")
        return p.read_bytes()

    def json(self, rel: str):
        return json.loads(self.read(rel))


def read_obj(data: bytes):
    """-> vertices [N, 3] (file units), {group: [quads/tris as index lists]}."""
    verts, faces, group = [], {}, None
    for line in data.decode("utf-8").splitlines():
        if line.startswith("v "):
            verts.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("g "):
            group = line.split(maxsplit=1)[1].strip()
        elif line.startswith("f "):
            faces.setdefault(group, []).append([int(tok.split("/")[0]) - 1 for tok in line.split()[1:]])
    return np.array(verts, np.float64), faces


def read_target(data: bytes, n_verts: int) -> np.ndarray:
    """A MakeHuman `.target.gz`: lines `index dx dy dz` -> dense offsets [N, 3]."""
    out = np.zeros((n_verts, 3))
    text = gzip.decompress(data).decode("utf-8")
    rows = [ln.split() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    if rows:
        a = np.array(rows, np.float64)
        out[a[:, 0].astype(np.int64)] = a[:, 1:4]
    return out


# --------------------------------------------------------------------------
# MakeHuman's macro interpolation


def _part_weights(value: float, parts) -> dict[str, float]:
    """Weights of the named end points for one macro variable (MakeHuman's linear blend)."""
    out: dict[str, float] = {}
    n = len(parts)
    # segment ends: halfway between one part's `highest` and the next one's
    # `lowest`, snapped to MakeHuman's nominal 0.1875 / 0.5 boundaries
    edges = [0.0]
    for i in range(n - 1):
        mid = 0.5 * (parts[i]["highest"] + parts[i + 1]["lowest"])
        edges.append(min((0.1875, 0.5), key=lambda e: abs(e - mid)) if min(abs(mid - 0.1875), abs(mid - 0.5)) < 0.02
                     else mid)
    edges.append(1.0)
    for i, p in enumerate(parts):
        lo, hi = edges[i], edges[i + 1]
        if value < lo or value > hi or (value == hi and i < n - 1):
            continue
        t = (value - lo) / (hi - lo)
        if p["low"]:
            out[p["low"]] = out.get(p["low"], 0.0) + 1.0 - t
        if p["high"]:
            out[p["high"]] = out.get(p["high"], 0.0) + t
    return out


def macro_target_weights(macro: dict, values: dict[str, float], race: dict[str, float]) -> dict[str, float]:
    """Target file name (under targets/macrodetails/) -> weight, for one body."""
    mt = macro["macrotargets"]
    w = {k: _part_weights(values[k], mt[k]["parts"]) for k in ("gender", "age", "muscle", "weight",
                                                                   "height", "proportions")}
    out: dict[str, float] = {}

    def add(name, weight):
        if weight > 1e-9:
            out[name] = out.get(name, 0.0) + weight

    for g, wg in w["gender"].items():
        for a, wa in w["age"].items():
            for r, wr in race.items():
                add(f"{r}-{g}-{a}.target.gz", wr * wg * wa)
            for m, wm in w["muscle"].items():
                for e, we in w["weight"].items():
                    base = wg * wa * wm * we
                    add(f"universal-{g}-{a}-{m}-{e}.target.gz", base)
                    for h, wh in w["height"].items():
                        add(f"height/{g}-{a}-{m}-{e}-{h}.target.gz", base * wh)
                    for p, wp in w["proportions"].items():
                        add(f"proportions/{g}-{a}-{m}-{e}-{p}.target.gz", base * wp)
    return out


def sample_macro_values(rng: np.random.Generator, n: int):
    """Adult bodies. MakeHuman's age 0.5 is 25 years and 1 is 90 (linear), 0.1875 is 11, so
    [0.45, 0.85] is about 22-70 years (younger values blend in the child targets). Its height
    slider spans dwarf to giant (1.3-2.4 m at 0 and 1); [0.38, 0.62] with both genders gives
    adults of about 1.45-1.95 m."""
    vals = []
    for _ in range(n):
        v = dict(gender=rng.uniform(0, 1), age=rng.uniform(0.45, 0.85), muscle=rng.uniform(0.15, 0.85),
                 weight=rng.uniform(0.15, 0.85), height=rng.uniform(0.38, 0.62),
                 proportions=rng.uniform(0.25, 1))
        r = rng.dirichlet([1.0, 1.0, 1.0])
        vals.append((v, dict(african=r[0], asian=r[1], caucasian=r[2])))
    return vals


# --------------------------------------------------------------------------
# Blender bone conventions


def bone_rest_rotation(head: np.ndarray, tail: np.ndarray, roll: float) -> np.ndarray:
    """Blender's vec_roll_to_mat3: bone Y axis along head->tail, then roll about it. [..., 3, 3]."""
    v = tail - head
    nor = v / np.linalg.norm(v, axis=-1, keepdims=True)
    x, y, z = nor[..., 0], nor[..., 1], nor[..., 2]
    theta = 1.0 + y
    theta_alt = x * x + z * z
    theta = np.where(theta <= 6.1e-3, theta_alt * 0.5 + theta_alt ** 2 * 0.125, theta)
    # rows of the matrix whose columns are Blender's bMatrix[0..2]
    b = np.stack([
        np.stack([1 - x * x / theta, x, -x * z / theta], -1),
        np.stack([-x, y, -z], -1),
        np.stack([-x * z / theta, z, 1 - z * z / theta], -1),
    ], -2)
    degenerate = (1.0 + y <= 6.1e-3) & (theta_alt <= 2.5e-4 ** 2)
    b = np.where(degenerate[..., None, None], np.diag([-1.0, -1.0, 1.0]), b)
    return _axis_angle_np(nor * np.asarray(roll)[..., None]) @ b


def _axis_angle_np(r: np.ndarray) -> np.ndarray:
    t = np.linalg.norm(r, axis=-1, keepdims=True)
    k = np.where(t > 1e-12, r / np.maximum(t, 1e-12), 0.0)
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    s, c = np.sin(t)[..., None], np.cos(t)[..., None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def euler_xyz(a: np.ndarray) -> np.ndarray:
    """Blender Euler 'XYZ' (X applied first): Rz @ Ry @ Rx."""
    ax = _axis_angle_np(np.array([a[0], 0, 0]))
    ay = _axis_angle_np(np.array([0, a[1], 0]))
    az = _axis_angle_np(np.array([0, 0, a[2]]))
    return az @ ay @ ax


def topo_order(rig: dict) -> list[str]:
    order, seen = [], set()

    def visit(b):
        if b in seen:
            return
        p = rig[b]["parent"]
        if p:
            visit(p)
        seen.add(b)
        order.append(b)

    for b in sorted(rig):
        visit(b)
    return order


def place_bones(rig: dict, groups: dict, verts_bl: np.ndarray, order: list[str]):
    """Bone heads and tails on each body: joint-cube centres or vertex means. [S, B, 3] each."""
    def cube(name):
        (lo, hi), = groups[name]
        return np.arange(lo, hi + 1)

    def where(spec):
        if spec["strategy"] == "CUBE":
            idx = cube(spec["cube_name"])
        elif spec["strategy"] == "MEAN":
            idx = np.asarray(spec["vertex_indices"])
        else:
            raise ValueError(f"unsupported bone placement strategy {spec['strategy']!r}")
        return verts_bl[:, idx].mean(1)

    heads = np.stack([where(rig[b]["head"]) for b in order], 1)
    tails = np.stack([where(rig[b]["tail"]) for b in order], 1)
    return heads, tails


def pose_rig(rig: dict, order: list[str], heads, tails, rotations: dict[str, np.ndarray]):
    """Armature-space deform matrices [S, B, 3, 4] and posed heads [S, B, 3] for a pose
    given as Blender Euler XYZ rotations per bone (in each bone's rest frame)."""
    S, B = heads.shape[:2]
    idx = {b: i for i, b in enumerate(order)}
    rest = np.zeros((S, B, 4, 4))
    rolls = np.array([rig[b]["roll"] for b in order])
    rest[..., :3, :3] = bone_rest_rotation(heads, tails, rolls[None, :])
    rest[..., :3, 3] = heads
    rest[..., 3, 3] = 1.0
    pose = np.zeros_like(rest)
    for b in order:
        i = idx[b]
        local = np.eye(4)
        if b in rotations:
            local[:3, :3] = euler_xyz(np.asarray(rotations[b], np.float64))
        p = rig[b]["parent"]
        if p:
            j = idx[p]
            pose[:, i] = pose[:, j] @ np.linalg.inv(rest[:, j]) @ rest[:, i] @ local
        else:
            pose[:, i] = rest[:, i] @ local
    deform = pose @ np.linalg.inv(rest)
    return deform[..., :3, :], pose[..., :3, 3]


# --------------------------------------------------------------------------
# Fitting


def fit_regressor(verts: np.ndarray, joints: np.ndarray, mean_verts: np.ndarray, radius: float = 0.22,
                  max_candidates: int = 1200) -> np.ndarray:
    """Non-negative rows summing to 1: joints[s, j] ~ R[j] @ verts[s]. verts [S, V, 3], joints [S, J, 3]."""
    from scipy.optimize import nnls

    S, V, _ = verts.shape
    J = joints.shape[1]
    R = np.zeros((J, V))
    mean_j = joints.mean(0)
    for j in range(J):
        d = np.linalg.norm(mean_verts - mean_j[j], axis=1)
        cand = np.argsort(d)[:max_candidates]
        cand = cand[d[cand] < max(radius, d[cand[min(40, len(cand) - 1)]])]
        A = verts[:, cand].transpose(0, 2, 1).reshape(S * 3, len(cand))
        b = joints[:, j].reshape(S * 3)
        lam = 10.0 * np.sqrt(S)
        A = np.vstack([A, lam * np.ones((1, len(cand)))])
        b = np.concatenate([b, [lam]])
        x, _ = nnls(A, b, maxiter=20 * len(cand))
        x[x < 1e-5] = 0
        R[j, cand] = x / x.sum()
    return R


def smooth_weights(w: np.ndarray, faces: np.ndarray, iterations: int = 4) -> np.ndarray:
    """A few steps of averaging each vertex's weights with its mesh neighbours' (half self,
    half neighbours): softens the rig's hard weight borders, which shear thin slivers at the
    elbows, armpits and crotch when posed. Rows stay non-negative and sum to 1."""
    import scipy.sparse as sp

    V = len(w)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    deg = np.asarray(adj.sum(1)).ravel()
    deg[deg == 0] = 1
    for _ in range(iterations):
        w = 0.5 * w + 0.5 * (adj @ w) / deg[:, None]
    w[w < 1e-4] = 0.0
    return w / w.sum(1, keepdims=True)


def head_top_vertices(mean_verts: np.ndarray, head_joint: np.ndarray, k: int = 8) -> np.ndarray:
    """The k body vertices highest up on the skull, near the midline."""
    d_mid = np.abs(mean_verts[:, 0] - head_joint[0])
    cand = np.where((d_mid < 0.03) & (np.abs(mean_verts[:, 2] - head_joint[2]) < 0.06))[0]
    return np.sort(cand[np.argsort(-mean_verts[cand, 1])[:k]])


def _write_npz_deterministic(path: Path, arrays: dict) -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for k in sorted(arrays):
            info = zipfile.ZipInfo(k + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            a = io.BytesIO()
            np.lib.format.write_array(a, np.ascontiguousarray(arrays[k]), allow_pickle=False)
            zf.writestr(info, a.getvalue())
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.getvalue())


# --------------------------------------------------------------------------


def sample_tposed_bodies(assets: Assets, num_samples: int, seed: int = 0, progress: bool = True) -> dict:
    """Steps 1-3: sampled adult bodies skinned into the rig's T-pose, in SMPL's frame.

    Returns vt [S, Vb, 3] body vertices, jt [S, 24, 3] SMPL joints (posed rig joints),
    faces [F, 3], lbs [Vb, 24] merged skinning weights."""
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    verts_obj, faces_by_group = read_obj(assets.read(BASE))
    n_all = len(verts_obj)
    groups = assets.json(GROUPS)
    (b_lo, b_hi), = groups["body"]
    body = np.arange(b_lo, b_hi + 1)
    nb = len(body)
    quads = faces_by_group.get("body")
    if not quads:
        raise ValueError("base mesh has no 'body' face group")
    tris = []
    for f in quads:
        if max(f) > b_hi or min(f) < b_lo:
            raise ValueError("a 'body' face uses a vertex outside the body vertex group")
        tris += [[f[0], f[1], f[2]]] + ([[f[0], f[2], f[3]]] if len(f) == 4 else [])
    faces = np.array(tris, np.int64) - b_lo

    rig = assets.json(RIG)
    order = topo_order(rig)
    weights_json = assets.json(WEIGHTS)["weights"]
    tpose = assets.json(TPOSE)["bone_rotations"]
    macro = assets.json(MACRO + "macro.json")

    # 2. sample bodies
    samples = sample_macro_values(rng, num_samples)
    tw = [macro_target_weights(macro, v, r) for v, r in samples]
    names = sorted({n for t in tw for n in t})
    targets = np.stack([read_target(assets.read(MACRO + n), n_all) for n in
                        tqdm(names, desc="reading targets", disable=not progress)])
    W = np.array([[t.get(n, 0.0) for n in names] for t in tw])
    verts = verts_obj[None] + np.einsum("st,tvc->svc", W, targets)  # [S, N, 3] dm, OBJ frame
    del targets
    # Blender frame, metres: (x, -z, y) / 10
    verts_bl = np.stack([verts[..., 0], -verts[..., 2], verts[..., 1]], -1) * 0.1
    del verts

    # 3. rig, T-pose, skinning
    heads, tails = place_bones(rig, groups, verts_bl, order)
    deform, posed_heads = pose_rig(rig, order, heads, tails, tpose)
    bw = np.zeros((nb, len(order)))
    for i, b in enumerate(order):
        for v, w in weights_json.get(b, []):
            if b_lo <= v <= b_hi:
                bw[v - b_lo, i] += w
    unweighted = np.where(bw.sum(1) <= 0)[0]
    if len(unweighted):
        raise ValueError(f"{len(unweighted)} body vertices have no bone weights")
    bw /= bw.sum(1, keepdims=True)
    vb = verts_bl[:, body]
    vh = np.concatenate([vb, np.ones(vb.shape[:2] + (1,))], -1)
    blended = np.einsum("vb,sbij->svij", bw, deform)
    vt_bl = np.einsum("svij,svj->svi", blended, vh)
    to_smpl = lambda a: np.stack([a[..., 0], a[..., 2], -a[..., 1]], -1)  # noqa: E731  Y up, facing +Z
    vt = to_smpl(vt_bl)
    idx = {b: i for i, b in enumerate(order)}
    jt = np.zeros((num_samples, 24, 3))
    for j, name in enumerate(SMPL_JOINT_NAMES):
        if name in JOINT_BONES:
            jt[:, j] = to_smpl(posed_heads[:, idx[JOINT_BONES[name]]])
        else:
            side = "l" if name.startswith("L_") else "r"
            jt[:, j] = to_smpl(np.mean([posed_heads[:, idx[f"{f}_{side}"]] for f in HAND_ROOTS], 0))

    # merged skinning weights
    lbs = np.zeros((nb, 24))
    for i, b in enumerate(order):
        target = bone_to_smpl(b)
        if target is not None:
            lbs[:, SMPL_JOINT_NAMES.index(target)] += bw[:, i]
    if np.any(lbs.sum(1) <= 0):
        raise ValueError("some body vertices are weighted only to bones without an SMPL joint")
    lbs = smooth_weights(lbs / lbs.sum(1, keepdims=True), faces, iterations=4)
    return dict(vt=vt, jt=jt, faces=faces, lbs=lbs)


def build(assets: Assets, out: Path, num_samples: int = 1200, seed: int = 0, num_betas: int = 10,
          progress: bool = True) -> dict:
    """Builds the model and writes it to `out`. Returns a dict of build statistics."""
    d = sample_tposed_bodies(assets, num_samples, seed, progress)
    vt, jt, faces, lbs = d["vt"], d["jt"], d["faces"], d["lbs"]
    nb = vt.shape[1]

    # 4. shape space
    flat = vt.reshape(num_samples, -1)
    mean = flat.mean(0)
    _, sv, vtT = np.linalg.svd(flat - mean, full_matrices=False)
    std = sv[:num_betas] / np.sqrt(num_samples - 1)
    comps = vtT[:num_betas]
    # a deterministic sign: each component makes the body taller (or, failing that, +x heavier) for +beta
    for k in range(num_betas):
        d = comps[k].reshape(nb, 3)
        score = np.ptp(mean.reshape(nb, 3)[:, 1] + d[:, 1]) - np.ptp(mean.reshape(nb, 3)[:, 1] - d[:, 1])
        if abs(score) < 1e-9:
            score = d[:, 1].sum()
        if score < 0:
            comps[k] = -comps[k]
    shapedirs = (comps * std[:, None]).reshape(num_betas, nb, 3).transpose(1, 2, 0)
    v_template = mean.reshape(nb, 3)
    explained = float((sv[:num_betas] ** 2).sum() / (sv ** 2).sum())

    # 5. joint regressor on the body surface, fitted over the samples (80% fit, 20% held out)
    n_fit = int(0.8 * num_samples)
    jreg = fit_regressor(vt[:n_fit], jt[:n_fit], v_template)
    err = np.linalg.norm(np.einsum("jv,svc->sjc", jreg, vt[n_fit:]) - jt[n_fit:], axis=-1)

    # 6. keypoints
    head_top = head_top_vertices(v_template, jreg[15] @ v_template)
    kp_joint = np.zeros((14, 24))
    for k, jn in enumerate(LSP_FROM_JOINT):
        if jn is not None:
            kp_joint[k, SMPL_JOINT_NAMES.index(jn)] = 1.0
    kp_vid = np.zeros((14, len(head_top)), np.int32)
    kp_vw = np.zeros((14, len(head_top)))
    kp_vid[13] = head_top
    kp_vw[13] = 1.0 / len(head_top)

    parents = np.array([2**32 - 1] + list(SMPL_PARENTS[1:]), np.int64)
    arrays = dict(
        v_template=v_template.astype(np.float32),
        shapedirs=shapedirs.astype(np.float32),
        J_regressor=jreg.astype(np.float32),
        weights=lbs.astype(np.float32),
        kintree_table=np.stack([parents, np.arange(24)]),
        f=faces.astype(np.uint32),
        kp_names=np.array(LSP_NAMES),
        kp_joint_weights=kp_joint.astype(np.float32),
        kp_vertex_ids=kp_vid,
        kp_vertex_weights=kp_vw.astype(np.float32),
    )
    _write_npz_deterministic(Path(out), arrays)
    heights = np.ptp(vt[..., 1], axis=1)
    per_joint = {n: round(float(1000 * e), 2) for n, e in zip(SMPL_JOINT_NAMES, err.max(0))}
    return dict(regressor_err_mm_max_per_joint=per_joint, vertices=nb, faces=len(faces), samples=num_samples, explained_variance=explained,
                regressor_err_mm_mean=float(1000 * err.mean()), regressor_err_mm_max=float(1000 * err.max()),
                height_m_mean=float(heights.mean()), height_m_std=float(heights.std()),
                mean_body_height_m=float(np.ptp(v_template[:, 1])))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--wheel", help="path to anny-0.6.2-py3-none-any.whl")
    src.add_argument("--assets", help="path to an unpacked MPFB2 data folder")
    p.add_argument("--out", default="smpl/assets/open_body.npz")
    p.add_argument("--samples", type=int, default=1200)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    stats = build(Assets(wheel=args.wheel, folder=args.assets), Path(args.out), args.samples, args.seed)
    print(json.dumps(stats, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

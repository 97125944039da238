"""CT isocentering from the mesh: the table's calibration, body parts, their thickness and centre.

Letters: B batch, V mesh vertices, J joints, H x W the depth frame, N points.

    table = table_plane(empty_depth, K)                      # once per camera (or load_calibration)
    res = isocenter(params.body, pred, table, "abdomen")     # pred: predict's (or refine's) output
    res.thickness, res.centre_height, res.table_move         # metres

The **table frame** (as `data_synth`'s): the table surface is `y = 0` with `y` up (towards the
camera), `z` along the table's long axis with the head end towards `-z` (the image's top),
`x = y x z`. `TablePlane` holds the camera -> table transform `x_table = R @ x_cam + t`.

A **body part** (`PARTS`) is the set of vertices whose skinning weights on the part's joints
sum to at least 0.5, cut to a slab along the body's long axis between two of its joints
(positions along the table's long axis, from the posed mesh's own joints), so the same
definition serves the open model and the official SMPL files:
- `head`: the Neck and Head weights, headward of the Neck joint;
- `thorax`: the trunk (Pelvis, Spine1-3, Neck, the collars), between Spine2 and the Neck;
- `abdomen`: the trunk between the Pelvis joint and Spine2;
- `pelvis`: the trunk and the hips, from the Pelvis joint less its distance to Spine1, to Spine1.

**Measurement** (`isocenter`): the part's highest point above the table plane, along its
normal, is its thickness (the patient lies on the table, whose surface under the part is the
plane); its centre is half way up, `centre_height = thickness / 2`; the table move that puts
that centre at the isocentre is `isocenter_height - centre_height` (positive: raise the
table), `isocenter_height` being the isocentre's height above the table's current surface.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import smpl

__all__ = ["PARTS", "TablePlane", "IsocenterResult", "table_plane", "part_vertices", "isocenter",
           "save_calibration", "load_calibration", "table_from_extrinsics", "DEFAULT_ISOCENTER_HEIGHT", "measure",
           "side_view", "run_isocenter"]

DEFAULT_ISOCENTER_HEIGHT = 0.15  # metres above the table top: an example scanner geometry (set yours)

_TRUNK = ("Pelvis", "Spine1", "Spine2", "Spine3", "Neck", "L_Collar", "R_Collar")
# part: (joints whose skinning weights select it, slab start, slab end) along the body (feet -> head);
# a slab end is a joint name, or ("mirror", a, b): a - (b - a)
PARTS = {
    "head": (("Neck", "Head"), "Neck", None),
    "thorax": (_TRUNK, "Spine2", "Neck"),
    "abdomen": (_TRUNK, "Pelvis", "Spine2"),
    "pelvis": (_TRUNK + ("L_Hip", "R_Hip"), ("mirror", "Pelvis", "Spine1"), "Spine1"),
}


@dataclasses.dataclass(frozen=True)
class TablePlane:
    """The table's calibration in a depth camera's frame (metres).

    `normal [3]` (unit, towards the camera) and `offset`: a point's height above the table is
    `normal . P + offset`; `R [3, 3]`, `t [3]`: camera -> table frame (module docstring);
    `inlier_fraction` of the valid depth samples on the plane and their `rms` distance."""

    normal: np.ndarray
    offset: float
    R: np.ndarray
    t: np.ndarray
    inlier_fraction: float = 1.0
    rms: float = 0.0

    def height(self, points: ArrayLike) -> jax.Array:
        """`[..., 3]` camera-frame points -> `[...]` metres above the table."""
        return jnp.asarray(points) @ jnp.asarray(self.normal, jnp.float32) + self.offset

    def to_table(self, points: ArrayLike) -> jax.Array:
        """`[..., 3]` camera frame -> table frame."""
        return jnp.asarray(points) @ jnp.asarray(self.R, jnp.float32).T + jnp.asarray(self.t, jnp.float32)

    def to_dict(self) -> dict:
        return {"format": "patient-jax-table-1", "normal": np.asarray(self.normal).tolist(),
                "offset": float(self.offset), "R": np.asarray(self.R).tolist(), "t": np.asarray(self.t).tolist(),
                "inlier_fraction": float(self.inlier_fraction), "rms": float(self.rms)}


def table_from_extrinsics(R_table_to_cam: ArrayLike, t_table_to_cam: ArrayLike) -> TablePlane:
    """The exact `TablePlane` of a camera whose table -> camera extrinsics are known
    (`x_cam = R @ x_table + t`, as `data_synth`'s `depth_R`, `depth_t`)."""
    Rc, tc = np.asarray(R_table_to_cam, np.float64), np.asarray(t_table_to_cam, np.float64)
    R = Rc.T
    t = -Rc.T @ tc
    return TablePlane(normal=R[1].astype(np.float32), offset=float(t[1]), R=R.astype(np.float32),
                      t=t.astype(np.float32))


def save_calibration(table: TablePlane, path) -> Path:
    """Write `table` as JSON (`load_calibration` reads it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(table.to_dict(), indent=2))
    return path


def load_calibration(path) -> TablePlane:
    """A `save_calibration` JSON file -> `TablePlane`; a clear error for a missing or bad file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"calibration file not found: {path} (make one with `patient-jax isocenter "
                                f"--empty-depth ... --save-calibration`)")
    try:
        d = json.loads(path.read_text())
        if d.get("format") != "patient-jax-table-1":
            raise ValueError("no 'patient-jax-table-1' format marker")
        normal, R, t = (np.asarray(d[k], np.float32) for k in ("normal", "R", "t"))
        offset = float(d["offset"])
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"{path} is not a table calibration: {e}") from None
    if normal.shape != (3,) or R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"{path}: expected normal [3], R [3, 3], t [3]; got {normal.shape}, {R.shape}, {t.shape}")
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and np.isfinite(offset)
            and abs(np.linalg.norm(normal) - 1) < 1e-3 and np.allclose(R @ R.T, np.eye(3), atol=1e-3)):
        raise ValueError(f"{path}: the calibration is not a rigid transform with a unit normal")
    return TablePlane(normal=normal, offset=offset, R=R, t=t, inlier_fraction=float(d.get("inlier_fraction", 1)),
                      rms=float(d.get("rms", 0)))


# --------------------------------------------------------------------------- calibration


def _check_depth(depth, intrinsics):
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"table_plane: depth must be [H, W] metres, got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.floating):
        raise ValueError(f"table_plane: depth must be floating metres (0 = missing), got dtype {d.dtype}")
    if not np.all(np.isfinite(d)) or np.any(d < 0):
        raise ValueError("table_plane: depth must be finite metres >= 0 (0 = missing)")
    K = np.asarray(intrinsics, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"table_plane: intrinsics must be a finite [3, 3] K with positive focal lengths, got "
                         f"shape {K.shape}")
    return d.astype(np.float64), K


def _points(d, K, stride):
    H, W = d.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = d[::stride, ::stride]
    ok = z > 0
    u, v, z = u[ok], v[ok], z[ok]
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1), np.stack([u, v], -1)


def _lsq_plane(P):
    c = P.mean(0)
    _, _, vt = np.linalg.svd(P - c, full_matrices=False)
    n = vt[2]
    return n, -n @ c


def table_plane(depth: ArrayLike, intrinsics: ArrayLike, key: jax.Array | None = None, iterations: int = 1000,
                threshold: float = 0.01, min_fraction: float = 0.05, max_tilt_deg: float = 35.0,
                stride: int = 2) -> TablePlane:
    """Fit the table (mattress) plane to `depth [H, W]` metres (0 = missing) by RANSAC.

    On an empty-table frame, or one where the mattress shows around the patient. Hypotheses
    from three random depth samples (`key`, default `PRNGKey(0)`) that face the camera (within
    `max_tilt_deg` of the optical axis) and hold at least `min_fraction` of the samples within
    `threshold` m are the candidates; the table is the nearest of them to the camera (the floor
    lies below it), the one with the most inliers within 5 cm of that distance; a least-squares
    refit on its inliers (twice) gives the plane. The long axis is the inliers' principal
    direction, pointing at the image's bottom (the feet: the head end is at the image's top);
    the origin is the centre of the inliers' extent. Raises ValueError when no plane is found."""
    d, K = _check_depth(depth, intrinsics)
    P, uv = _points(d, K, stride)
    N = len(P)
    if N < 100:
        raise ValueError(f"table_plane: only {N} valid depth samples; the frame has almost no depth")
    key = jax.random.PRNGKey(0) if key is None else key
    idx = np.asarray(jax.random.randint(key, (iterations, 3), 0, N))
    A, Bp, C = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
    n = np.cross(Bp - A, C - A)
    norm = np.linalg.norm(n, axis=-1)
    good = norm > 1e-9
    n = n / np.maximum(norm, 1e-12)[:, None]
    n = n * np.where(n[:, 2] < 0, 1.0, -1.0)[:, None]  # towards the camera: -z
    off = -np.sum(n * A, -1)  # height = n . P + off; the camera (origin) is at height off > 0
    faces = (-n[:, 2] >= np.cos(np.deg2rad(max_tilt_deg))) & good
    sub = P[:: max(1, N // 20000)]  # the counts on at most ~20k samples
    counts = np.where(faces, (np.abs(sub @ n.T + off[None, :]) < threshold).sum(0), 0)
    cand = counts >= min_fraction * len(sub)
    if not cand.any():
        raise ValueError(f"table_plane: no plane facing the camera holds {min_fraction:.0%} of the depth samples "
                         f"within {threshold * 100:.1f} cm (best {counts.max() / len(sub):.1%}); show the empty "
                         f"table, or more of the mattress")
    dist = np.where(cand, off, np.inf)
    near = dist.min()
    pick = np.argmax(np.where(cand & (dist < near + 0.05), counts, -1))
    nb, ob = n[pick], off[pick]
    for _ in range(2):
        inl = np.abs(P @ nb + ob) < threshold
        nb, ob = _lsq_plane(P[inl])
        if nb[2] > 0:
            nb, ob = -nb, -ob
    inl = np.abs(P @ nb + ob) < threshold
    res = P[inl] @ nb + ob
    # the table frame: y = normal; z = the long axis (towards the image's bottom); x = y x z
    Q = P[inl] - np.outer(P[inl] @ nb + ob, nb)  # on the plane
    c0 = Q.mean(0)
    _, _, vt = np.linalg.svd(Q - c0, full_matrices=False)
    z_ax = vt[0] - (vt[0] @ nb) * nb
    z_ax /= np.linalg.norm(z_ax)
    if z_ax[1] < 0:  # the camera's +y is the image's bottom: the feet
        z_ax = -z_ax
    x_ax = np.cross(nb, z_ax)
    R = np.stack([x_ax, nb, z_ax])
    q = (Q - c0) @ R.T
    lo, hi = np.percentile(q, 1, axis=0), np.percentile(q, 99, axis=0)
    origin = c0 + ((lo + hi) / 2) @ R
    origin = origin - (origin @ nb + ob) * nb
    t = -R @ origin
    return TablePlane(normal=nb.astype(np.float32), offset=float(ob), R=R.astype(np.float32), t=t.astype(np.float32),
                      inlier_fraction=float(inl.mean()), rms=float(np.sqrt(np.mean(res**2))))


# --------------------------------------------------------------------------- parts and measurement


def _check_part(part: str):
    if part not in PARTS:
        raise ValueError(f"unknown body part {part!r}; expected one of {sorted(PARTS)}")


def part_vertices(model: smpl.BodyModel, vertices: ArrayLike, joints: ArrayLike, table: TablePlane,
                  part: str) -> tuple[jax.Array, jax.Array]:
    """The part's vertex mask `[..., V]` and the vertices in the table frame `[..., V, 3]`,
    for a posed mesh `vertices [..., V, 3]` and its `joints [..., J, 3]` in the camera frame."""
    _check_part(part)
    names = list(model.joint_names)
    sel, a, b = PARTS[part]
    missing = [j for j in sel if j not in names]
    if missing:
        raise ValueError(f"the body model has no joints {missing} (it needs SMPL's joint names)")
    w = jnp.asarray(model.lbs_weights)[:, jnp.asarray([names.index(j) for j in sel])].sum(-1)  # [V]
    vt = table.to_table(vertices)
    jt = table.to_table(joints)
    s_v = -vt[..., 2]  # along the body: towards the head (-z)

    def pos(end):
        if end is None:
            return None
        if isinstance(end, tuple):
            _, p, q = end
            return 2 * -jt[..., names.index(p), 2] - -jt[..., names.index(q), 2]
        return -jt[..., names.index(end), 2]

    lo, hi = pos(a), pos(b)
    mask = (w >= 0.5) & (s_v >= lo[..., None])
    if hi is not None:
        mask = mask & (s_v <= hi[..., None])
    return mask, vt


@flax.struct.dataclass
class IsocenterResult:
    """`isocenter`'s measurement (metres; a leading batch axis for a batched prediction).

    `thickness` (the part's top above the table), `centre_height` (its centre above the
    table), `table_move` (raise the table by this to bring the centre to the isocentre),
    `extent [2]` (the part's span along the table's long axis, table-frame z: head end first),
    `centre [3]` (table frame: x and z the middle of the part's extent, y the centre height),
    `vertices` (how many vertices the part has; 0: the part was not found)."""

    thickness: jax.Array
    centre_height: jax.Array
    table_move: jax.Array
    extent: jax.Array
    centre: jax.Array
    vertices: jax.Array
    part: str = flax.struct.field(pytree_node=False, default="")
    isocenter_height: float = flax.struct.field(pytree_node=False, default=DEFAULT_ISOCENTER_HEIGHT)


def measure(model: smpl.BodyModel, vertices: ArrayLike, joints: ArrayLike, table: TablePlane, part: str,
            isocenter_height: float = DEFAULT_ISOCENTER_HEIGHT) -> IsocenterResult:
    """`isocenter` on a posed mesh `vertices [..., V, 3]`, `joints [..., J, 3]` (camera frame)."""
    mask, vt = part_vertices(model, vertices, joints, table, part)
    h = vt[..., 1]
    n = jnp.sum(mask, -1)
    top = jnp.max(jnp.where(mask, h, -jnp.inf), -1)
    thickness = jnp.where(n > 0, jnp.maximum(top, 0.0), 0.0)
    centre_h = thickness / 2
    z = vt[..., 2]
    z_lo = jnp.min(jnp.where(mask, z, jnp.inf), -1)
    z_hi = jnp.max(jnp.where(mask, z, -jnp.inf), -1)
    x = vt[..., 0]
    x_lo = jnp.min(jnp.where(mask, x, jnp.inf), -1)
    x_hi = jnp.max(jnp.where(mask, x, -jnp.inf), -1)
    ok = n > 0
    extent = jnp.where(ok[..., None], jnp.stack([z_lo, z_hi], -1), 0.0)
    centre = jnp.where(ok[..., None], jnp.stack([(x_lo + x_hi) / 2, centre_h, (z_lo + z_hi) / 2], -1), 0.0)
    return IsocenterResult(thickness=thickness, centre_height=centre_h, table_move=isocenter_height - centre_h,
                           extent=extent, centre=centre, vertices=n, part=part, isocenter_height=float(isocenter_height))


def isocenter(model: smpl.BodyModel, prediction, table: TablePlane, part: str,
              isocenter_height: float = DEFAULT_ISOCENTER_HEIGHT) -> IsocenterResult:
    """The part's thickness, centre height, table move and extent (module docstring) from a
    `Prediction` (`predict`'s or `refine`'s; one frame or a batch) and the table's
    calibration (`table_plane`, `load_calibration`). `isocenter_height`: metres above the
    table's current surface."""
    from patient_jax.inference import PredictParams, Prediction

    body = model.body if isinstance(model, PredictParams) else model
    if not isinstance(body, smpl.BodyModel):
        raise ValueError(f"isocenter: model must be an smpl.BodyModel, got {type(model).__name__}")
    if not isinstance(prediction, Prediction):
        raise ValueError(f"isocenter: prediction must be a Prediction, got {type(prediction).__name__}")
    if not isinstance(table, TablePlane):
        raise ValueError(f"isocenter: table must be a TablePlane (table_plane / load_calibration), got "
                         f"{type(table).__name__}")
    _check_part(part)
    if not np.isfinite(isocenter_height):
        raise ValueError(f"isocenter: isocenter_height must be finite metres, got {isocenter_height}")
    V = body.num_vertices
    if jnp.shape(prediction.vertices)[-2:] != (V, 3):
        raise ValueError(f"isocenter: the prediction's mesh {jnp.shape(prediction.vertices)} does not fit the body "
                         f"model's {V} vertices")
    return measure(body, prediction.vertices, prediction.joints3d, table, part, isocenter_height)


def side_view(model: smpl.BodyModel, vertices: ArrayLike, joints: ArrayLike, table: TablePlane,
              result: IsocenterResult, size: tuple[int, int] = (900, 360), truth: IsocenterResult | None = None
              ) -> np.ndarray:
    """A side view (table-frame z across, height up) `[H, W, 3]` uint8 BGR of one frame: the
    table, the mesh (grey; the part's vertices orange), the part's slab, its centre (red), the
    isocentre line (green) and, if given, the true centre (cyan)."""
    import cv2

    W, H = size
    mask, vt = part_vertices(model, vertices, joints, table, result.part)
    vt, mask = np.asarray(vt), np.asarray(mask)
    img = np.full((H, W, 3), 255, np.uint8)
    z_lo, z_hi = -1.05, 1.05
    y_lo, y_hi = -0.12, max(0.45, float(result.isocenter_height) + 0.08)
    sx = (W - 20) / (z_hi - z_lo)
    sy = (H - 20) / (y_hi - y_lo)
    s = min(sx, sy)

    def px(z, y):
        return int(round(10 + (z - z_lo) * s)), int(round(H - 10 - (y - y_lo) * s))

    cv2.rectangle(img, px(-0.975, 0.0), px(0.975, -0.1), (200, 200, 200), -1)  # the table / mattress
    cv2.line(img, px(z_lo, 0.0), px(z_hi, 0.0), (90, 90, 90), 1)
    for (z, y), m in zip(vt[:, [2, 1]][::2], mask[::2]):
        cv2.circle(img, px(z, y), 1, (0, 140, 255) if m else (150, 150, 150), -1)
    e0, e1 = (float(a) for a in np.asarray(result.extent))
    c = np.asarray(result.centre)
    th = float(result.thickness)
    cv2.rectangle(img, px(e0, 0.0), px(e1, th), (0, 100, 220), 1)
    cv2.line(img, px(z_lo, result.isocenter_height), px(z_hi, result.isocenter_height), (0, 160, 0), 1)
    cv2.circle(img, px(c[2], c[1]), 5, (0, 0, 230), -1)
    if truth is not None:
        ct = np.asarray(truth.centre)
        cv2.circle(img, px(ct[2], ct[1]), 5, (230, 200, 0), 2)
    txt = (f"{result.part}: thickness {th * 1000:.0f} mm, centre {float(result.centre_height) * 1000:.0f} mm, "
           f"move table {float(result.table_move) * 1000:+.0f} mm")
    cv2.putText(img, txt, (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "isocentre", px(z_lo + 0.02, result.isocenter_height + 0.01), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 130, 0), 1, cv2.LINE_AA)
    return img


def run_isocenter(rgbd: np.ndarray, K: np.ndarray, params, table: TablePlane, part: str, out,
                  isocenter_height: float = DEFAULT_ISOCENTER_HEIGHT, refine_config=None, weights: str = "") -> dict:
    """`patient-jax isocenter`: `predict` (then `refine` unless `refine_config` is False) on one
    frame, `isocenter` of `part`; writes `isocenter.json`, `side_view.png` and `mesh.ply` to
    `out`. Returns the JSON's dict."""
    import cv2

    from patient_jax.fitting import RefineConfig, refine
    from patient_jax.inference import predict

    _check_part(part)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pred = predict(params, rgbd, K)
    aux = None
    if refine_config is not False:
        pred, aux = refine(params.body, pred, rgbd, K, refine_config or RefineConfig(), table=table)
    res = isocenter(params.body, pred, table, part, isocenter_height)
    d = {"part": part, "thickness_m": float(res.thickness), "centre_height_m": float(res.centre_height),
         "table_move_m": float(res.table_move), "isocenter_height_m": float(isocenter_height),
         "extent_table_z_m": np.asarray(res.extent).round(5).tolist(),
         "centre_table_m": np.asarray(res.centre).round(5).tolist(), "part_vertices": int(res.vertices),
         "refined": aux is not None, "calibration": table.to_dict(), "weights": weights,
         "note": "synthetic-data weights; not validated on patients; not a medical device"}
    if aux is not None:
        d["refine_loss"] = {"before": {k: float(v) for k, v in aux["before"].items()},
                            "after": {k: float(v) for k, v in aux["after"].items()}}
    (out / "isocenter.json").write_text(json.dumps(d, indent=2))
    cv2.imwrite(str(out / "side_view.png"), side_view(params.body, pred.vertices, pred.joints3d, table, res))
    smpl.save_mesh(out / "mesh.ply", pred.vertices, params.body)
    return d

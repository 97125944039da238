"""CT isocentering from the mesh: body parts, their thickness and centre, and the table move.

Letters: B batch, V mesh vertices, J joints.

    table = table_plane(empty_depth, K)                      # once per camera (or load_calibration)
    res = isocenter(params.body, pred, table, "abdomen")     # pred: predict's (or refine's) output
    res.thickness, res.centre_height, res.table_move         # metres

The table and its frame: `geometry.table` (`TablePlane`, `table_plane`, the calibration files).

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

import json
from pathlib import Path

import cv2
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

import smpl
from patient_jax.geometry.table import TablePlane
from patient_jax.infer.fitting import RefineConfig, refine
from patient_jax.infer.pipeline import predict
from patient_jax.infer.types import PredictParams, Prediction

__all__ = ["PARTS", "IsocenterResult", "part_vertices", "isocenter", "DEFAULT_ISOCENTER_HEIGHT", "measure",
           "side_view", "run_isocenter", "check_part", "POOR_FIT", "CONTACT_COLOUR"]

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


def check_part(part: str):
    """A ValueError naming the parts for an unknown one."""
    if part not in PARTS:
        raise ValueError(f"unknown body part {part!r}; expected one of {sorted(PARTS)}")


def part_vertices(model: smpl.BodyModel, vertices: ArrayLike, joints: ArrayLike, table: TablePlane,
                  part: str) -> tuple[jax.Array, jax.Array]:
    """The part's vertex mask `[..., V]` and the vertices in the table frame `[..., V, 3]`,
    for a posed mesh `vertices [..., V, 3]` and its `joints [..., J, 3]` in the camera frame."""
    check_part(part)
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
    body = model.body if isinstance(model, PredictParams) else model
    if not isinstance(body, smpl.BodyModel):
        raise ValueError(f"isocenter: model must be an smpl.BodyModel, got {type(model).__name__}")
    if not isinstance(prediction, Prediction):
        raise ValueError(f"isocenter: prediction must be a Prediction, got {type(prediction).__name__}")
    if not isinstance(table, TablePlane):
        raise ValueError(f"isocenter: table must be a TablePlane (table_plane / load_calibration), got "
                         f"{type(table).__name__}")
    check_part(part)
    if not np.isfinite(isocenter_height):
        raise ValueError(f"isocenter: isocenter_height must be finite metres, got {isocenter_height}")
    V = body.num_vertices
    if jnp.shape(prediction.vertices)[-2:] != (V, 3):
        raise ValueError(f"isocenter: the prediction's mesh {jnp.shape(prediction.vertices)} does not fit the body "
                         f"model's {V} vertices")
    return measure(body, prediction.vertices, prediction.joints3d, table, part, isocenter_height)


SURFACE_COLOURS = {1: (40, 170, 40), 2: (220, 120, 30)}  # BGR: body samples green, cover samples blue
CONTACT_COLOUR = (200, 0, 200)  # magenta


def side_view(model: smpl.BodyModel, vertices: ArrayLike, joints: ArrayLike, table: TablePlane,
              result: IsocenterResult, size: tuple[int, int] = (900, 360), truth: IsocenterResult | None = None,
              samples: ArrayLike | None = None, surface: ArrayLike | None = None, contact: ArrayLike | None = None
              ) -> np.ndarray:
    """A side view (table-frame z across, height up) `[H, W, 3]` uint8 BGR of one frame: the
    table, the mesh as a filled silhouette (grey; the part's faces orange), the part's slab, its
    centre (red), the isocentre line (green) and, if given, the true centre (cyan). With
    `refine`'s `aux`: the depth samples it relied on, `samples [N, 3]` (camera frame) with their
    `surface [N]` classes (body green, cover blue; the rest not drawn), and the vertices the fit
    held at the table, `contact [C]` (magenta; `refine`'s aux, whose -1 entries, no table term
    weighing, are not drawn)."""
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

    def pts(zy):  # [N, 2] table (z, y) -> [N, 2] int32 pixels
        return np.stack([np.round(10 + (zy[:, 0] - z_lo) * s), np.round(H - 10 - (zy[:, 1] - y_lo) * s)], -1
                        ).astype(np.int32)

    cv2.rectangle(img, px(-0.975, 0.0), px(0.975, -0.1), (200, 200, 200), -1)  # the table / mattress
    cv2.line(img, px(z_lo, 0.0), px(z_hi, 0.0), (90, 90, 90), 1)
    faces = np.asarray(model.faces)
    tri = pts(vt[:, [2, 1]])[faces]  # [F, 3, 2]
    in_part = mask[faces].sum(1) >= 2
    for sel, colour in ((~in_part, (160, 160, 160)), (in_part, (0, 140, 255))):
        for t in tri[sel]:  # one triangle a call: fillPoly over many polygons cancels where they overlap
            cv2.fillConvexPoly(img, t, colour)
    if samples is not None and surface is not None:
        st = np.asarray(table.to_table(np.asarray(samples, np.float32)))
        cls = np.asarray(surface)
        for c, colour in SURFACE_COLOURS.items():
            for x, y in pts(st[cls == c][:, [2, 1]]):
                cv2.circle(img, (int(x), int(y)), 1, colour, -1)
    if contact is not None:
        idx = np.asarray(contact).reshape(-1)
        if not np.issubdtype(idx.dtype, np.integer) or np.any(idx >= len(vt)):
            raise ValueError(f"side_view: contact must be vertex indices below {len(vt)} (-1: none), got "
                             f"{idx.dtype} up to {idx.max(initial=-1)}")
        for x, y in pts(vt[idx[idx >= 0]][:, [2, 1]]):
            cv2.circle(img, (int(x), int(y)), 4, CONTACT_COLOUR, -1)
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
    if samples is not None:
        cv2.putText(img, "samples: body (green), cover (blue); held at the table (magenta)", (10, 42), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, "isocentre", px(z_lo + 0.02, result.isocenter_height + 0.01), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 130, 0), 1, cv2.LINE_AA)
    return img


POOR_FIT = 0.5  # refine's quality below this: the fit is not to be trusted (warned)


def run_isocenter(rgbd: np.ndarray, K: np.ndarray, params, table: TablePlane, part: str, out,
                  isocenter_height: float = DEFAULT_ISOCENTER_HEIGHT, refine_config=None, weights: str = "") -> dict:
    """`patient-jax isocenter`: `predict` (then `refine` unless `refine_config` is False) on one
    frame, `isocenter` of `part`; writes `isocenter.json`, `side_view.png` and `mesh.ply` to
    `out`. Returns the JSON's dict."""
    check_part(part)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pred = predict(params, rgbd, K, table=table)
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
    extra = {}
    if aux is not None:
        d["refine_loss"] = {"before": {k: float(v) for k, v in aux["before"].items()},
                            "after": {k: float(v) for k, v in aux["after"].items()}}
        d["fit_quality"] = float(aux["quality"])
        d["fit_quality_parts"] = {"depth": float(aux["quality_depth"]), "keypoints": float(aux["quality_keypoints"])}
        d["poor_fit"] = bool(float(aux["quality"]) < POOR_FIT)
        d["hypothesis"] = int(aux["hypothesis"])
        d["cover_thickness_m"] = float(aux["thickness"])
        extra = {"samples": aux["samples"], "surface": aux["surface"], "contact": aux["contact"]}
    (out / "isocenter.json").write_text(json.dumps(d, indent=2))
    cv2.imwrite(str(out / "side_view.png"), side_view(params.body, pred.vertices, pred.joints3d, table, res, **extra))
    smpl.save_mesh(out / "mesh.ply", pred.vertices, params.body)
    return d

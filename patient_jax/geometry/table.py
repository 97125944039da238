"""The table: its plane in a depth camera's frame, found on a frame or a calibration file.

Letters: H x W the depth frame, N points.

The **table frame** (as `data_synth`'s): the table surface is `y = 0` with `y` up (towards the
camera), `z` along the table's long axis with the head end towards `-z` (the image's top),
`x = y x z`. `TablePlane` holds the camera -> table transform `x_table = R @ x_cam + t`.

- `table_plane(depth, K)`: RANSAC on an empty-table frame (or the mattress around a
  patient) -> `TablePlane`; `table_from_extrinsics(R, t)`: the exact one from known extrinsics.
- `save_calibration` / `load_calibration`: a `TablePlane` as checked JSON.
- `mattress_plane(depth)`: `predict`'s fast fit, inverse depth linear in the pixels (jitted),
  and `plane_in_camera` to turn it into a plane in the camera's frame.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

__all__ = ["TablePlane", "table_plane", "table_height", "PLANE_STRIDE", "PLANE_BELOW", "table_from_extrinsics", "save_calibration", "load_calibration",
           "mattress_plane", "plane_in_camera", "plane_coef", "CALIBRATION_FORMAT"]

CALIBRATION_FORMAT = "patient-jax-table-1"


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
        return {"format": CALIBRATION_FORMAT, "normal": np.asarray(self.normal).tolist(),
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
        if d.get("format") != CALIBRATION_FORMAT:
            raise ValueError(f"no {CALIBRATION_FORMAT!r} format marker")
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


def _fit_plane(u, v, w_inv_z, w):
    """Weighted least squares `1/z = a u + b v + c` -> (a, b, c)."""
    A = jnp.stack([u, v, jnp.ones_like(u)], -1)
    Aw = A * w[:, None]
    M_ = A.T @ Aw + 1e-6 * jnp.eye(3)
    return jnp.linalg.solve(M_, Aw.T @ w_inv_z)


def mattress_plane(depth: ArrayLike, stride: int = 4, below: float = 0.3) -> jax.Array:
    """`depth [H, W]` metres (0 = missing) -> `coef [3]`: the mattress plane as inverse depth
    linear in the pixel coordinates, `1 / z = a u / W + b v / H + c`, fitted on every
    `stride`-th pixel, each refit on what lies at most 2 cm above and `below` m below the last
    (`infer.find_patient`'s fit;
    `plane_in_camera` turns it into a plane in the camera's frame)."""
    d = jnp.asarray(depth, jnp.float32)
    H, W = d.shape
    st = stride
    g = d[::st, ::st]
    vv, uu = jnp.meshgrid(jnp.arange(0, H, st, dtype=jnp.float32), jnp.arange(0, W, st, dtype=jnp.float32),
                          indexing="ij")
    z, u, v = g.reshape(-1), uu.reshape(-1) / W, vv.reshape(-1) / H
    valid = z > 0
    zq = jnp.where(valid, z, jnp.inf)
    near = jnp.sort(zq)[jnp.maximum(0, (jnp.sum(valid) // 100) - 1)]  # the 1st percentile: the nearest surface
    support = valid & (z < near + 0.55)
    inv = jnp.where(valid, 1.0 / jnp.where(valid, z, 1.0), 0.0)
    coef = _fit_plane(u, v, inv, support.astype(jnp.float32))
    for _ in range(6):
        zp = 1.0 / jnp.maximum(coef[0] * u + coef[1] * v + coef[2], 1e-3)
        # drop what stands above the fit (the patient, the pillow); keep what lies below it, so
        # that a first fit lifted by a large patient still sinks onto the mattress
        w = (support & (z > zp - 0.02) & (z < zp + below)).astype(jnp.float32)
        coef = _fit_plane(u, v, inv, w)
    return coef


PLANE_STRIDE = 4  # px: the mattress plane's grid (predict's `PredictConfig.plane_stride` and training's)
PLANE_BELOW = 0.3  # metres: its refits' band below the last fit (decided on the validation split)


def table_height(depth: ArrayLike, K: ArrayLike, coef: ArrayLike | None = None, stride: int = PLANE_STRIDE,
                 below: float = PLANE_BELOW) -> tuple[jax.Array, jax.Array]:
    """`depth [H, W]` metres (0 = missing), `K [3, 3]` -> `(height [H, W], valid [H, W])`: each
    pixel's distance above the fitted mattress plane (`mattress_plane`, or the given `coef`),
    perpendicular to it, in metres (0 where missing), and whether the pixel has depth. The
    floor, the camera's height and its tilt drop out: a point 0.2 m above the mattress reads
    0.2 wherever the camera is."""
    d = jnp.asarray(depth, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    H, W = d.shape
    coef = mattress_plane(d, stride, below) if coef is None else jnp.asarray(coef, jnp.float32)
    n, off = plane_in_camera(coef, K, (H, W))
    v, u = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32), indexing="ij")
    y = (v - K[1, 2]) / K[1, 1]
    x = (u - K[0, 2] - K[0, 1] * y) / K[0, 0]
    h = d * (n[0] * x + n[1] * y + n[2]) + off  # n . (d * ray) + offset
    valid = d > 0
    return jnp.where(valid, h, 0.0), valid


def plane_in_camera(coef: ArrayLike, K: ArrayLike, shape: tuple[int, int]) -> tuple[jax.Array, jax.Array]:
    """`mattress_plane`'s `coef [3]`, the intrinsics `K [3, 3]` and the frame's `(H, W)` ->
    `(normal [3], offset [])` in the camera's frame: `height(P) = normal . P + offset` is a
    point's distance above the plane, towards the camera (the unit normal points at it).

    With `u = fx X / Z + cx` (and v alike), `1 / Z = a u / W + b v / H + c` is `m . P = 1`
    for `m = (a fx / W, b fy / H, a cx / W + b cy / H + c)`, so `height = (1 - m . P) / |m|`."""
    a, b, c = jnp.asarray(coef, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    H, W = shape
    m = jnp.stack([a * K[0, 0] / W, b * K[1, 1] / H, a * K[0, 2] / W + b * K[1, 2] / H + c])
    n = jnp.linalg.norm(m)
    return -m / n, 1.0 / n


def plane_coef(normal: ArrayLike, offset: ArrayLike, K: ArrayLike, shape: tuple[int, int]) -> jax.Array:
    """`plane_in_camera`'s inverse: a camera-frame plane (`height = normal . P + offset`, e.g. a
    calibration's `TablePlane`), `K [3, 3]` (no skew) and `(H, W)` -> the `coef [3]` of
    `1 / Z = a u / W + b v / H + c` (`mattress_plane`'s form): `m = -normal / offset`."""
    n = jnp.asarray(normal, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    H, W = shape
    m = -n / jnp.asarray(offset, jnp.float32)
    a = m[0] * W / K[0, 0]
    b = m[1] * H / K[1, 1]
    return jnp.stack([a, b, m[2] - a * K[0, 2] / W - b * K[1, 2] / H])

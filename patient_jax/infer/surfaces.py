"""What each depth sample over the patient sees: the body, a cover, or the bed (`refine`'s input).

Letters: H x W the depth frame, G the sample grid's side, C = 6 input channels, S = 3
surfaces (`SURFACES`: 0 other, 1 body, 2 cover), V mesh vertices.

- `box_grid(box, grid, shape)`: the `G x G` pixel grid over a box (`predict`'s), nearest pixels:
  the samples `refine` fits and the head classifies.
- `surface_inputs(rgbd, K, box, normal, offset, vertices, grid) -> [G, G, C]`: at each
  sample the RGB (minus 0.5), the height above the table plane (x 5, metres; 0 where the
  depth is missing), the depth's validity, and the mesh's silhouette (its vertices splatted
  on the grid, dilated by one cell; 0 without a mesh).
- `grid_labels(surface, box, grid)`: a `write_slp` label map sampled on the same grid;
  `grid_cells(points, K, box, grid)`: the grid cell each camera-frame point projects into.
- `SurfaceHead`: a trained `models.SurfaceNet` (its width and grid) and its parameters, a
  pytree; `load_surface_head(name_or_path)` reads one (the shipped `surface-small`, in
  `patient_jax/pretrained/`), `save_surface_head(path, head, meta)` writes one (npz, no
  pickle: the arrays and a JSON meta entry), `surface_probs(head, inputs) -> [..., G, G, S]`.
"""

from __future__ import annotations

import json
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from data_synth.slp_layout import SURFACES
from patient_jax.models.surface import SurfaceNet
from patient_jax.models.transfer import flatten_variables, nest_paths

__all__ = ["SURFACES", "SurfaceHead", "box_grid", "grid_cells", "surface_inputs", "grid_labels", "surface_probs",
           "load_surface_head", "save_surface_head", "save_head_arrays", "load_head_arrays", "SURFACE_HEADS", "NUM_CHANNELS", "HEIGHT_SCALE"]

NUM_CHANNELS = 6
HEIGHT_SCALE = 5.0  # the height channel is metres x this
SURFACE_HEADS = Path(__file__).resolve().parent.parent / "pretrained"


def box_grid(box: ArrayLike, grid: int, shape: tuple[int, int]) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`box [3]` (x0, y0, side; px) -> the `grid x grid` sample pixels `ix, iy [G*G]` int32
    (row-major: y slow) and `inside [G*G]` (within an `[H, W]` frame)."""
    box = jnp.asarray(box, jnp.float32)
    H, W = shape
    g = (jnp.arange(grid, dtype=jnp.float32) + 0.5) / grid
    xs = box[0] - 0.5 + g * box[2]
    ys = box[1] - 0.5 + g * box[2]
    Y, X = jnp.meshgrid(ys, xs, indexing="ij")
    ix, iy = jnp.round(X).astype(jnp.int32).reshape(-1), jnp.round(Y).astype(jnp.int32).reshape(-1)
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    return ix, iy, inside


def grid_cells(vertices: ArrayLike, K: ArrayLike, box: ArrayLike, grid: int) -> tuple[jax.Array, jax.Array]:
    """Camera-frame points `[N, 3]` -> the grid cell each projects into `[N]` (row-major, 0 where
    off the grid) and whether it falls on the grid `[N]`."""
    v = jnp.asarray(vertices, jnp.float32)
    z = jnp.maximum(v[:, 2], 1e-3)
    u = K[0, 0] * v[:, 0] / z + K[0, 2]
    w = K[1, 1] * v[:, 1] / z + K[1, 2]
    cu = jnp.floor((u - (box[0] - 0.5)) / box[2] * grid).astype(jnp.int32)
    cv = jnp.floor((w - (box[1] - 0.5)) / box[2] * grid).astype(jnp.int32)
    ok = (cu >= 0) & (cu < grid) & (cv >= 0) & (cv < grid) & (v[:, 2] > 1e-3)
    return jnp.where(ok, cv * grid + cu, 0), ok


def _splat(vertices, K, box, grid):
    """The mesh's silhouette on the grid `[G, G]` in {0, 1}: cells holding a vertex, dilated by one."""
    cell, ok = grid_cells(vertices, K, box, grid)
    occ = jnp.zeros(grid * grid, jnp.float32).at[jnp.where(ok, cell, grid * grid)].add(1.0, mode="drop")
    occ = jnp.minimum(occ.reshape(grid, grid), 1.0)
    return jax.lax.reduce_window(occ, 0.0, jax.lax.max, (3, 3), (1, 1), "SAME")


def surface_inputs(rgbd: ArrayLike, K: ArrayLike, box: ArrayLike, normal: ArrayLike, offset: ArrayLike,
                   vertices: ArrayLike | None, grid: int) -> tuple[jax.Array, dict]:
    """One frame -> `(inputs [G, G, C], samples)`; `samples`: the grid's camera-frame points
    `points [G*G, 3]`, their `height [G*G]` above the plane and `valid [G*G]` (inside the frame,
    depth measured). `rgbd [H, W, 4]` (RGB in [0, 1], depth metres, 0 = missing), `K [3, 3]`,
    `box [3]`, the table plane `normal [3]`, `offset` (height = p . normal + offset, metres),
    `vertices [V, 3]` (camera frame) or None."""
    rgbd = jnp.asarray(rgbd, jnp.float32)
    K = jnp.asarray(K, jnp.float32)
    box = jnp.asarray(box, jnp.float32)
    H, W = rgbd.shape[:2]
    ix, iy, inside = box_grid(box, grid, (H, W))
    px = rgbd[jnp.clip(iy, 0, H - 1), jnp.clip(ix, 0, W - 1)]
    z = jnp.where(inside, px[:, 3], 0.0)
    rays = jnp.stack([ix.astype(jnp.float32), iy.astype(jnp.float32), jnp.ones_like(z)], -1) @ jnp.linalg.inv(K).T
    pts = rays * z[:, None]
    valid = inside & (z > 0)
    h = jnp.where(valid, pts @ jnp.asarray(normal, jnp.float32) + offset, 0.0)
    rgb = jnp.where(inside[:, None], px[:, :3] - 0.5, 0.0)
    sil = jnp.zeros((grid, grid)) if vertices is None else _splat(vertices, K, box, grid)
    x = jnp.concatenate([rgb, HEIGHT_SCALE * h[:, None], valid[:, None].astype(jnp.float32),
                         sil.reshape(-1, 1)], -1)
    return x.reshape(grid, grid, NUM_CHANNELS), {"points": pts, "height": h, "valid": valid}


def grid_labels(surface: ArrayLike, box: ArrayLike, grid: int) -> jax.Array:
    """A label map `[H, W]` (indices into SURFACES) sampled on the box's grid -> `[G, G]` int32
    (0, other, outside the frame)."""
    s = jnp.asarray(surface)
    H, W = s.shape
    ix, iy, inside = box_grid(box, grid, (H, W))
    lab = jnp.where(inside, s[jnp.clip(iy, 0, H - 1), jnp.clip(ix, 0, W - 1)], 0)
    return lab.astype(jnp.int32).reshape(grid, grid)


class SurfaceHead(flax.struct.PyTreeNode):
    """A trained surface classifier: `params` (a pytree) and its static `width`, `grid`."""

    params: dict
    width: int = flax.struct.field(pytree_node=False, default=16)
    grid: int = flax.struct.field(pytree_node=False, default=64)

    @property
    def module(self) -> SurfaceNet:
        return SurfaceNet(width=self.width)


def surface_probs(head: SurfaceHead, inputs: ArrayLike) -> jax.Array:
    """`inputs [..., G, G, C]` -> the surfaces' probabilities `[..., G, G, S]`."""
    x = jnp.asarray(inputs, jnp.float32)
    lead = x.shape[:-3]
    logits, _ = head.module.apply({"params": head.params}, x.reshape((-1,) + x.shape[-3:]))
    return jax.nn.softmax(logits, -1).reshape(lead + logits.shape[1:])


def save_head_arrays(path, params: dict, meta: dict) -> Path:
    """Write a head's `params` as an npz: `params/...` float32 arrays and `meta` (JSON bytes),
    atomically (a temporary file renamed). The surface and facing heads' format."""
    path = Path(path)
    flat = {f"params/{n}": np.asarray(v, np.float32) for (_, n), v in flatten_variables({"params": params}).items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **flat)
    tmp.rename(path)
    return path


def load_head_arrays(path, check, what: str) -> tuple[dict, dict]:
    """Read a `save_head_arrays` file -> `(params, meta)`, untrusted: no pickle, and every array
    checked against a template. `check(meta) -> (variables, name)`: the network's variables (or
    their shapes, `jax.eval_shape`) that meta names, and its name for the messages; it raises
    ValueError for a meta that is not `what`'s. A corrupt file is a ValueError."""
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
        variables, name = check(meta)
    except Exception as e:  # noqa: BLE001
        if isinstance(e, ValueError) and str(e).startswith(f"{p}:"):  # check's own verdict on the meta
            raise
        raise ValueError(f"cannot read the {what} {p}: {e} (expected a save_{what.replace(' ', '_')} file)") from None
    want = {n: tuple(a.shape) for (_, n), a in flatten_variables(variables).items()}
    got = {k[len("params/"):]: v for k, v in arrays.items() if k.startswith("params/")}
    extra, missing = sorted(set(arrays) - {f"params/{k}" for k in want}), sorted(set(want) - set(got))
    if extra or missing:
        raise ValueError(f"{p}: entries do not match {name}: missing {missing[:4]}, unexpected {extra[:4]}")
    for k, shape in want.items():
        if got[k].shape != shape or not np.all(np.isfinite(got[k])):
            raise ValueError(f"{p}: params/{k} has shape {got[k].shape} (expected {shape}) or non-finite values")
    return nest_paths({k: jnp.asarray(v, jnp.float32) for k, v in got.items()}), meta


def save_surface_head(path, head: SurfaceHead, meta: dict | None = None) -> Path:
    """Write `head` as an npz: `params/...` arrays and `meta` (JSON bytes: width, grid, channels
    and `meta`'s entries)."""
    return save_head_arrays(path, head.params, {"kind": "surface_head", "width": head.width, "grid": head.grid,
                                                 "channels": NUM_CHANNELS, "surfaces": list(SURFACES), **(meta or {})})


_HEADS: dict = {}


def load_surface_head(name_or_path="surface-small") -> SurfaceHead:
    """A `save_surface_head` file, by path or by the name of a shipped one (`SURFACE_HEADS`).
    Every array is checked against the network its meta names; a corrupt file is a ValueError."""
    p = Path(name_or_path)
    if not p.suffix and not p.exists():
        p = SURFACE_HEADS / f"{name_or_path}.npz"
    if not p.is_file():
        raise FileNotFoundError(f"surface head not found: {name_or_path} (a save_surface_head .npz, or a shipped name "
                                f"in {SURFACE_HEADS}: {sorted(q.stem for q in SURFACE_HEADS.glob('surface-*.npz'))})")
    st = p.stat()
    key = (str(p.resolve()), st.st_mtime_ns, st.st_size)
    if key in _HEADS:
        return _HEADS[key]

    def check(meta):
        width, grid = int(meta["width"]), int(meta["grid"])
        if meta.get("kind") != "surface_head" or meta.get("channels") != NUM_CHANNELS or grid % 4 or width < 1:
            raise ValueError(f"{p}: not a surface head of {NUM_CHANNELS} input channels (meta {meta})")
        v = jax.eval_shape(lambda: SurfaceNet(width=width).init(jax.random.PRNGKey(0),
                                                                jnp.zeros((1, 8, 8, NUM_CHANNELS))))
        return v, f"SurfaceNet(width={width})"

    params, meta = load_head_arrays(p, check, "surface head")
    head = SurfaceHead(params=params, width=int(meta["width"]), grid=int(meta["grid"]))
    _HEADS[key] = head
    return head

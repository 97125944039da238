"""Mesh export. Shapes: V vertices, F faces."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from jax.typing import ArrayLike

from smpl.model import BodyModel

__all__ = ["to_trimesh", "save_mesh"]

_MESH_SUFFIXES = (".ply", ".obj")


def to_trimesh(vertices: ArrayLike, model: BodyModel, vertex_colors: ArrayLike | None = None):
    """`vertices [V, 3]` (one posed body) and the model's faces -> `trimesh.Trimesh` (unprocessed)."""
    import trimesh

    v = np.asarray(vertices, dtype=np.float64)
    if v.shape != (model.num_vertices, 3):
        raise ValueError(f"to_trimesh: vertices must be [{model.num_vertices}, 3] for this model, "
                         f"got {v.shape} (index a batch first)")
    if not np.all(np.isfinite(v)):
        raise ValueError("to_trimesh: vertices contain NaN or Inf")
    kw = {}
    if vertex_colors is not None:
        kw["vertex_colors"] = np.asarray(vertex_colors)
    return trimesh.Trimesh(vertices=v, faces=np.asarray(model.faces), process=False, **kw)


def save_mesh(path: str | os.PathLike, vertices: ArrayLike, model: BodyModel,
              vertex_colors: ArrayLike | None = None) -> Path:
    """Writes one body mesh as `.ply` or `.obj` (by the suffix). Returns the path."""
    path = Path(path)
    if path.suffix.lower() not in _MESH_SUFFIXES:
        raise ValueError(f"save_mesh: path must end in {' or '.join(_MESH_SUFFIXES)}, got {path}")
    mesh = to_trimesh(vertices, model, vertex_colors)
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(path)
    return path

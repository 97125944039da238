"""Random SMPL-layout models, for tests and benchmarks (no licensed file needed).

Shapes: V vertices, J joints, S shape coefficients, P = 9 (J - 1).
"""

from __future__ import annotations

import numpy as np

from smpl.model import SMPL_PARENTS, BodyModel

__all__ = ["random_model_arrays", "random_model"]


def random_model_arrays(seed: int = 0, num_vertices: int = 6890, num_betas: int = 10,
                        num_faces: int | None = None, posedirs: bool = True,
                        parents: tuple[int, ...] = SMPL_PARENTS) -> dict:
    """Arrays of a random model in the official file layout (keys as in SMPL's .pkl).

    A body-sized point cloud with skinning weights that fall off with the
    distance to each joint, a non-negative row-normalised sparse-ish joint
    regressor, small shape and pose directions, and random triangles. It is
    not a body; it has the sizes and the structure of one (SMPL: V = 6890,
    F = 13776, J = 24, P = 207).
    """
    rng = np.random.default_rng(seed)
    V, J = num_vertices, len(parents)
    F = num_faces if num_faces is not None else 2 * V - 4
    v = rng.normal(size=(V, 3)) * np.array([0.15, 0.45, 0.1]) + np.array([0.0, 0.2, 0.0])
    # joints: random vertices averaged
    jreg = np.zeros((J, V))
    for j in range(J):
        idx = rng.choice(V, size=8, replace=False)
        jreg[j, idx] = rng.uniform(0.5, 1.5, size=8)
    jreg /= jreg.sum(1, keepdims=True)
    jpos = jreg @ v
    d2 = ((v[:, None, :] - jpos[None]) ** 2).sum(-1)
    w = np.exp(-d2 / 0.02)
    w[np.arange(V), d2.argmin(1)] += 1.0
    w /= w.sum(1, keepdims=True)
    w[w < 1e-4] = 0.0
    w /= w.sum(1, keepdims=True)
    kintree = np.stack([np.array([2**32 - 1] + list(parents[1:]), np.int64), np.arange(J)])
    out = dict(
        v_template=v,
        shapedirs=rng.normal(size=(V, 3, num_betas)) * 0.01,
        J_regressor=jreg,
        weights=w,
        kintree_table=kintree,
        f=rng.integers(0, V, size=(F, 3)).astype(np.uint32),
    )
    if posedirs:
        out["posedirs"] = rng.normal(size=(V, 3, 9 * (J - 1))) * 0.003
    return out


def random_model(seed: int = 0, num_vertices: int = 6890, num_betas: int = 10,
                 posedirs: bool = True, dtype=None) -> BodyModel:
    """A random `BodyModel` with SMPL's kinematic tree (see `random_model_arrays`)."""
    a = random_model_arrays(seed, num_vertices, num_betas, posedirs=posedirs)
    return BodyModel.create(
        v_template=a["v_template"], shapedirs=a["shapedirs"], j_regressor=a["J_regressor"],
        lbs_weights=a["weights"], faces=a["f"], parents=a["kintree_table"][0],
        posedirs=a.get("posedirs"), dtype=dtype, source="random_model")

"""An independent NumPy SMPL, written from the equations in REFERENCE.md.

Loop-based and float64 on purpose: it shares no code with `smpl.lbs`.
"""

import numpy as np


def rodrigues(r):
    theta = np.linalg.norm(r)
    if theta < 1e-12:
        return np.eye(3)
    k = r / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def smpl_forward(a, betas, pose, transl=None):
    """a: official-layout dict; betas [S']; pose [J, 3] -> (vertices [V, 3], joints [J, 3])."""
    v_template = a["v_template"].astype(np.float64)
    S = len(betas)
    v_shaped = v_template + a["shapedirs"][:, :, :S] @ np.asarray(betas, np.float64)
    J_rest = a["J_regressor"] @ v_shaped
    parents = [int(p) for p in a["kintree_table"][0]]
    parents[0] = -1
    nj = len(parents)
    R = [rodrigues(np.asarray(pose[j], np.float64)) for j in range(nj)]
    if a.get("posedirs") is not None:
        feat = np.concatenate([(R[j] - np.eye(3)).ravel() for j in range(1, nj)])
        v_posed = v_shaped + a["posedirs"] @ feat
    else:
        v_posed = v_shaped
    G = [None] * nj
    for j in range(nj):
        local = np.eye(4)
        local[:3, :3] = R[j]
        local[:3, 3] = J_rest[j] if parents[j] < 0 else J_rest[j] - J_rest[parents[j]]
        G[j] = local if parents[j] < 0 else G[parents[j]] @ local
    joints = np.array([g[:3, 3] for g in G])
    A = []
    for j in range(nj):
        rest = np.eye(4)
        rest[:3, 3] = -J_rest[j]
        A.append(G[j] @ rest)
    A = np.array(A)
    T = np.einsum("vj,jab->vab", a["weights"], A)
    vh = np.concatenate([v_posed, np.ones((len(v_posed), 1))], 1)
    verts = np.einsum("vab,vb->va", T, vh)[:, :3]
    if transl is not None:
        verts = verts + transl
        joints = joints + transl
    return verts, joints

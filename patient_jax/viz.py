"""Quick pictures with OpenCV: meshes (painter's algorithm, Lambertian shading), keypoints,
depth images, labels and contact sheets (`tile`).

Shapes: V vertices, F faces. Orthographic views of a body in SMPL's frame
(Y up, facing +Z): `front` looks along -Z, `side` along -X, `top` down -Y.
"""

from __future__ import annotations

import cv2
import numpy as np

_VIEWS = {
    # (image-right axis, image-up axis, towards-viewer axis) as rows
    "front": np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64),
    "side": np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], np.float64),
    "top": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64),
}


def render_mesh(vertices, faces, view: str = "front", size: int = 512, color=(180, 200, 230),
                bounds: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """`vertices [V, 3]`, `faces [F, 3]` -> BGR uint8 image `[size, size, 3]`.

    bounds: optional (centre [3], half-extent) so several pictures share a scale.
    """
    if view not in _VIEWS:
        raise ValueError(f"view must be one of {sorted(_VIEWS)}, got {view!r}")
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"render_mesh: expected vertices [V, 3] and faces [F, 3], got {v.shape}, {f.shape}")
    p = v @ _VIEWS[view].T
    if bounds is None:
        centre = (p.max(0) + p.min(0)) / 2
        half = 0.55 * np.max(p.max(0)[:2] - p.min(0)[:2])
    else:
        centre = np.asarray(bounds[0], np.float64) @ _VIEWS[view].T
        half = bounds[1]
    xy = (p[:, :2] - centre[:2]) / half
    px = np.stack([(xy[:, 0] + 1) * size / 2, (1 - xy[:, 1]) * size / 2], -1)
    tri = p[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    light = np.array([0.3, 0.4, 1.0])
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.clip(n @ light, 0, 1)
    visible = n[:, 2] > 0  # back faces culled
    order = np.argsort(tri[:, :, 2].mean(1))  # far to near
    img = np.full((size, size, 3), 255, np.uint8)
    pts = np.round(px[f] * 16).astype(np.int32)  # 4 bits of sub-pixel precision
    col = np.asarray(color, np.float64)
    for i in order:
        if visible[i]:
            c = tuple(int(x) for x in col * shade[i])
            cv2.fillConvexPoly(img, pts[i], c, lineType=cv2.LINE_AA, shift=4)
    return img


def label(img: np.ndarray, text: str, color=(30, 30, 30)) -> np.ndarray:
    out = img.copy()
    cv2.putText(out, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, color, 1, cv2.LINE_AA)
    return out


def render_mesh_camera(vertices_cam, faces, cam_K, size: int, scale: float = 1.0,
                       color=(180, 200, 230)) -> np.ndarray:
    """Perspective render of `vertices_cam [V, 3]` (camera frame, OpenCV axes) through
    `cam_K [3, 3]`, onto a `size x size` image; `scale` maps K's pixels to the image's."""
    v = np.asarray(vertices_cam, np.float64)
    f = np.asarray(faces, np.int64)
    K = np.asarray(cam_K, np.float64)
    uvw = v @ K.T
    px = (uvw[:, :2] / uvw[:, 2:] + 0.5) * scale
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    centre = tri.mean(1)
    facing = np.einsum("fc,fc->f", n, -centre) > 0  # towards the camera
    shade = 0.25 + 0.75 * np.abs(np.einsum("fc,fc->f", n, -centre / np.linalg.norm(centre, axis=1, keepdims=True)))
    order = np.argsort(-centre[:, 2])  # far to near
    img = np.full((size, size, 3), 255, np.uint8)
    pts = np.round(px[f] * 16).astype(np.int32)
    col = np.asarray(color, np.float64)
    for i in order:
        if facing[i]:
            cv2.fillConvexPoly(img, pts[i], tuple(int(x) for x in col * shade[i]), lineType=cv2.LINE_AA, shift=4)
    return img


# LSP skeleton edges (keypoint indices)
LSP_EDGES = ((0, 1), (1, 2), (2, 12), (3, 12), (3, 4), (4, 5), (6, 7), (7, 8), (8, 12), (9, 12), (9, 10), (10, 11),
             (12, 13))


def heatmap_overlay(heatmaps, keypoints2d, visible, size: int) -> np.ndarray:
    """`heatmaps [H, W, K]` (max over K, colour-mapped) with the 2D skeleton of
    `keypoints2d [K, 2]` (heatmap px) drawn over it, resized to `size`."""
    hm = np.asarray(heatmaps, np.float32).max(-1)
    H = hm.shape[0]
    img = cv2.applyColorMap(np.clip(hm * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST)
    s = size / H
    kp = (np.asarray(keypoints2d) + 0.5) * s
    vis = np.asarray(visible) > 0
    for a, b in LSP_EDGES:
        if vis[a] and vis[b]:
            cv2.line(img, tuple(int(x) for x in kp[a]), tuple(int(x) for x in kp[b]), (80, 255, 80), 1, cv2.LINE_AA)
    for k in range(len(kp)):
        if vis[k]:
            c = (255, 200, 0) if k in (0, 1, 2, 6, 7, 8) else (0, 200, 255)  # right side blue, left orange
            cv2.circle(img, tuple(int(x) for x in kp[k]), 2, c, -1, cv2.LINE_AA)
    return img


# LSP limbs (joint index pairs) for keypoint pictures
LSP_LIMBS = ((0, 1), (1, 2), (3, 4), (4, 5), (6, 7), (7, 8), (9, 10), (10, 11), (2, 3), (8, 9), (12, 13),
             (8, 12), (9, 12), (2, 8), (3, 9))


def depth_image(depth: np.ndarray) -> np.ndarray:
    """`depth [H, W]` metres (0 = missing) -> `[H, W, 3]` uint8 BGR, near bright; missing black."""
    d = np.asarray(depth, np.float32).reshape(depth.shape[0], depth.shape[1])
    valid = d > 0
    if not valid.any():
        return np.zeros(d.shape + (3,), np.uint8)
    lo, hi = np.percentile(d[valid], 1), np.percentile(d[valid], 99)
    v = np.clip((hi - d) / max(hi - lo, 1e-6), 0, 1)
    out = np.repeat((40 + 215 * v)[..., None], 3, -1).astype(np.uint8)
    out[~valid] = 0
    return out


def draw_keypoints(img: np.ndarray, points: np.ndarray, color=(0, 0, 255), radius: int = 2,
                   limbs: bool = True) -> np.ndarray:
    """Keypoints `[K, 2]` (px, pixel centres at integers) and the LSP limbs drawn over a copy
    of `img [H, W, 3]` uint8 (BGR)."""
    out = np.ascontiguousarray(img.copy())
    p = np.round(np.asarray(points, np.float64) * 4).astype(np.int64)  # 2 bits of sub-pixel precision
    if limbs:
        for a, b in LSP_LIMBS:
            if a < len(p) and b < len(p):
                cv2.line(out, tuple(map(int, p[a])), tuple(map(int, p[b])), color, 1, cv2.LINE_AA, shift=2)
    for q in p:
        cv2.circle(out, tuple(map(int, q)), radius * 4, color, -1, cv2.LINE_AA, shift=2)
    return out


def tile(tiles: list[np.ndarray], cols: int, fill: int = 255) -> np.ndarray:
    """Images of one shape `[h, w, 3]` as a grid of `cols` columns, row by row; the last row is
    padded with `fill`-valued tiles. The one contact-sheet layout of the project."""
    if not tiles:
        raise ValueError("tile: no images")
    cols = max(1, min(cols, len(tiles)))
    tiles = list(tiles) + [np.full_like(tiles[0], fill)] * (-len(tiles) % cols)
    return np.concatenate([np.concatenate(tiles[r:r + cols], 1) for r in range(0, len(tiles), cols)], 0)

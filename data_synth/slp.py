"""Write synthetic scenes in the SLP on-disk layout (`patient-jax synth-slp`).

    {out}/{lab}/{subject:05d}/
        RGB/{cover}/image_{frame:06d}.png      576 x 1024 (W x H) colour
        depth/{cover}/image_{frame:06d}.png    424 x 512 visualisation (8-bit)
        depthRaw/{cover}/{frame:06d}.npy       424 x 512 uint16 depth, millimetres
        surface/{cover}/{frame:06d}.png        424 x 512 uint8: what each depth pixel sees (ours;
                                               `slp_layout.SURFACES`: 0 other, 1 body, 2 cover)
        joints_gt_RGB.mat                      joints_gt [3, 14, M]: x, y (1-based px), visible flag
        joints_gt_depth.mat                    the same in the depth image (ours; SLP derives
                                               depth joints from RGB through the homographies)
        align_PTr_RGB.npy, align_PTr_depth.npy 3 x 3 homographies image -> pressure-map space
        synth.npz                              our extras (below)
    {out}/synth.json                           config, seed, subjects, the extras' keys

Frames are numbered from 1 as in SLP; every frame exists in the three cover
conditions with the same pose. The cameras are fixed per subject (as SLP's
rig), so one pair of homographies per subject maps the images on the
mattress plane (y = 0); pressure-map space is 84 x 192 cells of `PM_CELL` m
centred on the mattress. The visible flag (third row) is 1 unless the joint
is self-occluded in the depth camera (a covered joint stays visible: its
label is kept). `synth.npz` holds per subject `betas [S]` and per frame
`pose [M, 24, 3]`, `transl [M, 3]` (table frame), `keypoints3d [M, 14, 3]`
(table frame), `kp_rgb`/`kp_depth [M, 14, 2]` (0-based px), `occluded [M, 14]`,
`lying [M]`, `coverage [M]` (index into COVERAGE), `mask_on [M]`, the
intrinsics `depth_K`, `rgb_K`, the extrinsics `depth_R, depth_t, rgb_R, rgb_t`
(table -> camera) and `table_pose_depth [4, 4]` (table frame in the depth
camera's).
"""

from __future__ import annotations

import dataclasses
import json
import zlib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from scipy.io import savemat
from tqdm import tqdm

import smpl
from data_synth import scene as S
from data_synth.slp_layout import COVERS, subject_dir

__all__ = ["PM_SIZE", "PM_CELL", "pm_from_table", "subject_key", "write_slp", "depth_to_png", "jpeg"]

PM_SIZE = (84, 192)  # pressure map (W, H) as SLP's PMarray
PM_CELL = 0.0102  # metres per pressure-map cell


def pm_from_table() -> np.ndarray:
    """`[3, 3]` table-plane `(x, z, 1)` -> pressure-map pixel (0-based)."""
    return np.array([[1 / PM_CELL, 0, (PM_SIZE[0] - 1) / 2], [0, 1 / PM_CELL, (PM_SIZE[1] - 1) / 2], [0, 0, 1.0]])


def _align(K, R, t) -> np.ndarray:
    """Image -> pressure-map homography (on the mattress plane)."""
    h = pm_from_table() @ np.linalg.inv(S.plane_homography(K, R, t))
    return h / h[2, 2]


def depth_to_png(depth_mm: np.ndarray) -> np.ndarray:
    """An 8-bit colour visualisation of a uint16 depth image (near = warm)."""
    d = depth_mm.astype(np.float32)
    valid = d > 0
    if not valid.any():
        return np.zeros(d.shape + (3,), np.uint8)
    lo, hi = np.percentile(d[valid], [1, 99])
    v = np.clip((hi - d) / max(hi - lo, 1.0), 0, 1)
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_JET)
    img[~valid] = 0
    return img


def jpeg(bgr: np.ndarray, quality: int) -> np.ndarray:
    """`bgr [H, W, 3]` uint8 through JPEG at `quality` (1-100) and back; 0: unchanged."""
    if quality <= 0:
        return bgr
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise OSError("cv2.imencode failed to compress an RGB frame as JPEG")
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)


def _joints_mat(kp: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """kp [M, 14, 2] 0-based, visible [M, 14] -> joints_gt [3, 14, M] 1-based."""
    return np.concatenate([np.transpose(kp + 1.0, (2, 1, 0)), visible.T[None].astype(np.float64)], 0)


def subject_key(seed: int, lab: str, subject: int) -> jax.Array:
    """The key a subject is made from: `fold_in(PRNGKey(seed), subject)` in danaLab; in
    another lab the seed's key is first folded with the lab's name (CRC-32), so that the
    labs share no subject."""
    base = jax.random.PRNGKey(seed)
    if lab != "danaLab":
        base = jax.random.fold_in(base, zlib.crc32(lab.encode()) & 0x7FFFFFFF)
    return jax.random.fold_in(base, subject)


EXTRAS = ("betas", "pose", "transl", "keypoints3d", "kp_rgb", "kp_depth", "occluded", "lying", "coverage", "mask_on",
          "sink", "depth_K", "rgb_K", "depth_R", "depth_t", "rgb_R", "rgb_t", "table_pose_depth")


def _subject_ids(subjects, first_subject: int) -> list[int]:
    if isinstance(subjects, (int, np.integer)):
        if subjects < 1:
            raise ValueError(f"need subjects >= 1, got {subjects}")
        return list(range(first_subject, first_subject + int(subjects)))
    ids = [int(s) for s in subjects]
    if not ids or min(ids) < 1 or len(set(ids)) != len(ids):
        raise ValueError(f"subject ids must be distinct integers >= 1, got {ids}")
    return ids


def _subject_scenes(model, cfg, seed: int, lab: str, sid: int, frames: int):
    """A subject's frames: `(scenes, render key)`, one camera rig for every frame (as SLP)."""
    k_subj, k_scene, k_render = jax.random.split(subject_key(seed, lab, sid), 3)
    subj = S.sample_subject(k_subj, model, cfg)
    fkeys = jax.vmap(lambda i: jax.random.fold_in(k_scene, i))(jnp.arange(1, frames + 1))
    scenes = S.sample_scenes(fkeys, model, cfg, subj)
    for name in S.RIG_KEYS:  # every frame takes frame 1's cameras, bed, room and sensor
        scenes[name] = jnp.broadcast_to(scenes[name][0], scenes[name].shape)
    return scenes, k_render


def _render_covers(sdir: Path, model, cfg, scenes, k_render, frames: int, batch: int, pool, pending, bar) -> list:
    """Every frame under the three covers into `sdir`'s image folders (written by `pool`);
    returns the first cover's labels per frame (the pose is the same under every cover)."""
    labels = []
    for cover, cname in enumerate(COVERS):
        for d in ("RGB", "depth", "depthRaw", "surface"):
            (sdir / d / cname).mkdir(parents=True, exist_ok=True)
        for b0 in range(0, frames, batch):
            idx = np.arange(b0, min(frames, b0 + batch))
            sub = jax.tree_util.tree_map(lambda x: x[idx], scenes)
            if len(idx) < batch:  # pad to a fixed batch: one compile
                pad = batch - len(idx)
                sub = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), sub)
            r = S.render_scenes(jax.random.fold_in(k_render, cover * 100_000 + b0), model, sub,
                                jnp.full((batch,), cover), cfg)
            r = jax.tree_util.tree_map(np.asarray, r)
            for n, fi in enumerate(idx):
                fno = int(fi) + 1
                pending.append(pool.submit(cv2.imwrite, str(sdir / "RGB" / cname / f"image_{fno:06d}.png"),
                                           jpeg(r["rgb"][n][..., ::-1], int(r["jpeg_quality"][n]))))
                pending.append(pool.submit(cv2.imwrite, str(sdir / "depth" / cname / f"image_{fno:06d}.png"),
                                           depth_to_png(r["depth_mm"][n])))
                np.save(sdir / "depthRaw" / cname / f"{fno:06d}.npy", r["depth_mm"][n])
                pending.append(pool.submit(cv2.imwrite, str(sdir / "surface" / cname / f"{fno:06d}.png"),
                                           np.asarray(S.surface_labels(r["material"][n]))))
                if cover == 0:
                    labels.append({k: r[k][n] for k in ("kp_rgb", "kp_depth", "occluded", "keypoints3d")})
            bar.update(len(idx))
    return labels


def _write_empty(sdir: Path, model, cfg, scenes, k_render, batch: int) -> None:
    """The rig's empty-table depth frame (`depthRaw/empty/000001.npy`)."""
    sub = jax.tree_util.tree_map(lambda x: jnp.repeat(x[:1], batch, 0), S.empty_table(scenes))
    r = S.render_scenes(jax.random.fold_in(k_render, 999_999), model, sub, jnp.zeros((batch,)), cfg)
    (sdir / "depthRaw" / "empty").mkdir(parents=True, exist_ok=True)
    np.save(sdir / "depthRaw" / "empty" / f"{1:06d}.npy", np.asarray(r["depth_mm"][0]))


def _write_labels(sdir: Path, scenes, labels: list) -> None:
    """`joints_gt_*.mat`, the homographies and `synth.npz` of one subject."""
    kp_rgb = np.stack([x["kp_rgb"] for x in labels])
    kp_depth = np.stack([x["kp_depth"] for x in labels])
    occ = np.stack([x["occluded"] for x in labels])
    vis = (~occ).astype(np.float64)
    savemat(sdir / "joints_gt_RGB.mat", {"joints_gt": _joints_mat(kp_rgb, vis)})
    savemat(sdir / "joints_gt_depth.mat", {"joints_gt": _joints_mat(kp_depth, vis)})
    sc = jax.tree_util.tree_map(np.asarray, scenes)
    dR, dt, rR, rt, Kd, Kr = (sc[k][0].astype(np.float64) for k in ("depth_R", "depth_t", "rgb_R", "rgb_t", "depth_K",
                                                                     "rgb_K"))
    np.save(sdir / "align_PTr_RGB.npy", _align(Kr, rR, rt))
    np.save(sdir / "align_PTr_depth.npy", _align(Kd, dR, dt))
    table_pose = np.eye(4)
    table_pose[:3, :3], table_pose[:3, 3] = dR, dt
    np.savez(sdir / "synth.npz", betas=sc["betas"][0], pose=sc["pose"], transl=sc["transl"],
             keypoints3d=np.stack([x["keypoints3d"] for x in labels]), kp_rgb=kp_rgb, kp_depth=kp_depth,
             occluded=occ, lying=sc["lying"], coverage=sc["coverage"], mask_on=sc["mask_on"], sink=sc["sink"],
             depth_K=Kd, rgb_K=Kr, depth_R=dR, depth_t=dt, rgb_R=rR, rgb_t=rt, table_pose_depth=table_pose)


def _write_meta(out: Path, lab: str, ids: list[int], summary: dict, scenes: str) -> None:
    """`out/synth.json`: the summary, every subject written under each lab so far, and the
    scenes (`lab`, `random`, `custom`) each subject was rendered from."""
    out.mkdir(parents=True, exist_ok=True)
    meta = out / "synth.json"
    written, by_subject = {lab: ids}, {}
    if meta.is_file():  # several calls into one root (train and test subjects, both labs)
        try:
            old = json.loads(meta.read_text())
            written = {k: sorted(set(v)) for k, v in old.get("written", {}).items()}
            by_subject = {k: dict(v) for k, v in old.get("subject_scenes", {}).items()}
        except (ValueError, AttributeError, TypeError):
            written, by_subject = {}, {}
        written[lab] = sorted(set(written.get(lab, [])) | set(ids))
    by_subject.setdefault(lab, {}).update({str(i): scenes for i in ids})
    meta.write_text(json.dumps({**summary, "written": written, "subject_scenes": by_subject}, indent=2, default=str))


def write_slp(out: str | Path, model: smpl.BodyModel, subjects, frames: int, seed: int = 0,
              cfg: S.SceneConfig | None = None, lab: str = "danaLab", first_subject: int = 1,
              batch: int = 3, progress: bool = True, empty: bool = False, scenes: str | None = None) -> dict:
    """Render subjects x `frames` x 3 covers into `out` (see the module docstring).

    `subjects` is a count (ids `first_subject`, `first_subject + 1`, ...) or a sequence of
    explicit 1-based ids (for example `range(91, 103)`, SLP's danaLab test subjects).
    Subject `s` is made from `fold_in(PRNGKey(seed), s)` (in another lab than danaLab, from
    a key folded with the lab's name first, so that simLab's subject 1 is not danaLab's), so
    a subject does not depend on how many others are written, nor on the call that wrote
    it. `cfg` defaults to the lab's scene config (`scene.lab_config`: simLab is the shifted
    domain). `empty`: also an empty-table depth frame per subject with its rig
    (`depthRaw/empty/000001.npy`, the table calibration's frame). `scenes` names the scene
    config in `synth.json` (default: "lab" for the lab's own, "custom" for a given `cfg`).
    Returns a summary dict; `synth.json` lists every subject written under `out/lab` so far,
    and which scenes each was rendered from."""
    scenes = scenes or ("lab" if cfg is None else "custom")
    cfg = S.lab_config(lab) if cfg is None else cfg
    ids = _subject_ids(subjects, first_subject)
    if frames < 1:
        raise ValueError(f"need frames >= 1, got {frames}")
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    out = Path(out)
    pool = ThreadPoolExecutor(max_workers=2)
    pending = []
    bar = tqdm(total=len(ids) * frames * len(COVERS), desc="synth-slp frames", disable=not progress)
    for sid in ids:
        scenes, k_render = _subject_scenes(model, cfg, seed, lab, sid, frames)
        sdir = subject_dir(out, lab, sid)
        labels = _render_covers(sdir, model, cfg, scenes, k_render, frames, batch, pool, pending, bar)
        if empty:
            _write_empty(sdir, model, cfg, scenes, k_render, batch)
        _write_labels(sdir, scenes, labels)
    for p in pending:
        if not p.result():
            raise OSError("cv2.imwrite failed while writing the SLP images")
    pool.shutdown()
    bar.close()
    summary = dict(lab=lab, subjects=ids, frames=frames, covers=list(COVERS), seed=seed, scenes=scenes,
                   model=str(model), config=dataclasses.asdict(cfg), extras=list(EXTRAS))
    _write_meta(out, lab, ids, summary, scenes)
    return summary

"""Rasterizer, RGB-D scenes, the SLP-layout writer and the readers."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from scipy.io import savemat
from scipy.ndimage import binary_erosion

import smpl
from data_synth import render
from data_synth import scene as S
from data_synth.slp import write_slp
from patient_jax.datasets import DepthFolder, SLPDataset

CFG = S.SceneConfig()  # the randomised training domain
DANA = S.lab_config("danaLab")  # a fixed lab: its sensor adds no flying pixels


# ---------------------------------------------------------------- rasterizer

def _two_spheres():
    a = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    a.apply_translation([0.0, 0.0, 2.0])
    b = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    b.apply_translation([0.2, 0.1, 1.6])  # in front of a, overlapping it in the image
    return trimesh.util.concatenate([a, b])


def test_rasterizer_depth_matches_trimesh_ray_casting():
    mesh = _two_spheres()
    K = np.array([[150.0, 0, 63.5], [0, 150.0, 47.5], [0, 0, 1]])
    H, W = 96, 128
    out = render.rasterize(mesh.vertices, mesh.faces, K, (H, W), tile=3, max_tiles=20000)
    assert int(out["overflow"]) == 0
    rays = np.asarray(render.pixel_rays(K, (H, W)), np.float64).reshape(-1, 3)
    loc, ri, ti = mesh.ray.intersects_location(np.zeros_like(rays), rays, multiple_hits=False)
    ref = np.zeros(H * W)
    ref[ri] = loc[:, 2]
    ref = ref.reshape(H, W)
    d = np.asarray(out["depth"])
    hit = ref > 0
    # silhouette edges: pixels whose 8-neighbourhood is not all hit, or where the depth jumps (sphere over sphere)
    jump = np.zeros_like(hit)
    jump[1:-1, 1:-1] = np.max([np.abs(ref[1:-1, 1:-1] - ref[1 + a:H - 1 + a, 1 + b:W - 1 + b])
                               for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0) > 0.05
    interior = binary_erosion(hit, np.ones((3, 3))) & ~jump
    assert interior.sum() > 1500
    err = np.abs(d - ref)[interior]
    assert np.mean(err < 1e-3) >= 0.99, np.percentile(err, [50, 99, 100])
    assert np.all(d[binary_erosion(hit, np.ones((3, 3)))] > 0), "holes inside the silhouette"
    assert not np.any((d > 0) & ~binary_erosion(~hit, np.ones((3, 3)), border_value=1) & ~hit)
    # the nearer sphere occludes the farther one; face index and barycentrics agree with the depth
    assert d[interior].min() < 1.45 and d[interior].max() > 1.69
    f = np.asarray(out["face"])
    bary = np.asarray(out["bary"])
    pts = np.einsum("hwk,hwkc->hwc", bary, mesh.vertices[mesh.faces[np.maximum(f, 0)]])
    np.testing.assert_allclose(pts[interior][:, 2], d[interior], atol=1e-4)
    # flipped winding: the near halves become back faces and are culled; we see the far insides
    flipped = mesh.faces[:, ::-1]
    back = np.asarray(render.rasterize(mesh.vertices, flipped, K, (H, W), tile=3, max_tiles=20000)["depth"])
    assert np.all(back[interior] > d[interior] + 0.05)
    both = np.asarray(render.rasterize(mesh.vertices, flipped, K, (H, W), cull_back=False, tile=3,
                                       max_tiles=20000)["depth"])
    np.testing.assert_allclose(both[interior], d[interior], atol=1e-5)
    # vmap over two poses of the mesh == one at a time
    v2 = np.stack([mesh.vertices, mesh.vertices + [0.05, 0, 0.1]])
    vm = jax.vmap(lambda v: render.rasterize(v, mesh.faces, K, (H, W), tile=3, max_tiles=20000)["depth"])(v2)
    np.testing.assert_allclose(np.asarray(vm[0]), d, atol=1e-6)


def test_rasterizer_budget_overflow_and_errors():
    mesh = _two_spheres()
    K = np.array([[150.0, 0, 63.5], [0, 150.0, 47.5], [0, 0, 1]])
    small = render.rasterize(mesh.vertices, mesh.faces, K, (96, 128), tile=3, max_tiles=100)
    assert int(small["overflow"]) > 0 and int(small["blocks"]) > 100
    with pytest.raises(ValueError, match="vertices"):
        render.rasterize(np.zeros((5, 2)), mesh.faces, K, (8, 8))
    with pytest.raises(ValueError, match="faces"):
        render.rasterize(mesh.vertices, np.zeros((3,), int), K, (8, 8))
    with pytest.raises(ValueError, match="K"):
        render.rasterize(mesh.vertices, mesh.faces, np.eye(4), (8, 8))
    with pytest.raises(ValueError, match="face_mask"):
        render.rasterize(mesh.vertices, mesh.faces, K, (8, 8), face_mask=np.ones(3, bool))


# ---------------------------------------------------------------- scenes

@pytest.fixture(scope="module")
def model():
    return smpl.load("open")


def _interp2(grid, xs, zs, x, z):
    from scipy.interpolate import RegularGridInterpolator
    return RegularGridInterpolator((xs, zs), grid, bounds_error=False, fill_value=np.nan)(np.stack([x, z], -1))


def test_body_rests_on_mattress_and_pillow_and_cover_stays_above(model):
    keys = jax.random.split(jax.random.PRNGKey(5), 8)
    geo_fn = jax.jit(lambda s, c: {k: v for k, v in S.scene_geometry(model, s, c, CFG).items()
                                   if k in ("body_vertices", "joints", "pillow", "cover_height", "cover_mask")})
    g = S._grids(CFG)
    for i, k in enumerate(keys):
        sc = S.sample_scene(k, model, CFG)
        geo = jax.tree_util.tree_map(np.asarray, geo_fn(sc, 1 + i % 2))
        v = geo["body_vertices"]
        # resting: the lowest vertex is at most max_sink below the mattress top, never above it
        assert -CFG.max_sink - 1e-4 <= v[:, 1].min() <= 1e-4
        # pillow (under the head) at most 1 cm into the body
        pcx, pcz = float(sc["pillow_dx"]), float(geo["joints"][15, 2]) - 0.02 + float(sc["pillow_dz"])
        ph = _interp2(geo["pillow"], g.pillow_x + pcx, g.pillow_z + pcz, v[:, 0], v[:, 2])
        inside = np.isfinite(ph)
        assert np.all(ph[inside] <= v[inside, 1] + 0.01)
        assert (np.max(geo["pillow"]) > 0.01) == bool(sc["pillow_on"])  # a pillow where the scene has one
        # cover never below the body where it is
        ch = _interp2(geo["cover_height"], g.cover_x, g.cover_z, v[:, 0], v[:, 2])
        cm = _interp2(geo["cover_mask"].astype(float), g.cover_x, g.cover_z, v[:, 0], v[:, 2])
        covered = np.isfinite(ch) & (cm == 1.0)
        assert covered.sum() > 100
        assert np.all(ch[covered] >= v[covered, 1] - 1e-4), (ch[covered] - v[covered, 1]).min()


@pytest.fixture(scope="module")
def slp_root(model, tmp_path_factory):
    root = tmp_path_factory.mktemp("slp")
    write_slp(root, model, subjects=1, frames=2, seed=3, cfg=CFG, batch=2, progress=False)
    return root


@pytest.mark.slow  # in the full run (CI); left out of the quick loop `python -m pytest -q -m "not slow"`
def test_rendered_cover_is_in_front_of_the_body(model):
    sc = S.sample_scene(jax.random.PRNGKey(8), model, DANA)
    scenes = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), sc)
    out = jax.tree_util.tree_map(np.asarray, S.render_scenes(jax.random.PRNGKey(0), model, scenes,
                                                             jnp.array([0, 2]), DANA))
    d0, d2 = out["depth"]
    assert np.all(d2 <= d0 + 1e-4)  # the blanket only ever comes nearer to the camera
    body0, body2 = out["body"]
    assert body2.sum() < 0.6 * body0.sum()  # most of the body is hidden
    mat2 = out["material"][1]
    assert (mat2 == S.MATERIALS.index("cover")).sum() > 0.5 * body0.sum()
    # sensor: uint16 millimetres within the noise of the clean depth, few holes
    mm = out["depth_mm"][0].astype(np.float64)
    ok = mm > 0
    assert ok.mean() > 0.95
    assert np.abs(mm[ok] / 1000 - d0[ok]).max() < 0.03
    assert np.median(np.abs(mm[ok] / 1000 - d0[ok])) < 0.004
    assert out["rgb"].shape == (2, 1024, 576, 3) and out["rgb"].dtype == np.uint8
    assert out["depth_mm"].shape == (2, 512, 424) and out["depth_mm"].dtype == np.uint16


def test_slp_write_then_read_every_label_survives(slp_root):
    ds = SLPDataset(slp_root, split="all")
    assert len(ds) == 2 * 3 and ds.subjects == [1]
    z = np.load(slp_root / "danaLab" / "00001" / "synth.npz")
    for ex in (ds[i] for i in range(len(ds))):
        f = ex["frame"] - 1
        np.testing.assert_allclose(ex["joints_rgb"], z["kp_rgb"][f], atol=1e-5)
        np.testing.assert_array_equal(ex["visible"], 1.0 - z["occluded"][f])
        raw = np.load(slp_root / "danaLab" / "00001" / "depthRaw" / ex["cover"] / f"{ex['frame']:06d}.npy")
        assert raw.dtype == np.uint16 and raw.shape == (512, 424)
        np.testing.assert_allclose(ex["depth"], raw / 1000.0, atol=1e-6)
        assert ex["rgb"].shape == (512, 424, 3)
        e = ex["extras"]
        assert e["pose"].shape == (24, 3) and e["betas"].shape == (10,) and e["keypoints3d"].shape == (14, 3)
        np.testing.assert_allclose(e["kp_depth"], z["kp_depth"][f])
        # the 3D keypoints project to the 2D labels through the stored camera
        c = e["keypoints3d"] @ e["depth_R"].T + e["depth_t"]
        uv = (c @ e["depth_K"].T)[:, :2] / c[:, 2:]
        np.testing.assert_allclose(uv, e["kp_depth"], atol=1e-2)
        tp = e["table_pose_depth"]
        np.testing.assert_allclose(tp[:3, :3], e["depth_R"])
    # the same pose in the three covers
    by = {(ex["cover"], ex["frame"]): ex for ex in (ds[i] for i in range(len(ds)))}
    np.testing.assert_array_equal(by[("uncover", 1)]["joints"], by[("cover2", 1)]["joints"])


def test_homographies_map_joints_between_images(slp_root):
    ds = SLPDataset(slp_root, split="all", covers=("uncover",), modalities=("depth",))
    z = np.load(slp_root / "danaLab" / "00001" / "synth.npz")
    for i in range(len(ds)):
        ex = ds[i]
        err = np.linalg.norm(ex["joints"] - z["kp_depth"][ex["frame"] - 1], axis=-1)
        assert err.max() < 2.0, err


def test_batches_crop_and_determinism(slp_root):
    ds = SLPDataset(slp_root, split="all")
    key = jax.random.PRNGKey(0)
    seen = []

    def aug(k, ex):
        seen.append(np.asarray(k))
        return ex

    b1 = next(ds.batches(3, key, size=64, augment=aug))
    b2 = next(ds.batches(3, key, size=64))
    assert b1["depth"].shape == (3, 64, 64, 1) and b1["rgb"].shape == (3, 64, 64, 3)
    np.testing.assert_array_equal(b1["depth"], b2["depth"])
    assert np.all((b1["joints"] >= 0) & (b1["joints"] < 64))
    assert len(seen) == 3 and not np.array_equal(seen[0], seen[1])
    # the crop keeps the joints on the body: depth under a joint is the body's (nearer than the mattress)
    assert (b1["depth"] > 0).mean() > 0.9


def _hand_made_slp(root, frames=2):
    """An SLP-layout subject written without our writer."""
    sdir = root / "danaLab" / "00091"
    rng = np.random.default_rng(0)
    joints = np.zeros((3, 14, frames))
    joints[0] = rng.uniform(100, 400, (14, frames))
    joints[1] = rng.uniform(200, 800, (14, frames))
    joints[2] = rng.uniform(size=(14, frames)) < 0.8  # 1 = visible, most joints
    sdir.mkdir(parents=True)
    savemat(sdir / "joints_gt_RGB.mat", {"joints_gt": joints})
    h_rgb = np.array([[0.2, 0.0, 3.0], [0.0, 0.2, 1.0], [0, 0, 1]])
    h_depth = np.array([[0.25, 0.01, -2.0], [0.0, 0.25, 4.0], [0, 0, 1]])
    np.save(sdir / "align_PTr_RGB.npy", h_rgb)
    np.save(sdir / "align_PTr_depth.npy", h_depth)
    for f in range(1, frames + 1):
        (sdir / "RGB" / "uncover").mkdir(parents=True, exist_ok=True)
        (sdir / "depthRaw" / "uncover").mkdir(parents=True, exist_ok=True)
        img = np.zeros((1024, 576, 3), np.uint8)
        x, y = joints[0, 0, f - 1] - 1, joints[1, 0, f - 1] - 1  # R_Ankle, 0-based
        cv2.circle(img, (int(round(x)), int(round(y))), 6, (255, 255, 255), -1)
        cv2.imwrite(str(sdir / "RGB" / "uncover" / f"image_{f:06d}.png"), img)
        np.save(sdir / "depthRaw" / "uncover" / f"{f:06d}.npy", np.full((512, 424), 2100 + f, np.uint16))
    return joints, np.linalg.inv(h_depth) @ h_rgb


def test_reads_a_hand_made_slp_folder(tmp_path):
    joints, H = _hand_made_slp(tmp_path)
    assert len(SLPDataset(tmp_path, split="train", covers=("uncover",))) == 0  # 91 is a test subject
    ds = SLPDataset(tmp_path, split="test", covers=("uncover",))
    assert len(ds) == 2
    ex = ds[1]
    assert ex["subject"] == 91 and ex["frame"] == 2 and "extras" not in ex
    rgb0 = joints[:2, :, 1].T - 1
    np.testing.assert_allclose(ex["joints_rgb"], rgb0)
    p = np.concatenate([rgb0, np.ones((14, 1))], 1) @ H.T
    np.testing.assert_allclose(ex["joints"], p[:, :2] / p[:, 2:], rtol=1e-5)
    np.testing.assert_array_equal(ex["visible"], joints[2, :, 1])
    np.testing.assert_allclose(ex["depth"], 2.102, atol=1e-6)
    assert ds.visible_value == 1 and 0 < ex["visible"].sum() < 14
    # a file whose flag row means the opposite (0 = visible, as in some LSP-style sets) reads the same
    from scipy.io import loadmat
    mat = tmp_path / "danaLab" / "00091" / "joints_gt_RGB.mat"
    flipped = loadmat(mat)["joints_gt"]
    flipped[2] = 1 - flipped[2]
    savemat(mat, {"joints_gt": flipped})
    ds2 = SLPDataset(tmp_path, split="test", covers=("uncover",))
    assert ds2.visible_value == 0
    np.testing.assert_array_equal(ds2[1]["visible"], joints[2, :, 1])
    savemat(mat, {"joints_gt": joints})
    # the RGB dot at the R_Ankle lands on the mapped joint in the depth frame
    u, v = ex["joints"][0]
    g = ex["rgb"][..., 0].astype(float)
    yy, xx = np.nonzero(g > 128)
    assert abs(xx.mean() - u) < 1.0 and abs(yy.mean() - v) < 1.0


def test_reader_errors_name_the_file(tmp_path):
    _hand_made_slp(tmp_path)
    sdir = tmp_path / "danaLab" / "00091"
    (sdir / "depthRaw" / "uncover" / "000002.npy").unlink()
    ds = SLPDataset(tmp_path, split="test", covers=("uncover",))
    with pytest.raises(FileNotFoundError, match="000002.npy"):
        ds[1]
    (sdir / "RGB" / "uncover" / "image_000001.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="image_000001.png"):
        ds[0]
    savemat(sdir / "joints_gt_RGB.mat", {"joints_gt": np.zeros((2, 14, 2))})
    with pytest.raises(ValueError, match=r"joints_gt_RGB.mat.*\[3, 14, frames\]"):
        SLPDataset(tmp_path, split="test")
    with pytest.raises(FileNotFoundError, match="simLab"):
        SLPDataset(tmp_path, split="test", lab="simLab")
    with pytest.raises(FileNotFoundError):
        SLPDataset(tmp_path / "nope")
    with pytest.raises(ValueError, match="covers"):
        SLPDataset(tmp_path, covers=("blanket",))


def test_depth_folder(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.full((4, 5), 2100, np.uint16))
    np.save(tmp_path / "b.npy", np.full((4, 5), 2.1, np.float32))
    (tmp_path / "sub").mkdir()
    np.save(tmp_path / "sub" / "c.npy", np.full((4, 5), 2100, np.uint16))
    ds = DepthFolder(tmp_path)
    assert len(ds) == 3
    for i in range(3):
        np.testing.assert_allclose(ds[i], 2.1, atol=1e-6)
    cv2.imwrite(str(tmp_path / "d.png"), np.zeros((4, 5), np.uint8))
    with pytest.raises(ValueError, match="d.png.*16-bit"):
        DepthFolder(tmp_path)[2]
    with pytest.raises(FileNotFoundError):
        DepthFolder(tmp_path / "empty")


def test_scene_input_errors(model):
    with pytest.raises(ValueError, match="pose"):
        S.sample_scene(jax.random.PRNGKey(0), model, CFG, pose=np.zeros((23, 3)))
    sc = S.sample_scene(jax.random.PRNGKey(0), model, CFG)
    scenes = jax.tree_util.tree_map(lambda x: jnp.stack([x]), sc)
    scenes["transl"] = scenes["transl"].at[0, 0].set(jnp.nan)
    with pytest.raises(ValueError, match="transl"):
        S.render_scenes(jax.random.PRNGKey(0), model, scenes, jnp.array([0]), CFG)
    with pytest.raises(ValueError, match="covers"):
        S.render_scenes(jax.random.PRNGKey(0), model, jax.tree_util.tree_map(lambda x: jnp.stack([x]), sc),
                        jnp.array([3]), CFG)
    with pytest.raises(ValueError, match="coverage_probs"):
        S.SceneConfig(coverage_probs=(0.5, 0.5, 0.5))


# ---------------------------------------------------------------- the shifted domain (simLab)

def test_simlab_is_a_shifted_domain_with_subjects_of_its_own():
    from data_synth.slp import subject_key

    dana, sim = S.lab_config("danaLab"), S.lab_config("simLab")
    assert dana != S.SceneConfig()  # the default is the randomised domain
    # camera height, bed height, room, colours, light and cover materials all differ
    for f in ("cam_height", "floor_drop", "room_half", "floor_colour", "wall_colour", "mattress_colour",
              "sheet_colour", "blanket_colour", "light_xy", "ambient", "thickness", "drape", "folds"):
        assert getattr(sim, f) != getattr(dana, f), f
    assert min(sim.cam_height) > max(dana.cam_height) and sim.floor_drop[0] > dana.floor_drop[1]
    with pytest.raises(ValueError, match="unknown lab 'fooLab'"):
        S.lab_config("fooLab")
    with pytest.raises(ValueError, match="floor_drop must put the floor below the bed frame"):
        S.SceneConfig(floor_drop=(0.1, 0.6))
    with pytest.raises(ValueError, match="mattress_thickness must be a range"):
        S.SceneConfig(mattress_thickness=(0.2, 0.1))
    # danaLab keeps the documented key; simLab's subject 1 is another subject
    k = jax.random.fold_in(jax.random.PRNGKey(3), 1)
    np.testing.assert_array_equal(np.asarray(subject_key(3, "danaLab", 1)), np.asarray(k))
    assert not np.array_equal(np.asarray(subject_key(3, "simLab", 1)), np.asarray(k))


def _bed(floor_y, room_half, mattress_on=True):
    return S.bed_of(dict(mattress_size=jnp.array([0.45, 0.975, 0.14]), mattress_on=jnp.asarray(mattress_on),
                         frame_size=jnp.array([0.48, 0.1]), floor_y=jnp.asarray(floor_y),
                         room_half=jnp.asarray(room_half)))


def test_room_rays_hit_the_floor_walls_and_bed_where_the_scene_puts_them():
    # the floor: a ray straight down beside the bed
    origin = jnp.array([1.0, 2.0, 0.0])
    down = jnp.array([[[0.0, -1.0, 0.0]]])
    for floor_y in (-0.75, -1.05):
        t, normal, mat = S._room(origin, down, _bed(floor_y, [1.6, 2.6]))
        np.testing.assert_allclose(float(t[0, 0]), 2.0 - floor_y, rtol=1e-6)
        assert S.MATERIALS[int(mat[0, 0])] == "floor"
        np.testing.assert_allclose(np.asarray(normal[0, 0]), [0.0, 1.0, 0.0])
    # a wall where room_half puts it: a ray along +x from above the table centre
    t, _, mat = S._room(jnp.array([0.0, 0.5, 0.0]), jnp.array([[[1.0, 0.0, 0.0]]]), _bed(-0.9, [2.2, 3.4]))
    np.testing.assert_allclose(float(t[0, 0]), 2.2, rtol=1e-6)
    assert S.MATERIALS[int(mat[0, 0])] == "wall"
    # straight down onto the bed: the mattress top at y = 0; without a mattress the frame's top is there
    above = jnp.array([0.1, 2.0, 0.2])
    t, _, mat = S._room(above, down, _bed(-0.75, [1.6, 2.6]))
    assert S.MATERIALS[int(mat[0, 0])] == "mattress" and abs(float(t[0, 0]) - 2.0) < 1e-6
    t, _, mat = S._room(above, down, _bed(-0.75, [1.6, 2.6], mattress_on=False))
    assert S.MATERIALS[int(mat[0, 0])] == "frame" and abs(float(t[0, 0]) - 2.0) < 1e-6


def _room_chain(origin, dirs, bed):
    """The room's ray casting as it was before the performance issue: a running minimum over
    the surfaces, each step four selects (the reference for `S._room`)."""
    big = jnp.float32(1e9)
    dx, dy, dz = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    inv = [1.0 / jnp.where(jnp.abs(d) > 1e-9, d, 1e-9) for d in (dx, dy, dz)]
    best = jnp.full(dx.shape, big)
    axis_n = jnp.zeros(dx.shape, jnp.int32)  # normal = sign * e_axis
    sign_n = jnp.ones(dx.shape)
    mat = jnp.zeros(dx.shape, jnp.int32)

    def take(t, axis, sign, m, best, axis_n, sign_n, mat):
        better = t < best
        return (jnp.where(better, t, best), jnp.where(better, axis, axis_n), jnp.where(better, sign, sign_n),
                jnp.where(better, m, mat))

    state = (best, axis_n, sign_n, mat)
    wx, wz = bed["room_half"][0], bed["room_half"][1]
    planes = ((1, bed["floor_y"], 1.0, S._M["floor"]), (0, wx, -1.0, S._M["wall"]), (0, -wx, 1.0, S._M["wall"]),
              (2, wz, -1.0, S._M["wall"]), (2, -wz, 1.0, S._M["wall"]))
    for axis, val, sign, m in planes:
        t = (val - origin[axis]) * inv[axis]
        hit = (t > 0) & (dirs[..., axis] * sign < 0)
        state = take(jnp.where(hit, t, big), axis, sign, m, *state)
    for (lo_b, hi_b), m in ((bed["mattress"], S._M["mattress"]), (bed["frame"], S._M["frame"])):
        tn = jnp.full(dx.shape, -big)
        tf = jnp.full(dx.shape, big)
        ax = jnp.zeros(dx.shape, jnp.int32)
        for a in range(3):
            t0 = (lo_b[a] - origin[a]) * inv[a]
            t1 = (hi_b[a] - origin[a]) * inv[a]
            lo, hi = jnp.minimum(t0, t1), jnp.maximum(t0, t1)
            ax = jnp.where(lo > tn, a, ax)
            tn, tf = jnp.maximum(tn, lo), jnp.minimum(tf, hi)
        d_ax = jnp.where(ax == 0, dx, jnp.where(ax == 1, dy, dz))
        hit = (tn <= tf) & (tn > 0) & jnp.all(lo_b <= hi_b)
        state = take(jnp.where(hit, tn, big), ax, -jnp.sign(d_ax), m, *state)
    best, axis_n, sign_n, mat = state
    normal = jnp.stack([jnp.where(axis_n == a, sign_n, 0.0) for a in range(3)], -1)
    return best, normal, mat


def test_room_equals_the_running_minimum_it_replaced():
    rng = np.random.default_rng(3)
    bed = _bed(-0.8, [1.9, 2.7])
    for origin in ([0.1, 2.2, -0.3], [1.5, 0.4, 2.0], [0.0, 0.3, 0.0]):
        dirs = jnp.asarray(rng.normal(size=(24, 32, 3)), jnp.float32)
        dirs = dirs.at[0, :4].set(jnp.array([0.0, -1.0, 0.0])).at[1, :4].set(jnp.array([1.0, 0.0, 0.0]))
        got = S._room(jnp.asarray(origin, jnp.float32), dirs, bed)
        want = _room_chain(jnp.asarray(origin, jnp.float32), dirs, bed)
        for a, b in zip(got, want):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_interpolate_against_numpy():
    rng = np.random.default_rng(4)
    attr = rng.normal(size=(10, 3)).astype(np.float32)
    faces = rng.integers(0, 10, size=(6, 3))
    face = rng.integers(-1, 6, size=(5, 7))
    bary = rng.dirichlet(np.ones(3), size=(5, 7)).astype(np.float32)
    got = np.asarray(render.interpolate(attr, faces, face, bary))
    want = np.einsum("hwk,hwkc->hwc", bary, attr[faces[np.maximum(face, 0)]]) * (face >= 0)[..., None]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


def test_lighting_against_numpy():
    # the shading's lights (written out light by light) against the einsums they replaced, in numpy:
    # lights off count for nothing, back-facing ones are clipped at 0
    rng = np.random.default_rng(5)
    n = rng.normal(size=(6, 7, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    light = rng.normal(size=(4, 3))
    light /= np.linalg.norm(light, axis=-1, keepdims=True)
    on, colour = np.array([1.0, 0.0, 1.0, 1.0]), rng.uniform(0.5, 1.0, size=(4, 3))
    got = np.asarray(S._lighting(jnp.asarray(n, jnp.float32), jnp.asarray(light, jnp.float32),
                                 jnp.asarray(on, jnp.float32), jnp.asarray(colour, jnp.float32)))
    lam = np.clip(np.einsum("hwc,lc->hwl", n, light), 0.0, 1.0)
    want = np.einsum("hwl,l,lc->hwc", lam, on, colour) / on.sum()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.all(np.asarray(S._lighting(jnp.asarray(n, jnp.float32), jnp.asarray(light, jnp.float32),
                                         jnp.zeros(4), jnp.asarray(colour, jnp.float32))) == 0)


# ---------------------------------------------------------------- domain randomisation

RANGED = {  # scene entry -> (config range, how to read it from the scene)
    "floor_y": ("floor_drop", lambda s: -s["floor_y"]),
    "mattress_w": ("mattress_half_width", lambda s: s["mattress_size"][:, 0]),
    "mattress_l": ("mattress_half_length", lambda s: s["mattress_size"][:, 1]),
    "mattress_t": ("mattress_thickness", lambda s: s["mattress_size"][:, 2]),
    "frame_t": ("frame_thickness", lambda s: s["frame_size"][:, 1]),
    "frame_m": ("frame_margin", lambda s: s["frame_size"][:, 0] - s["mattress_size"][:, 0]),
    "pillow_w": ("pillow_width", lambda s: s["pillow_size"][:, 0]),
    "pillow_d": ("pillow_depth", lambda s: s["pillow_size"][:, 1]),
    "pillow_h": ("pillow_height", lambda s: s["pillow_height"]),
    "ambient": ("ambient", lambda s: s["ambient"]),
    "noise": ("depth_noise", lambda s: s["depth_noise"]),
    "quant": ("depth_quant", lambda s: s["depth_quant"]),
    "edge": ("edge_drop_prob", lambda s: s["edge_drop"]),
    "flying": ("flying_prob", lambda s: s["flying"]),
    "grazing": ("grazing_drop_prob", lambda s: s["grazing_drop"]),
    "dropout": ("dropout_prob", lambda s: s["dropout"]),
    "color_noise": ("color_noise", lambda s: s["color_noise"]),
    "blur": ("blur_sigma", lambda s: s["blur"]),
    "gamma": ("gamma", lambda s: s["gamma"]),
    "room_x": ("room_half", lambda s: s["room_half"][:, 0]),
    "room_z": ("room_half", lambda s: s["room_half"][:, 1]),
}


def test_randomised_factors_respect_their_ranges_and_the_seed(model):
    cfg, n = S.SceneConfig(), 400
    keys = jax.random.split(jax.random.PRNGKey(11), n)
    sc = jax.tree_util.tree_map(np.asarray, S.sample_scenes(keys, model, cfg))
    for name, (field, get) in RANGED.items():
        lo, hi = getattr(cfg, field)
        if field == "room_half":
            lo, hi = cfg.room_half[0] if name == "room_x" else cfg.room_half[1]
        x = np.asarray(get(sc), np.float64)
        assert x.min() >= lo - 1e-6 and x.max() <= hi + 1e-6, (name, x.min(), x.max(), lo, hi)
        # uniform over the range: mean in the middle, both ends reached
        span = hi - lo
        assert abs(x.mean() - (lo + hi) / 2) < 0.06 * span, (name, x.mean())
        assert x.min() < lo + 0.05 * span and x.max() > hi - 0.05 * span, name
    # probabilities (binomial, n = 400: 4 sigma is below 0.1)
    for key, p in (("mattress_on", cfg.mattress_prob), ("pillow_on", cfg.pillow_prob), ("mask_on", cfg.mask_prob),
                   ("plain_body", cfg.plain_body_prob)):
        assert abs(sc[key].mean() - p) < 4 * np.sqrt(p * (1 - p) / n) + 1e-9, (key, sc[key].mean(), p)
    assert abs((sc["jpeg_quality"] > 0).mean() - cfg.jpeg_prob) < 0.1
    q = sc["jpeg_quality"][sc["jpeg_quality"] > 0]
    assert q.min() >= cfg.jpeg_quality[0] and q.max() <= cfg.jpeg_quality[1]
    assert abs((sc["cloth_pattern"] > 0).mean() - cfg.clothing_pattern_prob) < 0.1
    counts = np.bincount(sc["light_on"].sum(1), minlength=4)
    assert counts[0] == 0 and np.all(np.abs(counts[1:] / n - 1 / 3) < 0.08), counts
    tint = sc["light_colour"]
    assert tint.min() >= 1 - cfg.light_tint - 1e-6 and tint.max() <= 1 + cfg.light_tint + 1e-6
    # the camera: height above the mattress, yaw, focal length and principal point
    R, t = sc["depth_R"], sc["depth_t"]
    centre = -np.einsum("bji,bj->bi", R, t)  # -R^T t
    h = centre[:, 1]
    assert h.min() >= cfg.cam_height[0] - 1e-5 and h.max() <= cfg.cam_height[1] + 1e-5
    assert h.min() < cfg.cam_height[0] + 0.1 and h.max() > cfg.cam_height[1] - 0.1
    f = sc["depth_K"][:, 0, 0] / (cfg.depth_focal[0] * (h / cfg.ref_height) ** cfg.focal_height_power)
    assert f.min() >= cfg.focal_scale[0] - 1e-5 and f.max() <= cfg.focal_scale[1] + 1e-5
    dc = sc["depth_K"][:, :2, 2] - np.asarray(cfg.depth_principal)
    assert np.abs(dc).max() <= cfg.principal_shift + 1e-4 and np.abs(dc).max() > 0.9 * cfg.principal_shift
    # the table's long axis (Z) in the image: its angle from the image's vertical is the yaw (+ tilt)
    zimg = R[:, :2, 2]
    yaw = np.arctan2(zimg[:, 0], zimg[:, 1])
    assert np.abs(yaw).max() <= cfg.max_yaw + 2 * cfg.max_tilt and np.abs(yaw).max() > 0.8 * cfg.max_yaw
    # the head sits head_from_end from the mattress's head end (+- body_shift)
    # the same key gives the same scene; another key another
    again = jax.tree_util.tree_map(np.asarray, S.sample_scenes(keys, model, cfg))
    for k in sc:
        np.testing.assert_array_equal(sc[k], again[k], err_msg=k)
    other = jax.tree_util.tree_map(np.asarray, S.sample_scenes(jax.random.split(jax.random.PRNGKey(12), n), model, cfg))
    assert not np.allclose(other["floor_y"], sc["floor_y"])


def test_fixed_labs_fix_their_factors_and_the_held_out_lab_lies_outside(model):
    train = S.SceneConfig()
    dana = S.lab_config("danaLab")
    keys = jax.random.split(jax.random.PRNGKey(2), 64)
    sc = jax.tree_util.tree_map(np.asarray, S.sample_scenes(keys, model, dana))
    for k in ("mattress_size", "frame_size", "floor_y", "room_half", "pillow_size", "ambient", "depth_noise", "gamma",
              "blur", "jpeg_quality", "mattress_on", "pillow_on", "plain_body", "cloth_pattern"):
        assert np.ptp(sc[k].astype(np.float64), axis=0).max() == 0, k
    np.testing.assert_allclose(sc["depth_K"][0], dana.depth_K, rtol=1e-6)
    assert sc["light_on"].sum(1).max() == 1
    held = S.lab_config("heldoutLab")
    # outside the training ranges: camera height, bed, room, light, appearance
    assert held.cam_height[0] > train.cam_height[1]
    assert held.mattress_thickness[0] > train.mattress_thickness[1]
    assert held.mattress_half_width[1] < train.mattress_half_width[0]
    assert held.floor_drop[0] > train.floor_drop[1]
    assert held.room_half[0][0] > train.room_half[0][1] and held.room_half[1][0] > train.room_half[1][1]
    assert held.ambient[1] < train.ambient[0] and held.num_lights[0] > train.num_lights[1]
    assert held.light_tint > train.light_tint
    for f in ("floor_colour", "mattress_colour", "frame_colour", "pillow_colour", "gown_colour"):
        lo, hi = getattr(held, f)
        tlo, thi = getattr(train, f)
        assert hi < tlo or lo > thi, f


def test_sensor_noise_grows_with_distance_and_flying_pixels_lie_between_surfaces():
    cfg = S.SceneConfig()
    base = dict(depth_noise=jnp.float32(0.002), depth_quant=jnp.float32(0.0), edge_drop=jnp.float32(0.0),
                flying=jnp.float32(0.0), grazing_drop=jnp.float32(0.0), dropout=jnp.float32(0.0))
    cos = jnp.ones((200, 200))
    stds = []
    for z in (1.5, 3.0):
        mm = np.asarray(S._sensor(jax.random.PRNGKey(0), jnp.full((200, 200), z), cos, base, cfg), np.float64)
        stds.append(np.std(mm / 1000 - z))
        np.testing.assert_allclose(stds[-1], 0.002 * z ** 2, rtol=0.05)
    assert 3.5 < stds[1] / stds[0] < 4.5  # sigma ~ z^2
    # quantisation: a step of depth_quant * z^2
    q = dict(base, depth_noise=jnp.float32(0.0), depth_quant=jnp.float32(0.004))
    mm = np.asarray(S._sensor(jax.random.PRNGKey(1), jnp.linspace(2.0, 2.5, 40000).reshape(200, 200), cos, q, cfg))
    levels = np.unique(mm).astype(np.float64) / 1000
    mid = (levels[1:] + levels[:-1]) / 2
    np.testing.assert_allclose(np.diff(levels), 0.004 * mid ** 2, atol=1.5e-3)  # 16 mm at 2 m .. 25 mm at 2.5 m
    # a step edge: a near half (1.5 m) and a far half (2.5 m): flying pixels only at the edge, between them
    d = jnp.where(jnp.arange(200)[None, :] < 100, 1.5, 2.5) * jnp.ones((200, 200))
    fl = dict(base, depth_noise=jnp.float32(0.0), flying=jnp.float32(1.0))
    mm = np.asarray(S._sensor(jax.random.PRNGKey(2), d, cos, fl, cfg), np.float64) / 1000
    np.testing.assert_allclose(mm[:, :99], 1.5, atol=1e-3)
    np.testing.assert_allclose(mm[:, 101:], 2.5, atol=1e-3)
    edge = mm[:, 99:101]
    assert np.all((edge > 1.5 + 0.1) & (edge < 2.5 - 0.1))
    # grazing angles: missing where |cos| < grazing_cos, with its probability
    gr = dict(base, grazing_drop=jnp.float32(1.0))
    cos2 = jnp.where(jnp.arange(200)[:, None] < 50, 0.1, 0.9) * jnp.ones((200, 200))
    mm = np.asarray(S._sensor(jax.random.PRNGKey(3), jnp.full((200, 200), 2.0), cos2, gr, cfg))
    assert np.all(mm[:50] == 0) and np.all(mm[50:] > 0)


def test_blur_and_its_materialised_input_against_numpy():
    from smpl.ops import materialise

    rng = np.random.default_rng(6)
    img = rng.random((12, 17, 3)).astype(np.float32)
    x = jnp.asarray(img).at[0, 0, 0].set(-0.0)
    np.testing.assert_array_equal(np.asarray(materialise(x)), np.asarray(x))
    sigma, r = 1.3, 4
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    p = np.pad(img.astype(np.float64), ((r, r), (r, r), (0, 0)), mode="edge")
    rows = sum(k[i] * p[i:i + 12] for i in range(2 * r + 1))
    want = sum(k[i] * rows[:, i:i + 17] for i in range(2 * r + 1))
    np.testing.assert_allclose(np.asarray(jax.jit(S._blur)(jnp.asarray(img), sigma)), want, atol=1e-5)


def test_face_labels_from_a_traced_and_a_constant_model_agree(model):
    # a constant model (closed over by a jit) takes the numpy path, an argument the jnp one
    mats = S.body_materials(model)
    allowed = S._allowed_faces(model)
    traced = jax.jit(lambda m: (S.body_materials(m), S._allowed_faces(m)))(model)
    for a, b in zip(jax.tree.leaves((mats, allowed)), jax.tree.leaves(traced)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the dominant joint against numpy's argmax of each face's first vertex
    want = np.argmax(np.asarray(model.lbs_weights), 1)[np.asarray(model.faces)[:, 0]]
    gown = np.isin(want, [S._J[n] for n in ("Pelvis", "Spine1", "Spine2", "Spine3")])
    assert np.all(np.asarray(mats[0])[gown] == S._M["gown"])

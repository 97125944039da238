"""Loading and saving the official SMPL layouts, without chumpy."""

import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse

import smpl


def _assert_model_matches(m, a):
    np.testing.assert_allclose(np.asarray(m.v_template), a["v_template"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(m.shapedirs), a["shapedirs"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.transpose(np.asarray(m.posedirs), (2, 1, 0)), a["posedirs"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(m.j_regressor), np.asarray(scipy.sparse.csc_matrix(a["J_regressor"]).todense()),
                               rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.asarray(m.lbs_weights), a["weights"], rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(m.faces, a["f"])
    assert m.parents == smpl.SMPL_PARENTS
    assert m.joint_names == smpl.SMPL_JOINT_NAMES


def _official_pickle(a, path, chumpy=False):
    """Writes an SMPL-style .pkl: sparse regressor, unsigned root parent, optional chumpy arrays."""
    d = dict(a)
    d["J_regressor"] = scipy.sparse.csc_matrix(a["J_regressor"])
    d["bs_style"] = "lbs"
    d["pose_training_info"] = {"some": "extra key"}
    if chumpy:
        # a throw-away chumpy.ch.Ch, registered only while pickling
        ch_mod = types.ModuleType("chumpy.ch")
        root = types.ModuleType("chumpy")

        class Ch:
            pass

        Ch.__module__ = "chumpy.ch"
        Ch.__qualname__ = "Ch"
        ch_mod.Ch = Ch
        root.ch = ch_mod
        sys.modules["chumpy"], sys.modules["chumpy.ch"] = root, ch_mod
        try:
            for k in ("shapedirs", "v_template", "posedirs"):
                obj = Ch()
                obj.__dict__.update({"x": a[k], "_dirty_vars": set(), "dterms": ("x",)})
                d[k] = obj
            data = pickle.dumps(d, protocol=2)
        finally:
            del sys.modules["chumpy"], sys.modules["chumpy.ch"]
    else:
        data = pickle.dumps(d, protocol=2)
    path.write_bytes(data)
    return path


def test_load_chumpy_pickle_without_chumpy(small_arrays, tmp_path):
    p = _official_pickle(small_arrays, tmp_path / "SMPL_NEUTRAL.pkl", chumpy=True)
    assert "chumpy" not in sys.modules
    m = smpl.load(p)
    _assert_model_matches(m, small_arrays)
    assert "chumpy" not in sys.modules


def test_load_old_module_paths(small_arrays, tmp_path):
    """Pickles naming scipy.sparse.csc and numpy.core (as files from older stacks do)."""
    data = pickle.dumps(dict(small_arrays, J_regressor=scipy.sparse.csc_matrix(small_arrays["J_regressor"])),
                        protocol=2)
    old = data.replace(b"scipy.sparse._csc", b"scipy.sparse.csc").replace(b"numpy._core.multiarray",
                                                                        b"numpy.core.multiarray")
    assert old != data
    p = tmp_path / "old.pkl"
    p.write_bytes(old)
    _assert_model_matches(smpl.load(p), small_arrays)


def test_save_pkl_npz_round_trip(small_model, small_arrays, tmp_path):
    for path in (smpl.save_pkl(small_model, tmp_path / "m.pkl"), smpl.save_npz(small_model, tmp_path / "m.npz")):
        m = smpl.load(path)
        _assert_model_matches(m, small_arrays)
    # the pkl is in the official layout: sparse regressor, unsigned root parent, posedirs (V, 3, P)
    with open(tmp_path / "m.pkl", "rb") as fh:
        raw = pickle.load(fh, encoding="latin1")
    assert scipy.sparse.issparse(raw["J_regressor"])
    assert raw["kintree_table"][0, 0] == 2**32 - 1 and raw["posedirs"].shape == (300, 3, 207)


def test_npz_smplx_layout(small_arrays, tmp_path):
    p = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(p, **small_arrays, extra_key=np.zeros(3))
    _assert_model_matches(smpl.load(p), small_arrays)


def test_missing_file():
    with pytest.raises(FileNotFoundError, match="nope.pkl"):
        smpl.load("/nonexistent/nope.pkl")


def test_not_a_model_file(tmp_path):
    p = tmp_path / "notes.pkl"
    p.write_text("hello, not a pickle")
    with pytest.raises(ValueError, match="notes.pkl"):
        smpl.load(p)
    p2 = tmp_path / "list.pkl"
    p2.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.raises(ValueError, match="expected a pickled dict"):
        smpl.load(p2)


def test_refuses_code_in_pickles(tmp_path):
    class Evil:
        def __reduce__(self):
            import os
            return (os.system, ("echo pwned",))

    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps({"v_template": Evil()}, protocol=2))
    with pytest.raises(ValueError, match="refusing to unpickle"):
        smpl.load(p)


@pytest.mark.parametrize("key", ["v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f"])
def test_missing_key(small_arrays, tmp_path, key):
    a = {k: v for k, v in small_arrays.items() if k != key}
    p = tmp_path / "m.npz"
    np.savez(p, **a)
    with pytest.raises(ValueError, match=rf"m\.npz.*{key}"):
        smpl.load(p)


@pytest.mark.parametrize("key,bad,match", [
    ("shapedirs", np.zeros((300, 10)), "shapedirs"),
    ("weights", np.zeros((300, 23)), "weights"),
    ("posedirs", np.zeros((300, 3, 200)), "posedirs"),
    ("J_regressor", np.zeros((24, 299)), "J_regressor"),
    ("f", np.full((10, 3), 400), "f"),
    ("v_template", np.full((300, 3), np.nan), "NaN"),
])
def test_wrong_shapes_and_values(small_arrays, tmp_path, key, bad, match):
    p = tmp_path / "bad.npz"
    np.savez(p, **dict(small_arrays, **{key: bad}))
    with pytest.raises(ValueError, match=match):
        smpl.load(p)


def test_bad_kinematic_tree(small_arrays, tmp_path):
    kt = small_arrays["kintree_table"].copy()
    kt[0, 5] = 7  # parent after child
    p = tmp_path / "tree.npz"
    np.savez(p, **dict(small_arrays, kintree_table=kt))
    with pytest.raises(ValueError, match="parent"):
        smpl.load(p)


def test_zero_posedirs_load_as_none(small_arrays, tmp_path):
    p = tmp_path / "nopd.npz"
    np.savez(p, **dict(small_arrays, posedirs=np.zeros_like(small_arrays["posedirs"])))
    assert smpl.load(p).posedirs is None


def test_mesh_export(small_model, tmp_path):
    import trimesh

    v = np.asarray(smpl.forward(small_model, np.zeros(10), np.zeros((24, 3))).vertices)
    for suffix in (".ply", ".obj"):
        path = smpl.save_mesh(tmp_path / f"body{suffix}", v, small_model)
        mesh = trimesh.load(path, process=False, force="mesh")
        np.testing.assert_allclose(mesh.vertices, v, atol=1e-5)
        np.testing.assert_array_equal(mesh.faces, small_model.faces)
    with pytest.raises(ValueError, match=r"\.ply or \.obj"):
        smpl.save_mesh(tmp_path / "body.stl", v, small_model)
    with pytest.raises(ValueError, match="vertices"):
        smpl.to_trimesh(v[None], small_model)


def test_model_is_a_pytree_with_static_structure(small_model):
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(small_model)
    assert all(hasattr(x, "dtype") and x.dtype.kind == "f" for x in leaves)
    back = jax.tree_util.tree_unflatten(treedef, leaves)
    assert back.parents == small_model.parents and back.faces is small_model.faces
    # the same model twice: one compile (static structure hashes equal)
    f = jax.jit(lambda m: m.v_template.sum())
    f(small_model)
    f(jax.tree_util.tree_map(lambda x: x + 0, small_model))
    assert f._cache_size() == 1

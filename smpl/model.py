"""The body model pytree and its file formats.

Letters used in shapes:
  V vertices, F faces, J joints, S shape coefficients, P = 9 (J - 1) pose
  features.

`BodyModel` is an immutable pytree: its arrays are leaves (they trace under
`jax.jit`, so one compiled function serves every model of the same sizes), its
kinematic tree and joint names are static metadata.
"""

from __future__ import annotations

import dataclasses
import io
import os
import pickle
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "BodyModel",
    "SMPL_JOINT_NAMES",
    "SMPL_PARENTS",
    "load",
    "save_npz",
    "save_pkl",
]

SMPL_JOINT_NAMES = (
    "Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2",
    "L_Ankle", "R_Ankle", "Spine3", "L_Foot", "R_Foot", "Neck", "L_Collar",
    "R_Collar", "Head", "L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow",
    "L_Wrist", "R_Wrist", "L_Hand", "R_Hand",
)
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

# The open body model shipped in the package (smpl/assets/NOTICE.md).
OPEN_MODEL_PATH = Path(__file__).resolve().parent / "assets" / "open_body.npz"

# The official files mark the root's parent with an unsigned -1.
_ROOT_PARENT_U32 = 2**32 - 1

_REQUIRED_KEYS = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")
_KP_KEYS = ("kp_names", "kp_joint_weights", "kp_vertex_ids", "kp_vertex_weights")
_READ_KEYS = _REQUIRED_KEYS + ("posedirs",) + _KP_KEYS


def _numeric(source: str, name: str, x, ndim: int) -> np.ndarray:
    """A dense numeric array of `ndim` dims, finite where floating; a ValueError naming it."""
    x = _to_dense(x)
    if x.dtype == object or not np.issubdtype(x.dtype, np.number):
        raise ValueError(f"{source}: {name!r} is not a numeric array (dtype {x.dtype})")
    if x.ndim != ndim:
        raise ValueError(f"{source}: {name!r} has shape {x.shape}, expected {ndim} dims")
    if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
        raise ValueError(f"{source}: {name!r} contains NaN or Inf")
    return x


def _check_mesh(source: str, v_template, shapedirs, j_regressor, lbs_weights, faces):
    """The mesh arrays checked against each other (V vertices, J joints, S betas): returns
    `v_template [V, 3]`, `shapedirs [V, 3, S]`, `j_regressor [J, V]`, `lbs_weights [V, J]`,
    `faces [F, 3]` int64."""
    v_template = _numeric(source, "v_template", v_template, 2)
    V = v_template.shape[0]
    if v_template.shape[1] != 3:
        raise ValueError(f"{source}: 'v_template' has shape {v_template.shape}, expected (V, 3)")
    shapedirs = _numeric(source, "shapedirs", shapedirs, 3)
    if shapedirs.shape[:2] != (V, 3):
        raise ValueError(f"{source}: 'shapedirs' has shape {shapedirs.shape}, expected ({V}, 3, S)")
    j_regressor = _numeric(source, "J_regressor", j_regressor, 2)
    J = j_regressor.shape[0]
    if j_regressor.shape[1] != V:
        raise ValueError(f"{source}: 'J_regressor' has shape {j_regressor.shape}, expected (J, {V})")
    lbs_weights = _numeric(source, "weights", lbs_weights, 2)
    if lbs_weights.shape != (V, J):
        raise ValueError(f"{source}: 'weights' has shape {lbs_weights.shape}, expected ({V}, {J})")
    faces = _numeric(source, "f", faces, 2)
    if faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"{source}: 'f' must be integer triangles (F, 3), got {faces.dtype} {faces.shape}")
    faces = faces.astype(np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        raise ValueError(f"{source}: 'f' indexes vertices outside 0..{V - 1}")
    return v_template, shapedirs, j_regressor, lbs_weights, faces


def _check_parents(source: str, parents, J: int) -> tuple[int, ...]:
    """J parent indices, the root's -1 (or the files' 2**32 - 1), every parent before its child."""
    parents = tuple(int(p) for p in np.asarray(parents).reshape(-1))
    if len(parents) != J:
        raise ValueError(f"{source}: {len(parents)} parents for {J} joints (J_regressor rows)")
    parents = tuple(-1 if (i == 0 and p in (-1, _ROOT_PARENT_U32)) else p for i, p in enumerate(parents))
    if parents[0] != -1 or any(not 0 <= p < i for i, p in enumerate(parents) if i > 0):
        raise ValueError(
            f"{source}: kinematic tree must have the root first (parent -1) and every "
            f"parent before its child; got parents {parents}")
    return parents


def _check_posedirs(source: str, posedirs, V: int, J: int):
    """The files' `posedirs [V, 3, 9 (J - 1)]` as `[9 (J - 1), 3, V]`, or None (absent or all zeros)."""
    if posedirs is None:
        return None
    P = 9 * (J - 1)
    posedirs = _numeric(source, "posedirs", posedirs, 3)
    if posedirs.shape != (V, 3, P):
        raise ValueError(f"{source}: 'posedirs' has shape {posedirs.shape}, expected ({V}, 3, {P})")
    return np.transpose(posedirs, (2, 1, 0)) if np.any(posedirs) else None


def _joint_names(source: str, joint_names, J: int) -> tuple[str, ...]:
    """J joint names; SMPL's by default when J == 24."""
    if joint_names is None:
        joint_names = SMPL_JOINT_NAMES if J == len(SMPL_JOINT_NAMES) else tuple(f"joint_{i}" for i in range(J))
    joint_names = tuple(str(n) for n in joint_names)
    if len(joint_names) != J:
        raise ValueError(f"{source}: {len(joint_names)} joint names for {J} joints")
    return joint_names


@dataclasses.dataclass(frozen=True, eq=False)
class BodyModel:
    """An SMPL-layout linear-blend-skinned body model.

    Array fields (pytree leaves):
      v_template  [V, 3]    rest (T-pose) vertices, metres, Y up.
      shapedirs   [V, 3, S] shape blend directions.
      posedirs    [P, 3, V] pose blend directions, or None for a model without
                  them. The pose feature `(R_j - I)` for joints 1..J-1,
                  flattened row-major, indexes the first axis; the file
                  layout [V, 3, P] is transposed so that the blend is one
                  matmul straight into the planar [3, V] vertex layout the
                  forward pass works in.
      j_regressor [J, V]    rest joints = j_regressor @ shaped vertices.
      lbs_weights [V, J]    skinning weights, rows sum to 1.
      j_template  [J, 3]    j_regressor @ v_template, and
      j_shapedirs [J, 3, S] j_regressor applied to shapedirs: cached once per
                  model for the `smpl.joints` fast path. (`forward` regresses
                  from the arrays above, so its gradients w.r.t. the model
                  are exact; `joints` differentiates w.r.t. these caches.)
    Static fields (part of the tree structure, not traced): `parents` (tuple
    of J ints, -1 for the root, each parent before its child), `joint_names`
    (tuple of J strings), `faces` [F, 3] (a read-only int32 numpy array) and
    `keypoints`: the K = 14 SLP keypoints as a sparse regressor, a tuple of
    `(name, ((joint, weight), ...), ((vertex, weight), ...))`, see
    `smpl.keypoints`.

    Build one with `BodyModel.create(...)`, which validates the arrays and
    fills the cached joint arrays, or with `smpl.load(path)`.
    """

    v_template: jax.Array
    shapedirs: jax.Array
    posedirs: jax.Array | None
    j_regressor: jax.Array
    lbs_weights: jax.Array
    j_template: jax.Array
    j_shapedirs: jax.Array
    parents: tuple[int, ...]
    joint_names: tuple[str, ...]
    faces: np.ndarray
    keypoints: tuple = ()

    @classmethod
    def create(
        cls,
        v_template,
        shapedirs,
        j_regressor,
        lbs_weights,
        faces,
        parents,
        posedirs=None,
        joint_names=None,
        keypoints=None,
        *,
        dtype=None,
        source: str = "BodyModel",
    ) -> "BodyModel":
        """Validates and builds a model from arrays in the file layout.

        Args:
          v_template [V, 3]; shapedirs [V, 3, S]; j_regressor [J, V] (dense or
          scipy.sparse); lbs_weights [V, J]; faces [F, 3]; parents: J ints
          (-1 or 2**32-1 for the root); posedirs [V, 3, P] as in the official
          files (None, or all zeros, for none); joint_names:
          J strings (SMPL's names by default when J == 24); keypoints: a
          keypoint regressor as in the class docstring (default: the SLP
          keypoints of `default_keypoints`).
          dtype: float dtype of the arrays (default: JAX's default float,
          float32, or float64 with x64 enabled).
          source: named in error messages (a file path, usually).
        """
        dtype = jnp.dtype(dtype or jnp.result_type(float))
        v_template, shapedirs, j_regressor, lbs_weights, faces = _check_mesh(
            source, v_template, shapedirs, j_regressor, lbs_weights, faces)
        V, J = lbs_weights.shape
        parents = _check_parents(source, parents, J)
        posedirs = _check_posedirs(source, posedirs, V, J)
        joint_names = _joint_names(source, joint_names, J)
        if keypoints is None:
            keypoints = default_keypoints(V, joint_names)
        keypoints = _check_keypoints(keypoints, V, J, source)

        # Cached joint arrays: rest joints are linear in betas.
        j64 = j_regressor.astype(np.float64)
        j_template = j64 @ v_template.astype(np.float64)
        j_shapedirs = np.einsum("jv,vcs->jcs", j64, shapedirs.astype(np.float64))

        f = lambda x: jnp.asarray(x, dtype=dtype)  # noqa: E731
        faces = faces.astype(np.int32)
        faces.flags.writeable = False
        return cls(
            v_template=f(v_template),
            shapedirs=f(shapedirs),
            posedirs=None if posedirs is None else f(posedirs),
            j_regressor=f(j_regressor),
            lbs_weights=f(lbs_weights),
            j_template=f(j_template),
            j_shapedirs=f(j_shapedirs),
            parents=parents,
            joint_names=joint_names,
            faces=faces,
            keypoints=keypoints,
        )

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_joints(self) -> int:
        return len(self.parents)

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[-1]

    def __repr__(self) -> str:
        pd = "none" if self.posedirs is None else str(self.posedirs.shape[0])
        return (f"BodyModel(V={self.num_vertices}, F={self.faces.shape[0]}, J={self.num_joints}, "
                f"S={self.num_betas}, posedirs={pd}, dtype={self.v_template.dtype})")


# The 14 SLP keypoints, LSP order (REFERENCE.md).
SLP_KEYPOINT_NAMES = ("R_Ankle", "R_Knee", "R_Hip", "L_Hip", "L_Knee", "L_Ankle", "R_Wrist", "R_Elbow",
                      "R_Shoulder", "L_Shoulder", "L_Elbow", "L_Wrist", "Thorax", "Head_top")
# SMPL joint for each keypoint; the thorax is SMPL's Neck joint (base of the neck).
_SLP_FROM_JOINT = ("R_Ankle", "R_Knee", "R_Hip", "L_Hip", "L_Knee", "L_Ankle", "R_Wrist", "R_Elbow",
                   "R_Shoulder", "L_Shoulder", "L_Elbow", "L_Wrist", "Neck", "Head")
# Official SMPL (6890 vertices): top of the skull, vertex 411 (as in the LSP
# "head top" mappings of SPIN/VIBE-style regressors).
SMPL_HEAD_TOP_VERTEX = 411


def default_keypoints(num_vertices: int, joint_names: tuple[str, ...]) -> tuple:
    """The SLP keypoints for a model without its own keypoint regressor.

    Official SMPL layout (V = 6890, SMPL joint names): 13 joints and vertex
    411 for the head top. Other models with SMPL's joint names: the Head
    joint stands in for the head top (an approximation). Otherwise none.
    """
    if tuple(joint_names) != SMPL_JOINT_NAMES:
        return ()
    out = []
    for name, jn in zip(SLP_KEYPOINT_NAMES, _SLP_FROM_JOINT):
        j = SMPL_JOINT_NAMES.index(jn)
        if name == "Head_top" and num_vertices == 6890:
            out.append((name, (), ((SMPL_HEAD_TOP_VERTEX, 1.0),)))
        else:
            out.append((name, ((j, 1.0),), ()))
    return tuple(out)


def _check_keypoints(kps, V: int, J: int, source: str) -> tuple:
    out = []
    for entry in kps:
        try:
            name, jw, vw = entry
            jw = tuple((int(j), float(w)) for j, w in jw)
            vw = tuple((int(v), float(w)) for v, w in vw)
        except (TypeError, ValueError):
            raise ValueError(f"{source}: keypoint entries must be (name, ((joint, w), ...), ((vertex, w), ...)), "
                             f"got {entry!r}") from None
        if any(not 0 <= j < J for j, _ in jw) or any(not 0 <= v < V for v, _ in vw):
            raise ValueError(f"{source}: keypoint {name!r} refers to a joint or vertex out of range")
        if not jw and not vw:
            raise ValueError(f"{source}: keypoint {name!r} has no joints or vertices")
        out.append((str(name), jw, vw))
    return tuple(out)


def _keypoints_to_arrays(kps: tuple) -> dict:
    """Keypoint regressor -> the npz/pkl keys (kp_names, kp_joint_weights [K, J] and
    kp_vertex_ids / kp_vertex_weights [K, M], padded with weight 0)."""
    if not kps:
        return {}
    J = len(SMPL_JOINT_NAMES)
    M = max(1, max(len(vw) for _, _, vw in kps))
    jwm = np.zeros((len(kps), J), np.float32)
    vid = np.zeros((len(kps), M), np.int32)
    vwt = np.zeros((len(kps), M), np.float32)
    for k, (_, jw, vw) in enumerate(kps):
        for j, w in jw:
            jwm[k, j] = w
        for m, (v, w) in enumerate(vw):
            vid[k, m], vwt[k, m] = v, w
    return dict(kp_names=np.array([n for n, _, _ in kps]), kp_joint_weights=jwm, kp_vertex_ids=vid,
                kp_vertex_weights=vwt)


def _keypoints_from_arrays(d: dict, source: str) -> tuple | None:
    keys = ("kp_names", "kp_joint_weights", "kp_vertex_ids", "kp_vertex_weights")
    if not all(k in d for k in keys):
        return None
    names, jwm, vid, vwt = (np.asarray(d[k]) for k in keys)
    if not (len(names) == len(jwm) == len(vid) == len(vwt)) or vid.shape != vwt.shape:
        raise ValueError(f"{source}: keypoint arrays disagree in shape: {[np.shape(d[k]) for k in keys]}")
    return tuple((str(n), tuple((int(j), float(w)) for j, w in enumerate(jr) if w != 0),
                  tuple((int(v), float(w)) for v, w in zip(vi, vw) if w != 0))
                 for n, jr, vi, vw in zip(names, jwm, vid, vwt))


class _StaticArray:
    """A read-only array as hashable pytree metadata (content equality, cached hash)."""

    __slots__ = ("array", "_hash")

    def __init__(self, array: np.ndarray):
        self.array = array
        self._hash = hash((array.shape, array.dtype.str, array.tobytes()))

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, _StaticArray) and (
            self is other or (self._hash == other._hash and np.array_equal(self.array, other.array)))


_DATA_FIELDS = ("v_template", "shapedirs", "posedirs", "j_regressor", "lbs_weights", "j_template", "j_shapedirs")


def _flatten(m: BodyModel):
    key = m.__dict__.get("_faces_key")
    if key is None:
        key = _StaticArray(m.faces)
        object.__setattr__(m, "_faces_key", key)
    children = tuple((jax.tree_util.GetAttrKey(k), getattr(m, k)) for k in _DATA_FIELDS)
    return children, (m.parents, m.joint_names, key, m.keypoints)


def _unflatten(aux, children):
    m = object.__new__(BodyModel)
    for k, v in zip(_DATA_FIELDS, children):
        object.__setattr__(m, k, v)
    parents, names, key, kps = aux
    object.__setattr__(m, "keypoints", kps)
    object.__setattr__(m, "parents", parents)
    object.__setattr__(m, "joint_names", names)
    object.__setattr__(m, "faces", key.array)
    object.__setattr__(m, "_faces_key", key)
    return m


jax.tree_util.register_pytree_with_keys(BodyModel, _flatten, _unflatten)


def _to_dense(x: Any) -> np.ndarray:
    if hasattr(x, "toarray") and hasattr(x, "nnz"):  # scipy.sparse
        x = x.toarray()
    return np.asarray(x)


# --------------------------------------------------------------------------
# Loading


class _ChumpyStandIn:
    """What a pickled `chumpy` object becomes: its state, to pull the array from."""

    _chumpy_name = "chumpy.Ch"

    def __init__(self, *args, **kwargs):
        self.state = None

    def __setstate__(self, state):
        self.state = state


_NUMPY_NAMES = {"_reconstruct", "scalar", "dtype", "ndarray", "_frombuffer", "frombuffer"}
_BUILTIN_NAMES = {"object", "set", "frozenset", "slice", "complex", "bytearray", "list", "dict",
                  "tuple", "int", "float", "str", "bytes", "bool", "range", "long", "unicode"}


class _SMPLUnpickler(pickle.Unpickler):
    """Reads official SMPL pickles without chumpy; loads nothing but data.

    chumpy classes become `_ChumpyStandIn`s; old module paths of numpy and
    scipy.sparse are mapped onto current ones; any other class is refused.
    """

    def __init__(self, f, source):
        super().__init__(f, encoding="latin1")
        self._source = source

    def find_class(self, module, name):
        if module == "chumpy" or module.startswith("chumpy."):
            return type(name, (_ChumpyStandIn,), {"_chumpy_name": f"{module}.{name}"})
        if module.startswith("numpy"):
            if module.startswith("numpy.core"):
                module = "numpy._core" + module[len("numpy.core"):]
            if name in _NUMPY_NAMES or module.startswith("numpy.dtypes"):
                return super().find_class(module, name)
        if module.startswith("scipy.sparse") and (name.endswith("_matrix") or name.endswith("_array")):
            import scipy.sparse
            return getattr(scipy.sparse, name)
        if module in ("copy_reg", "copyreg") and name in ("_reconstructor", "__newobj__"):
            return super().find_class("copyreg", name)
        if module in ("__builtin__", "builtins") and name in _BUILTIN_NAMES:
            name = {"long": "int", "unicode": "str"}.get(name, name)
            return super().find_class("builtins", name)
        if module == "_codecs" and name == "encode":
            return super().find_class(module, name)
        raise ValueError(
            f"{self._source}: refusing to unpickle {module}.{name}; an SMPL model file holds "
            "only numpy arrays, scipy.sparse matrices and chumpy arrays")


def _unwrap(value: Any, key: str, source: str) -> Any:
    if isinstance(value, _ChumpyStandIn):
        state = value.state
        if isinstance(state, dict) and "x" in state:
            return np.asarray(state["x"])
        raise ValueError(
            f"{source}: {key!r} is a chumpy {value._chumpy_name} object without a stored array "
            "(state key 'x'); re-save the model with its arrays evaluated")
    return value


def _read_pkl(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            data = _SMPLUnpickler(fh, str(path)).load()
    except ValueError as e:
        if str(path) in str(e):
            raise
        raise ValueError(f"{path}: not a readable SMPL .pkl model file ({e})") from e
    except Exception as e:  # truncated, not a pickle, ...
        raise ValueError(f"{path}: not a readable SMPL .pkl model file ({type(e).__name__}: {e})") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not an SMPL model file: expected a pickled dict, got {type(data).__name__}")
    return {k: _unwrap(v, k, str(path)) for k, v in data.items() if k in _READ_KEYS}


def _read_npz(path: Path) -> dict:
    try:
        npz = np.load(path, allow_pickle=False)
    except Exception as e:
        raise ValueError(f"{path}: not a readable .npz model file ({type(e).__name__}: {e})") from e
    out = {}
    with npz:
        for k in _READ_KEYS:
            if k in npz.files:
                try:
                    out[k] = npz[k]
                except ValueError as e:
                    raise ValueError(f"{path}: key {k!r} cannot be read without pickle ({e})") from e
    return out


def load(path: str | os.PathLike, *, dtype=None) -> BodyModel:
    """Loads an SMPL-layout body model.

    `path="open"` loads the open body model shipped with the package (built
    from the CC0 MakeHuman assets; see smpl/assets/NOTICE.md). Otherwise reads
    the official SMPL `.pkl` files (Python-2 pickles with chumpy arrays
    and a scipy.sparse J_regressor; chumpy need not be installed) and the
    `.npz` layout that smplx reads. Extra keys are ignored. posedirs that are
    missing or all zero give a model without pose blend shapes.

    Raises:
      FileNotFoundError: no file at `path`.
      ValueError: the file is not a body model, or a key is missing or has the
        wrong shape (the message names the file and the key).
    """
    if str(path) == "open":
        path = OPEN_MODEL_PATH
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"body model file not found: {path} (expected an SMPL .pkl or .npz file, or 'open')")
    with open(path, "rb") as fh:
        magic = fh.read(4)
    data = _read_npz(path) if magic[:2] == b"PK" else _read_pkl(path)
    missing = [k for k in _REQUIRED_KEYS if k not in data]
    if missing:
        raise ValueError(
            f"{path}: not an SMPL-layout body model: missing key(s) {missing} "
            f"(expected {list(_REQUIRED_KEYS)} and optionally 'posedirs')")
    kintree = np.asarray(data["kintree_table"])
    if kintree.ndim != 2 or kintree.shape[0] != 2:
        raise ValueError(f"{path}: 'kintree_table' has shape {kintree.shape}, expected (2, J)")
    return BodyModel.create(
        v_template=data["v_template"],
        shapedirs=data["shapedirs"],
        j_regressor=data["J_regressor"],
        lbs_weights=data["weights"],
        faces=data["f"],
        parents=kintree[0].astype(np.int64),
        posedirs=data.get("posedirs"),
        keypoints=_keypoints_from_arrays(data, str(path)),
        dtype=dtype,
        source=str(path),
    )


# --------------------------------------------------------------------------
# Saving


def _official_dict(model: BodyModel) -> dict:
    V, J = model.num_vertices, model.num_joints
    P = 9 * (J - 1)
    if model.posedirs is None:
        posedirs = np.zeros((V, 3, P), np.float64)
    else:
        posedirs = np.transpose(np.asarray(model.posedirs, np.float64), (2, 1, 0))
    parents = np.array(model.parents, np.int64)
    parents[0] = _ROOT_PARENT_U32
    kintree = np.stack([parents, np.arange(J, dtype=np.int64)])
    return dict(
        v_template=np.asarray(model.v_template, np.float64),
        shapedirs=np.asarray(model.shapedirs, np.float64),
        posedirs=posedirs,
        J_regressor=np.asarray(model.j_regressor, np.float64),
        weights=np.asarray(model.lbs_weights, np.float64),
        kintree_table=kintree,
        f=model.faces.astype(np.uint32),
        J=np.asarray(model.j_template, np.float64),
        **_keypoints_to_arrays(model.keypoints),
    )


def save_pkl(model: BodyModel, path: str | os.PathLike) -> Path:
    """Writes the official SMPL `.pkl` layout (protocol 2, sparse J_regressor).

    A model without posedirs is written with zero posedirs, as the format
    requires them. Returns the path.
    """
    import scipy.sparse

    d = _official_dict(model)
    d["J_regressor"] = scipy.sparse.csc_matrix(d["J_regressor"])
    d["bs_style"] = "lbs"
    d["bs_type"] = "lrotmin"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    pickle.dump(d, buf, protocol=2)
    path.write_bytes(buf.getvalue())
    return path


def save_npz(model: BodyModel, path: str | os.PathLike) -> Path:
    """Writes the `.npz` layout that smplx reads (dense J_regressor). Returns the path."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"save_npz: path must end in .npz, got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **_official_dict(model))
    return path


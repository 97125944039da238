"""smpl.rotations against scipy.spatial.transform.Rotation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from smpl import rotations as R


@pytest.fixture(scope="module")
def aa():
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 190), [0, 1e-9, 1e-5, 1e-3, np.pi - 1e-6, np.pi - 1e-3,
                                                           np.pi, 0.5, 2.0, 3.0]])
    return (axes * angles[:, None]).astype(np.float32)


def test_axis_angle_to_matrix(aa):
    np.testing.assert_allclose(np.asarray(R.axis_angle_to_matrix(aa)), Rotation.from_rotvec(aa).as_matrix(),
                               atol=2e-6)


def test_matrix_to_axis_angle_stable_near_0_and_pi(aa):
    m = Rotation.from_rotvec(aa.astype(np.float64)).as_matrix().astype(np.float32)
    back = np.asarray(R.matrix_to_axis_angle(m))
    # compare as rotations (near pi the axis sign is ambiguous)
    np.testing.assert_allclose(Rotation.from_rotvec(back).as_matrix(), m, atol=5e-6)
    small = np.linalg.norm(aa, axis=1) < 0.5
    np.testing.assert_allclose(back[small], aa[small], atol=2e-6)
    assert np.all(np.linalg.norm(back, axis=1) <= np.pi + 1e-5)


def test_quaternions(aa):
    q = np.asarray(R.axis_angle_to_quaternion(aa))
    ref = Rotation.from_rotvec(aa).as_quat()[:, [3, 0, 1, 2]]  # scipy is (x, y, z, w)
    # q and -q are the same rotation (and at 180 degrees w = 0 fixes no sign)
    np.testing.assert_allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=2e-6)
    np.testing.assert_allclose(np.asarray(R.quaternion_to_matrix(q)), Rotation.from_rotvec(aa).as_matrix(), atol=2e-6)
    q2 = np.asarray(R.matrix_to_quaternion(R.quaternion_to_matrix(q)))
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, axis=1)), 1.0, atol=2e-6)
    assert np.all(q2[:, 0] >= 0)


def test_rot6d_round_trip(aa):
    m = np.asarray(R.axis_angle_to_matrix(aa))
    six = np.asarray(R.matrix_to_rot6d(m))
    np.testing.assert_allclose(six, np.concatenate([m[:, :, 0], m[:, :, 1]], 1))
    np.testing.assert_allclose(np.asarray(R.rot6d_to_matrix(six)), m, atol=1e-6)
    # any 6-vector gives a proper rotation
    x = np.random.default_rng(0).normal(size=(50, 6))
    r = np.asarray(R.rot6d_to_matrix(x))
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)


def test_gradients_finite_at_identity():
    for f, x in [(R.axis_angle_to_matrix, jnp.zeros(3)), (R.axis_angle_to_quaternion, jnp.zeros(3)),
                 (R.matrix_to_axis_angle, jnp.eye(3)), (R.quaternion_to_axis_angle, jnp.array([1.0, 0, 0, 0]))]:
        jac = jax.jit(jax.jacrev(f))(x)  # jitted: eagerly every op compiles apart
        assert np.all(np.isfinite(np.asarray(jac))), f.__name__
    # d R / d aa at 0 is the cross-product generator
    jac = np.asarray(jax.jit(jax.jacfwd(R.axis_angle_to_matrix))(jnp.zeros(3)))
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1
        np.testing.assert_allclose(jac[..., i], np.asarray(R.skew(e)), atol=1e-7)


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        R.axis_angle_to_matrix(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"3, 3"):
        R.matrix_to_axis_angle(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="6"):
        R.rot6d_to_matrix(np.zeros(5))

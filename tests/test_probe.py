"""The k-NN probe (`train.probe`) against a brute-force numpy k-NN written here, its crop-px
convention against a hand-derived value, and its errors."""

import numpy as np
import pytest

from patient_jax.train.probe import crop_to_frame, input_features, knn_keypoints, knn_predict


def _numpy_knn(bank, targets, queries, k):
    """One query at a time: cosine similarity by explicit sums, neighbours by sorting
    (similarity descending, then index ascending), the mean of their targets."""
    out = []
    for q in queries:
        sims = []
        for i, b in enumerate(bank):
            nq, nb = np.sqrt(np.sum(q * q)), np.sqrt(np.sum(b * b))
            sims.append((-(np.sum(q * b) / (nq * nb)) if nq > 0 and nb > 0 else 0.0, i))
        idx = [i for _, i in sorted(sims)[:k]]
        out.append(np.mean([targets[i] for i in idx], axis=0))
    return np.array(out)


def test_knn_predict_matches_a_brute_force_numpy_knn():
    rng = np.random.default_rng(0)
    bank, queries = rng.normal(size=(40, 7)), rng.normal(size=(13, 7))
    targets = rng.normal(size=(40, 5))
    for k in (1, 3, 10, 40):
        np.testing.assert_allclose(knn_predict(bank, targets, queries, k, chunk=4), _numpy_knn(bank, targets, queries, k),
                                   rtol=1e-12, atol=1e-12)
    # cosine, not euclidean: a scaled copy of a bank row finds that row first
    np.testing.assert_allclose(knn_predict(bank, targets, 5.0 * bank[[3, 17]], 1), targets[[3, 17]])
    # ties go to the lower index: two identical bank rows, k = 1
    b2 = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_array_equal(knn_predict(b2, np.array([[1.0], [2.0], [3.0]]), np.array([[2.0, 0.1]]), 1), [[1.0]])
    # a zero row is as far from everything as an orthogonal one (similarity 0)
    z = np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, -1.0]])
    np.testing.assert_allclose(knn_predict(z, np.array([[0.0], [1.0], [2.0]]), np.array([[1.0, 1.0]]), 2), [[0.5]])


def test_the_probe_maps_crop_px_to_frame_px_as_the_crops_are_cut():
    # a crop of side 50 px from (10, 20) at size 100: the crop's edge -0.5 is the box edge, its
    # centre (49.5) the box centre, one crop px half a frame px
    box = np.array([[10.0, 20.0, 50.0]])
    xy = np.array([[[-0.5, -0.5], [49.5, 49.5], [99.5, 0.0]]])
    np.testing.assert_allclose(crop_to_frame(xy, box, 100), [[[10.0, 20.0], [35.0, 45.0], [60.0, 20.25]]])
    # the neighbours' crop px land in each query's own box
    bank = np.eye(2)
    joints = np.array([[[0.0, 0.0]], [[99.0, 99.0]]])
    got = knn_keypoints(bank, joints, np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([[0, 0, 100], [50, 50, 200]]),
                        100, 1)
    np.testing.assert_allclose(got, [[[99.5, 99.5]], [[51.0, 51.0]]])


def test_input_features_average_the_input_onto_the_grid():
    x = np.arange(2 * 4 * 4 * 1, dtype=np.float32).reshape(2, 4, 4, 1)
    f = input_features(x, 2)
    want = np.array([[x[b, i:i + 2, j:j + 2, 0].mean() for i in (0, 2) for j in (0, 2)] for b in range(2)])
    np.testing.assert_allclose(f, want)
    with pytest.raises(ValueError, match="does not divide into a 3 x 3 grid"):
        input_features(x, 3)


def test_knn_errors_name_what_was_wrong():
    b, t, q = np.zeros((4, 3)), np.zeros((4, 2)), np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"k must be in \[1, 4\]"):
        knn_predict(b, t, q, 5)
    with pytest.raises(ValueError, match="one F"):
        knn_predict(b, t, np.zeros((2, 4)), 1)
    with pytest.raises(ValueError, match=r"targets \[N, T\] with N = 4"):
        knn_predict(b, np.zeros((3, 2)), q, 1)
    with pytest.raises(ValueError, match="NaN or inf"):
        knn_predict(b, t, np.full((2, 3), np.nan), 1)
    with pytest.raises(ValueError, match=r"bank_joints \[N, K, 2\]"):
        knn_keypoints(b, np.zeros((4, 3)), q, np.zeros((2, 3)), 10, 1)


def test_flip_similarity_against_hand_values():
    from patient_jax.train.probe import flip_similarity

    # centred on the mean of the first set (0, 0): the mirrored features are the same rows
    # (cos 1) or their negatives (cos -1); the two crops point opposite ways (other = -1)
    a = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert flip_similarity(a, a) == {"flip": 1.0, "other": -1.0}
    assert flip_similarity(a, -a)["flip"] == -1.0
    # three crops on orthogonal axes after centring: cos(x, y) = -1/2 for each pair
    b = np.eye(3)
    got = flip_similarity(b, b[[1, 2, 0]])
    assert got["other"] == pytest.approx(-0.5) and got["flip"] == pytest.approx(-0.5)
    with pytest.raises(ValueError, match=r"two \[M, F\] arrays of one shape"):
        flip_similarity(a, a[:1])

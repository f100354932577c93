"""Tests for ssp_pose.align: closed-form Umeyama, RANSAC, and the batched torch version."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ssp_pose.align import AlignmentError, ransac_umeyama, umeyama, umeyama_torch


def _random_similarity(rng):
    rot = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    s = float(rng.uniform(0.05, 2.0))
    t = rng.uniform(-1.0, 1.0, 3)
    return s, rot, t


def _rot_angle_deg(r1, r2):
    c = (np.trace(r1 @ r2.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def test_umeyama_recovers_known_similarity_exactly():
    rng = np.random.default_rng(0)
    for _ in range(5):
        src = rng.uniform(-0.5, 0.5, (200, 3))
        s, rot, t = _random_similarity(rng)
        tgt = s * src @ rot.T + t
        s_hat, r_hat, t_hat = umeyama(src, tgt)
        assert s_hat == pytest.approx(s, rel=1e-10)
        np.testing.assert_allclose(r_hat, rot, atol=1e-10)
        np.testing.assert_allclose(t_hat, t, atol=1e-10)
        assert np.linalg.det(r_hat) == pytest.approx(1.0)


def test_umeyama_least_squares_optimality_under_noise():
    # The fit must beat small perturbations of itself (it is the least-squares minimiser).
    rng = np.random.default_rng(1)
    src = rng.uniform(-0.5, 0.5, (300, 3))
    s, rot, t = _random_similarity(rng)
    tgt = s * src @ rot.T + t + rng.normal(0, 0.01, (300, 3))
    s_hat, r_hat, t_hat = umeyama(src, tgt)

    def cost(s_, r_, t_):
        return np.sum((tgt - (s_ * src @ r_.T + t_)) ** 2)

    base = cost(s_hat, r_hat, t_hat)
    for _ in range(20):
        dr = Rotation.from_rotvec(rng.normal(0, 1e-3, 3)).as_matrix()
        assert cost(s_hat * (1 + rng.normal(0, 1e-3)), dr @ r_hat, t_hat + rng.normal(0, 1e-4, 3)) > base


def test_umeyama_rigid_mode_keeps_unit_scale():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(50, 3))
    _, rot, t = _random_similarity(rng)
    tgt = src @ rot.T + t
    s_hat, r_hat, t_hat = umeyama(src, 2.0 * tgt, with_scale=False)
    assert s_hat == 1.0
    np.testing.assert_allclose(r_hat, rot, atol=1e-9)


def test_reflected_input_gives_proper_rotation():
    rng = np.random.default_rng(3)
    src = rng.uniform(-0.5, 0.5, (100, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    tgt = src @ mirror.T  # a reflection: no rotation reproduces it
    s_hat, r_hat, _ = umeyama(src, tgt)
    assert np.linalg.det(r_hat) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(r_hat @ r_hat.T, np.eye(3), atol=1e-12)
    # The best proper fit of a mirror in z flips the weakest-covariance axis; scale shrinks below 1.
    assert 0 < s_hat < 1.0
    # Also for a planar source, where the reflection is exactly representable by a rotation.
    planar = src.copy()
    planar[:, 2] = 0.0
    s_p, r_p, t_p = umeyama(planar, planar @ np.diag([1.0, -1.0, 1.0]).T)
    assert np.linalg.det(r_p) == pytest.approx(1.0)
    np.testing.assert_allclose(s_p * planar @ r_p.T + t_p, planar * [1, -1, 1], atol=1e-10)


@pytest.mark.parametrize(
    "src, tgt",
    [
        (np.zeros((2, 3)), np.zeros((2, 3))),  # fewer than 3 points
        (np.full((10, 3), np.nan), np.zeros((10, 3))),  # NaN
        (np.ones((10, 3)), np.zeros((10, 3))),  # coincident
        (np.outer(np.arange(10.0), [1, 2, 3]), np.outer(np.arange(10.0), [3, 2, 1])),  # collinear
        (np.zeros((10, 2)), np.zeros((10, 2))),  # not 3-D
        (np.zeros((10, 3)), np.zeros((9, 3))),  # mismatched
    ],
)
def test_degenerate_input_raises(src, tgt):
    with pytest.raises(ValueError):
        umeyama(src, tgt)
    with pytest.raises(ValueError):
        ransac_umeyama(src, tgt, np.random.default_rng(0))


def test_ransac_recovers_similarity_with_40_percent_outliers():
    rng = np.random.default_rng(4)
    n = 500
    src = rng.uniform(-0.5, 0.5, (n, 3))
    s, rot, t = 0.25, Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix(), np.array([0.1, -0.05, 0.7])
    tgt = s * src @ rot.T + t + rng.normal(0, 0.001, (n, 3))
    outlier = rng.random(n) < 0.4
    tgt[outlier] += rng.uniform(-0.5, 0.5, (outlier.sum(), 3))  # gross: up to 2x the object size
    # Plain least squares is pulled away by the outliers ...
    s_ls, r_ls, t_ls = umeyama(src, tgt)
    assert _rot_angle_deg(r_ls, rot) > 5 or abs(s_ls / s - 1) > 0.1
    # ... RANSAC is not.
    s_hat, r_hat, t_hat, mask = ransac_umeyama(src, tgt, np.random.default_rng(5))
    assert _rot_angle_deg(r_hat, rot) < 1.0
    assert np.linalg.norm(t_hat - t) < 0.003
    assert s_hat == pytest.approx(s, rel=0.01)
    # The inliers are (almost) exactly the uncorrupted points; corrupted points within the
    # threshold (s * 0.1 * diameter ~ 4 cm) can be accepted, a few of them.
    assert mask[~outlier].mean() > 0.99
    assert mask[outlier].mean() < 0.1


def test_ransac_is_deterministic_and_fails_on_pure_noise():
    rng = np.random.default_rng(6)
    src = rng.uniform(-0.5, 0.5, (200, 3))
    tgt = 0.3 * src + rng.normal(0, 0.002, (200, 3))
    a = ransac_umeyama(src, tgt, np.random.default_rng(7))
    b = ransac_umeyama(src, tgt, np.random.default_rng(7))
    assert a[0] == b[0] and np.array_equal(a[1], b[1]) and np.array_equal(a[3], b[3])
    noise_tgt = rng.uniform(-10, 10, (200, 3))
    with pytest.raises(AlignmentError):
        ransac_umeyama(src, noise_tgt, np.random.default_rng(8), min_inlier_ratio=0.5)


def test_umeyama_torch_matches_numpy():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(9)
    b, n = 4, 64
    src = rng.uniform(-0.5, 0.5, (b, n, 3))
    tgt = np.empty_like(src)
    for i in range(b):
        s, rot, t = _random_similarity(rng)
        tgt[i] = s * src[i] @ rot.T + t + rng.normal(0, 0.01, (n, 3))
    tgt[1] = src[1] @ np.diag([1.0, 1.0, -1.0])  # a reflected batch element
    s_t, r_t, t_t = umeyama_torch(torch.from_numpy(src), torch.from_numpy(tgt))
    for i in range(b):
        s_n, r_n, t_n = umeyama(src[i], tgt[i])
        assert float(s_t[i]) == pytest.approx(s_n, rel=1e-8)
        np.testing.assert_allclose(r_t[i].numpy(), r_n, atol=1e-8)
        np.testing.assert_allclose(t_t[i].numpy(), t_n, atol=1e-8)
        assert float(torch.det(r_t[i])) == pytest.approx(1.0)

    # Weights: a binary weight equals the numpy fit on the selected subset.
    w = (rng.random((b, n)) < 0.5).astype(np.float64)
    s_w, r_w, t_w = umeyama_torch(torch.from_numpy(src), torch.from_numpy(tgt), torch.from_numpy(w))
    for i in range(b):
        sel = w[i] > 0
        s_n, r_n, t_n = umeyama(src[i][sel], tgt[i][sel])
        assert float(s_w[i]) == pytest.approx(s_n, rel=1e-8)
        np.testing.assert_allclose(r_w[i].numpy(), r_n, atol=1e-8)
        np.testing.assert_allclose(t_w[i].numpy(), t_n, atol=1e-8)

    # Differentiable: gradients reach the inputs.
    src_t = torch.from_numpy(src).requires_grad_(True)
    s_g, r_g, t_g = umeyama_torch(src_t, torch.from_numpy(tgt))
    (s_g.sum() + r_g.sum() + t_g.sum()).backward()
    assert src_t.grad is not None and torch.isfinite(src_t.grad).all()

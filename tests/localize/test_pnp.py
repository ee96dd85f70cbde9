"""PnP-RANSAC (localize/pnp.py): exact poses from clean matches among outliers, clear
failures with too few inliers."""
import numpy as np

from gsplatloc.geometry import rotation_from_axis_angle
from gsplatloc.localize import PnPConfig, solve_pnp
from helpers import pose_errors


def test_pnp_too_few_inliers():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    rng = np.random.default_rng(0)
    res = solve_pnp(rng.random((10, 2)) * 100, rng.random((10, 3)) + [0, 0, 3], K, 100, 100)
    assert not res.success and "too few" in res.reason and res.R is None and res.t is None
    res = solve_pnp(rng.random((300, 2)) * 100, rng.random((300, 3)) + [0, 0, 3], K, 100, 100,
                    PnPConfig(max_reproj_error=1.0))
    assert not res.success and res.num_inliers < 20


def test_pnp_recovers_exact_pose():
    """140 exact matches and 60 random ones: the true pose to rounding, every exact match an
    inlier (measured: centre and t 2e-14, rotation 4e-13 deg; asserted at rounding level)."""
    K = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    rng = np.random.default_rng(0)
    R = rotation_from_axis_angle([0.1, -0.2, 0.05])
    t = np.array([0.1, 0.2, 0.3])
    X = rng.random((200, 3)) * [2, 2, 1] + [-1, -1, 3]
    Xc = X @ R.T + t
    x = (Xc[:, :2] / Xc[:, 2:]) * 300 + [160, 120]
    x[:60] = rng.random((60, 2)) * [320, 240]  # 30% outliers
    res = solve_pnp(x, X, K, 320, 240)
    assert res.success and res.num_inliers >= 140
    assert res.inliers[60:].all()
    dC, dR = pose_errors(res.R, res.t, R, t)
    assert dC < 1e-10 and dR < 1e-9, (dC, dR)
    np.testing.assert_allclose(res.R, R, atol=1e-10)
    np.testing.assert_allclose(res.t, t, atol=1e-10)


def test_reprojection_sigma_recovers_the_keypoint_noise():
    """reprojection_sigma: 1000 matches with isotropic Gaussian pixel noise of sigma 0.5 and
    2 px (and 20 % outliers) give back sigma within 8 % at a threshold of 5 sigma; a
    threshold of 2 sigma cuts the inliers and underestimates it (documented)."""
    from gsplatloc.localize.pnp import reprojection_sigma

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    rng = np.random.default_rng(1)
    R = rotation_from_axis_angle([0.05, 0.1, -0.02])
    t = np.array([0.2, -0.1, 0.4])
    X = rng.random((1000, 3)) * [4, 3, 2] + [-2, -1.5, 4]
    Xc = X @ R.T + t
    clean = (Xc[:, :2] / Xc[:, 2:]) * 500 + [320, 240]
    for sigma in (0.5, 2.0):
        x = clean + rng.normal(0, sigma, clean.shape)
        x[:200] = rng.random((200, 2)) * [640, 480]
        res = solve_pnp(x, X, K, 640, 480, PnPConfig(max_reproj_error=5 * sigma))
        assert res.success
        assert abs(reprojection_sigma(res, x, X, K) / sigma - 1) < 0.08, reprojection_sigma(res, x, X, K)
        cut = solve_pnp(x, X, K, 640, 480, PnPConfig(max_reproj_error=2 * sigma))
        assert reprojection_sigma(cut, x, X, K) < 0.95 * sigma  # measured 0.89-0.90 sigma

"""PnP-RANSAC backends on synthetic correspondences with known pose and known outliers."""

from __future__ import annotations

import numpy as np
import pytest

from fsi2p.errors import FsI2PError
from fsi2p.geometry import se3
from fsi2p.geometry.camera import intrinsics, project
from fsi2p.geometry.metrics import relative_rotation_error, relative_translation_error
from fsi2p.geometry.pnp import PNP_BACKENDS, solve_pnp

K = intrinsics(585.0, 585.0, 320.0, 240.0)
W, H = 640, 480


def synthetic_matches(rng: np.random.Generator, n: int = 400, outlier_ratio: float = 0.5,
                      noise_px: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points 0.5-4 m in front of the camera, seen from a random pose; outliers get uniformly random pixels.

    Returns pixels (n, 2) (u, v), cloud points (n, 3), T_gt (4, 4) cloud -> camera, is_inlier (n,) bool.
    """
    uv = rng.uniform([0.0, 0.0], [W - 1.0, H - 1.0], (n, 2))
    z = rng.uniform(0.5, 4.0, n)
    cam = np.c_[(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z]
    T_gt = se3.make_transform(se3.rodrigues(rng.normal(size=3), rng.uniform(0.0, np.pi)), rng.normal(size=3))
    cloud = se3.apply(se3.inverse(T_gt), cam)
    pixels = uv + rng.normal(0.0, noise_px, uv.shape) if noise_px > 0 else uv.copy()
    is_outlier = np.zeros(n, dtype=bool)
    is_outlier[rng.choice(n, int(round(outlier_ratio * n)), replace=False)] = True
    pixels[is_outlier] = rng.uniform([0.0, 0.0], [W - 1.0, H - 1.0], (int(is_outlier.sum()), 2))
    return pixels, cloud, T_gt, ~is_outlier


@pytest.mark.parametrize("backend", PNP_BACKENDS)
def test_recovers_pose_with_half_outliers(backend):
    rng = np.random.default_rng(10)
    for _ in range(3):
        pixels, cloud, T_gt, truth = synthetic_matches(rng, n=400, outlier_ratio=0.5)
        reg = solve_pnp(pixels, cloud, K, backend)
        assert reg.success
        T = reg.transform
        assert relative_rotation_error(T[:3, :3], T_gt[:3, :3]) < 0.1
        assert relative_translation_error(T[:3, 3], T_gt[:3, 3]) < 1e-3
        assert reg.inliers.shape == (400,) and reg.inliers.dtype == bool
        assert np.mean(reg.inliers == truth) >= 0.95
        assert reg.score == pytest.approx(reg.num_inliers / 400)
        assert reg.timings["pnp"] > 0


@pytest.mark.parametrize("backend", PNP_BACKENDS)
def test_inliers_reproject_within_threshold(backend):
    rng = np.random.default_rng(11)
    pixels, cloud, T_gt, truth = synthetic_matches(rng, n=300, outlier_ratio=0.6, noise_px=1.0)
    reg = solve_pnp(pixels, cloud, K, backend, reprojection_error=4.0)
    err = np.linalg.norm(project(se3.apply(reg.transform, cloud), K) - pixels, axis=1)
    # Inliers are judged by the RANSAC model; the returned transform is a refit, so allow a small margin.
    assert np.mean(err[reg.inliers] < 4.5) > 0.98
    assert np.mean(reg.inliers[truth]) > 0.95  # 1 px noise vs a 4 px threshold: nearly all true inliers kept


def test_backends_agree_on_noisy_data():
    """The OpenCV path is the reference; PoseLib must land on the same pose and inlier set."""
    rng = np.random.default_rng(12)
    for _ in range(3):
        pixels, cloud, T_gt, truth = synthetic_matches(rng, n=300, outlier_ratio=0.7, noise_px=2.0)
        ref = solve_pnp(pixels, cloud, K, "opencv")
        fast = solve_pnp(pixels, cloud, K, "poselib")
        assert ref.success and fast.success
        for reg in (ref, fast):
            assert relative_rotation_error(reg.transform[:3, :3], T_gt[:3, :3]) < 1.0
            assert relative_translation_error(reg.transform[:3, 3], T_gt[:3, 3]) < 0.05
        assert np.mean(ref.inliers == fast.inliers) > 0.95


@pytest.mark.parametrize("backend", PNP_BACKENDS)
def test_seed_makes_results_deterministic(backend):
    rng = np.random.default_rng(13)
    pixels, cloud, _, _ = synthetic_matches(rng, n=200, outlier_ratio=0.6, noise_px=2.0)
    a = solve_pnp(pixels, cloud, K, backend, seed=7)
    b = solve_pnp(pixels, cloud, K, backend, seed=7)
    np.testing.assert_array_equal(a.transform, b.transform)
    np.testing.assert_array_equal(a.inliers, b.inliers)


@pytest.mark.parametrize("backend", PNP_BACKENDS)
@pytest.mark.parametrize("m", [0, 1, 3])
def test_too_few_correspondences(backend, m):
    rng = np.random.default_rng(14)
    pixels, cloud, _, _ = synthetic_matches(rng, n=10, outlier_ratio=0.0)
    reg = solve_pnp(pixels[:m], cloud[:m], K, backend)
    assert not reg.success
    np.testing.assert_array_equal(reg.transform, np.eye(4))
    assert reg.inliers.shape == (m,) and not reg.inliers.any()
    assert reg.score == 0.0


def test_pure_outliers_do_not_crash():
    rng = np.random.default_rng(15)
    pixels = rng.uniform(0, 640, (50, 2))
    cloud = np.ones((50, 3))  # all points identical: degenerate
    for backend in PNP_BACKENDS:
        reg = solve_pnp(pixels, cloud, K, backend, max_iterations=200)
        assert reg.transform.shape == (4, 4) and reg.inliers.shape == (50,)


def test_bad_inputs_raise_user_errors():
    rng = np.random.default_rng(16)
    pixels, cloud, _, _ = synthetic_matches(rng, n=20, outlier_ratio=0.0)
    with pytest.raises(FsI2PError, match="opencv, poselib"):
        solve_pnp(pixels, cloud, K, "magsac")
    bad = pixels.copy()
    bad[3, 1] = np.nan
    with pytest.raises(FsI2PError, match="NaN or inf"):
        solve_pnp(bad, cloud, K)
    bad_cloud = cloud.copy()
    bad_cloud[0, 0] = np.inf
    with pytest.raises(FsI2PError, match="NaN or inf"):
        solve_pnp(pixels, bad_cloud, K, "poselib")
    with pytest.raises(FsI2PError, match="20 pixels but 19 points"):
        solve_pnp(pixels, cloud[:19], K)
    with pytest.raises(FsI2PError, match=r"\(M, 2\)"):
        solve_pnp(cloud, cloud, K)
    with pytest.raises(FsI2PError, match="3x3"):
        solve_pnp(pixels, cloud, np.eye(4))
    with pytest.raises(FsI2PError, match="confidence"):
        solve_pnp(pixels, cloud, K, confidence=1.0)


def test_config_accepts_exactly_the_pnp_backends():
    """eval.pnp_backend's Literal is spelled out in the config (which does not import geometry): keep it in step."""
    import typing

    from fsi2p.config import EvalConfig
    from fsi2p.geometry.pnp import PNP_BACKENDS

    assert typing.get_args(typing.get_type_hints(EvalConfig)["pnp_backend"]) == PNP_BACKENDS

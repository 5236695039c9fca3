"""Camera model and SE(3) helpers: round trips and hand-checked values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fsi2p.errors import FsI2PError
from fsi2p.geometry import camera, se3

K_7SCENES = camera.intrinsics(585.0, 585.0, 320.0, 240.0)


def test_project_back_project_round_trip():
    rng = np.random.default_rng(1)
    h, w = 24, 32
    K = camera.intrinsics(30.0, 28.0, 15.5, 11.0)
    depth = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
    depth[3, 5] = 0.0  # invalid pixel
    depth[7, 9] = np.nan
    pts, valid = camera.back_project(depth, K)
    assert pts.shape == (h, w, 3) and pts.dtype == np.float32
    assert not valid[3, 5] and not valid[7, 9] and valid.sum() == h * w - 2
    assert np.all(pts[~valid] == 0.0)
    np.testing.assert_allclose(pts[..., 2][valid], depth[valid])
    uv = camera.project(pts[valid].astype(np.float64), K)
    v, u = np.nonzero(valid)  # row-major: v is the row, u the column
    np.testing.assert_allclose(uv[:, 0], u, atol=1e-4)
    np.testing.assert_allclose(uv[:, 1], v, atol=1e-4)


def test_back_project_depth_limit():
    depth = np.full((2, 3), 2.0, np.float32)
    depth[0, 0] = 5.0
    _, valid = camera.back_project(depth, K_7SCENES, depth_limit=4.0)
    assert not valid[0, 0] and valid.sum() == 5


def test_project_matches_pinhole_formula():
    p = np.array([[0.3, -0.2, 2.0]])
    uv = camera.project(p, K_7SCENES)
    np.testing.assert_allclose(uv, [[585 * 0.15 + 320, 585 * -0.1 + 240]])


def test_scale_intrinsics_pixel_centres():
    # Half resolution: original pixels 0 and 1 (centres 0, 1) merge into new pixel 0, whose centre is at
    # original coordinate 0.5. The left image edge (-0.5) stays at -0.5 and the right edge W - 0.5 -> sW - 0.5.
    K = camera.intrinsics(585.0, 585.0, 320.0, 240.0)
    K2 = camera.scale_intrinsics(K, 0.5, 0.5)
    np.testing.assert_allclose(K2, [[292.5, 0, 159.75], [0, 292.5, 119.75], [0, 0, 1]])
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 3, 50)]
    for sx, sy in [(0.5, 0.5), (2.0, 3.0), (0.3, 0.7)]:
        Ks = camera.scale_intrinsics(K, sx, sy)
        uv, uv_s = camera.project(pts, K), camera.project(pts, Ks)
        # Edge coordinates (u + 0.5) scale linearly with the image.
        np.testing.assert_allclose(uv_s[:, 0] + 0.5, sx * (uv[:, 0] + 0.5), atol=1e-9)
        np.testing.assert_allclose(uv_s[:, 1] + 0.5, sy * (uv[:, 1] + 0.5), atol=1e-9)
    # The centre of new pixel 0 (at half resolution) is original coordinate 0.5.
    ray = np.array([[(0.5 - K[0, 2]) / K[0, 0], (0.5 - K[1, 2]) / K[1, 1], 1.0]])
    np.testing.assert_allclose(camera.project(ray, K2), [[0.0, 0.0]], atol=1e-12)
    assert K[0, 2] == 320.0  # input not modified


def test_validate_intrinsics_errors():
    camera.validate_intrinsics(K_7SCENES)
    with pytest.raises(FsI2PError, match="3x3"):
        camera.validate_intrinsics(np.eye(4))
    with pytest.raises(FsI2PError, match="NaN"):
        camera.validate_intrinsics(np.full((3, 3), np.nan))
    with pytest.raises(FsI2PError, match="focal"):
        camera.validate_intrinsics(camera.intrinsics(-1.0, 1.0, 0.0, 0.0))


def test_points_in_image():
    uv = np.array([[-0.6, 0.0], [-0.4, 0.0], [9.4, 4.4], [9.6, 0.0], [0.0, 4.6]])
    np.testing.assert_array_equal(camera.points_in_image(uv, height=5, width=10), [False, True, True, False, False])


def _random_transform(rng: np.random.Generator) -> np.ndarray:
    return se3.make_transform(se3.rodrigues(rng.normal(size=3), rng.uniform(0, np.pi)), rng.normal(size=3))


def test_se3_inverse_and_apply():
    rng = np.random.default_rng(3)
    for _ in range(5):
        T = _random_transform(rng)
        assert se3.is_rigid(T)
        np.testing.assert_allclose(T @ se3.inverse(T), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(se3.inverse(T) @ T, np.eye(4), atol=1e-12)
        p = rng.normal(size=(20, 3))
        q = se3.apply(T, p)
        homog = (T @ np.c_[p, np.ones(20)].T).T[:, :3]
        np.testing.assert_allclose(q, homog, atol=1e-12)
        np.testing.assert_allclose(se3.apply(se3.inverse(T), q), p, atol=1e-12)
    p32 = rng.normal(size=(4, 3)).astype(np.float32)
    assert se3.apply(T, p32).dtype == np.float32
    assert not se3.is_rigid(np.diag([2.0, 1.0, 1.0, 1.0]))


def test_rodrigues_and_rotation_angle():
    R = se3.rodrigues(np.array([0.0, 0.0, 2.0]), math.radians(90))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert se3.rotation_angle_deg(R) == pytest.approx(90.0)
    assert se3.rotation_angle_deg(np.eye(3)) == 0.0


def test_quaternion_to_matrix():
    h = math.sqrt(0.5)
    np.testing.assert_allclose(se3.quaternion_to_matrix(np.array([h, 0, 0, h])),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(se3.quaternion_to_matrix(np.array([1.0, 0, 0, 0])), np.eye(3))
    rng = np.random.default_rng(4)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, np.pi)
        q = np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis]
        R = se3.rodrigues(axis, angle)
        np.testing.assert_allclose(se3.quaternion_to_matrix(q), R, atol=1e-12)
        np.testing.assert_allclose(se3.quaternion_to_matrix(-3.0 * q), R, atol=1e-12)  # sign and norm free


def test_random_small_transform_bounds():
    rng = np.random.default_rng(5)
    bound = math.degrees(0.1 * math.pi / math.sqrt(3.0))
    assert bound == pytest.approx(10.392, abs=1e-3)
    transforms = [se3.random_small_transform(rng) for _ in range(2000)]
    angles = np.array([se3.rotation_angle_deg(T[:3, :3]) for T in transforms])
    assert angles.max() <= bound + 1e-9
    assert angles.max() > 0.98 * bound  # uniform angle: the bound is approached
    assert all(se3.is_rigid(T) for T in transforms)
    t = np.stack([T[:3, 3] for T in transforms])
    # Gaussian translation with sigma = 0.1 / sqrt(3) per axis.
    np.testing.assert_allclose(t.std(axis=0), 0.1 / math.sqrt(3.0), rtol=0.08)

"""Pose refinement with depth (``fsi2p.geometry.refine``, ``eval.depth_refinement``): a near-miss pose moves onto
the measured surfaces, a right one stays right, too little depth keeps the pose, and the inference path keeps the
PnP pose beside the refined one."""

from __future__ import annotations

import numpy as np
import pytest

from fsi2p.geometry import metrics as M
from fsi2p.geometry.refine import depth_points_and_normals, refine_with_depth
from fsi2p.geometry.se3 import make_transform, rodrigues

K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])


def room_view(h: int = 120, w: int = 160) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(depth (H, W), cloud (N, 3) in its own frame, T cloud -> camera): a corner of three walls seen obliquely."""
    centre, target = np.array([1.7, 1.5, 1.6]), np.array([0.4, 0.3, 0.5])  # inside the corner, looking into it
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(np.array([0.0, 0.0, 1.0]), z)
    x /= np.linalg.norm(x)
    c2w = np.stack([x, np.cross(z, x), z], axis=1)  # columns: the camera axes in the cloud frame
    T = make_transform(c2w.T, -c2w.T @ centre)
    rng = np.random.default_rng(0)
    walls = []
    for axis in range(3):  # planes x=0, y=0, z=0 of the cloud frame, 2 m squares
        p = rng.uniform(0.0, 2.0, (4000, 3))
        p[:, axis] = 0.0
        walls.append(p)
    cloud = np.concatenate(walls)
    # the depth: ray-cast the three planes of the cloud frame, seen through T
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((h, w))], -1)
    R, t = T[:3, :3], T[:3, 3]
    origin = -R.T @ t  # camera centre in the cloud frame
    dirs = rays @ R  # (R^T ray) per pixel
    depth = np.full((h, w), np.inf)
    for axis in range(3):
        s = -origin[axis] / dirs[..., axis]
        hit = origin + s[..., None] * dirs
        inside = (s > 0) & np.all((hit >= -1e-9) & (hit <= 2.0), axis=-1)
        depth = np.where(inside & (s < depth), s, depth)  # z of the ray (1, ., .) scaled by s is s
    depth[~np.isfinite(depth)] = 0.0
    return depth, cloud, T


def test_normals_of_a_plane_point_along_its_axis():
    depth = np.full((20, 30), 2.0)
    X, N, valid = depth_points_and_normals(depth, K)
    assert valid[1:-1, 1:-1].all() and not valid[0].any()
    np.testing.assert_allclose(np.abs(N[valid][:, 2]), 1.0, atol=1e-9)
    np.testing.assert_allclose(X[5, 7], [(7 - 79.5) * 2 / 200, (5 - 59.5) * 2 / 200, 2.0])


@pytest.mark.parametrize("angle_deg,shift", [(2.0, 0.06), (4.0, 0.10)])
def test_a_near_miss_is_moved_onto_the_measured_surfaces(angle_deg, shift):
    depth, cloud, T = room_view()
    off = make_transform(rodrigues(np.array([1.0, -0.5, 0.3]), np.deg2rad(angle_deg)), np.array([shift, -shift / 2, 0]))
    start = off @ T
    assert M.registration_rmse(start, T, cloud) > 0.05
    refined, paired = refine_with_depth(start, cloud, depth, K)
    assert paired > 500 and M.registration_rmse(refined, T, cloud) < 0.005
    assert M.depth_agreement(refined, cloud, depth, K, 0.02) > M.depth_agreement(start, cloud, depth, K, 0.02)


def test_a_right_pose_stays_and_too_little_depth_keeps_the_pose():
    depth, cloud, T = room_view()
    refined, _ = refine_with_depth(T, cloud, depth, K)
    assert M.registration_rmse(refined, T, cloud) < 1e-3
    sparse = np.zeros_like(depth)
    sparse[:5, :5] = depth[:5, :5]
    start = make_transform(np.eye(3), np.array([0.05, 0, 0])) @ T
    same, paired = refine_with_depth(start, cloud, sparse, K)
    assert paired == 0 and np.array_equal(same, start)


def test_the_inference_step_refines_only_when_asked_and_keeps_the_pnp_pose():
    from types import SimpleNamespace

    from fsi2p.engine.inference import refine
    from fsi2p.records import Registration

    depth, cloud, T = room_view()
    start = make_transform(rodrigues(np.array([0.0, 1.0, 0.0]), np.deg2rad(3)), np.array([0.05, 0.0, 0.02])) @ T
    reg = Registration(transform=start, inliers=np.ones(10, bool))
    on = SimpleNamespace(depth_refinement=True, inlier_radius=0.05)
    out = refine(reg, on, cloud=cloud, depth=depth, K=K)
    assert out is not reg and np.array_equal(out.pnp_transform, start) and "refine" in out.timings
    assert M.registration_rmse(out.transform, T, cloud) < 0.005 and out.num_inliers == 10
    assert refine(reg, SimpleNamespace(depth_refinement=False, inlier_radius=0.05), cloud=cloud, depth=depth,
                  K=K) is reg
    assert refine(reg, on, cloud=cloud, depth=None, K=K) is reg

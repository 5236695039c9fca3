"""Pose refinement with the image's depth: projective point-to-plane ICP of the cloud onto the depth map.

A PnP pose from learned matches is often a near miss (a few centimetres, a degree or two off: the matches' pixel
noise at 1/8-resolution patches). When the image's depth is known, the cloud seen through the pose should lie on
the measured surfaces; aligning it to them by ICP (Chen & Medioni 1991, point-to-plane; projective data
association as in KinectFusion, Newcombe et al. 2011) moves such a pose onto them. The learned matches give the
start ICP needs; ICP alone from the identity would not find the pose.

Each iteration transforms the cloud by the current pose, projects it into the depth map, pairs each point with the
back-projected pixel it falls on (kept when both are closer than a distance that shrinks over the iterations),
and solves the linearised point-to-plane problem for a small rigid update. Deterministic for a given seed.
"""

from __future__ import annotations

import numpy as np

DISTANCES = (0.2, 0.1, 0.05)  # metres: the pairing distance of the first, middle and last third of the iterations
ITERATIONS = 15
MAX_POINTS = 4000  # cloud points used (a seeded subset of larger clouds)
MIN_PAIRS = 50  # fewer paired points than this: the refinement stops and the pose is kept


def depth_points_and_normals(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(H, W, 3) back-projected points, (H, W, 3) unit normals from central differences, (H, W) bool where both are
    defined (the pixel and its four neighbours have depth)."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    z = np.asarray(depth, dtype=np.float64)
    X = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
    dx, dy = np.zeros_like(X), np.zeros_like(X)
    dx[:, 1:-1] = X[:, 2:] - X[:, :-2]
    dy[1:-1] = X[2:] - X[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1)
    valid = (z > 0) & (norm > 0)
    valid[1:-1, 1:-1] &= (z[:-2, 1:-1] > 0) & (z[2:, 1:-1] > 0) & (z[1:-1, :-2] > 0) & (z[1:-1, 2:] > 0)
    valid[[0, -1], :] = False
    valid[:, [0, -1]] = False
    return X, n / np.maximum(norm, 1e-12)[..., None], valid


def _pairs(T: np.ndarray, pts: np.ndarray, X: np.ndarray, N: np.ndarray, valid: np.ndarray, K: np.ndarray,
           max_distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p camera-frame cloud points, q depth points, n normals) of the projective pairs closer than the distance."""
    h, w = valid.shape
    cam = pts @ T[:3, :3].T + T[:3, 3]
    z = cam[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u = np.round(K[0, 0] * cam[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * cam[:, 1] / zs + K[1, 2]).astype(np.int64)
    idx = np.flatnonzero(front & (u >= 0) & (u < w) & (v >= 0) & (v < h))
    idx = idx[valid[v[idx], u[idx]]]
    p, q, n = cam[idx], X[v[idx], u[idx]], N[v[idx], u[idx]]
    near = np.linalg.norm(p - q, axis=1) < max_distance
    return p[near], q[near], n[near]


def _update(p: np.ndarray, q: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The (4, 4) rigid update minimising sum(((R p + t - q) . n)^2) to first order in the rotation."""
    A = np.concatenate([np.cross(p, n), n], axis=1)  # (P, 6): d residual / d (omega, t)
    b = -((p - q) * n).sum(axis=1)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    wx, wy, wz = x[:3]
    R = np.array([[1.0, -wz, wy], [wz, 1.0, -wx], [-wy, wx, 1.0]])
    U, _, Vt = np.linalg.svd(R)  # the nearest rotation to the linearised one
    dT = np.eye(4)
    dT[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    dT[:3, 3] = x[3:]
    return dT


def refine_with_depth(T: np.ndarray, cloud: np.ndarray, depth: np.ndarray, K: np.ndarray, *,
                      iterations: int = ITERATIONS, distances: tuple[float, ...] = DISTANCES,
                      max_points: int = MAX_POINTS, seed: int = 0) -> tuple[np.ndarray, int]:
    """Refine ``T`` (4, 4) cloud -> camera so that ``cloud`` (N, 3) lies on ``depth`` (H, W) metres (0 = invalid)
    seen with ``K`` (3, 3). Returns (refined T, points paired in the last iteration); ``T`` unchanged with 0 when
    fewer than :data:`MIN_PAIRS` points pair up."""
    T0 = np.asarray(T, dtype=np.float64)
    pts = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    if len(pts) > max_points:
        pts = pts[np.sort(np.random.default_rng(seed).choice(len(pts), max_points, replace=False))]
    K = np.asarray(K, dtype=np.float64)
    X, N, valid = depth_points_and_normals(np.asarray(depth, dtype=np.float64), K)
    T_cur, paired = T0.copy(), 0
    for k in range(iterations):
        p, q, n = _pairs(T_cur, pts, X, N, valid, K, distances[k * len(distances) // iterations])
        if len(p) < MIN_PAIRS:
            return T0, 0
        T_cur = _update(p, q, n) @ T_cur
        paired = len(p)
    return T_cur, paired

"""Fragment fusion (depth frames -> one voxel-averaged cloud) and image/cloud overlap.

A *fragment* is the cloud fused from consecutive depth frames of one sequence, expressed in the camera frame of its
reference frame (docs/data.md). The voxel grid is KPConv's (``floor(p / voxel)``; its origin ``floor(min / v) * v``
is a multiple of ``v``, so it is the same grid) and each voxel keeps the **mean** of its points, as the baseline's
``grid_subsample`` does. Fusion reduces each frame to per-voxel sums first, so memory stays at one frame.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from fsi2p.geometry.camera import back_project
from fsi2p.geometry.se3 import apply, inverse
from fsi2p.reference import DEPTH_LIMIT, MATCH_RADIUS_3D

# Voxel keys are packed into one int64: 21 bits per axis (±1,048,576 voxels, ±26 km at 2.5 cm).
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_KEY_MASK = (1 << _KEY_BITS) - 1

OVERLAP_RADIUS = MATCH_RADIUS_3D  # m, the baseline's 3D matching radius (r3d)
OVERLAP_STRIDE = 4  # pixel grid step used to sample the image's depth for the overlap
MAX_DEPTH = DEPTH_LIMIT  # m, the baseline's depth_limit


def _voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) points -> (N,) int64 packed voxel keys (sorting them sorts voxels by x, then y, then z)."""
    idx = np.floor(points.astype(np.float64) / voxel_size).astype(np.int64) + _KEY_OFFSET
    if idx.size and (idx.min() < 0 or idx.max() > _KEY_MASK):
        raise ValueError("cloud too large for the voxel grid (more than 1e6 voxels along an axis)")
    return (idx[:, 0] << (2 * _KEY_BITS)) | (idx[:, 1] << _KEY_BITS) | idx[:, 2]


def _reduce(keys: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Merge rows with equal keys: (N,), (N, 3) float64, (N,) -> unique sorted keys, summed sums and counts."""
    uniq, inv = np.unique(keys, return_inverse=True)
    inv = inv.reshape(-1)
    out = np.zeros((uniq.size, 3), dtype=np.float64)
    for d in range(3):
        out[:, d] = np.bincount(inv, weights=sums[:, d], minlength=uniq.size)
    return uniq, out, np.bincount(inv, weights=counts, minlength=uniq.size)


class VoxelAccumulator:
    """Running per-voxel means over batches of points; the result does not depend on how points are batched
    (up to float64 rounding) and comes out sorted by voxel key, so it is deterministic."""

    def __init__(self, voxel_size: float) -> None:
        if not voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, points: np.ndarray) -> None:
        """Add (N, 3) points (any float dtype)."""
        if len(points) == 0:
            return
        pts = np.asarray(points, dtype=np.float64)
        self._parts.append(_reduce(_voxel_keys(pts, self.voxel_size), pts, np.ones(len(pts))))
        if len(self._parts) >= 8:  # keep memory bounded on long fragments
            self._parts = [self._merged()]

    def _merged(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self._parts:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0)
        if len(self._parts) == 1:
            return self._parts[0]
        keys, sums, counts = (np.concatenate(x) for x in zip(*self._parts))
        return _reduce(keys, sums, counts)

    def result(self) -> np.ndarray:
        """(M, 3) float32 voxel means, sorted by voxel."""
        _, sums, counts = self._merged()
        return (sums / counts[:, None]).astype(np.float32)


def voxel_downsample_mean(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) -> (M, 3) float32: the mean of the points in each occupied voxel, sorted by voxel (fast path)."""
    acc = VoxelAccumulator(voxel_size)
    acc.add(points)
    return acc.result()


def voxel_downsample_mean_reference(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Plain-Python oracle of :func:`voxel_downsample_mean` (dict of voxel -> points; slow)."""
    cells: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in np.asarray(points, dtype=np.float64):
        key = tuple(int(np.floor(c / voxel_size)) for c in p)
        cells.setdefault(key, []).append(p)  # type: ignore[arg-type]
    keys = sorted(cells)
    return np.array([np.mean(cells[k], axis=0) for k in keys], dtype=np.float32).reshape(-1, 3)


def fuse_fragment(depths: Sequence[np.ndarray], poses: Sequence[np.ndarray], K: np.ndarray,
                  reference_pose: np.ndarray, voxel_size: float, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """Fuse depth frames into one cloud in the reference camera's frame.

    depths: F arrays (H, W) float32 metres (0 = invalid); poses: F (4, 4) camera->world; K: (3, 3);
    reference_pose: (4, 4) camera->world of the fragment's frame. Pixels deeper than ``max_depth`` are dropped.
    Returns (M, 3) float32 voxel means.
    """
    world_to_ref = inverse(np.asarray(reference_pose, dtype=np.float64))
    acc = VoxelAccumulator(voxel_size)
    for depth, pose in zip(depths, poses):
        pts, valid = back_project(depth, K, depth_limit=max_depth)
        T = world_to_ref @ np.asarray(pose, dtype=np.float64)
        # float64 for the move so the voxel keys match the reference exactly
        acc.add(pts[valid].astype(np.float64) @ T[:3, :3].T + T[:3, 3])
    return acc.result()


def sample_image_points(depth: np.ndarray, K: np.ndarray, stride: int = OVERLAP_STRIDE,
                        max_depth: float = MAX_DEPTH) -> np.ndarray:
    """Back-project the valid pixels (0 < z <= max_depth) with u % stride == 0 and v % stride == 0.

    depth: (H, W) metres. Returns (S, 3) float64 camera-frame points.
    """
    pts, valid = back_project(depth, K, depth_limit=max_depth)
    pts, valid = pts[::stride, ::stride], valid[::stride, ::stride]
    return pts[valid].astype(np.float64)


def overlap_upper_bound(image_points_in_cloud: np.ndarray, cloud_min: np.ndarray, cloud_max: np.ndarray,
                        radius: float) -> float:
    """Fraction of (S, 3) points inside the cloud's bounding box grown by ``radius``: an upper bound on
    :func:`image_cloud_overlap`, cheap enough to skip most non-overlapping pairs."""
    if len(image_points_in_cloud) == 0:
        return 0.0
    inside = np.all((image_points_in_cloud >= cloud_min - radius) & (image_points_in_cloud <= cloud_max + radius),
                    axis=1)
    return float(inside.mean())


def image_cloud_overlap(image_points: np.ndarray, cloud_to_image: np.ndarray, cloud_tree: cKDTree,
                        radius: float = OVERLAP_RADIUS, prune_below: float | None = None) -> float:
    """Overlap of an image with a cloud (docs/data.md, "Overlap").

    image_points: (S, 3) camera-frame points sampled from the image's depth (:func:`sample_image_points`);
    cloud_to_image: (4, 4); cloud_tree: KD-tree of the (N, 3) cloud in its own frame. Returns the fraction of the
    image points that have a cloud point within ``radius`` (0 when the image has no valid depth). With
    ``prune_below`` set, pairs whose bounding-box bound is below it return that bound instead (still below).
    """
    if len(image_points) == 0 or cloud_tree.n == 0:
        return 0.0
    pts = apply(inverse(np.asarray(cloud_to_image, dtype=np.float64)), image_points)
    if prune_below is not None:
        bound = overlap_upper_bound(pts, cloud_tree.mins, cloud_tree.maxes, radius)
        if bound < prune_below:
            return bound
    dist, _ = cloud_tree.query(pts, k=1, distance_upper_bound=radius)
    return float(np.count_nonzero(dist <= radius) / len(pts))


def image_cloud_overlap_reference(image_points: np.ndarray, cloud_to_image: np.ndarray, cloud: np.ndarray,
                                  radius: float = OVERLAP_RADIUS) -> float:
    """Brute-force oracle of :func:`image_cloud_overlap` (all pairwise distances; toy sizes only)."""
    if len(image_points) == 0 or len(cloud) == 0:
        return 0.0
    pts = apply(inverse(np.asarray(cloud_to_image, dtype=np.float64)), image_points)
    d2 = ((pts[:, None, :] - np.asarray(cloud, dtype=np.float64)[None, :, :]) ** 2).sum(-1)
    return float(np.mean(d2.min(axis=1) <= radius * radius))

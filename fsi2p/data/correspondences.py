"""Ground-truth pixel <-> point correspondences from a depth map and the true pose.

2D3D-MATR's ``get_2d3d_correspondences_mutual`` (reference §1.3 step 7), vectorised with two KD-trees:
back-project the valid pixels, move the cloud into the camera frame, keep MUTUAL 3D nearest neighbours closer than
``r3d`` whose pixel is within ``r2d`` of the point's projection.

Differences from the reference code (deliberate, both tiny):
- the back-projection is exact (the reference's numpy version uses ``v = idx / W`` with true division, shifting y by
  up to 1 px); ours comes from :func:`fsi2p.geometry.camera.back_project`;
- the projection is truncated to int like the reference's ``render`` (``astype(int)``, i.e. floor for pixels inside the
  image), so the 2D test is ``|| (u, v) - trunc(project(p)) || < r2d``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from fsi2p.geometry.camera import back_project, project
from fsi2p.geometry.se3 import apply
from fsi2p.reference import DEPTH_LIMIT, MATCH_RADIUS_2D, MATCH_RADIUS_3D


def gt_correspondences(depth: np.ndarray, cloud: np.ndarray, K: np.ndarray, T: np.ndarray,
                       r2d: float = MATCH_RADIUS_2D, r3d: float = MATCH_RADIUS_3D,
                       depth_limit: float = DEPTH_LIMIT) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-nearest GT correspondences.

    depth: (H, W) metres (0 = invalid; > depth_limit ignored). cloud: (N, 3) in its own frame. K: (3, 3) for depth's
    resolution. T: (4, 4) cloud -> camera. Returns pixels (C, 2) int64 (u, v) and indices (C,) int64 into ``cloud``,
    ordered by flat pixel index v * W + u; each pixel and each point appears at most once.
    """
    depth = np.asarray(depth, dtype=np.float32)
    cloud = np.asarray(cloud)
    if depth.ndim != 2 or cloud.ndim != 2 or cloud.shape[1] != 3:
        raise ValueError(f"depth must be (H, W) and cloud (N, 3), got {depth.shape} and {cloud.shape}")
    empty = (np.zeros((0, 2), dtype=np.int64), np.zeros((0,), dtype=np.int64))
    cam, valid = back_project(depth, K, depth_limit=depth_limit)
    vv, uu = np.nonzero(valid)  # row-major, so results come out sorted by flat index
    if len(vv) == 0 or len(cloud) == 0:
        return empty
    img_pts = cam[vv, uu].astype(np.float64)
    pts = apply(np.asarray(T, dtype=np.float64), cloud.astype(np.float64))

    # Pixels farther than r3d from the cloud's bounding box can be nobody's neighbour within r3d: dropping them first
    # shrinks the big tree and changes no result.
    lo, hi = pts.min(axis=0) - r3d, pts.max(axis=0) + r3d
    near = np.ones(len(img_pts), dtype=bool)
    for c in range(3):  # per column: ~4x faster than np.all over an (M, 3) mask
        near &= (img_pts[:, c] >= lo[c]) & (img_pts[:, c] <= hi[c])
    pix_ids = np.flatnonzero(near)
    if len(pix_ids) == 0:
        return empty
    # sliding-midpoint, non-compact tree: builds ~2.5x faster on 300k pixels than scipy's default; same answers
    img_tree = cKDTree(img_pts[pix_ids], balanced_tree=False, compact_nodes=False)
    # point -> nearest pixel, only within r3d (a farther pair fails the 3D test anyway)
    dist, nearest_pix = img_tree.query(pts, k=1, distance_upper_bound=r3d, workers=-1)
    cand = np.flatnonzero(nearest_pix < len(pix_ids))
    if len(cand) == 0:
        return empty
    cand_pix = nearest_pix[cand]
    # pixel -> nearest point, only for the candidate pixels; mutual when it points back
    _, back = cKDTree(pts, balanced_tree=False).query(img_pts[pix_ids[cand_pix]], k=1, workers=-1)
    mutual = back == cand
    idx = cand[mutual]
    pix = pix_ids[cand_pix[mutual]]
    keep = dist[idx] < r3d

    proj = np.trunc(project(pts[idx], K)).astype(np.int64)
    pixels = np.stack([uu[pix], vv[pix]], axis=1).astype(np.int64)
    keep &= np.linalg.norm((pixels - proj).astype(np.float64), axis=1) < r2d
    order = np.argsort(pix[keep], kind="stable")
    return pixels[keep][order], idx[keep][order].astype(np.int64)


def gt_correspondences_ref(depth: np.ndarray, cloud: np.ndarray, K: np.ndarray, T: np.ndarray,
                           r2d: float = MATCH_RADIUS_2D, r3d: float = MATCH_RADIUS_3D,
                           depth_limit: float = DEPTH_LIMIT) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force reference of :func:`gt_correspondences` (full distance matrix; toy sizes only)."""
    cam, valid = back_project(np.asarray(depth, dtype=np.float32), K, depth_limit=depth_limit)
    vv, uu = np.nonzero(valid)
    img_pts = cam[vv, uu].astype(np.float64)
    pts = apply(np.asarray(T, dtype=np.float64), np.asarray(cloud, dtype=np.float64))
    if len(img_pts) == 0 or len(pts) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros((0,), dtype=np.int64)
    d = np.sqrt(((img_pts[:, None, :] - pts[None, :, :]) ** 2).sum(-1))  # (M, N)
    nn_pt = d.argmin(axis=1)
    nn_px = d.argmin(axis=0)
    out_pix, out_idx = [], []
    for i, j in enumerate(nn_pt):
        if nn_px[j] != i or d[i, j] >= r3d:
            continue
        proj = np.trunc(project(pts[j:j + 1], K)[0]).astype(np.int64)
        if np.hypot(uu[i] - proj[0], vv[i] - proj[1]) < r2d:
            out_pix.append((uu[i], vv[i]))
            out_idx.append(j)
    return np.array(out_pix, dtype=np.int64).reshape(-1, 2), np.array(out_idx, dtype=np.int64)

"""Image/point patches and their ground-truth overlap, as in 2D3D-MATR.

Conventions (docs/conventions.md): pixels are ``(u, v)`` = (column, row), flat pixel index ``v * W + u``, depth in
metres, ``transform`` maps cloud -> camera. All functions are device-agnostic (everything follows the inputs) and
run without gradients where they compute ground truth or indices.

Every fast path here has a plain reference beside it (``*_ref``) that the tests compare against.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import pixel_grid  # noqa: F401 - the patch code's pixel coordinates
from fsi2p.models.layers import DEFAULT_MAX_ELEMENTS
from fsi2p.reference import MATCH_RADIUS_2D, MATCH_RADIUS_3D

# Default number of elements one chunk of a dense distance tensor may hold (~64 MiB in float32).


# ---------------------------------------------------------------------------------------------------------------------
# Camera (torch)
# ---------------------------------------------------------------------------------------------------------------------


def _as_tensor_like(K, ref: Tensor) -> Tensor:
    """K (3, 3) (array or tensor) as a tensor with ref's dtype and device."""
    return torch.as_tensor(K, dtype=ref.dtype if ref.is_floating_point() else torch.float32, device=ref.device)


def render(points: Tensor, K, eps: float = 1e-8) -> Tensor:
    """Project camera-frame points to float pixels (2D3D-MATR's ``render(..., rounding=False)``).

    Args:
        points: (N, 3) camera frame (apply ``transform`` first).
        K: (3, 3) intrinsics.
        eps: z is clamped to at least this (points behind the camera give garbage, as in the reference).

    Returns:
        (N, 2) float ``(u, v)``.
    """
    K = _as_tensor_like(K, points)
    z = points[..., 2].clamp(min=eps)
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    return torch.stack([u, v], dim=-1)


def apply_transform(points: Tensor, transform) -> Tensor:
    """(..., 3) points mapped by a (4, 4) rigid transform: ``R p + t``."""
    T = _as_tensor_like(transform, points)
    return points @ T[:3, :3].T + T[:3, 3]


# ---------------------------------------------------------------------------------------------------------------------
# Point patches (§3.5)
# ---------------------------------------------------------------------------------------------------------------------


def _chunked_nearest(points: Tensor, nodes: Tensor, max_elements: int) -> tuple[Tensor, Tensor]:
    """For each point its nearest node: (N,) long index (first on ties) and (N,) squared distance.

    Distances are exact differences (not the |a|^2 - 2ab + |b|^2 expansion) so the brute-force reference agrees bit
    for bit; the chunk keeps the (chunk, M, 3) temporary bounded.
    """
    n, m = points.shape[0], nodes.shape[0]
    chunk = max(1, max_elements // max(1, 3 * m))
    idx = torch.empty(n, dtype=torch.long, device=points.device)
    sq = torch.empty(n, dtype=points.dtype, device=points.device)
    for s in range(0, n, chunk):
        d2 = ((points[s : s + chunk, None, :] - nodes[None, :, :]) ** 2).sum(-1)  # (c, M)
        sq[s : s + chunk], idx[s : s + chunk] = d2.min(dim=1)
    return idx, sq


@torch.no_grad()
def point_to_node_partition(
    points: Tensor,
    nodes: Tensor,
    point_limit: int | None = 128,
    min_node_size: int = 5,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[Tensor, Tensor, Tensor]:
    """Partition points among their nearest nodes (2D3D-MATR / GeoTransformer point patches).

    Each point goes to its nearest node (ties: lowest node index). Each node keeps up to
    ``K = min(largest node size, point_limit)`` of its own points, nearest first (ties: lowest point index).
    Instead of the reference's dense (M, N) matrix + top-k, this sorts the points by (node, distance), which gives
    the same patches with O(N) memory beyond a chunked nearest-node search.

    Args:
        points: (N, 3) fine points.
        nodes: (M, 3) coarse nodes.
        point_limit: the cap on K (None = no cap).
        min_node_size: a node is valid when it has MORE than this many points (the reference's ``> 5``).
        max_elements: chunk size of the nearest-node search, in elements of the (chunk, M, 3) temporary.

    Returns:
        node_knn_indices: (M, K) long point indices, padded with N.
        node_knn_masks: (M, K) bool, True where a real point sits.
        node_masks: (M,) bool, node nonempty and its size > min_node_size.
    """
    n, m = points.shape[0], nodes.shape[0]
    if n == 0 or m == 0:
        raise FsI2PError(f"point_to_node_partition needs points and nodes, got {n} points and {m} nodes")
    point_to_node, sq = _chunked_nearest(points, nodes, max_elements)
    sizes = torch.bincount(point_to_node, minlength=m)  # (M,)
    k = int(sizes.max().item())
    if point_limit is not None:
        k = min(k, int(point_limit))
    # Two stable sorts = lexicographic order by (node, distance, point index).
    _, by_dist = torch.sort(sq, stable=True)
    _, by_node = torch.sort(point_to_node[by_dist], stable=True)
    perm = by_dist[by_node]  # (N,) points grouped by node, nearest first
    sorted_nodes = point_to_node[perm]
    starts = torch.cumsum(sizes, 0) - sizes  # (M,) first slot of each node in perm
    rank = torch.arange(n, device=points.device) - starts[sorted_nodes]
    keep = rank < k
    node_knn_indices = torch.full((m, k), n, dtype=torch.long, device=points.device)
    node_knn_indices[sorted_nodes[keep], rank[keep]] = perm[keep]
    node_knn_masks = node_knn_indices < n
    node_masks = (sizes > 0) & (sizes > min_node_size)
    return node_knn_indices, node_knn_masks, node_masks


@torch.no_grad()
def point_to_node_partition_ref(
    points: Tensor, nodes: Tensor, point_limit: int | None = 128, min_node_size: int = 5
) -> tuple[Tensor, Tensor, Tensor]:
    """Plain reference of :func:`point_to_node_partition`: dense distances and a Python loop over nodes."""
    n, m = points.shape[0], nodes.shape[0]
    d2 = ((nodes[:, None, :] - points[None, :, :]) ** 2).sum(-1)  # (M, N)
    owner = d2.argmin(dim=0)  # (N,)
    members = [[j for j in range(n) if int(owner[j]) == i] for i in range(m)]
    k = max(len(mem) for mem in members)
    if point_limit is not None:
        k = min(k, point_limit)
    idx = torch.full((m, k), n, dtype=torch.long)
    for i, mem in enumerate(members):
        mem = sorted(mem, key=lambda j: (float(d2[i, j]), j))[:k]
        idx[i, : len(mem)] = torch.tensor(mem, dtype=torch.long)
    sizes = torch.tensor([len(mem) for mem in members])
    idx = idx.to(points.device)
    return idx, idx < n, ((sizes > 0) & (sizes > min_node_size)).to(points.device)


# ---------------------------------------------------------------------------------------------------------------------
# Image patches (§3.5)
# ---------------------------------------------------------------------------------------------------------------------


def patchify(height: int, width: int, grid_h: int, grid_w: int, stride: int = 2, device=None) -> Tensor:
    """Flat pixel indices of a grid of image patches (as in 2D3D-MATR).

    The image is cut into ``grid_h x grid_w`` patches of ``(height/grid_h) x (width/grid_w)`` pixels; each patch keeps
    every ``stride``-th pixel in both directions starting at its top-left pixel, in row-major order. Patches are in
    row-major order over the grid. 480x640 with stride 2 gives 100 / 400 / 1600 pixels per patch for grids
    24x32 / 12x16 / 6x8.

    Returns:
        (grid_h * grid_w, P) long flat indices ``v * width + u``, P = ceil(ph/stride) * ceil(pw/stride).
    """
    if grid_h <= 0 or grid_w <= 0 or stride <= 0:
        raise FsI2PError(f"patch grid {grid_h}x{grid_w} and stride {stride} must be positive")
    if height % grid_h != 0 or width % grid_w != 0:
        raise FsI2PError(
            f"image size {height}x{width} (HxW) is not divisible by the patch grid {grid_h}x{grid_w}; "
            f"the height must be a multiple of {grid_h} and the width of {grid_w}"
        )
    ph, pw = height // grid_h, width // grid_w
    rows = torch.arange(0, ph, stride, device=device)  # offsets inside a patch
    cols = torch.arange(0, pw, stride, device=device)
    v = torch.arange(grid_h, device=device)[:, None] * ph + rows[None, :]  # (gh, r)
    u = torch.arange(grid_w, device=device)[:, None] * pw + cols[None, :]  # (gw, c)
    flat = v[:, None, :, None] * width + u[None, :, None, :]  # (gh, gw, r, c)
    return flat.reshape(grid_h * grid_w, -1)


def gather_image_patches(
    img_points: Tensor, img_pixels: Tensor, img_masks: Tensor, patch_indices: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Points, pixels and depth masks of image patches.

    Args:
        img_points: (H*W, 3) or (H, W, 3) back-projected points (0 where invalid).
        img_pixels: (H*W, 2) or (H, W, 2) float (u, v).
        img_masks: (H*W,) or (H, W) depth validity.
        patch_indices: (M, Ki) flat indices from :func:`patchify`.

    Returns:
        points (M, Ki, 3), pixels (M, Ki, 2), masks (M, Ki), node_masks (M,) = any valid pixel.
    """
    pts = img_points.reshape(-1, 3)[patch_indices]
    pix = img_pixels.reshape(-1, 2)[patch_indices]
    msk = img_masks.reshape(-1)[patch_indices]
    return pts, pix, msk, msk.any(dim=1)


# ---------------------------------------------------------------------------------------------------------------------
# Coarse ground truth: bilateral overlap (§3.6)
# ---------------------------------------------------------------------------------------------------------------------


def _centres_and_radii(points: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    """Masked mean (the reference's eps 1e-6 in the count) and max masked distance to it: (M, 3), (M,)."""
    w = masks.to(points.dtype).unsqueeze(-1)
    safe = torch.where(masks.unsqueeze(-1), points, torch.zeros_like(points))  # padding may be 1e10 / inf / nan
    centres = (safe * w).sum(1) / (w.sum(1) + 1e-6)
    d = torch.linalg.norm(safe - centres.unsqueeze(1), dim=-1)
    d = torch.where(masks, d, torch.zeros_like(d))
    return centres, d.max(dim=1).values if d.shape[1] > 0 else d.new_zeros(d.shape[0])


def _pixel_boxes(pixels: Tensor, masks: Tensor) -> tuple[Tensor, Tensor]:
    """Per-patch (u, v) bounding box of the masked entries: lo (M, 2), hi (M, 2); empty patches get lo > hi."""
    m = masks.unsqueeze(-1)
    lo = torch.where(m, pixels, torch.full_like(pixels, float("inf"))).amin(1)
    hi = torch.where(m, pixels, torch.full_like(pixels, float("-inf"))).amax(1)
    return lo, hi


def _candidate_pairs(
    img_points, img_pixels, img_masks, pcd_points, pcd_pixels, pcd_masks, img_node_masks, pcd_node_masks, r3d, r2d
) -> tuple[Tensor, Tensor, Tensor]:
    """Patch pairs that can overlap: (B,) img index, (B,) pcd index (row-major), pcd centres.

    Two exact tests: the enclosing spheres come within r3d, and the pixel boxes of the depth-valid pixels and
    of the real points' projections come within r2d on both axes. Every overlap test in
    :func:`node_correspondences` pairs a valid pixel with a real point's projection closer than r2d, so a pair
    failing either test has both ratios 0. The box test drops many of the big patches' loose sphere candidates
    (the whole ground truth is 2.9x faster on synthetic-benchmark pairs at cpu-small, identical result).
    """
    ci, ri = _centres_and_radii(img_points, img_masks)
    cp, rp = _centres_and_radii(pcd_points, pcd_masks)
    dist = torch.linalg.norm(ci[:, None, :] - cp[None, :, :], dim=-1)  # (M, N)
    inter = (ri[:, None] + rp[None, :] + r3d - dist) > 0
    inter &= img_node_masks[:, None] & pcd_node_masks[None, :]
    lo_i, hi_i = _pixel_boxes(img_pixels, img_masks)
    lo_p, hi_p = _pixel_boxes(pcd_pixels, pcd_masks)
    gap = torch.maximum(lo_i[:, None] - hi_p[None], lo_p[None] - hi_i[:, None])  # (M, N, 2); NaN keeps the pair
    inter &= ~(gap >= r2d).any(-1)
    ii, jj = torch.nonzero(inter, as_tuple=True)
    return ii, jj, cp


@torch.no_grad()
def node_correspondences(
    img_points: Tensor,
    img_pixels: Tensor,
    img_masks: Tensor,
    pcd_points: Tensor,
    pcd_pixels: Tensor,
    pcd_masks: Tensor,
    img_node_masks: Tensor,
    pcd_node_masks: Tensor,
    r3d: float = MATCH_RADIUS_3D,
    r2d: float = MATCH_RADIUS_2D,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Ground-truth patch correspondences by bilateral overlap, for one image level (as in 2D3D-MATR).

    Candidate pairs (i, j): valid nodes whose enclosing spheres (masked mean centre, max masked distance radius)
    satisfy ``|c_i - c_j| < rad_i + rad_j + r3d`` and whose pixel boxes come within ``r2d`` (both exact
    prunings, see :func:`_candidate_pairs`). For each candidate:

    - image side: each pixel point's 3D nearest neighbour among the patch's point entries; the pixel overlaps when
      ``d3 < r3d``, ``|pixel - pcd_pixel(NN)| < r2d``, the NN is a real point and the pixel has depth;
      ``ratio_img = #overlapping / #valid pixels``.
    - point side: each point's 3D nearest neighbour among ALL the image patch's entries (pixels without depth sit at
      their given position, (0, 0, 0) from :func:`back_project`, and count as NN candidates, as in the reference),
      then the same tests; ``ratio_pcd = #overlapping / #valid points``.

    Pairs with both ratios > 0 are returned in row-major (img, pcd) order. The padded point entries are never used
    as nearest neighbours (the reference's 1e10 padding has the same effect), so any padding value is fine.
    Distances use a centred ``|a|^2 + |b|^2 - 2ab`` batched product, chunked over candidates so at most about
    ``max_elements`` distances live at once.

    Args:
        img_points: (M, Ki, 3) camera frame; img_pixels: (M, Ki, 2) (u, v); img_masks: (M, Ki) depth valid.
        pcd_points: (N, Kc, 3) CAMERA frame; pcd_pixels: (N, Kc, 2) float projections; pcd_masks: (N, Kc).
        img_node_masks: (M,) bool; pcd_node_masks: (N,) bool.
        r3d: 3D radius in metres; r2d: 2D radius in pixels.

    Returns:
        img_idx (C,), pcd_idx (C,) long; ratio_img (C,), ratio_pcd (C,) in the points' dtype.
    """
    dev, dtype = img_points.device, img_points.dtype
    ii, jj, pcd_centres = _candidate_pairs(
        img_points, img_pixels, img_masks, pcd_points, pcd_pixels, pcd_masks, img_node_masks, pcd_node_masks, r3d, r2d
    )
    num_cand = ii.shape[0]
    ki, kc = img_points.shape[1], pcd_points.shape[1]
    ratio_img = torch.zeros(num_cand, dtype=dtype, device=dev)
    ratio_pcd = torch.zeros(num_cand, dtype=dtype, device=dev)
    chunk = max(1, max_elements // max(1, ki * kc))
    for s in range(0, num_cand, chunk):
        ci, cj = ii[s : s + chunk], jj[s : s + chunk]
        centre = pcd_centres[cj].unsqueeze(1)  # (B, 1, 3): centring keeps the expansion accurate in float32
        pm = pcd_masks[cj]  # (B, Kc)
        im = img_masks[ci]  # (B, Ki)
        a = img_points[ci] - centre  # (B, Ki, 3)
        b = torch.where(pm.unsqueeze(-1), pcd_points[cj] - centre, torch.zeros_like(centre))  # (B, Kc, 3)
        # padded point entries get |b|^2 = inf: never anyone's nearest neighbour (the reference's 1e10 padding)
        b2 = torch.where(pm, (b * b).sum(-1), torch.full_like(pm, float("inf"), dtype=dtype))
        d2 = ((a * a).sum(-1).unsqueeze(2) + b2.unsqueeze(1)).baddbmm_(a, b.transpose(1, 2), alpha=-2.0)
        d2 = d2.clamp_(min=0.0)  # (B, Ki, Kc)
        pix_i, pix_p = img_pixels[ci], pcd_pixels[cj]

        # image side: NN among the real points only
        d_img, j_img = d2.min(dim=2)  # (B, Ki)
        nn_pix = torch.gather(pix_p, 1, j_img.unsqueeze(-1).expand(-1, -1, 2))
        nn_ok = torch.gather(pm, 1, j_img)
        ov_img = (d_img.sqrt() < r3d) & (torch.linalg.norm(pix_i - nn_pix, dim=-1) < r2d) & nn_ok & im

        # point side: NN among all image entries, invalid ones included (then rejected by their mask)
        d_pcd, i_pcd = d2.min(dim=1)  # (B, Kc)
        nn_pix = torch.gather(pix_i, 1, i_pcd.unsqueeze(-1).expand(-1, -1, 2))
        nn_ok = torch.gather(im, 1, i_pcd)
        pix_p_safe = torch.where(pm.unsqueeze(-1), pix_p, torch.zeros_like(pix_p))
        ov_pcd = (d_pcd.sqrt() < r3d) & (torch.linalg.norm(pix_p_safe - nn_pix, dim=-1) < r2d) & nn_ok & pm

        ratio_img[s : s + chunk] = ov_img.sum(1).to(dtype) / im.sum(1).to(dtype)
        ratio_pcd[s : s + chunk] = ov_pcd.sum(1).to(dtype) / pm.sum(1).to(dtype)
    keep = (ratio_img > 0) & (ratio_pcd > 0)
    return ii[keep], jj[keep], ratio_img[keep], ratio_pcd[keep]


@torch.no_grad()
def node_correspondences_ref(
    img_points: Tensor,
    img_pixels: Tensor,
    img_masks: Tensor,
    pcd_points: Tensor,
    pcd_pixels: Tensor,
    pcd_masks: Tensor,
    img_node_masks: Tensor,
    pcd_node_masks: Tensor,
    r3d: float = MATCH_RADIUS_3D,
    r2d: float = MATCH_RADIUS_2D,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Plain reference of :func:`node_correspondences`: a loop over all patch pairs with explicit differences."""
    m, n = img_points.shape[0], pcd_points.shape[0]
    out_i, out_j, out_ri, out_rp = [], [], [], []
    for i in range(m):
        if not bool(img_node_masks[i]):
            continue
        vi = img_masks[i]
        pi_all = img_points[i]  # all entries, invalid ones included (reference behaviour)
        ci = pi_all[vi].sum(0) / (vi.sum() + 1e-6)
        rad_i = torch.linalg.norm(pi_all[vi] - ci, dim=-1).max()
        for j in range(n):
            if not bool(pcd_node_masks[j]):
                continue
            vj = pcd_masks[j]
            pj = pcd_points[j][vj]  # real points only
            xj = pcd_pixels[j][vj]
            cj = pj.sum(0) / (vj.sum() + 1e-6)
            rad_j = torch.linalg.norm(pj - cj, dim=-1).max()
            if not bool(rad_i + rad_j + r3d - torch.linalg.norm(ci - cj) > 0):
                continue
            # image side
            count_i = 0
            for a in range(pi_all.shape[0]):
                if not bool(vi[a]):
                    continue
                d = torch.linalg.norm(pj - pi_all[a], dim=-1)
                b = int(d.argmin())
                if bool(d[b] < r3d) and bool(torch.linalg.norm(img_pixels[i][a] - xj[b]) < r2d):
                    count_i += 1
            # point side
            count_p = 0
            for b in range(pj.shape[0]):
                d = torch.linalg.norm(pi_all - pj[b], dim=-1)
                a = int(d.argmin())
                if bool(vi[a]) and bool(d[a] < r3d) and bool(torch.linalg.norm(xj[b] - img_pixels[i][a]) < r2d):
                    count_p += 1
            if count_i > 0 and count_p > 0:
                out_i.append(i)
                out_j.append(j)
                out_ri.append(count_i / int(vi.sum()))
                out_rp.append(count_p / int(vj.sum()))
    dev, dtype = img_points.device, img_points.dtype
    return (
        torch.tensor(out_i, dtype=torch.long, device=dev),
        torch.tensor(out_j, dtype=torch.long, device=dev),
        torch.tensor(out_ri, dtype=dtype, device=dev),
        torch.tensor(out_rp, dtype=dtype, device=dev),
    )

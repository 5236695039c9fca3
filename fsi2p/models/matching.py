"""Coarse (patch) and fine (pixel-point) matching of 2D3D-MATR.

Pure torch, device follows the inputs. Index conventions: image pixels are flat indices ``v * W + u``; point patches
are padded with index N (the number of points) and carry masks.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fsi2p.models.layers import DEFAULT_MAX_ELEMENTS, pad_rows, unit_distance



# ---------------------------------------------------------------------------------------------------------------------
# Mutual top-k selection
# ---------------------------------------------------------------------------------------------------------------------


def _topk_mask(scores: Tensor, k: int, dim: int, largest: bool) -> Tensor:
    """Bool mask of the top-k entries along ``dim`` (k clamped to the size of that dim)."""
    size = scores.shape[dim]
    mask = torch.zeros_like(scores, dtype=torch.bool)
    k = min(k, size)
    if k <= 0:
        return mask
    idx = scores.topk(k=k, dim=dim, largest=largest).indices
    return mask.scatter_(dim, idx, True)


def _select_mask(
    scores: Tensor,
    k: int,
    largest: bool,
    threshold: float | None,
    mutual: bool,
    row_masks: Tensor | None,
    col_masks: Tensor | None,
) -> Tensor:
    """Selection mask of (..., M, N) scores, the reference's ``batch_mutual_topk_select`` semantics.

    NB (as the reference): masks do not take part in the top-k; masked rows/cols still compete for the k slots and
    are removed afterwards. To exclude entries from the competition, index them out first (coarse matching does).
    """
    row_sel = _topk_mask(scores, k, dim=-1, largest=largest)  # top-k of each row
    col_sel = _topk_mask(scores, k, dim=-2, largest=largest)  # top-k of each column
    sel = row_sel & col_sel if mutual else row_sel | col_sel
    if threshold is not None:
        sel &= scores > threshold if largest else scores < threshold
    if row_masks is not None:
        sel &= row_masks.unsqueeze(-1)
    if col_masks is not None:
        sel &= col_masks.unsqueeze(-2)
    return sel


def mutual_topk_select(
    scores: Tensor,
    k: int,
    largest: bool = True,
    threshold: float | None = None,
    mutual: bool = True,
    row_masks: Tensor | None = None,
    col_masks: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Entries in the top-k of their row AND (``mutual``) / OR their column (vision3d ``mutual_topk_select``).

    Args:
        scores: (M, N).
        k: top-k on both sides (clamped to the dimension; the reference would raise).
        largest: True = larger is better; threshold keeps ``> thr`` (largest) or ``< thr`` (smallest), strict.
        row_masks: (M,) bool, col_masks: (N,) bool: AND-ed AFTER the top-k (reference semantics).

    Returns:
        row_idx (C,), col_idx (C,) long, in row-major order.
    """
    sel = _select_mask(scores, k, largest, threshold, mutual, row_masks, col_masks)
    rows, cols = torch.nonzero(sel, as_tuple=True)
    return rows, cols


def batch_mutual_topk_select(
    scores: Tensor,
    k: int,
    largest: bool = True,
    threshold: float | None = None,
    mutual: bool = True,
    row_masks: Tensor | None = None,
    col_masks: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Batched :func:`mutual_topk_select` on (B, M, N) with (B, M) / (B, N) masks -> (batch, row, col) indices."""
    sel = _select_mask(scores, k, largest, threshold, mutual, row_masks, col_masks)
    b, r, c = torch.nonzero(sel, as_tuple=True)
    return b, r, c


def _topk_set_ref(values: list[float], k: int, largest: bool) -> set[int]:
    order = sorted(range(len(values)), key=lambda t: values[t], reverse=largest)
    return set(order[:k])


def mutual_topk_select_ref(
    scores: Tensor,
    k: int,
    largest: bool = True,
    threshold: float | None = None,
    mutual: bool = True,
    row_masks: Tensor | None = None,
    col_masks: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Brute-force reference of :func:`mutual_topk_select` (Python sorting per row and column; no ties assumed)."""
    s = scores.tolist()
    m = len(s)
    n = scores.shape[1]
    row_top = [_topk_set_ref(s[i], k, largest) for i in range(m)]
    col_top = [_topk_set_ref([s[i][j] for i in range(m)], k, largest) for j in range(n)]
    rows, cols = [], []
    for i in range(m):
        for j in range(n):
            in_row, in_col = j in row_top[i], i in col_top[j]
            ok = (in_row and in_col) if mutual else (in_row or in_col)
            if threshold is not None:
                ok = ok and (s[i][j] > threshold if largest else s[i][j] < threshold)
            if row_masks is not None:
                ok = ok and bool(row_masks[i])
            if col_masks is not None:
                ok = ok and bool(col_masks[j])
            if ok:
                rows.append(i)
                cols.append(j)
    dev = scores.device
    return torch.tensor(rows, dtype=torch.long, device=dev), torch.tensor(cols, dtype=torch.long, device=dev)


def batch_mutual_topk_select_ref(
    scores: Tensor,
    k: int,
    largest: bool = True,
    threshold: float | None = None,
    mutual: bool = True,
    row_masks: Tensor | None = None,
    col_masks: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Reference of :func:`batch_mutual_topk_select`: a loop over the batch of the brute-force 2D version."""
    bs, rs, cs = [], [], []
    for b in range(scores.shape[0]):
        r, c = mutual_topk_select_ref(
            scores[b],
            k,
            largest,
            threshold,
            mutual,
            None if row_masks is None else row_masks[b],
            None if col_masks is None else col_masks[b],
        )
        bs.append(torch.full_like(r, b))
        rs.append(r)
        cs.append(c)
    empty = torch.zeros(0, dtype=torch.long, device=scores.device)
    return (torch.cat(bs) if bs else empty, torch.cat(rs) if rs else empty, torch.cat(cs) if cs else empty)


# ---------------------------------------------------------------------------------------------------------------------
# Coarse matching (§3.7)
# ---------------------------------------------------------------------------------------------------------------------


def feature_distance(x: Tensor, y: Tensor, eps: float = 1e-8) -> Tensor:
    """(M, N) distance of L2-normalised features, ``sqrt(max(2 - 2 x.y, 0) + eps)`` (the reference's formula)."""
    return unit_distance(x @ y.T, eps)


def coarse_matching(
    img_feats: Tensor,
    pcd_feats: Tensor,
    img_masks: Tensor | None = None,
    pcd_masks: Tensor | None = None,
    num_correspondences: int = 96,
    k: int = 3,
    distance_threshold: float | None = 0.75,
) -> tuple[Tensor, Tensor, Tensor]:
    """Patch correspondences by mutual top-k on feature distance (vision3d ``SuperPointMatchingMutualTopk``).

    1. Drop invalid patches (masks), ``S = sqrt(2 - 2 x.y + 1e-8)`` between the rest.
    2. Keep pairs in the k smallest of their row AND of their column.
    3. ``n = min(num_correspondences, #mutual)``. If at least n mutual pairs have ``S <= distance_threshold``, keep
       all of those (possibly more than num_correspondences), in row-major order; otherwise keep the n mutual pairs
       with the smallest S, in increasing S. ``distance_threshold=None`` keeps every mutual pair.

    Defaults are 7-Scenes' (k=3, 0.75); RGB-D V2 uses k=5, 0.85.

    Args:
        img_feats: (M, d) L2-normalised; pcd_feats: (N, d) L2-normalised.
        img_masks: (M,) bool; pcd_masks: (N,) bool (None = all valid).

    Returns:
        img_idx (C,), pcd_idx (C,) long in the ORIGINAL numbering; scores (C,) = feature distances S
        (smaller is better).
    """
    if img_masks is None:
        img_masks = torch.ones(img_feats.shape[0], dtype=torch.bool, device=img_feats.device)
    if pcd_masks is None:
        pcd_masks = torch.ones(pcd_feats.shape[0], dtype=torch.bool, device=pcd_feats.device)
    return coarse_matching_scores(img_feats @ pcd_feats.T, img_masks, pcd_masks, num_correspondences, k,
                                  distance_threshold)


def coarse_matching_scores(
    similarity: Tensor,
    img_masks: Tensor,
    pcd_masks: Tensor,
    num_correspondences: int = 96,
    k: int = 3,
    distance_threshold: float | None = 0.75,
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`coarse_matching` on a given (M, N) cosine score map (FS-I2P's HTS max-over-levels map).

    The distance is ``sqrt(2 - 2 s + 1e-8)``, i.e. the unit-feature distance when ``s`` is a cosine.
    """
    img_valid = torch.nonzero(img_masks).squeeze(1)
    pcd_valid = torch.nonzero(pcd_masks).squeeze(1)
    sub = similarity[img_valid][:, pcd_valid]
    dist = unit_distance(sub)
    if dist.numel() == 0:
        empty = torch.zeros(0, dtype=torch.long, device=similarity.device)
        return empty, empty, dist.new_zeros(0)
    rows, cols = mutual_topk_select(dist, k, largest=False, mutual=True)
    scores = dist[rows, cols]
    if distance_threshold is not None:
        n = min(num_correspondences, scores.numel())
        good = scores <= distance_threshold
        if int(good.sum()) >= n:
            rows, cols, scores = rows[good], cols[good], scores[good]
        else:
            # Fallback: the n best mutual pairs (stable sort, so ties keep row-major order).
            order = torch.sort(scores, stable=True).indices[:n]
            rows, cols, scores = rows[order], cols[order], scores[order]
    return img_valid[rows], pcd_valid[cols], scores


# ---------------------------------------------------------------------------------------------------------------------
# Fine matching (§3.8)
# ---------------------------------------------------------------------------------------------------------------------


def unique_pairs(
    pixel_idx: Tensor, point_idx: Tensor, num_points: int, scores: Tensor | None = None
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """Unique (pixel, point) pairs, sorted by ``pixel * num_points + point`` (as the reference's ``torch.unique``).

    Use it for the union over image levels. ``scores`` (C,), if given, are carried along (duplicates of a pair have
    equal scores when they come from the same features; the first occurrence's score is kept).

    Returns:
        pixel_idx (U,), point_idx (U,) [, scores (U,)].
    """
    key = pixel_idx.long() * int(num_points) + point_idx.long()
    uniq, inverse = torch.unique(key, sorted=True, return_inverse=True)
    out_pix = torch.div(uniq, num_points, rounding_mode="floor")
    out_pt = uniq % num_points
    if scores is None:
        return out_pix, out_pt
    # first occurrence of each unique key: scatter the smallest original position per group
    pos = torch.arange(key.shape[0], device=key.device)
    first = torch.full((uniq.shape[0],), key.shape[0], dtype=torch.long, device=key.device)
    first = first.scatter_reduce(0, inverse, pos, reduce="amin")
    return out_pix, out_pt, scores[first]


def fine_matching(
    img_node_pixel_indices: Tensor,
    pcd_node_point_indices: Tensor,
    pcd_node_masks: Tensor,
    img_feats_f: Tensor,
    pcd_feats_f: Tensor,
    k: int = 1,
    threshold: float = 0.75,
    max_elements: int = DEFAULT_MAX_ELEMENTS,
) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel-point matches inside matched patch pairs, for one image level (as in 2D3D-MATR).

    For each of the P patch pairs: ``sim = 0.5 (f_img . f_pcd + 1)`` between the patch's pixels and the point
    patch's entries (padding has feature 0, so sim 0.5); batch mutual top-k (largest) with ``sim > threshold``;
    image masks are all true (pixels without depth can match), point masks are the patch masks, AND-ed after the
    top-k as in the reference. Pairs are made unique and sorted (:func:`unique_pairs`). Chunked over P so at most
    about ``max_elements`` similarities live at once. Defaults are 7-Scenes' (k=1); RGB-D V2 uses k=2.

    Args:
        img_node_pixel_indices: (P, Ki) flat pixel indices of the matched image patches.
        pcd_node_point_indices: (P, Kc) point indices of the matched point patches, padded with N.
        pcd_node_masks: (P, Kc) bool.
        img_feats_f: (H*W, C) L2-normalised fine image features.
        pcd_feats_f: (N, C) L2-normalised fine point features.

    Returns:
        pixel_flat_idx (C,), point_idx (C,) long; scores (C,) = raw cosine ``f_img . f_pcd`` (as the reference).
    """
    n = pcd_feats_f.shape[0]
    padded = pad_rows(pcd_feats_f)
    p, ki = img_node_pixel_indices.shape
    kc = pcd_node_point_indices.shape[1]
    chunk = max(1, max_elements // max(1, ki * kc))
    pix_out, pt_out = [], []
    for s in range(0, p, chunk):
        pix = img_node_pixel_indices[s : s + chunk]
        pts = pcd_node_point_indices[s : s + chunk]
        sim = 0.5 * (torch.bmm(img_feats_f[pix], padded[pts].transpose(1, 2)) + 1.0)  # (B, Ki, Kc)
        b, r, c = batch_mutual_topk_select(
            sim, k, largest=True, threshold=threshold, mutual=True, col_masks=pcd_node_masks[s : s + chunk]
        )
        pix_out.append(pix[b, r])
        pt_out.append(pts[b, c])
    empty = torch.zeros(0, dtype=torch.long, device=img_feats_f.device)
    pix_all = torch.cat(pix_out) if pix_out else empty
    pt_all = torch.cat(pt_out) if pt_out else empty
    pix_u, pt_u = unique_pairs(pix_all, pt_all, n)
    scores = (img_feats_f[pix_u] * pcd_feats_f[pt_u]).sum(-1)
    return pix_u, pt_u, scores

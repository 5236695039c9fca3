"""Losses of 2D3D-MATR: weighted circle loss, the coarse (patch) loss and the fine (pixel-point) loss.

Rows are image anchors, columns point anchors. Device follows the inputs.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torch.nn import functional as F

from fsi2p.config import CircleLossConfig, CoarseLossConfig, FineLossConfig
from fsi2p.geometry.camera import scaled_radius
from fsi2p.models.layers import unit_distance
from fsi2p.reference import MATCH_RADIUS_2D, MATCH_RADIUS_3D


def circle_loss(
    distances: Tensor,
    pos_mask: Tensor,
    neg_mask: Tensor,
    pos_scales: Tensor | None = None,
    *,
    pos_margin: float,
    neg_margin: float,
    pos_optimal: float,
    neg_optimal: float,
    log_scale: float,
) -> Tensor:
    """Weighted circle loss on a distance matrix, exactly vision3d's / GeoTransformer's.

    ``w+ = detach(relu(D - pos_optimal) [P] s)``, ``w- = detach(relu(neg_optimal - D) [Q])``;
    ``Lp = logsumexp(log_scale (D - pos_margin) w+)`` and ``Ln = logsumexp(log_scale (neg_margin - D) w-)`` over ALL
    entries of a row (column): an entry with zero weight adds exp(0) = 1, i.e. a constant count term, as the
    reference. ``loss_row = softplus(Lp + Ln) / log_scale``; the loss is ½ (mean over rows with >= 1 positive and
    >= 1 negative + the same over columns).

    Deviation: where no row (column) qualifies, the reference's empty mean gives NaN; here that side contributes 0
    (still inside the ½), and the result stays connected to the graph.

    Args:
        distances: (M, N) feature distances.
        pos_mask, neg_mask: (M, N) bool.
        pos_scales: (M, N) optional weights of the positives (the coarse loss passes sqrt(overlap)).

    Returns:
        scalar loss.
    """
    pos_mask = pos_mask.bool()
    neg_mask = neg_mask.bool()
    row_ok = (pos_mask.any(-1) & neg_mask.any(-1)).detach()
    col_ok = (pos_mask.any(-2) & neg_mask.any(-2)).detach()

    zero = torch.zeros_like(distances)
    pos_w = torch.where(pos_mask, (distances - pos_optimal).clamp(min=0.0), zero)
    if pos_scales is not None:
        pos_w = pos_w * pos_scales
    pos_w = pos_w.detach()
    neg_w = torch.where(neg_mask, (neg_optimal - distances).clamp(min=0.0), zero).detach()

    pos_logits = log_scale * (distances - pos_margin) * pos_w
    neg_logits = log_scale * (neg_margin - distances) * neg_w
    loss_row = F.softplus(torch.logsumexp(pos_logits, dim=-1) + torch.logsumexp(neg_logits, dim=-1)) / log_scale
    loss_col = F.softplus(torch.logsumexp(pos_logits, dim=-2) + torch.logsumexp(neg_logits, dim=-2)) / log_scale

    anchor = distances.sum() * 0.0  # keeps an empty side differentiable and zero
    row_term = loss_row[row_ok].mean() if bool(row_ok.any()) else anchor
    col_term = loss_col[col_ok].mean() if bool(col_ok.any()) else anchor
    return 0.5 * (row_term + col_term)


def coarse_loss(
    img_feats_c: Tensor,
    pcd_feats_c: Tensor,
    gt_img_idx: Tensor,
    gt_pcd_idx: Tensor,
    ratio_img: Tensor,
    ratio_pcd: Tensor,
    **options: Any,
) -> Tensor:
    """Coarse (patch) circle loss over all image patches of all levels x all point patches (as in 2D3D-MATR).

    ``D = sqrt(max(2 - 2 x.y, 0) + 1e-8)``. With ``min_ov`` / ``max_ov`` the matrices of min / max of the bilateral
    overlaps (zero off the GT pairs):

    - positives ``P = min_ov > pos_threshold``, scaled by ``sqrt(min_ov)``;
    - negatives ``Q = max_ov < neg_threshold`` (the paper's intent: both overlaps small), or, with
      ``reference_overlap_bug=True``, ``Q = min_ov < neg_threshold`` as the released code does (it reads the min
      overlaps for the max), which also makes negatives of GT pairs whose one-sided overlap is large but whose other
      side is below the threshold.

    Args:
        img_feats_c: (M, d) L2-normalised image patch features (all levels concatenated).
        pcd_feats_c: (N, d) L2-normalised point patch features.
        gt_img_idx, gt_pcd_idx: (C,) GT patch pairs (image indices with level offsets), unique pairs.
        ratio_img, ratio_pcd: (C,) their bilateral overlaps.
        options: the keywords of :func:`coarse_loss_from_similarity` (reference_overlap_bug, thresholds,
            margins, optima, log_scale; defaults are the reference's).

    Returns:
        scalar loss.
    """
    return coarse_loss_from_similarity(img_feats_c @ pcd_feats_c.T, gt_img_idx, gt_pcd_idx, ratio_img, ratio_pcd,
                                       **options)


def coarse_loss_from_similarity(
    similarity: Tensor,
    gt_img_idx: Tensor,
    gt_pcd_idx: Tensor,
    ratio_img: Tensor,
    ratio_pcd: Tensor,
    *,
    reference_overlap_bug: bool = False,
    pos_threshold: float = 0.3,
    neg_threshold: float = 0.2,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 40.0,
) -> Tensor:
    """:func:`coarse_loss` on a given (M, N) cosine-similarity matrix (FS-I2P's HTS max-over-levels score map)."""
    dist = unit_distance(similarity)
    min_ov = torch.zeros_like(dist)
    max_ov = torch.zeros_like(dist)
    r_i = ratio_img.to(dist.dtype)
    r_p = ratio_pcd.to(dist.dtype)
    min_ov[gt_img_idx, gt_pcd_idx] = torch.minimum(r_i, r_p)
    max_ov[gt_img_idx, gt_pcd_idx] = torch.maximum(r_i, r_p)
    pos_mask = min_ov > pos_threshold
    pos_scales = torch.sqrt(min_ov * pos_mask.to(dist.dtype))
    neg_mask = (min_ov if reference_overlap_bug else max_ov) < neg_threshold
    return circle_loss(
        dist,
        pos_mask,
        neg_mask,
        pos_scales,
        pos_margin=pos_margin,
        neg_margin=neg_margin,
        pos_optimal=pos_optimal,
        neg_optimal=neg_optimal,
        log_scale=log_scale,
    )


def _pairwise_norm(x: Tensor, y: Tensor) -> Tensor:
    """(M, N) exact Euclidean distances (explicit differences, the reference's ``strict=True``)."""
    return torch.linalg.norm(x[:, None, :] - y[None, :, :], dim=-1)


def sample_correspondences(num: int, max_samples: int, generator: torch.Generator | None = None) -> Tensor | None:
    """``randperm(num)[:max_samples]`` (the reference's draw of the GT correspondences the fine loss uses, on the
    ``generator``'s device or the global CPU RNG), or None to use all of them (num <= max_samples)."""
    if num <= max_samples:
        return None
    gen_dev = generator.device if generator is not None else torch.device("cpu")
    return torch.randperm(num, generator=generator, device=gen_dev)[:max_samples]


def fine_loss(
    img_feats_f: Tensor,
    pcd_feats_f: Tensor,
    corr_pixels: Tensor,
    corr_indices: Tensor,
    img_points: Tensor,
    pcd_points_cam: Tensor,
    pcd_pixels: Tensor,
    image_width: int | None = None,
    max_samples: int = 256,
    generator: torch.Generator | None = None,
    *,
    pos_radius_3d: float = MATCH_RADIUS_3D,
    neg_radius_3d: float = 0.1,
    pos_radius_2d: float = MATCH_RADIUS_2D,
    neg_radius_2d: float = 12.0,
    pos_margin: float = 0.1,
    neg_margin: float = 1.4,
    pos_optimal: float = 0.1,
    neg_optimal: float = 1.4,
    log_scale: float = 24.0,
) -> tuple[Tensor, Tensor]:
    """Fine circle loss on sampled GT pixel-point correspondences (as in 2D3D-MATR), and the feature-match recall.

    1. If there are more than ``max_samples`` GT correspondences, keep ``randperm(C, generator)[:max_samples]``
       (without replacement; the generator's device is used for the draw).
    2. Rows: the sampled pixels (3D from ``img_points``, 2D the integer (u, v)); columns: their points (camera-frame
       3D, float GT projection).
    3. ``P = (d3 < 0.0375) & (d2 < 8)``, ``Q = (d3 > 0.1) | (d2 > 12)`` (exact distances).
    4. ``D = |f_i|^2 + |f_j|^2 - 2 f_i.f_j`` clamped at 0: the SQUARED feature distance (range [0, 4]).
    5. ``f_recall = #rows whose nearest feature (first on ties) is positive / (#rows with a positive + 1e-12)``.

    Args:
        img_feats_f: (H*W, C) L2-normalised fine image features.
        pcd_feats_f: (N, C) L2-normalised fine point features.
        corr_pixels: (K, 2) integer (u, v) of the GT correspondences; corr_indices: (K,) their point indices.
        img_points: (H, W, 3) back-projected camera points (or (H*W, 3) with ``image_width`` given).
        pcd_points_cam: (N, 3) cloud in the camera frame; pcd_pixels: (N, 2) float (u, v) projections.
        image_width: W; taken from ``img_points`` when it is (H, W, 3).

    Returns:
        loss (scalar), f_recall (scalar, no grad).
    """
    if img_points.dim() == 3:
        if image_width is not None and image_width != img_points.shape[1]:
            raise ValueError(f"image_width {image_width} does not match img_points {tuple(img_points.shape)}")
        image_width = img_points.shape[1]
    elif image_width is None:
        raise ValueError("image_width is required when img_points is flat (H*W, 3)")
    img_points = img_points.reshape(-1, 3)
    dev = img_feats_f.device

    sel = sample_correspondences(corr_pixels.shape[0], max_samples, generator)
    if sel is not None:
        sel = sel.to(dev)
        corr_pixels, corr_indices = corr_pixels[sel], corr_indices[sel]

    corr_pixels = corr_pixels.long()
    flat = corr_pixels[:, 1] * image_width + corr_pixels[:, 0]  # v * W + u
    img_pts = img_points[flat]
    img_pix = corr_pixels.to(img_pts.dtype)
    pcd_pts = pcd_points_cam[corr_indices]
    pcd_pix = pcd_pixels[corr_indices].to(img_pts.dtype)
    f_i = img_feats_f[flat]
    f_p = pcd_feats_f[corr_indices]

    with torch.no_grad():
        d3 = _pairwise_norm(img_pts, pcd_pts)
        d2 = _pairwise_norm(img_pix, pcd_pix)
        pos = (d3 < pos_radius_3d) & (d2 < pos_radius_2d)
        neg = (d3 > neg_radius_3d) | (d2 > neg_radius_2d)
    fdist = ((f_i**2).sum(-1, keepdim=True) + (f_p**2).sum(-1)[None, :] - 2.0 * (f_i @ f_p.T)).clamp(min=0.0)

    loss = circle_loss(fdist, pos, neg, pos_margin=pos_margin, neg_margin=neg_margin, pos_optimal=pos_optimal,
                       neg_optimal=neg_optimal, log_scale=log_scale)
    return loss, feature_match_recall(fdist, pos)


@torch.no_grad()
def feature_match_recall(fdist: Tensor, pos: Tensor) -> Tensor:
    """Rows whose nearest feature (first on ties) is a positive, over the rows with a positive; fdist, pos (M, N)."""
    if fdist.shape[0] == 0 or fdist.shape[1] == 0:
        return fdist.new_zeros(())
    hit = pos[torch.arange(pos.shape[0], device=pos.device), fdist.argmin(dim=1)]
    return (hit.sum().to(fdist.dtype) / (pos.any(dim=1).sum().to(fdist.dtype) + 1e-12)).detach()


# --------------------------------------------------------------------------------------------------------------------
# The two losses as the model builds them, once, from its config


def circle_options(cfg: CircleLossConfig) -> dict[str, float]:
    """The keywords of :func:`circle_loss` for one loss section of the config."""
    return dict(pos_margin=cfg.positive_margin, neg_margin=cfg.negative_margin, pos_optimal=cfg.positive_optimal,
                neg_optimal=cfg.negative_optimal, log_scale=cfg.scale)


class CoarseLoss:
    """``model.loss.coarse``: the patch circle loss on the (M, N) score map and the GT patch pairs."""

    def __init__(self, cfg: CoarseLossConfig, reference_overlap_bug: bool = False) -> None:
        self.cfg, self.reference_overlap_bug = cfg, reference_overlap_bug

    def ground_truth_radii(self, pixel_scale: float) -> tuple[float, float]:
        """(r3d metres, r2d pixels at this image's scale) of the bilateral overlap."""
        return self.cfg.radius_3d, scaled_radius(self.cfg.radius_2d, pixel_scale)

    def __call__(self, similarity: Tensor, gt: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
        c = self.cfg
        return coarse_loss_from_similarity(similarity, *gt, reference_overlap_bug=self.reference_overlap_bug,
                                           pos_threshold=c.positive_overlap, neg_threshold=c.negative_overlap,
                                           **circle_options(c))


class FineLoss:
    """``model.loss.fine``: the pixel-point circle loss on sampled GT correspondences, and the fine recall."""

    def __init__(self, cfg: FineLossConfig) -> None:
        self.cfg = cfg

    def __call__(self, img_feats_f: Tensor, pcd_feats_f: Tensor, corr_pixels: Tensor, corr_indices: Tensor,
                 img_points: Tensor, pcd_points_cam: Tensor, pcd_pixels: Tensor, pixel_scale: float = 1.0
                 ) -> tuple[Tensor, Tensor]:
        c = self.cfg
        return fine_loss(img_feats_f, pcd_feats_f, corr_pixels, corr_indices, img_points, pcd_points_cam, pcd_pixels,
                         max_samples=c.max_samples,
                         pos_radius_3d=c.positive_radius_3d,
                         neg_radius_3d=c.negative_radius_3d,
                         pos_radius_2d=scaled_radius(c.positive_radius_2d, pixel_scale),
                         neg_radius_2d=scaled_radius(c.negative_radius_2d, pixel_scale), **circle_options(c))

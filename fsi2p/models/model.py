"""The assembled registration network: 2D3D-MATR baseline and FS-I2P in ONE code path.

    image ─ ImageBackbone ─┬─ fine map (1, Cf, H, W) ──────────────────────────────┐
                           └─ 1/8 map ─┐                                          │
    cloud ─ PointBackbone ─┬─ fine (N0, Cf) ───────────────────────────────────────┤
                           └─ coarse (N3, Cc) ─ FusionModule ─ FeaturePyramid ─ [interaction] ─ score map
                                                                 (3 image levels)   (Focus/Sweep, DLAS)  (HTS)
    score map ─ coarse mutual top-k ─ fine matching inside matched patches ─ (u, v) <-> (x, y, z)

Every ablation of the paper is a switch in :class:`fsi2p.config.ModelConfig` (``interaction.*``, ``policy.*``);
with ``interaction.enabled = False`` the network is the baseline ("Base", Table 2's M1).

Training uses the ground truth in the :class:`~fsi2p.records.Batch` (depth, transform, correspondences); inference
needs only image, K and cloud. Without depth no image patch is dropped (the baseline drops depthless patches).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsi2p.config import ModelConfig
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import back_project, pixel_grid
from fsi2p.models.image_backbone import ImageBackbone
from fsi2p.models.layers import gather_padded
from fsi2p.models.losses import CoarseLoss, FineLoss
from fsi2p.models.matching import coarse_matching_scores, fine_matching, unique_pairs
from fsi2p.models.patches import (apply_transform, gather_image_patches, node_correspondences,
                                  patchify, point_to_node_partition, render)
from fsi2p.models.point_backbone import PointBackbone
from fsi2p.models.transformer import FeaturePyramid, FusionModule, tokens_to_map
from fsi2p.reference import DEPTH_LIMIT


@dataclass
class ImagePatches:
    """Image patches of all levels, concatenated (M = sum of level sizes).

    pixel_indices: list per level of (M_k, P_k) flat pixel indices (v * W + u).
    node_masks: (M,) bool, patch usable for matching (has depth, when depth is given).
    offsets: (L + 1,) start of each level in the concatenated numbering.
    """

    pixel_indices: list[Tensor]
    node_masks: Tensor
    offsets: list[int]

    def to(self, device: Any) -> "ImagePatches":
        return ImagePatches([x.to(device) for x in self.pixel_indices], self.node_masks.to(device), self.offsets)


@dataclass
class BackboneFeatures:
    """What the backbones hand to the rest of the network (all the trainable part after them reads).

    img_fine (1, Cf, H, W) the image backbone's full-resolution map; img_coarse (1, Cc, H/8, W/8) its 1/8 map;
    pcd_fine (N0, Cf) and pcd_coarse (N3, Cp) the point backbone's first and last stage; dino (1, D, H/8, W/8) the
    frozen DINOv2 patch tokens (before the trainable projection) or None. ``train.feature_cache`` stores these.
    """

    img_fine: Tensor
    img_coarse: Tensor
    pcd_fine: Tensor
    pcd_coarse: Tensor
    dino: Tensor | None = None

    def to(self, device: Any, dtype: torch.dtype | None = None) -> "BackboneFeatures":
        def move(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.to(device=device, dtype=dtype or x.dtype)

        return BackboneFeatures(*(move(getattr(self, k)) for k in BACKBONE_FEATURE_KEYS))  # type: ignore[arg-type]


BACKBONE_FEATURE_KEYS = ("img_fine", "img_coarse", "pcd_fine", "pcd_coarse", "dino")
BACKBONES = ("image_backbone", "point_backbone")  # what train.feature_cache replaces by stored outputs


@dataclass
class BatchGeometry:
    """The parameter-free, per-batch quantities of the network: a function of the batch's geometry alone.

    Computed by :meth:`I2PModel.geometry` inside the forward, or once per batch ahead of it by
    :class:`GeometryPrecompute` (the trainer runs that in its data-loader worker, off the compute threads); the
    forward then uses ``batch.geometry`` as is. Same numbers either way.

    img_points (H*W, 3) camera frame (zeros without depth); img_masks (H*W,) bool; patches (ImagePatches);
    pcd_node_knn_indices (N3, K) padded with N0, pcd_node_knn_masks (N3, K), pcd_node_masks (N3,) the point patches;
    gt_patches: the coarse ground truth of :meth:`I2PModel.ground_truth_patches` (needs depth and transform) or None.
    """

    img_points: Tensor
    img_masks: Tensor
    patches: ImagePatches
    pcd_node_knn_indices: Tensor
    pcd_node_knn_masks: Tensor
    pcd_node_masks: Tensor
    gt_patches: tuple[Tensor, Tensor, Tensor, Tensor] | None = None

    def to(self, device: Any) -> "BatchGeometry":
        gt = None if self.gt_patches is None else tuple(x.to(device) for x in self.gt_patches)
        return BatchGeometry(self.img_points.to(device), self.img_masks.to(device), self.patches.to(device),
                             self.pcd_node_knn_indices.to(device), self.pcd_node_knn_masks.to(device),
                             self.pcd_node_masks.to(device), gt)  # type: ignore[arg-type]


class I2PModel(nn.Module):
    """Image-to-point-cloud matcher. ``forward(batch) -> dict``; ``compute_loss(batch, outputs) -> dict``."""

    def __init__(self, cfg: ModelConfig, depth_limit: float = DEPTH_LIMIT):
        super().__init__()
        self.cfg = cfg
        self.depth_limit = depth_limit
        b, t, p = cfg.backbone, cfg.transformer, cfg.patches
        if b.image_encoder not in ("resnet", "dinov2"):
            raise ValueError(f"image encoder {b.image_encoder!r} is not available in this build")
        self.image_backbone = ImageBackbone(b.image_in_channels, b.image_base_channels, b.image_out_channels)
        self.point_backbone = PointBackbone(b.point_in_channels, b.point_init_channels, b.point_out_channels,
                                            b.kernel_size, b.init_radius, b.init_sigma, num_stages=4)
        image_coarse = 4 * b.image_base_channels  # the backbone's 1/8 map width
        point_coarse = b.point_init_channels * 16  # encoder4 width
        self.fusion = FusionModule(image_coarse, point_coarse, t.d_model, t.heads, t.blocks, t.fourier_frequencies,
                                   grid_size=tuple(p.coarse_size))
        self.pyramid = FeaturePyramid(t.d_model, p.num_levels)
        self.precompute = GeometryPrecompute(cfg, depth_limit)  # the parameter-free part (patches, partition, GT)
        self.level_sizes = self.precompute.level_sizes
        self.interaction = build_interaction(cfg, self.level_sizes)
        self.coarse_loss = self.precompute.coarse_loss
        self.fine_loss = FineLoss(cfg.loss.fine)
        self.frozen: tuple[str, ...] = ()  # freeze()
        self.dino = None  # built last, so every other module's initialisation is the ResNet-only model's
        if b.image_encoder == "dinov2":
            from fsi2p.models.dinov2 import build_dinov2_encoder  # frozen ViT from local weights

            self.dino = build_dinov2_encoder(b, image_coarse)

    def freeze(self, names: tuple[str, ...] | list[str]) -> None:
        """Fix the named top-level modules (``train.freeze``): no gradient, always in eval mode; their weights stay
        bit-identical through training. Unknown names raise FsI2PError listing the modules that have weights."""
        known = [n for n, m in self.named_children() if any(True for _ in m.parameters())]
        for name in names:
            if name not in known:
                raise FsI2PError(f"train.freeze: no module {name!r} in this model (modules with weights: "
                                 f"{', '.join(known)})")
            for p in getattr(self, name).parameters():
                p.requires_grad_(False)
        self.frozen = tuple(dict.fromkeys(self.frozen + tuple(names)))
        self.train(self.training)

    def train(self, mode: bool = True) -> "I2PModel":
        super().train(mode)
        for name in self.frozen:
            getattr(self, name).eval()
        return self

    # ------------------------------------------------------------------------------------------------ encoding
    def encode(self, batch: Any) -> BackboneFeatures:
        """The backbones on one batch (no gradient through frozen ones). See :class:`BackboneFeatures`."""
        image = batch.image
        grad = torch.is_grad_enabled()
        with torch.set_grad_enabled(grad and "image_backbone" not in self.frozen):
            img_maps = self.image_backbone(image)
        dino = None
        if self.dino is not None:
            absolute = image if batch.image_mean is None else image + batch.image_mean.view(-1, 1, 1, 1)
            dino = self.dino.tokens(absolute, tuple(img_maps[-1].shape[-2:]))
        with torch.set_grad_enabled(grad and "point_backbone" not in self.frozen):
            pcd_maps = self.point_backbone(batch.feats, batch.points, batch.neighbors, batch.subsampling,
                                           batch.upsampling)
        return BackboneFeatures(img_maps[0], img_maps[-1], pcd_maps[0], pcd_maps[-1], dino)

    def geometry(self, batch: Any, ground_truth: bool = False) -> BatchGeometry:
        """``batch.geometry`` when it was precomputed, else :class:`GeometryPrecompute`'s (see there)."""
        pre = getattr(batch, "geometry", None)
        return pre if pre is not None else self.precompute.geometry(batch, ground_truth)

    def forward(self, batch: Any) -> dict[str, Any]:
        """batch: :class:`fsi2p.records.Batch` (batch size 1). Returns features, patches and, in eval mode, matches.
        With ``batch.features`` (stored backbone outputs, :class:`BackboneFeatures`) the backbones do not run.

        Keys: img_feats_c (M, d) and pcd_feats_c (N3, d) L2-normalised; similarity (M, N3) coarse score map;
        img_feats_f (H*W, Cf), pcd_feats_f (N0, Cf) L2-normalised; img_points (H*W, 3) camera frame (zeros without
        depth), img_masks (H*W,); patches (ImagePatches); pcd_node_* partition (all of them from ``geometry``, the
        :class:`BatchGeometry`: ``batch.geometry`` when precomputed); level_depths (L,) int when an
        interaction runs; in eval mode also corr_pixels (M', 2) float (u, v), corr_points (M', 3) cloud frame,
        corr_scores (M',), coarse_img_idx, coarse_pcd_idx.
        """
        width = batch.image.shape[-1]
        feats = batch.features if getattr(batch, "features", None) is not None else self.encode(batch)
        img_coarse = feats.img_coarse
        if self.dino is not None:  # DINOv2 patch tokens added to the 1/8 map (zero at initialisation)
            img_coarse = img_coarse + self.dino.proj(feats.dino)

        img_tokens, pcd_tokens = self.fusion(img_coarse, feats.pcd_coarse, batch.points[-1])
        level_maps, _ = self.pyramid(tokens_to_map(img_tokens, tuple(self.cfg.patches.coarse_size)))
        out: dict[str, Any] = {}
        if self.interaction is not None:
            level_maps, level_pcd, extra = self.interaction(level_maps, pcd_tokens)
            out.update(extra)
        else:
            level_pcd = [pcd_tokens] * len(level_maps)
        img_c, pcd_c, similarity = self._score_map(level_maps, level_pcd)

        geo = self.geometry(batch)
        out.update(
            img_feats_c=img_c, pcd_feats_c=pcd_c, similarity=similarity,
            img_feats_f=F.normalize(feats.img_fine[0].flatten(1).t(), dim=1),
            pcd_feats_f=F.normalize(feats.pcd_fine, dim=1),
            img_points=geo.img_points, img_masks=geo.img_masks, patches=geo.patches,
            pcd_node_knn_indices=geo.pcd_node_knn_indices, pcd_node_knn_masks=geo.pcd_node_knn_masks,
            pcd_node_masks=geo.pcd_node_masks, geometry=geo,
        )
        if not self.training:
            out.update(self._match(out, width))
        return out

    def _score_map(self, level_maps: list[Tensor], level_pcd: list[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Coarse features and the (M, N3) cosine score map.

        Image tokens of all levels are concatenated; with per-level point features (FS-I2P) the score is the
        element-wise max over levels of cos(image tokens, level point features) — Hierarchical Top-k Selection.
        With one shared point feature (the baseline) this is plain cosine similarity.
        """
        img_c = F.normalize(torch.cat([m[0].flatten(1).t() for m in level_maps], dim=0), dim=1)
        pcd_levels = [F.normalize(p, dim=1) for p in level_pcd]
        similarity = img_c @ pcd_levels[0].t()
        for p in pcd_levels[1:]:
            if p is not level_pcd[0]:
                similarity = torch.maximum(similarity, img_c @ p.t())
        return img_c, pcd_levels[-1], similarity

    # ------------------------------------------------------------------------------------------------ matching
    @torch.no_grad()
    def _match(self, out: dict[str, Any], width: int) -> dict[str, Tensor]:
        """Coarse patch matches, then fine pixel-point matches inside them, per level (reference 3.7-3.8)."""
        m = self.cfg.matching
        patches: ImagePatches = out["patches"]
        img_idx, pcd_idx, _ = coarse_matching_scores(out["similarity"], patches.node_masks, out["pcd_node_masks"],
                                                     m.num_correspondences, m.coarse_topk, m.coarse_threshold)
        pix_all, pt_all = [], []
        for level, idx in enumerate(patches.pixel_indices):
            lo, hi = patches.offsets[level], patches.offsets[level + 1]
            sel = (img_idx >= lo) & (img_idx < hi)
            if not bool(sel.any()):
                continue
            pix, pt, _ = fine_matching(idx[img_idx[sel] - lo], out["pcd_node_knn_indices"][pcd_idx[sel]],
                                       out["pcd_node_knn_masks"][pcd_idx[sel]], out["img_feats_f"],
                                       out["pcd_feats_f"], k=m.fine_topk, threshold=m.fine_threshold)
            pix_all.append(pix)
            pt_all.append(pt)
        device = out["img_feats_f"].device
        if pix_all:
            pix, pt = unique_pairs(torch.cat(pix_all), torch.cat(pt_all), out["pcd_feats_f"].shape[0])[:2]
        else:
            pix = pt = torch.zeros(0, dtype=torch.long, device=device)
        scores = (out["img_feats_f"][pix] * out["pcd_feats_f"][pt]).sum(-1)
        pixels = torch.stack([pix % width, torch.div(pix, width, rounding_mode="floor")], dim=1).float()
        return dict(corr_pixels=pixels, corr_pixel_indices=pix, corr_point_indices=pt, corr_scores=scores,
                    coarse_img_idx=img_idx, coarse_pcd_idx=pcd_idx)

    # ------------------------------------------------------------------------------------------------ losses
    def ground_truth_patches(self, batch: Any, out: dict[str, Any]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Bilateral-overlap patch correspondences of all levels (image indices with level offsets).

        Radii: ``loss.coarse.radius_3d`` metres and ``loss.coarse.radius_2d`` px at the reference width, scaled by
        ``batch.pixel_scale``.
        """
        geo: BatchGeometry = out["geometry"]
        if geo.gt_patches is not None:
            return geo.gt_patches
        return self.precompute.ground_truth(batch, geo)

    def compute_loss(self, batch: Any, out: dict[str, Any]) -> dict[str, Tensor]:
        """Coarse + fine circle losses (reference 4); with DLAS also the REINFORCE term (FS-I2P)."""
        lc = self.cfg.loss
        if batch.depth is None or batch.transform is None or batch.corr_indices is None:
            raise ValueError("training needs depth, transform and ground-truth correspondences in the batch")
        with torch.no_grad():
            gt = self.ground_truth_patches(batch, out)
        coarse = self.coarse_loss(out["similarity"], gt)
        height, width = batch.image.shape[-2:]
        pcd_cam = apply_transform(batch.points[0], batch.transform)
        fine, f_recall = self.fine_loss(out["img_feats_f"], out["pcd_feats_f"], batch.corr_pixels, batch.corr_indices,
                                        out["img_points"].reshape(height, width, 3), pcd_cam,
                                        render(pcd_cam, batch.K), batch.pixel_scale)
        matching = lc.coarse.weight * coarse + lc.fine.weight * fine
        losses = {"loss": matching, "coarse_loss": coarse.detach(), "fine_loss": fine.detach(),
                  "fine_recall": f_recall.detach(), "gt_patch_pairs": torch.tensor(float(gt[0].numel()))}
        if self.interaction is not None and hasattr(self.interaction, "policy_loss"):
            losses.update(self.interaction.policy_loss(matching, out))
            losses["loss"] = losses["loss_total"]
            del losses["loss_total"]
        return losses


def build_interaction(cfg: ModelConfig, level_sizes: list[tuple[int, int]]) -> nn.Module | None:
    """The FS-I2P hierarchical interaction module for ``cfg.interaction`` (None for the baseline)."""
    if not cfg.interaction.enabled:
        return None
    from fsi2p.models.focus_sweep import HierarchicalInteraction  # FS-I2P only

    return HierarchicalInteraction(cfg, level_sizes)


class GeometryPrecompute:
    """The network's parameter-free part: ``batch -> batch`` with ``batch.geometry`` (:class:`BatchGeometry`) filled
    in, the coarse ground truth included when the batch has depth and transform. The model calls
    :meth:`geometry` inside its forward; the trainer runs the same object in its data-loader worker after collate,
    so the compute threads never do this work. Picklable; holds only configs."""

    def __init__(self, cfg: ModelConfig, depth_limit: float = DEPTH_LIMIT) -> None:
        self.cfg, self.depth_limit = cfg, depth_limit
        self.level_sizes = FeaturePyramid.level_sizes(tuple(cfg.patches.coarse_size), cfg.patches.num_levels)
        self.coarse_loss = CoarseLoss(cfg.loss.coarse, cfg.loss.reference_overlap_bug)  # its GT radii

    def __call__(self, batch: Any) -> Any:
        batch.geometry = self.geometry(batch, ground_truth=True)
        return batch

    @torch.no_grad()
    def geometry(self, batch: Any, ground_truth: bool = False) -> BatchGeometry:
        """Image points and patches, point patches and (with ``ground_truth``, depth and transform) the coarse GT."""
        image, K, points = batch.image, batch.K, batch.points
        height, width = image.shape[-2:]
        device = image.device
        if batch.depth is not None:
            pts, msk = back_project(batch.depth[0], K, self.depth_limit)
            img_points, img_masks = pts.reshape(-1, 3), msk.reshape(-1)
        else:
            img_points = torch.zeros(height * width, 3, device=device, dtype=image.dtype)
            img_masks = torch.ones(height * width, dtype=torch.bool, device=device)
        patches = self.image_patches(height, width, img_masks, device)
        if not self.cfg.interaction.hts:
            # without hierarchical top-k selection only the finest level's patches compete (Table 2, M2/M6)
            patches.node_masks[patches.offsets[1]:] = False
        knn_idx, knn_masks, node_masks = point_to_node_partition(
            points[0], points[-1], self.cfg.patches.point_limit, self.cfg.patches.min_node_size)
        geo = BatchGeometry(img_points, img_masks, patches, knn_idx, knn_masks, node_masks)
        if ground_truth and batch.depth is not None and batch.transform is not None:
            geo.gt_patches = self.ground_truth(batch, geo)
        return geo

    def image_patches(self, height: int, width: int, img_masks: Tensor, device: torch.device) -> ImagePatches:
        """Patchify every level; a patch is usable when any of its pixels has depth (all usable without depth)."""
        indices, masks, offsets = [], [], [0]
        for gh, gw in self.level_sizes:
            idx = patchify(height, width, gh, gw, self.cfg.patches.stride, device=device)  # (gh*gw, P)
            indices.append(idx)
            masks.append(img_masks[idx].any(dim=1))
            offsets.append(offsets[-1] + idx.shape[0])
        return ImagePatches(indices, torch.cat(masks), offsets)

    @torch.no_grad()
    def ground_truth(self, batch: Any, geo: BatchGeometry) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        T = batch.transform
        height, width = batch.image.shape[-2:]
        img_pixels = pixel_grid(height, width, device=T.device).reshape(-1, 2)
        patches = geo.patches
        pcd_cam = apply_transform(batch.points[0], T)
        pcd_pix = render(pcd_cam, batch.K)
        knn_idx, knn_masks = geo.pcd_node_knn_indices, geo.pcd_node_knn_masks
        pcd_points = gather_padded(pcd_cam, knn_idx, 1e10)  # index N = padding, far away in 3D and 2D
        pcd_pixels = gather_padded(pcd_pix, knn_idx, 1e10)
        r3d, r2d = self.coarse_loss.ground_truth_radii(batch.pixel_scale)
        results = []
        for level, idx in enumerate(patches.pixel_indices):
            pts, pix, msk, node_msk = gather_image_patches(geo.img_points, img_pixels, geo.img_masks, idx)
            lo, hi = patches.offsets[level], patches.offsets[level + 1]
            node_msk = node_msk & patches.node_masks[lo:hi]
            i, j, ri, rp = node_correspondences(pts, pix, msk, pcd_points, pcd_pixels, knn_masks, node_msk,
                                                geo.pcd_node_masks, r3d=r3d, r2d=r2d)
            results.append((i + lo, j, ri, rp))
        return tuple(torch.cat([r[k] for r in results]) for k in range(4))  # type: ignore[return-value]

def build_model(cfg: ModelConfig, depth_limit: float = DEPTH_LIMIT) -> I2PModel:
    """The network for a model config (the trainer's and evaluator's single entry point)."""
    return I2PModel(cfg, depth_limit=depth_limit)

"""Evaluator: a checkpoint on a prepared split with the 2D3D-MATR protocol (reference section 5.2).

``fsi2p eval --checkpoint CKPT --data DIR [--split test] --out DIR [--pnp opencv|poselib] [--repeats N] [--seed S]
[--max-pairs N] [--device auto|cpu|cuda] [eval.*=value | data.*=value | model.matching.*=value |
model.patches.stride=N ...]``

- CKPT: a checkpoint folder, its ``model.safetensors``, or a run folder (-> ``checkpoints/last``). The config stored in
  the weights decides the model and the data pipeline; overrides may change only ``eval.*``, ``data.*`` and the
  inference-only ``model.matching.*`` keys (coarse/fine top-k, thresholds, patch correspondences, fine window)
  and ``model.patches.stride``, and never the point pyramid (``data.neighbor_limits``, ``num_stages``,
  ``voxel_size``, ``radius_factor``): the neighbour limits are the checkpoint's own, never recalibrated.
- Data: the split as the config says, without augmentation, with ``data.test_max_points`` and the overlap filter,
  built by the trainer's :class:`fsi2p.engine.train.DataSource` (the same dataset/collate code as validation).
- Per pair: one forward pass, then PnP ``--repeats`` times with seeds S .. S+N-1 (RANSAC is random; the reference's
  README warns about it; with OpenCV a seed picks the order of the matches, see
  :func:`fsi2p.engine.inference.solve_correspondences`). The data and model RNGs depend on the config's seed only,
  so repeat r of seed S is repeat 0 of seed S + r.
- Metrics (:func:`fsi2p.geometry.metrics.evaluate_pair`): IR of the fine matches, where the camera point of a match
  is the back-projected depth at its (rounded) pixel and pixels without depth are outliers; FMR; RR = [RMSE <
  eval.rmse_threshold] over the stage-0 cloud fed to the model; RRE/RTE. Mdpt = median of the pair's valid depth.
  Coarse PIR when the model also returns the GT patch matches (``gt_coarse_img_idx``, ``gt_coarse_pcd_idx``: every
  pair with bilateral overlap > 0).
- FS-I2P reports (the rebuttal's depth table, the paper's appendix A): ``summary.depths`` = the distribution of the
  interaction depth chosen per level over the pairs (counts, percent, mean; null for a model without
  ``level_depths``, e.g. the baseline); ``summary.mmd`` = mean / median over pairs of the RBF MMD between the valid
  image and the valid point coarse patch features (``img_feats_c`` / ``pcd_feats_c`` under ``patches.node_masks`` /
  ``pcd_node_masks``; at most :data:`MMD_MAX_SAMPLES` of each, drawn with a per-pair seeded generator; fixed
  bandwidths :data:`MMD_BANDWIDTHS`), computed for every model that returns coarse features, the baseline included.
- Output, all appearing at the end (staged in a hidden folder beside OUT, then renamed in)::

      OUT/metrics.json  OUT/metrics.md     scene-balanced Table-1 summary of seed S (+ repeats, PIR, timings, pairs)
      OUT/pairs/<scene>/<image_id>_<cloud_id>.npz   corr_pixels, corr_points, corr_scores, camera_points, inliers,
                                                    T_est, T_gt, K, metrics (JSON), cloud_mean and
                                                    cloud_second_moment (the RMSE cloud's moments), ...

Same inputs and seed give the same metrics.json apart from ``summary.timings``.
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import math
import os
import re
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Subset

from fsi2p.config import Config, apply_overrides, is_inference_key
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.inference import CORRESPONDENCE_OUTPUTS, run_model, select_correspondences, solve_correspondences
from fsi2p.engine.train import (DataSource, SeededDataset, _accept_overrides_anywhere, default_data_source,
                                default_model_builder, derive_seed, seeded, worker_init_fn)
from fsi2p.errors import FsI2PError
from fsi2p.atomic import replace_folder
from fsi2p.geometry import metrics as M
from fsi2p.geometry.camera import scaled_radius
from fsi2p.geometry.pnp import PNP_BACKENDS
from fsi2p.geometry.report import default_settings, write_report
from fsi2p.models.analysis import DepthDistribution, depth_distribution, mmd
from fsi2p.records import Correspondences, Registration

OVERRIDABLE = "eval.*, data.*, model.matching.* and model.patches.stride"
# The point pyramid is part of the model (KPConv radii, neighbour counts it was trained with).
FROZEN_KEYS = ("data.neighbor_limits", "data.num_stages", "data.voxel_size", "data.radius_factor")
PAIRS_DIR = "pairs"
KEPT_OUTPUTS = ("coarse_img_idx", "coarse_pcd_idx", "level_depths")  # also stored in the per-pair npz
GT_COARSE_OUTPUTS = ("gt_coarse_img_idx", "gt_coarse_pcd_idx")  # optional: enables the coarse PIR
MMD_OUTPUT = "coarse_mmd"  # added by the post-forward hook: the pair's image/point coarse-feature MMD
# The features are L2-normalised (distances in [0, 2]), so one fixed bandwidth set suits every model and keeps the
# numbers comparable across pairs and models (the median heuristic of analysis.mmd would change the kernel per pair).
MMD_KERNEL = "rbf"
MMD_BANDWIDTHS = (0.5, 1.0, 2.0)
MMD_MAX_SAMPLES = 512  # per side and pair: 512 x 512 kernel matrices keep the MMD cheap next to the forward pass


# --------------------------------------------------------------------------------------------------------------------
# Inputs


def check_overrides(overrides: list[str] | tuple[str, ...]) -> None:
    """Only ``data.*`` and inference keys (:func:`fsi2p.config.is_inference_key`), and none of :data:`FROZEN_KEYS`."""
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if not ((key.startswith("data.") and key != "data.") or is_inference_key(key)):
            raise FsI2PError(f"override {item!r}: fsi2p eval may change only {OVERRIDABLE} "
                             f"(the rest of the model comes from the checkpoint)")
        if key in FROZEN_KEYS:
            raise FsI2PError(f"override {item!r}: {key} is fixed by the checkpoint (the model was trained with it)")


def eval_config(cfg: Config, *, data_root: str | os.PathLike, split: str | None = None,
                pnp_backend: str | None = None, repeats: int | None = None, seed: int | None = None,
                overrides: list[str] | tuple[str, ...] = ()) -> tuple[Config, str]:
    """The checkpoint's config with ``overrides`` (:func:`check_overrides`), then the explicit arguments.

    Returns (config, split). Raises FsI2PError on a bad value or when the checkpoint has no neighbour limits.
    """
    check_overrides(overrides)
    if pnp_backend is not None and pnp_backend not in PNP_BACKENDS:
        raise FsI2PError(f"--pnp {pnp_backend!r}: choose one of {', '.join(PNP_BACKENDS)}")
    if repeats is not None and repeats < 1:
        raise FsI2PError(f"--repeats must be >= 1, got {repeats}")
    if seed is not None and seed < 0:
        raise FsI2PError(f"--seed must be >= 0, got {seed}")
    cfg = apply_overrides(cfg, list(overrides))
    cfg.data.root = str(data_root)
    if pnp_backend is not None:
        cfg.eval.pnp_backend = pnp_backend  # type: ignore[assignment]
    if repeats is not None:
        cfg.eval.repeats = int(repeats)
    if seed is not None:
        cfg.eval.seed = int(seed)
    if cfg.eval.num_correspondences is not None and cfg.eval.num_correspondences < 1:
        raise FsI2PError(f"eval.num_correspondences must be >= 1 or null, got {cfg.eval.num_correspondences}")
    if cfg.data.neighbor_limits is None:
        raise FsI2PError("the checkpoint's config has no data.neighbor_limits (calibrated at training time); "
                         "evaluation never recalibrates them")
    split = split if split is not None else cfg.data.test_split
    if not split:
        raise FsI2PError("no split given (--split) and the config has no data.test_split")
    return cfg, split


def resolve_device(device: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; anything else is checked."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise FsI2PError(f"--device {device!r}: not a torch device (auto, cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FsI2PError(f"--device {device}: CUDA is not available on this machine")
    return dev


def _test_view(cfg: Config) -> Config:
    """The config the data source sees: test-time data whatever the split (no augmentation, test max points)."""
    view = copy.deepcopy(cfg)
    view.data.augment = False
    view.data.train_max_points = view.data.test_max_points
    return view


class _KeepGroundTruth:
    """collate_fn: (batch, float64 GT transform and K of the pair when the item is a ``Pair``). Picklable."""

    def __init__(self, collate: Callable[[list], Any]) -> None:
        self.collate = collate

    def __call__(self, items: list) -> tuple[Any, dict[str, Any]]:
        batch = self.collate(items)
        item = items[0]
        extras: dict[str, Any] = {}
        for name in ("transform", "K"):
            value = getattr(item, name, None)
            if value is not None:
                extras[name] = np.asarray(value, dtype=np.float64)
        return batch, extras


# --------------------------------------------------------------------------------------------------------------------
# Per-pair metrics


def camera_points_at(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray,
                     depth_limit: float | None = None) -> np.ndarray:
    """Back-projected 3D camera points of (M, 2) (u, v) pixels, from (H, W) depth in metres: (M, 3) float64.

    Each pixel is rounded to the nearest integer pixel and that pixel's point is returned (as the reference indexes
    its back-projected depth map). Pixels outside the image, without depth (0 / non-finite) or beyond
    ``depth_limit`` give (0, 0, 0), which :func:`fsi2p.geometry.metrics.inlier_ratio` counts as outliers.
    """
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    depth = np.asarray(depth, dtype=np.float64)
    h, w = depth.shape
    out = np.zeros((pixels.shape[0], 3), dtype=np.float64)
    finite = np.isfinite(pixels).all(axis=1)
    uv = np.zeros((pixels.shape[0], 2), dtype=np.int64)
    uv[finite] = np.floor(pixels[finite] + 0.5).astype(np.int64)
    inside = finite & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    z = np.zeros(pixels.shape[0], dtype=np.float64)
    z[inside] = depth[uv[inside, 1], uv[inside, 0]]
    valid = inside & np.isfinite(z) & (z > 0)
    if depth_limit is not None:
        valid &= z <= depth_limit
    u, v, zv = uv[valid, 0].astype(np.float64), uv[valid, 1].astype(np.float64), z[valid]
    out[valid, 0] = (u - K[0, 2]) * zv / K[0, 0]
    out[valid, 1] = (v - K[1, 2]) * zv / K[1, 1]
    out[valid, 2] = zv
    return out


def camera_points_at_ref(pixels: np.ndarray, depth: np.ndarray, K: np.ndarray,
                         depth_limit: float | None = None) -> np.ndarray:
    """Plain per-pixel loop version of :func:`camera_points_at` (tests compare the two)."""
    out = np.zeros((len(pixels), 3))
    h, w = depth.shape
    for i, (u, v) in enumerate(np.asarray(pixels, dtype=np.float64).reshape(-1, 2)):
        if not (math.isfinite(u) and math.isfinite(v)):
            continue
        iu, iv = int(math.floor(u + 0.5)), int(math.floor(v + 0.5))
        if not (0 <= iu < w and 0 <= iv < h):
            continue
        z = float(depth[iv, iu])
        if not (math.isfinite(z) and z > 0) or (depth_limit is not None and z > depth_limit):
            continue
        out[i] = [(iu - K[0, 2]) * z / K[0, 0], (iv - K[1, 2]) * z / K[1, 1], z]
    return out


def median_valid_depth(depth: np.ndarray, depth_limit: float | None = None) -> float:
    """Median of the valid (finite, > 0, <= depth_limit) depth values in metres; NaN when none (the Mdpt row)."""
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    ok = np.isfinite(d) & (d > 0)
    if depth_limit is not None:
        ok &= d <= depth_limit
    return float(np.median(d[ok])) if ok.any() else math.nan


def coarse_precision(outputs: dict[str, Any]) -> float | None:
    """Coarse PIR = |pred ∩ GT| / |pred| of the patch matches (0 with no prediction), or None when the outputs do
    not carry the GT (``gt_coarse_img_idx`` / ``gt_coarse_pcd_idx``, pairs with bilateral overlap > 0)."""
    keys = ("coarse_img_idx", "coarse_pcd_idx", "gt_coarse_img_idx", "gt_coarse_pcd_idx")
    if any(outputs.get(k) is None for k in keys):
        return None
    pred_i, pred_p, gt_i, gt_p = (np.asarray(outputs[k], dtype=np.int64).reshape(-1) for k in keys)
    if pred_i.size == 0:
        return 0.0
    width = int(max(pred_p.max(initial=0), gt_p.max(initial=0))) + 1
    hit = np.isin(pred_i * width + pred_p, gt_i * width + gt_p)
    return float(hit.mean())


def _ground_truth_patches(model: nn.Module, batch: Any, outputs: dict[str, Any]) -> dict[str, Any]:
    """GT patch matches (bilateral overlap > 0) from ``model.ground_truth_patches`` for the coarse PIR.

    Not part of the timed forward; about a tenth of a forward pass on CPU at toy size.
    """
    if any(k in outputs for k in GT_COARSE_OUTPUTS) or batch.depth is None or batch.transform is None:
        return {}
    gt = model.ground_truth_patches(batch, outputs)
    return {"gt_coarse_img_idx": gt[0], "gt_coarse_pcd_idx": gt[1]}


def subsample_rows(x: torch.Tensor, max_rows: int, generator: torch.Generator) -> torch.Tensor:
    """At most ``max_rows`` rows of (n, d) ``x``, uniformly without replacement (all rows, in order, when n <= max).

    ``generator`` is a CPU generator (the draw does not depend on the device); the rows stay on x's device.
    """
    if x.shape[0] <= max_rows:
        return x
    idx = torch.randperm(x.shape[0], generator=generator)[:max_rows]
    return x[idx.to(x.device)]


def valid_coarse_features(outputs: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor] | None:
    """(valid image patch features (M', d), valid point patch features (N', d)), or None without coarse features.

    Image rows are kept where ``patches.node_masks`` (M,) is true, point rows where ``pcd_node_masks`` (N,) is;
    a missing mask keeps every row. Accepts tensors (on any device) or arrays.
    """
    if outputs.get("img_feats_c") is None or outputs.get("pcd_feats_c") is None:
        return None
    img, pcd = torch.as_tensor(outputs["img_feats_c"]), torch.as_tensor(outputs["pcd_feats_c"])
    img_mask = getattr(outputs.get("patches"), "node_masks", None)
    pcd_mask = outputs.get("pcd_node_masks")
    for name, feats, mask in (("patches.node_masks", img, img_mask), ("pcd_node_masks", pcd, pcd_mask)):
        if mask is not None and tuple(torch.as_tensor(mask).shape) != tuple(feats.shape[:1]):
            raise ValueError(f"{name} has shape {tuple(torch.as_tensor(mask).shape)}, features {tuple(feats.shape)}")
    if img_mask is not None:
        img = img[torch.as_tensor(img_mask, device=img.device).bool()]
    if pcd_mask is not None:
        pcd = pcd[torch.as_tensor(pcd_mask, device=pcd.device).bool()]
    return img, pcd


def coarse_feature_mmd(outputs: dict[str, Any], seed: int, *, max_samples: int = MMD_MAX_SAMPLES,
                       kernel: str = MMD_KERNEL, bandwidths: tuple[float, ...] | None = MMD_BANDWIDTHS
                       ) -> float | None:
    """:func:`fsi2p.models.analysis.mmd` between the valid image and point coarse features of one pair.

    Each side is subsampled to at most ``max_samples`` rows with a CPU generator seeded with ``seed`` (image draw
    first, then point draw). None without coarse features, NaN when a side has no valid patch.
    """
    feats = valid_coarse_features(outputs)
    if feats is None:
        return None
    img, pcd = feats
    if img.shape[0] == 0 or pcd.shape[0] == 0:
        return math.nan
    g = torch.Generator()
    g.manual_seed(int(seed))
    img, pcd = subsample_rows(img, max_samples, g), subsample_rows(pcd, max_samples, g)
    return float(mmd(img, pcd, kernel=kernel, bandwidths=bandwidths))


def _after_forward(model: nn.Module, mmd_seed: int, batch: Any, outputs: dict[str, Any]) -> dict[str, Any]:
    """run_model's post hook: GT patches (when the model can give them) and the coarse-feature MMD, on the device."""
    extra = _ground_truth_patches(model, batch, outputs) if hasattr(model, "ground_truth_patches") else {}
    extra[MMD_OUTPUT] = coarse_feature_mmd(outputs, mmd_seed)
    return extra


@dataclass
class PairOutcome:
    """One pair's evaluation: metrics of each PnP repeat (repeat 0 = seed S) and what the npz stores."""

    scene: str
    image_id: str
    cloud_id: str
    index: int
    metrics: list[dict[str, Any]]  # one evaluate_pair dict per repeat
    registrations: list[Registration]
    corr: Correspondences
    camera_points: np.ndarray
    T_gt: np.ndarray
    K: np.ndarray
    pir: float | None = None
    t_model: float = 0.0
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # optional model outputs kept for visualisation
    level_depths: list[int] | None = None  # interaction depth per level (FS-I2P); None without an interaction
    mmd: float | None = None  # image/point coarse-feature MMD; None without coarse features


def evaluate_batch(model: nn.Module, batch: Any, extras: dict[str, Any], cfg: Config, *, index: int = 0
                   ) -> PairOutcome:
    """Forward once, PnP ``cfg.eval.repeats`` times (seeds eval.seed + r), metrics per repeat."""
    e = cfg.eval
    if batch.depth is None:
        raise FsI2PError(f"pair {index} ({batch.meta.get('scene', '?')}) has no depth: cannot compute IR")
    if batch.transform is None and "transform" not in extras:
        raise FsI2PError(f"pair {index} ({batch.meta.get('scene', '?')}) has no ground-truth transform")
    T_gt = extras.get("transform", None)
    T_gt = np.asarray(batch.transform.detach().cpu().numpy() if T_gt is None else T_gt, dtype=np.float64)
    K = extras.get("K", None)
    K = np.asarray(batch.K.detach().cpu().numpy() if K is None else K, dtype=np.float64)
    depth = batch.depth.detach().cpu().numpy().reshape(batch.depth.shape[-2:])
    eval_points = batch.points[0].detach().cpu().numpy()

    # the MMD subsample seed depends on the config's seed and the pair only (like the data and model RNGs)
    outputs, t_model = run_model(model, batch, (*CORRESPONDENCE_OUTPUTS, *KEPT_OUTPUTS, *GT_COARSE_OUTPUTS),
                                 post=functools.partial(_after_forward, model, derive_seed(cfg.train.seed, 8, index)))
    corr = select_correspondences(outputs, e.num_correspondences, cloud=eval_points)
    cam = camera_points_at(corr.pixels, depth, K, cfg.data.depth_limit)
    mdpt = median_valid_depth(depth, cfg.data.depth_limit)
    scene = str(batch.meta.get("scene", ""))
    results, regs = [], []
    for r in range(e.repeats):
        reg = solve_correspondences(corr, K, pnp_backend=e.pnp_backend, iterations=e.pnp_iterations,
                                    reprojection_error=scaled_radius(e.reprojection_error, batch.pixel_scale),
                                    confidence=e.confidence,
                                    seed=e.seed + r)
        regs.append(reg)
        # A failed RANSAC returns no pose (the reference would score OpenCV's zero rvec/tvec, i.e. the identity,
        # which is exactly right for a pair whose cloud is expressed in that camera's frame).
        T_est = reg.transform if reg.success else None
        results.append(M.evaluate_pair(T_gt, T_est, corr.points, cam, eval_points, scene=scene,
                                       median_depth=mdpt, ir_threshold=e.inlier_radius,
                                       rr_threshold=e.rmse_threshold))
    kept = {k: np.asarray(outputs[k]) for k in KEPT_OUTPUTS if outputs.get(k) is not None}
    # the RMSE cloud's moments let a later tool score any other estimate of this pair exactly (match_quality --oracle)
    kept["cloud_mean"], kept["cloud_second_moment"] = M.cloud_moments(eval_points)
    depths = outputs.get("level_depths")
    mmd_value = outputs.get(MMD_OUTPUT)
    return PairOutcome(scene=scene, image_id=str(batch.meta.get("image_id", "")),
                       cloud_id=str(batch.meta.get("cloud_id", "")), index=index, metrics=results,
                       registrations=regs, corr=corr, camera_points=cam, T_gt=T_gt, K=K,
                       pir=coarse_precision(outputs), t_model=t_model, arrays=kept,
                       level_depths=None if depths is None else [int(d) for d in np.asarray(depths).reshape(-1)],
                       mmd=None if mmd_value is None else float(mmd_value))


# --------------------------------------------------------------------------------------------------------------------
# Summary


def _std(values: list[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.std()) if v.size else math.nan


def _finite_mean(values: list[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def repeat_statistics(outcomes: list[PairOutcome], seeds: list[int]) -> dict[str, Any]:
    """RR (and RRE/RTE means) of each PnP repeat, scene-balanced, with their mean / std (population) over repeats."""
    per_repeat = [M.aggregate([o.metrics[r] for o in outcomes]) for r in range(len(seeds))]
    order = per_repeat[0]["scene_order"]

    def stats(pick: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
        rr = [float(pick(s)["rr"]) for s in per_repeat]
        rre = [float(pick(s)["rre_mean"]) for s in per_repeat]
        rte = [float(pick(s)["rte_mean"]) for s in per_repeat]
        return {"rr_values": rr, "rr_mean": float(np.mean(rr)), "rr_std": float(np.std(rr)),
                "rr_min": float(np.min(rr)), "rr_max": float(np.max(rr)),
                "rre_mean": _finite_mean(rre), "rre_std": _std(rre),
                "rte_mean": _finite_mean(rte), "rte_std": _std(rte)}

    return {"seeds": list(seeds), "scenes": {s: stats(lambda x, s=s: x["scenes"][s]) for s in order},
            "mean": stats(lambda x: x["mean"]), "pair_average": stats(lambda x: x["pair_average"])}


def pir_statistics(outcomes: list[PairOutcome], order: list[str]) -> dict[str, Any] | None:
    """Scene-balanced coarse PIR (per-scene mean over pairs, then mean over scenes); None when not available."""
    if not outcomes or any(o.pir is None for o in outcomes):
        return None
    scenes = {s: float(np.mean([o.pir for o in outcomes if o.scene == s])) for s in order}
    return {"scenes": scenes, "mean": float(np.mean(list(scenes.values()))),
            "pair_average": float(np.mean([o.pir for o in outcomes]))}


def depth_statistics(outcomes: list[PairOutcome], l_max: int = 0) -> dict[str, Any] | None:
    """Distribution of the interaction depth chosen per level, pooled over the pairs that report ``level_depths``
    (the rebuttal's table); None when no pair does (no interaction, e.g. the baseline).

    Columns are depths 0 .. max(l_max, largest depth seen). Returns {"num_pairs", "l_max", "levels": [{"level"
    (1 = finest), "counts" (l_max + 1,), "percent" (l_max + 1,), "mean"}]}.
    """
    records = [o.level_depths for o in outcomes if o.level_depths is not None]
    if not records:
        return None
    width = max(int(l_max), max((max(r, default=0) for r in records), default=0))
    table = depth_distribution(records, l_max=width)
    levels = [{"level": k + 1, "counts": table.counts[k].tolist(), "percent": table.percent[k].tolist(),
               "mean": float(table.mean[k])} for k in range(table.counts.shape[0])]
    return {"num_pairs": len(records), "l_max": width, "levels": levels}


def mmd_statistics(outcomes: list[PairOutcome]) -> dict[str, Any] | None:
    """Mean / median over pairs of the coarse-feature MMD (pairs with a finite value), with the kernel used;
    None when no pair has coarse features."""
    values = [o.mmd for o in outcomes if o.mmd is not None]
    if not values:
        return None
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return {"mean": float(v.mean()) if v.size else math.nan, "median": float(np.median(v)) if v.size else math.nan,
            "num_pairs": int(v.size), "num_missing": len(values) - int(v.size), "kernel": MMD_KERNEL,
            "bandwidths": list(MMD_BANDWIDTHS), "squared": False, "max_samples": MMD_MAX_SAMPLES,
            "features": "img_feats_c[patches.node_masks] vs pcd_feats_c[pcd_node_masks]"}


def depth_markdown(depths: dict[str, Any] | None) -> list[str]:
    """The depth section of metrics.md (the table of :meth:`fsi2p.models.analysis.DepthDistribution.to_markdown`)."""
    lines = ["", "## Interaction depths", ""]
    if depths is None:
        return lines + ["No interaction: the model reports no level_depths (e.g. the 2D3D-MATR baseline)."]
    levels = depths["levels"]
    table = DepthDistribution(torch.tensor([lv["counts"] for lv in levels], dtype=torch.long),
                              torch.tensor([lv["percent"] for lv in levels], dtype=torch.float64),
                              torch.tensor([lv["mean"] for lv in levels], dtype=torch.float64))
    return lines + [f"% of the {depths['num_pairs']} pair(s) running each number of MLayers per level "
                    "(level 1 = finest, 24x32 at full size); the mean depth in brackets.", "", table.to_markdown()]


def mmd_markdown(stats: dict[str, Any] | None) -> list[str]:
    """The MMD line of metrics.md."""
    lines = ["", "## Image-point feature gap (MMD)", ""]
    if stats is None:
        return lines + ["No coarse features (img_feats_c / pcd_feats_c) in the model outputs."]
    sigmas = ", ".join(f"{b:g}" for b in stats["bandwidths"])
    missing = f"; {stats['num_missing']} pair(s) without a valid patch on one side" if stats["num_missing"] else ""
    return lines + [f"MMD between the valid image and point coarse patch features ({stats['kernel']} kernel, "
                    f"σ = {sigmas}; at most {stats['max_samples']} patches of each side per pair): mean "
                    f"{_fmt(stats['mean'], 1.0, 4)}, median {_fmt(stats['median'], 1.0, 4)} over "
                    f"{stats['num_pairs']} pair(s){missing}."]


def _fmt(value: Any, scale: float, decimals: int) -> str:
    if value is None or not math.isfinite(float(value)):
        return "-"
    return f"{float(value) * scale:.{decimals}f}"


def extra_markdown(summary: dict[str, Any]) -> str:
    """The sections :func:`fsi2p.geometry.report.render_markdown` does not know: PnP repeats, coarse PIR,
    interaction depths, MMD."""
    order = summary["scene_order"]
    lines: list[str] = []
    rep = summary["repeats"]
    seeds = rep["seeds"]
    lines += ["", "## PnP repeats", "",
              f"RANSAC is random: PnP ran {len(seeds)} time(s) per pair with seeds {seeds[0]}..{seeds[-1]} "
              f"(the tables above are seed {seeds[0]}). Std is over repeats (population).", ""]
    rows = (("RR mean (%)", "rr_mean", 100.0, 1), ("RR std (%)", "rr_std", 100.0, 2),
            ("RR min (%)", "rr_min", 100.0, 1), ("RR max (%)", "rr_max", 100.0, 1),
            ("RRE mean (°)", "rre_mean", 1.0, 2), ("RTE mean (m)", "rte_mean", 1.0, 3))
    lines.append("| Metric | " + " | ".join([*order, "Mean"]) + " |")
    lines.append("|" + "|".join(["---"] + ["---:"] * (len(order) + 1)) + "|")
    for label, key, scale, dec in rows:
        cells = [_fmt(rep["scenes"][s][key], scale, dec) for s in order] + [_fmt(rep["mean"][key], scale, dec)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    pir = summary.get("coarse_pir")
    if pir is not None:
        lines += ["", "## Coarse matching", "", "PIR: precision of the coarse patch matches against every GT patch "
                  "pair with bilateral overlap > 0.", ""]
        lines.append("| Metric | " + " | ".join([*order, "Mean"]) + " |")
        lines.append("|" + "|".join(["---"] + ["---:"] * (len(order) + 1)) + "|")
        lines.append("| PIR (%) | " + " | ".join([_fmt(pir["scenes"][s], 100.0, 1) for s in order]
                                                + [_fmt(pir["mean"], 100.0, 1)]) + " |")
    if "depths" in summary:
        lines += depth_markdown(summary["depths"])
    if "mmd" in summary:
        lines += mmd_markdown(summary["mmd"])
    t = summary.get("timings") or {}
    if t:
        lines += ["", "## Timings (mean per pair)", "",
                  f"model forward {t['model_s_mean'] * 1e3:.1f} ms, PnP {t['pnp_s_mean'] * 1e3:.1f} ms per repeat "
                  f"({t['device']})."]
    return "\n".join(lines) + "\n"


def pair_record(o: PairOutcome, file: str) -> dict[str, Any]:
    """The per-pair entry of metrics.json (repeat 0 metrics + RR of every repeat)."""
    m = dict(o.metrics[0])
    m.update(image_id=o.image_id, cloud_id=o.cloud_id, index=o.index, file=file,
             rr_repeats=[float(x["rr"]) for x in o.metrics], num_inliers=o.registrations[0].num_inliers)
    if o.pir is not None:
        m["pir"] = o.pir
    if o.level_depths is not None:
        m["level_depths"] = list(o.level_depths)
    if o.mmd is not None:
        m["mmd"] = o.mmd
    return m


# --------------------------------------------------------------------------------------------------------------------
# Output files


_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _safe_name(text: str, fallback: str) -> str:
    name = _SAFE.sub("_", text).strip("._")
    return name or fallback


def pair_file(o: PairOutcome, taken: set[str]) -> str:
    """``pairs/<scene>/<image_id>_<cloud_id>.npz`` (relative to OUT); the dataset index is appended on a clash."""
    scene = _safe_name(o.scene, "scene")
    stem = _safe_name(f"{o.image_id}_{o.cloud_id}", f"pair{o.index}")
    rel = f"{PAIRS_DIR}/{scene}/{stem}.npz"
    if rel in taken:
        rel = f"{PAIRS_DIR}/{scene}/{stem}_{o.index}.npz"
    taken.add(rel)
    return rel


def _plain(obj: Any) -> Any:
    """JSON-ready copy: NaN/inf -> None, numpy scalars -> Python numbers."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_pair_npz(path: Path, o: PairOutcome, record: dict[str, Any]) -> None:
    """Per-pair arrays for later visualisation (np.load(path) works without allow_pickle)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    regs = o.registrations
    arrays = {
        "corr_pixels": o.corr.pixels.astype(np.float32), "corr_points": o.corr.points.astype(np.float32),
        "corr_scores": o.corr.scores.astype(np.float32), "camera_points": o.camera_points.astype(np.float32),
        "inliers": regs[0].inliers, "T_est": regs[0].transform, "T_gt": o.T_gt, "K": o.K,
        "T_est_repeats": np.stack([r.transform for r in regs]), "inliers_repeats": np.stack([r.inliers for r in regs]),
        "seeds": np.asarray(record["seeds"], dtype=np.int64),
        "metrics": np.asarray(json.dumps(_plain(record["metrics"]), sort_keys=True)),
        "timings": np.asarray(json.dumps({"model": o.t_model, "pnp": [r.timings.get("pnp", math.nan) for r in regs]})),
        "scene": np.asarray(o.scene), "image_id": np.asarray(o.image_id), "cloud_id": np.asarray(o.cloud_id),
    }
    arrays.update(o.arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def _commit(staging: Path, out: Path) -> None:
    """Move the finished outputs into ``out`` (pairs/ first, metrics.json last), replacing older ones there."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        if out.exists():
            out.rmdir()
        os.replace(staging, out)
        return
    for name in (PAIRS_DIR, "metrics.md", "metrics.json"):
        src, dst = staging / name, out / name
        if not src.exists():
            continue
        if dst.is_dir() and not dst.is_symlink():
            replace_folder(src, dst)
        else:
            os.replace(src, dst)
    shutil.rmtree(staging, ignore_errors=True)


# --------------------------------------------------------------------------------------------------------------------
# The loop


def _progress(total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="eval", unit="pair", disable=not sys.stderr.isatty(), leave=False,
                dynamic_ncols=True)


def _info(message: str) -> None:
    from tqdm import tqdm

    tqdm.write(f"[fsi2p eval] {message}", file=sys.stderr)


@dataclass
class EvalRun:
    """Everything one evaluation needs, loaded and checked before anything is written."""

    cfg: Config
    split: str
    model: nn.Module
    loader: DataLoader
    num_pairs: int
    device: torch.device
    seeds: list[int]
    checkpoint: str
    weights_file: Path
    meta: dict[str, str]
    data_root: str
    max_pairs: int | None


def load_evaluation(checkpoint: str | os.PathLike, data_root: str | os.PathLike, *, split: str | None = None,
                    pnp_backend: str | None = None, repeats: int | None = None, seed: int | None = None,
                    max_pairs: int | None = None, overrides: list[str] | tuple[str, ...] = (), device: str = "auto",
                    data: DataSource | None = None, model_builder: Callable[[Any], nn.Module] | None = None
                    ) -> EvalRun:
    """The checkpoint's model and config (with the evaluation's overrides) and a loader over ``split``."""
    weights_file = ckpt.find_weights(checkpoint)
    state, stored = ckpt.load_weights(weights_file, device="cpu")
    cfg, split = eval_config(stored, data_root=data_root, split=split, pnp_backend=pnp_backend, repeats=repeats,
                             seed=seed, overrides=overrides)
    dev = resolve_device(device)
    source = data or default_data_source()
    view = _test_view(cfg)
    dataset = source.dataset(view, split)
    if dataset is None or len(dataset) == 0:  # type: ignore[arg-type]
        raise FsI2PError(f"{data_root}: the {split!r} split has no pairs"
                         + (f" with overlap >= {cfg.data.overlap_threshold}" if cfg.data.overlap_threshold else ""))
    if max_pairs is not None:
        dataset = Subset(dataset, range(min(max_pairs, len(dataset))))  # type: ignore[arg-type]
    model = (model_builder or default_model_builder)(cfg.model)
    ckpt.load_model_state(model, state, str(weights_file))
    model.to(dev).eval()
    if dev.type == "cuda":
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
    workers = cfg.data.num_workers
    g = torch.Generator()
    g.manual_seed(derive_seed(cfg.train.seed, 6))
    # Data and model RNGs come from the config's seed, not from --seed: --seed S only picks the PnP seeds, so
    # repeat r of seed S is exactly repeat 0 of seed S + r.
    loader = DataLoader(SeededDataset(dataset, derive_seed(cfg.train.seed, 5)), batch_size=1, shuffle=False,
                        collate_fn=_KeepGroundTruth(source.collate(view, split)), num_workers=workers,
                        worker_init_fn=worker_init_fn, generator=g, prefetch_factor=2 if workers > 0 else None)
    return EvalRun(cfg=cfg, split=split, model=model, loader=loader, num_pairs=len(dataset),  # type: ignore[arg-type]
                   device=dev, seeds=[cfg.eval.seed + r for r in range(cfg.eval.repeats)], checkpoint=str(checkpoint),
                   weights_file=weights_file, meta=ckpt.read_metadata(weights_file), data_root=str(data_root),
                   max_pairs=max_pairs)


def iterate_outcomes(run: EvalRun, staging: Path) -> tuple[list[PairOutcome], list[dict[str, Any]]]:
    """Evaluate every pair (each under its own seed); per-pair arrays go to ``staging/pairs``."""
    outcomes: list[PairOutcome] = []
    records: list[dict[str, Any]] = []
    taken: set[str] = set()
    bar = _progress(run.num_pairs)
    try:
        for i, (batch, extras) in enumerate(run.loader):
            with seeded(derive_seed(run.cfg.train.seed, 7, i), run.device):
                o = evaluate_batch(run.model, batch, extras, run.cfg, index=i)
            rel = pair_file(o, taken)
            rec = pair_record(o, rel)
            write_pair_npz(staging / rel, o, {"seeds": run.seeds, "metrics": rec})
            outcomes.append(o)
            records.append(rec)
            bar.update(1)
            bar.set_postfix(RR=f"{np.mean([x.metrics[0]['rr'] for x in outcomes]) * 100:.1f}%")
    finally:
        bar.close()
    return outcomes, records


def summarise(run: EvalRun, outcomes: list[PairOutcome], records: list[dict[str, Any]], elapsed: float
              ) -> dict[str, Any]:
    """The reference's aggregation plus RANSAC repeats, coarse PIR, DLAS depths, MMD, timings and per-pair rows."""
    summary = M.aggregate([o.metrics[0] for o in outcomes])
    summary["repeats"] = repeat_statistics(outcomes, run.seeds)
    summary["coarse_pir"] = pir_statistics(outcomes, summary["scene_order"])
    summary["depths"] = depth_statistics(outcomes, run.cfg.model.policy.l_max)
    summary["mmd"] = mmd_statistics(outcomes)
    pnp_times = [r.timings.get("pnp", math.nan) for o in outcomes for r in o.registrations]
    summary["timings"] = {"device": str(run.device), "model_s_mean": _finite_mean([o.t_model for o in outcomes]),
                          "pnp_s_mean": _finite_mean(pnp_times), "elapsed_s": elapsed}
    summary["pairs"] = records
    return summary


def report_settings(run: EvalRun) -> dict[str, Any]:
    e, d = run.cfg.eval, run.cfg.data
    return default_settings(
        pnp_backend=e.pnp_backend, max_iterations=e.pnp_iterations, reprojection_error=e.reprojection_error,
        confidence=e.confidence, seed=e.seed, ir_threshold=e.inlier_radius, rr_threshold=e.rmse_threshold,
        checkpoint=run.checkpoint, weights=str(run.weights_file), config=run.cfg.name,
        checkpoint_step=run.meta.get("fsi2p.step"), checkpoint_epoch=run.meta.get("fsi2p.epoch"),
        split=run.split, repeats=e.repeats, seeds=run.seeds, num_correspondences=e.num_correspondences,
        max_pairs=run.max_pairs, device=str(run.device),
        matching={**asdict(run.cfg.model.matching), "patch_stride": run.cfg.model.patches.stride},
        data={"root": run.data_root, "format": d.format, "image_size": d.image_size,
              "test_max_points": d.test_max_points, "overlap_threshold": d.overlap_threshold,
              "neighbor_limits": d.neighbor_limits, "grayscale": d.grayscale, "depth_limit": d.depth_limit,
              "dataset_seed": run.cfg.train.seed,
              # pixel radii (the RANSAC threshold too) are given at this width, scaled to the image's
              "pixel_reference_width": d.pixel_reference_width})


def evaluate(checkpoint: str | os.PathLike, data_root: str | os.PathLike, out: str | os.PathLike, *,
             verbose: bool = True, **options: Any) -> dict[str, Any]:
    """Evaluate ``checkpoint`` on a split of the prepared dataset ``data_root``; write the report into ``out``.

    load (:func:`load_evaluation`, whose keyword ``options`` these are) -> iterate (:func:`iterate_outcomes`) ->
    summarise (:func:`summarise`) -> write (staged beside ``out``, moved in at the end: on any error nothing
    appears in ``out``). Returns the payload of metrics.json ({"title", "settings", "summary"}).
    """
    t_start = time.perf_counter()
    out = Path(os.path.abspath(out))  # "." has no name to stage beside
    run = load_evaluation(checkpoint, data_root, **options)
    e = run.cfg.eval
    if verbose:
        _info(f"{run.num_pairs} pair(s) of {run.split!r} from {data_root}; {run.weights_file} ({run.cfg.name}) on "
              f"{run.device}; PnP {e.pnp_backend} x{e.repeats} (seeds {run.seeds[0]}..{run.seeds[-1]})")
    staging = out.parent / f".{out.name}.eval-tmp-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        staging.mkdir(parents=True)
        outcomes, records = iterate_outcomes(run, staging)
        summary = summarise(run, outcomes, records, time.perf_counter() - t_start)
        title = f"fsi2p eval: {run.cfg.name} on {run.split} ({Path(data_root).name})"
        json_path, md_path = write_report(summary, staging, title=title, settings=report_settings(run))
        md_path.write_text(md_path.read_text() + extra_markdown(summary))
        payload = json.loads(json_path.read_text())
        _commit(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if verbose:
        m, rep = summary["mean"], summary["repeats"]["mean"]
        _info(f"RR {m['rr'] * 100:.1f}% (repeats {rep['rr_mean'] * 100:.1f} ± {rep['rr_std'] * 100:.1f}%), "
              f"IR {m['ir'] * 100:.1f}%, FMR {m['fmr'] * 100:.1f}% over {len(summary['scene_order'])} scene(s), "
              f"{run.num_pairs} pair(s) -> {out / 'metrics.md'}")
    return payload


# --------------------------------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True,
                        help="checkpoint folder, its model.safetensors, or a run folder (uses checkpoints/last)")
    parser.add_argument("--data", required=True, help="prepared dataset folder (metadata/ + data/)")
    parser.add_argument("--split", default=None, help="split to evaluate (default: the config's data.test_split)")
    parser.add_argument("--out", required=True, help="output folder: metrics.json, metrics.md, pairs/")
    parser.add_argument("--pnp", default=None,
                        help=f"PnP backend: {' | '.join(PNP_BACKENDS)} (default: eval.pnp_backend)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="PnP runs per pair with seeds S..S+N-1; reports RR mean and std (default: eval.repeats)")
    parser.add_argument("--seed", type=int, default=None, help="first PnP seed S (default: eval.seed)")
    parser.add_argument("--max-pairs", type=int, default=None, help="evaluate only the first N pairs")
    parser.add_argument("--device", default="auto", help="auto (cuda when available), cpu, cuda, cuda:N")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="eval.* / data.* / model.matching.* / model.patches.stride overrides, e.g. "
                        "eval.num_correspondences=500 model.matching.fine_topk=2 data.num_workers=0")
    _accept_overrides_anywhere(parser)


def check_arguments(args: argparse.Namespace) -> None:
    """The command line's own checks (one-line errors before anything is loaded)."""
    out = Path(os.path.abspath(args.out))
    if out.exists() and not out.is_dir():
        raise FsI2PError(f"--out {out}: exists and is not a folder")
    if args.max_pairs is not None and args.max_pairs < 1:
        raise FsI2PError(f"--max-pairs must be >= 1, got {args.max_pairs}")
    if not Path(args.data).is_dir():
        raise FsI2PError(f"--data {args.data}: dataset folder not found")


def run(args: argparse.Namespace, *, data: DataSource | None = None,
        model_builder: Callable[[Any], nn.Module] | None = None) -> int:
    check_arguments(args)
    evaluate(args.checkpoint, args.data, args.out, split=args.split, pnp_backend=args.pnp, repeats=args.repeats,
             seed=args.seed, max_pairs=args.max_pairs, overrides=list(args.overrides), device=args.device,
             data=data, model_builder=model_builder)
    return 0


def main(argv: list[str] | None = None, *, data: DataSource | None = None,
         model_builder: Callable[[Any], nn.Module] | None = None) -> int:
    """``fsi2p eval`` with injectable data/model (tests run their stand-ins through the real CLI code)."""
    from fsi2p.cli import run_subcommand

    return run_subcommand("fsi2p eval", add_arguments, run, argv, data=data, model_builder=model_builder)

"""What an evaluation measures beside the protocol's IR / FMR / RR: camera points of the matches, coarse PIR,
the image/point coarse-feature MMD (the paper's appendix A) and the depths DLAS picked (the rebuttal's table), with
their summaries over pairs and their Markdown."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from fsi2p.models.analysis import DepthDistribution, depth_distribution, mmd

GT_COARSE_OUTPUTS = ("gt_coarse_img_idx", "gt_coarse_pcd_idx")  # optional: enables the coarse PIR


MMD_OUTPUT = "coarse_mmd"  # added by the post-forward hook: the pair's image/point coarse-feature MMD


# The features are L2-normalised (distances in [0, 2]), so one fixed bandwidth set suits every model and keeps the
# numbers comparable across pairs and models (the median heuristic of analysis.mmd would change the kernel per pair).
MMD_KERNEL = "rbf"


MMD_BANDWIDTHS = (0.5, 1.0, 2.0)


MMD_MAX_SAMPLES = 512  # per side and pair: 512 x 512 kernel matrices keep the MMD cheap next to the forward pass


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


def ground_truth_patches(model: nn.Module, batch: Any, outputs: dict[str, Any]) -> dict[str, Any]:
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


def after_forward(model: nn.Module, mmd_seed: int, batch: Any, outputs: dict[str, Any]) -> dict[str, Any]:
    """run_model's post hook: GT patches (when the model can give them) and the coarse-feature MMD, on the device."""
    extra = ground_truth_patches(model, batch, outputs) if hasattr(model, "ground_truth_patches") else {}
    extra[MMD_OUTPUT] = coarse_feature_mmd(outputs, mmd_seed)
    return extra


def pir_statistics(outcomes: list[Any], order: list[str]) -> dict[str, Any] | None:
    """Scene-balanced coarse PIR (per-scene mean over pairs, then mean over scenes); None when not available."""
    if not outcomes or any(o.pir is None for o in outcomes):
        return None
    scenes = {s: float(np.mean([o.pir for o in outcomes if o.scene == s])) for s in order}
    return {"scenes": scenes, "mean": float(np.mean(list(scenes.values()))),
            "pair_average": float(np.mean([o.pir for o in outcomes]))}


def depth_statistics(outcomes: list[Any], l_max: int = 0) -> dict[str, Any] | None:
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


def mmd_statistics(outcomes: list[Any]) -> dict[str, Any] | None:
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
                    f"{fmt(stats['mean'], 1.0, 4)}, median {fmt(stats['median'], 1.0, 4)} over "
                    f"{stats['num_pairs']} pair(s){missing}."]


def fmt(value: Any, scale: float, decimals: int) -> str:
    if value is None or not math.isfinite(float(value)):
        return "-"
    return f"{float(value) * scale:.{decimals}f}"


def decision_statistics(outcomes: list[Any], settings: Any) -> dict[str, Any]:
    """How the registration decision did against the truth (RMSE < ``eval.rmse_threshold``), per RANSAC repeat and
    their mean: precision = right poses among the accepted ones (None when none was accepted), recall = accepted
    among the right ones (None when none was right), and the counts. ``outcomes`` carry ``metrics`` and
    ``decisions`` per repeat."""
    per_repeat = []
    for r in range(len(outcomes[0].metrics) if outcomes else 0):
        right = [bool(o.metrics[r]["rr"]) for o in outcomes]
        accepted = [o.decisions[r].registered for o in outcomes]
        tp = sum(a and t for a, t in zip(accepted, right))
        per_repeat.append({"accepted": sum(accepted), "right": sum(right), "accepted_right": tp,
                           "precision": tp / sum(accepted) if any(accepted) else None,
                           "recall": tp / sum(right) if any(right) else None})

    def mean_of(key: str) -> float | None:
        values = [x[key] for x in per_repeat if x[key] is not None]
        return float(np.mean(values)) if values else None

    rule = {k: getattr(settings, k) for k in ("min_inliers", "min_inlier_ratio", "min_match_score",
                                              "min_depth_agreement", "min_inliers_without_depth")}
    return {"rule": rule, "num_pairs": len(outcomes), "repeats": per_repeat, "precision": mean_of("precision"),
            "recall": mean_of("recall"), "accepted_mean": mean_of("accepted"), "right_mean": mean_of("right")}


def decision_markdown(stats: dict[str, Any] | None) -> list[str]:
    if not stats or not stats["repeats"]:
        return []
    rule = stats["rule"]
    return ["", f"Registration decision ({rule['min_inliers']} inliers, inlier ratio {rule['min_inlier_ratio']:g}, "
                f"match score {rule['min_match_score']:g}, depth agreement {rule['min_depth_agreement']:g}): precision "
                f"{fmt(stats['precision'], 100.0, 1)} %, recall {fmt(stats['recall'], 100.0, 1)} % "
                f"({stats['accepted_mean']:.1f} of {stats['num_pairs']} pairs accepted, "
                f"{stats['right_mean']:.1f} right, "
                f"mean over the RANSAC repeats)"]


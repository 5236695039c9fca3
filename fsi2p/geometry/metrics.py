"""Registration metrics and their aggregation, following 2D3D-MATR's eval.py.

Per pair: IR (fraction of matches within 0.05 m under the GT transform), FMR = [IR >= 0.1], RMSE of the cloud under
GT vs estimate, RR = [RMSE < 0.1 m] (0 with fewer than 4 matches), RRE (degrees) and RTE (metres).
Aggregation: per-scene means, then the mean over scenes (scene-balanced). RRE/RTE means and medians use only the
successful pairs (RR = 1) of each scene. Pair-averaged numbers are given beside them, clearly labelled.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any, Iterable

import numpy as np

from fsi2p.errors import FsI2PError

IR_THRESHOLD = 0.05  # m, "acceptance_radius"
FMR_THRESHOLD = 0.1  # IR needed for a pair to count as a feature match
RR_THRESHOLD = 0.1  # m, RMSE for a registration to count as recalled
MIN_CORRESPONDENCES = 4  # the reference runs PnP only with >= 4 matches; RR = 0 below

# Per-pair keys averaged per scene over all pairs, and keys averaged only over a scene's successful pairs.
PAIR_MEAN_KEYS = ("ir", "fmr", "rr", "num_corr")
SUCCESS_KEYS = ("rre", "rte")


def relative_rotation_error(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic angle between (3, 3) rotations in degrees: arccos(clip((tr(R_est^T R_gt) - 1) / 2, -1, 1))."""
    R_est = np.asarray(R_est, dtype=np.float64)
    R_gt = np.asarray(R_gt, dtype=np.float64)
    c = (np.trace(R_est.T @ R_gt) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def relative_translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """||t_gt - t_est|| in metres for (3,) translations (not of the relative transform, as the reference)."""
    return float(np.linalg.norm(np.asarray(t_gt, np.float64).reshape(3) - np.asarray(t_est, np.float64).reshape(3)))


def registration_rmse(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """sqrt(mean_i ||T_gt p_i - T_est p_i||^2) over (N, 3) ``points`` (the evaluation cloud), in metres."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if points.shape[0] == 0:
        raise FsI2PError("registration_rmse needs a non-empty evaluation cloud")
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    # T_gt p - T_est p = (R_gt - R_est) p + (t_gt - t_est): one matmul instead of two transforms.
    diff = points @ (T_gt[:3, :3] - T_est[:3, :3]).T + (T_gt[:3, 3] - T_est[:3, 3])
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


def cloud_moments(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean (3,), second moment E[p p^T] (3, 3)) of an (N, 3) evaluation cloud: all :func:`rmse_from_moments` needs,
    so an evaluation's per-pair file can score any later estimate without the cloud."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if points.shape[0] == 0:
        raise FsI2PError("cloud_moments needs a non-empty evaluation cloud")
    return points.mean(axis=0), points.T @ points / points.shape[0]


def rmse_from_moments(T_est: np.ndarray, T_gt: np.ndarray, mean: np.ndarray, second: np.ndarray) -> float:
    """:func:`registration_rmse` from the cloud's moments: with A = R_gt - R_est, b = t_gt - t_est,
    E||A p + b||^2 = tr(A E[p p^T] A^T) + 2 b^T A E[p] + ||b||^2."""
    T_est = np.asarray(T_est, dtype=np.float64)
    T_gt = np.asarray(T_gt, dtype=np.float64)
    A, b = T_gt[:3, :3] - T_est[:3, :3], T_gt[:3, 3] - T_est[:3, 3]
    ms = np.trace(A @ np.asarray(second, dtype=np.float64) @ A.T) + 2.0 * b @ A @ np.asarray(mean, np.float64) + b @ b
    return float(np.sqrt(max(ms, 0.0)))


def inlier_mask(cloud_points: np.ndarray, camera_points: np.ndarray, T_gt: np.ndarray,
                threshold: float = IR_THRESHOLD) -> np.ndarray:
    """(M,) bool: ||T_gt p - q|| < threshold for each match.

    cloud_points: (M, 3) matched points in the cloud frame (p).
    camera_points: (M, 3) back-projected 3D points of the matched pixels in the camera frame (q); pixels without
    depth have q = (0, 0, 0) and always count as outliers.
    """
    p = np.asarray(cloud_points, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(camera_points, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] != q.shape[0]:
        raise FsI2PError(f"inlier_ratio got {p.shape[0]} cloud points but {q.shape[0]} camera points")
    T_gt = np.asarray(T_gt, dtype=np.float64)
    dist = np.linalg.norm(p @ T_gt[:3, :3].T + T_gt[:3, 3] - q, axis=1)
    # The reference relies on q = 0 being far from any transformed point; we make it explicit (same result
    # unless a cloud point sits within `threshold` of the camera centre).
    has_depth = np.any(q != 0.0, axis=1)
    return (dist < threshold) & has_depth


def inlier_ratio(cloud_points: np.ndarray, camera_points: np.ndarray, T_gt: np.ndarray,
                 threshold: float = IR_THRESHOLD) -> float:
    """mean(:func:`inlier_mask`) over matches (the protocol's IR); empty -> 0."""
    mask = inlier_mask(cloud_points, camera_points, T_gt, threshold)
    return float(np.mean(mask)) if mask.size else 0.0


def depth_agreement(T: np.ndarray, cloud: np.ndarray, depth: np.ndarray, K: np.ndarray, tolerance: float) -> float:
    """How well the cloud seen through ``T`` (cloud -> camera) fits the image's depth: of the points that project
    into the (H, W) ``depth`` map (metres, 0 = invalid) onto a valid pixel, the fraction whose z is within
    ``tolerance`` metres of it (0.0 when none lands on valid depth). A pose check that needs no ground truth:
    a right pose puts the cloud on the surfaces the depth map measured, a near miss a few centimetres off them."""
    pts = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    cam = pts @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    cam = cam[cam[:, 2] > 1e-6]
    h, w = depth.shape
    u = np.round(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(np.int64)
    v = np.round(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    measured = depth[v[inside], u[inside]]
    valid = measured > 0
    if not valid.any():
        return 0.0
    return float(np.mean(np.abs(measured[valid] - cam[inside, 2][valid]) < tolerance))


def evaluate_pair(T_gt: np.ndarray, T_est: np.ndarray | None, cloud_points: np.ndarray,
                  camera_points: np.ndarray, eval_points: np.ndarray, *, scene: str = "",
                  median_depth: float | None = None, ir_threshold: float = IR_THRESHOLD,
                  fmr_threshold: float = FMR_THRESHOLD, rr_threshold: float = RR_THRESHOLD) -> dict[str, Any]:
    """All per-pair metrics of one registration.

    T_gt: (4, 4) ground-truth cloud -> camera. T_est: (4, 4) estimate (used whatever the solver's success flag,
    as the reference), or None when no registration was run.
    cloud_points: (M, 3) matched cloud points; camera_points: (M, 3) back-projected matched pixels (0 = no depth).
    eval_points: (N, 3) the evaluation cloud for RMSE (the stage-0 cloud fed to the model).
    scene / median_depth: carried into the result for :func:`aggregate`.

    Returns {"scene", "num_corr", "ir", "fmr", "rr", "rmse", "rre", "rte", "median_depth"}; rmse/rre/rte are NaN
    when no estimate was used (fewer than 4 matches or T_est None). RR is 0 with fewer than 4 matches.
    """
    num_corr = int(np.asarray(cloud_points).reshape(-1, 3).shape[0])
    ir = inlier_ratio(cloud_points, camera_points, T_gt, ir_threshold)
    result: dict[str, Any] = {"scene": scene, "num_corr": num_corr, "ir": ir, "fmr": float(ir >= fmr_threshold),
                              "rr": 0.0, "rmse": math.nan, "rre": math.nan, "rte": math.nan,
                              "median_depth": math.nan if median_depth is None else float(median_depth)}
    if T_est is None or num_corr < MIN_CORRESPONDENCES:
        return result
    T_gt = np.asarray(T_gt, dtype=np.float64)
    T_est = np.asarray(T_est, dtype=np.float64)
    rmse = registration_rmse(T_est, T_gt, eval_points)
    result.update(rmse=rmse, rr=float(rmse < rr_threshold),
                  rre=relative_rotation_error(T_est[:3, :3], T_gt[:3, :3]),
                  rte=relative_translation_error(T_est[:3, 3], T_gt[:3, 3]))
    return result


def _mean(values: Iterable[float]) -> float:
    v = np.asarray(list(values), dtype=np.float64)
    return float(v.mean()) if v.size else math.nan


def _median(values: Iterable[float]) -> float:
    v = np.asarray(list(values), dtype=np.float64)
    return float(np.median(v)) if v.size else math.nan


def _nanmean(values: Iterable[float]) -> float:
    v = np.asarray(list(values), dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def _summarise(pairs: list[dict[str, Any]]) -> dict[str, Any]:
    """Means over ``pairs`` of the per-pair metrics, RRE/RTE mean/median over successes, median depth, counts."""
    out: dict[str, Any] = {"num_pairs": len(pairs), "num_success": int(sum(p["rr"] > 0 for p in pairs))}
    for key in PAIR_MEAN_KEYS:
        out[key] = _mean(float(p[key]) for p in pairs)
    successes = [p for p in pairs if p["rr"] > 0]
    for key in SUCCESS_KEYS:
        out[f"{key}_mean"] = _mean(float(p[key]) for p in successes)
        out[f"{key}_median"] = _median(float(p[key]) for p in successes)
    depths = [float(p["median_depth"]) for p in pairs if np.isfinite(p.get("median_depth", math.nan))]
    out["mdpt"] = _median(depths)
    return out


def aggregate(pair_results: list[dict[str, Any]], scene_key: str = "scene") -> dict[str, Any]:
    """Scene-balanced summary of :func:`evaluate_pair` results, as 2D3D-MATR's eval.py.

    Returns {"scenes": {name: summary}, "mean": summary, "pair_average": summary, "scene_order": [names]} where a
    summary holds num_pairs, num_success, ir, fmr, rr, num_corr (means), rre_mean, rre_median, rte_mean,
    rte_median (over successful pairs only) and mdpt (median of the pairs' median_depth; NaN if none given).

    "mean" = the mean over scenes of each per-scene number (the paper's "Mean" column; counts are summed). A scene
    without successes has NaN RRE/RTE and is left out of their mean over scenes (the reference would give NaN).
    "pair_average" pools all pairs, ignoring scenes. Scenes are sorted by name, as the reference's glob.
    """
    if not pair_results:
        raise FsI2PError("aggregate needs at least one evaluated pair")
    by_scene: dict[str, list[dict[str, Any]]] = OrderedDict()
    for p in pair_results:
        by_scene.setdefault(str(p.get(scene_key, "")), []).append(p)
    order = sorted(by_scene)
    scenes = {name: _summarise(by_scene[name]) for name in order}
    mean: dict[str, Any] = {"num_pairs": sum(s["num_pairs"] for s in scenes.values()),
                            "num_success": sum(s["num_success"] for s in scenes.values())}
    for key in (*PAIR_MEAN_KEYS, *(f"{k}_{stat}" for k in SUCCESS_KEYS for stat in ("mean", "median")), "mdpt"):
        mean[key] = _nanmean(s[key] for s in scenes.values())
    return {"scenes": scenes, "mean": mean, "pair_average": _summarise(list(pair_results)), "scene_order": order}

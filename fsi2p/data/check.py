"""``fsi2p check``: verify prepared pairs against their own depth maps.

For each pair the cloud is moved with its ground-truth ``cloud_to_image`` and projected; where a point lands on a
pixel with valid depth, |z_point - depth| should be at sensor-noise level (about a centimetre at 2 m for a Kinect)
when the pose, intrinsics, depth scale and pose direction are all right. A wrong convention (inverted pose, mm vs m,
swapped axes) gives decimetres or puts the cloud outside the image. Optionally, PnP on ground-truth pixel/point
correspondences (mutual nearest neighbours, as the baseline builds them) should give back the stored pose.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.errors import FsI2PError
from fsi2p.reference import DEPTH_LIMIT, MATCH_RADIUS_2D, MATCH_RADIUS_3D



def depth_residuals(cloud: np.ndarray, T: np.ndarray, K: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, float]:
    """Signed z_point - depth (metres) for the cloud points that project onto valid depth, and the fraction of
    points that land in the image (in front of the camera, rounded pixel inside).

    cloud: (N, 3) in its own frame; T: (4, 4) cloud -> camera; K: (3, 3); depth: (H, W) metres, 0 = invalid.
    Returns ((M,) float64 residuals, fraction in [0, 1]).
    """
    cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    if len(cloud) == 0:
        return np.zeros(0), 0.0
    T = np.asarray(T, dtype=np.float64)
    pts = cloud @ T[:3, :3].T + T[:3, 3]
    h, w = depth.shape
    front = pts[:, 2] > 1e-6
    z = pts[front, 2]
    u = np.round(K[0, 0] * pts[front, 0] / z + K[0, 2])
    v = np.round(K[1, 1] * pts[front, 1] / z + K[1, 2])
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    frac = float(np.count_nonzero(inside) / len(cloud))
    d = depth[v[inside].astype(np.int64), u[inside].astype(np.int64)].astype(np.float64)
    ok = np.isfinite(d) & (d > 0)
    return z[inside][ok] - d[ok], frac


def projection_depth_error(cloud: np.ndarray, T: np.ndarray, K: np.ndarray, depth: np.ndarray) -> tuple[float, float]:
    """Median |z - depth| over cloud points that project onto valid depth, and the fraction that land in the image.

    cloud: (N, 3) in its own frame; T: (4, 4) cloud -> camera; K: (3, 3); depth: (H, W) metres, 0 = invalid.
    A point lands in the image when it is in front of the camera (z > 0) and its rounded pixel is inside.
    Returns (median_abs_dz in metres, NaN if no point lands on valid depth; fraction_in_image in [0, 1]).
    """
    res, frac = depth_residuals(cloud, T, K, depth)
    return (float(np.median(np.abs(res))) if res.size else float("nan")), frac


def ground_truth_correspondences(cloud: np.ndarray, T: np.ndarray, K: np.ndarray, depth: np.ndarray,
                                 radius_3d: float = MATCH_RADIUS_3D, radius_2d: float = MATCH_RADIUS_2D,
                                 depth_limit: float = DEPTH_LIMIT, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Baseline-style GT matches: mutual 3D nearest neighbours between back-projected pixels and the cloud in the
    camera frame, kept when closer than ``radius_3d`` and the point projects within ``radius_2d`` px of its pixel.

    Pixels are sampled every ``stride``. Returns pixels (C, 2) float64 (u, v) and cloud indices (C,) int64.
    """
    from scipy.spatial import cKDTree

    from fsi2p.geometry.camera import back_project

    T = np.asarray(T, dtype=np.float64)
    cloud = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    pts_img, valid = back_project(depth, K, depth_limit=depth_limit)
    vv, uu = np.nonzero(valid[::stride, ::stride])
    pix = np.stack([uu * stride, vv * stride], axis=1).astype(np.float64)
    img_pts = pts_img[::stride, ::stride][valid[::stride, ::stride]].astype(np.float64)
    cam = cloud @ T[:3, :3].T + T[:3, 3]
    if len(img_pts) == 0 or len(cam) == 0:
        return np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    d12, nn12 = cKDTree(cam).query(img_pts, k=1)
    _, nn21 = cKDTree(img_pts).query(cam, k=1)
    mutual = nn21[nn12] == np.arange(len(img_pts))
    keep = mutual & (d12 < radius_3d)
    idx = nn12[keep]
    pix = pix[keep]
    z = np.maximum(cam[idx, 2], 1e-6)
    proj = np.stack([K[0, 0] * cam[idx, 0] / z + K[0, 2], K[1, 1] * cam[idx, 1] / z + K[1, 2]], axis=1)
    near = np.linalg.norm(proj - pix, axis=1) < radius_2d
    return pix[near], idx[near].astype(np.int64)


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Angle of R_est^T R_gt in degrees via atan2(sin, cos): unlike arccos((tr - 1) / 2) it does not collapse to 0
    when the rotations are orthonormal only to ~1e-6 (poses read from text with 6 decimals)."""
    R = np.asarray(R_est, dtype=np.float64).T @ np.asarray(R_gt, dtype=np.float64)
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return float(np.degrees(np.arctan2(s, 0.5 * (np.trace(R) - 1.0))))


def _pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    return rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]), float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]))


def _load_solver():
    """fsi2p.geometry.pnp.solve_pnp, or None when this build has no PnP module."""
    try:
        from fsi2p.geometry.pnp import solve_pnp
    except ImportError:
        return None
    return solve_pnp


def find_metadata(data: Path, split: str) -> Path:
    """``metadata/{split}.pkl``, or 2D3D-MATR's 7-Scenes name ``metadata/{split}-full.pkl``."""
    for name in (f"{split}.pkl", f"{split}-full.pkl"):
        if (data / "metadata" / name).is_file():
            return data / "metadata" / name
    raise FsI2PError(f"{data / 'metadata'}: no {split}.pkl or {split}-full.pkl (is --data a prepared dataset?)")


def check_pair(entry: dict[str, Any], data_dir: Path, solve_pnp=None, backend: str = "poselib",
               stride: int = 2, K_cache: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Check one metadata entry (paths relative to ``data_dir``). Returns a JSON-ready dict."""
    from fsi2p.data.io import load_cloud_npy, read_depth, read_intrinsics

    try:
        scene = str(entry["scene_name"])
        T = np.asarray(entry["cloud_to_image"], dtype=np.float64).reshape(4, 4)
        image_file, cloud_file = str(entry["image_file"]), str(entry["cloud_file"])
        depth_file = str(entry["depth_file"])
    except (KeyError, ValueError, TypeError) as exc:
        raise FsI2PError(f"metadata entry without scene_name/image_file/depth_file/cloud_file/cloud_to_image "
                         f"({exc})") from None
    K_cache = {} if K_cache is None else K_cache
    if scene not in K_cache:
        K_cache[scene] = read_intrinsics(data_dir / scene / "camera-intrinsics.txt")
    K = K_cache[scene]
    cloud = load_cloud_npy(data_dir / cloud_file)
    depth = read_depth(data_dir / depth_file)
    res, frac = depth_residuals(cloud, T, K, depth)
    nan = float("nan")
    # signed median ~ 0 says no bias (scale, pose direction); |dz| also holds sensor noise, occlusions, edges
    out: dict[str, Any] = {"scene": scene, "image_file": image_file, "cloud_file": cloud_file,
                           "overlap": float(entry.get("overlap", nan)), "num_points": int(len(cloud)),
                           "median_abs_dz": float(np.median(np.abs(res))) if res.size else nan,
                           "median_dz": float(np.median(res)) if res.size else nan, "fraction_in_image": frac}
    if solve_pnp is not None:
        pix, idx = ground_truth_correspondences(cloud, T, K, depth, stride=stride)
        out["num_gt_corr"] = int(len(idx))
        reg = solve_pnp(pix, cloud[idx].astype(np.float64), K, backend)
        ok = bool(reg.success) and len(idx) >= 4
        rre, rte = _pose_errors(np.asarray(reg.transform), T) if ok else (float("nan"), float("nan"))
        out.update({"pnp_success": ok, "rre_deg": rre, "rte_m": rte})
    return out


def _nanmedian(values: list[float]) -> float:
    arr = np.asarray([v for v in values if np.isfinite(v)], dtype=np.float64)
    return float(np.median(arr)) if arr.size else float("nan")


def summarise(rows: list[dict[str, Any]], tolerance: float) -> dict[str, Any]:
    """Per-pair rows -> medians (of per-pair values) and counts."""
    out: dict[str, Any] = {
        "pairs": len(rows),
        "median_abs_dz": _nanmedian([r["median_abs_dz"] for r in rows]),
        "median_dz": _nanmedian([r["median_dz"] for r in rows]),
        "p90_abs_dz": float(np.nanpercentile([r["median_abs_dz"] for r in rows], 90))
        if any(np.isfinite(r["median_abs_dz"]) for r in rows) else float("nan"),
        "mean_fraction_in_image": float(np.mean([r["fraction_in_image"] for r in rows])) if rows else float("nan"),
        "suspect": int(sum(not (r["median_abs_dz"] <= tolerance) for r in rows)),
    }
    if rows and "rre_deg" in rows[0]:
        out.update({"pnp_success": int(sum(r["pnp_success"] for r in rows)),
                    "median_rre_deg": _nanmedian([r["rre_deg"] for r in rows]),
                    "median_rte_m": _nanmedian([r["rte_m"] for r in rows])})
    return out


def _fmt(x: float, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if not np.isfinite(x) else f"{x * scale:.{digits}f}"


def format_table(per_scene: dict[str, dict[str, Any]], total: dict[str, Any]) -> str:
    """Text table: pairs, median / p90 |dz| and signed median dz (cm), in-image %, suspect pairs, PnP (when run)."""
    pnp = "median_rre_deg" in total
    width = max([len(s) for s in per_scene] + [5])
    head = (f"{'scene':<{width}}  {'pairs':>5}  {'|dz| cm':>7}  {'p90 cm':>6}  {'dz cm':>6}  {'in-img%':>7}"
            f"  {'suspect':>7}")
    if pnp:
        head += f"  {'pnp ok':>6}  {'RRE deg':>7}  {'RTE cm':>6}"
    lines = [head]
    for name, s in list(per_scene.items()) + [("total", total)]:
        line = (f"{name:<{width}}  {s['pairs']:>5}  {_fmt(s['median_abs_dz'], 100):>7}  {_fmt(s['p90_abs_dz'], 100):>6}"
                f"  {_fmt(s['median_dz'], 100):>6}  {_fmt(s['mean_fraction_in_image'], 100, 1):>7}  {s['suspect']:>7}")
        if pnp:
            line += (f"  {s.get('pnp_success', 0):>6}  {_fmt(s.get('median_rre_deg', np.nan), 1, 3):>7}"
                     f"  {_fmt(s.get('median_rte_m', np.nan), 100):>6}")
        lines.append(line)
    return "\n".join(lines)


def check(data: str | Path, split: str = "test", max_pairs: int | None = None, pnp: bool = True,
          backend: str = "poselib", tolerance: float = 0.1, stride: int = 2, output: str | Path | None = None,
          verbose: bool = True) -> dict[str, Any]:
    """Check up to ``max_pairs`` pairs of ``split`` (evenly spaced, deterministic); write and return the report."""
    from tqdm import tqdm

    from fsi2p.data.io import load_metadata

    root = Path(data)
    if not root.is_dir():
        raise FsI2PError(f"--data {root}: folder not found")
    meta_path = find_metadata(root, split)
    entries = load_metadata(meta_path)
    if max_pairs is not None and max_pairs < len(entries):
        if max_pairs < 1:
            raise FsI2PError(f"--max-pairs must be >= 1, got {max_pairs}")
        entries = [entries[i] for i in np.linspace(0, len(entries) - 1, max_pairs).round().astype(int)]
    solver = _load_solver() if pnp else None
    if pnp and solver is None:
        sys.stderr.write("note: fsi2p.geometry.pnp is not available; skipping the PnP check\n")
    K_cache: dict[str, np.ndarray] = {}
    rows = [check_pair(e, root / "data", solver, backend, stride, K_cache)
            for e in tqdm(entries, desc="check", disable=not sys.stderr.isatty(), leave=False)]
    per_scene = {s: summarise([r for r in rows if r["scene"] == s], tolerance)
                 for s in sorted({r["scene"] for r in rows})}
    total = summarise(rows, tolerance)
    report = {"data": str(root), "split": split, "metadata": str(meta_path), "tolerance_m": tolerance,
              "total": total, "per_scene": per_scene, "pairs": rows}
    out_path = Path(output) if output is not None else root / "check.json"
    from fsi2p.data.io import atomic_path

    try:
        with atomic_path(out_path) as tmp:
            Path(tmp).write_text(json.dumps(report, indent=2, allow_nan=True))
    except OSError as exc:
        raise FsI2PError(f"{out_path}: cannot write the report ({exc.strerror}); use --output") from None
    if verbose:
        print(format_table(per_scene, total))
        print(f"report: {out_path}")
    return report

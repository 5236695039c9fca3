"""Write an evaluation summary (from :func:`fsi2p.geometry.metrics.aggregate`) as metrics.json + metrics.md.

The Markdown follows the layout of the paper's Table 1: one column per scene plus "Mean" (scene-balanced), rows
Mdpt, IR, FMR, RR, RRE, RTE; then a small table of pair counts and pair-averaged numbers.
"""

from __future__ import annotations

import json
import math
import os
from importlib import metadata
from pathlib import Path
from typing import Any

from fsi2p.atomic import write_text
from fsi2p.geometry import metrics
from fsi2p.reference import MATCH_RADIUS_2D, PNP_CONFIDENCE, PNP_ITERATIONS

# (row label, summary key, scale, decimals) for the main table.
_MAIN_ROWS = (
    ("Mdpt (m)", "mdpt", 1.0, 2),
    ("IR (%)", "ir", 100.0, 1),
    ("FMR (%)", "fmr", 100.0, 1),
    ("RR (%)", "rr", 100.0, 1),
    ("RRE (°)", "rre_mean", 1.0, 2),
    ("RTE (m)", "rte_mean", 1.0, 3),
    ("RRE median (°)", "rre_median", 1.0, 2),
    ("RTE median (m)", "rte_median", 1.0, 3),
)

# Distribution names whose versions go into every report.
_VERSIONED = {"numpy": ("numpy",), "cv2": ("opencv-python-headless", "opencv-python", "opencv-contrib-python"),
              "poselib": ("poselib",), "torch": ("torch",)}


def library_versions() -> dict[str, str | None]:
    """Installed versions of numpy, OpenCV, PoseLib and torch (from package metadata: nothing heavy is imported)."""
    out: dict[str, str | None] = {}
    for name, dists in _VERSIONED.items():
        out[name] = None
        for dist in dists:
            try:
                out[name] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
    return out


def default_settings(*, pnp_backend: str = "opencv", max_iterations: int = PNP_ITERATIONS,
                     reprojection_error: float = MATCH_RADIUS_2D,
                     confidence: float = PNP_CONFIDENCE, seed: int | None = 0,
                     ir_threshold: float = metrics.IR_THRESHOLD,
                     fmr_threshold: float = metrics.FMR_THRESHOLD,
                     rr_threshold: float = metrics.RR_THRESHOLD, **extra: Any) -> dict[str, Any]:
    """The settings block of a report: PnP settings, metric thresholds and any ``extra`` entries."""
    return {"pnp": {"backend": pnp_backend, "max_iterations": max_iterations,
                    "reprojection_error_px": reprojection_error, "confidence": confidence, "seed": seed},
            "thresholds": {"ir_m": ir_threshold, "fmr": fmr_threshold, "rr_rmse_m": rr_threshold,
                           "min_correspondences": metrics.MIN_CORRESPONDENCES},
            **extra}


def write_report(summary: dict[str, Any], out_dir: str | os.PathLike, *, title: str,
                 settings: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``out_dir/metrics.json`` and ``out_dir/metrics.md`` atomically; returns their paths.

    summary: the dict from :func:`fsi2p.geometry.metrics.aggregate`.
    settings: what produced it (see :func:`default_settings`); library versions are added under "versions".
    NaN values are written as JSON null and as "-" in Markdown.
    """
    out = Path(out_dir)
    payload = {"title": title, "settings": {**settings, "versions": library_versions()}, "summary": summary}
    json_path = out / "metrics.json"
    md_path = out / "metrics.md"
    write_text(json_path, json.dumps(_json_safe(payload), indent=2, allow_nan=False) + "\n")
    write_text(md_path, render_markdown(summary, title=title, settings=payload["settings"]))
    return json_path, md_path


def render_markdown(summary: dict[str, Any], *, title: str, settings: dict[str, Any] | None = None) -> str:
    """The Markdown text of a report (Table-1 layout, then counts and pair-averaged numbers, then settings)."""
    order = list(summary.get("scene_order") or summary["scenes"].keys())
    scenes, mean, pooled = summary["scenes"], summary["mean"], summary["pair_average"]
    lines = [f"# {title}", "", "Scene-balanced: each column is a scene's mean over its pairs; **Mean** is the mean "
             "over scenes. RRE/RTE are over successful pairs only (RMSE < RR threshold).", ""]
    lines += _table(["Metric", *order, "Mean"],
                    [[label, *(_fmt(scenes[s].get(key), scale, dec) for s in order), _fmt(mean.get(key), scale, dec)]
                     for label, key, scale, dec in _MAIN_ROWS])
    lines += ["", "## Pair counts and pair-averaged numbers", "",
              "The last row pools all pairs (pair-averaged, not scene-balanced).", ""]
    rows = [[s, str(scenes[s]["num_pairs"]), str(scenes[s]["num_success"]), _fmt(scenes[s]["num_corr"], 1, 1),
             *(_fmt(scenes[s].get(k), sc, d) for _, k, sc, d in _MAIN_ROWS[1:6])] for s in order]
    rows.append(["All pairs", str(pooled["num_pairs"]), str(pooled["num_success"]), _fmt(pooled["num_corr"], 1, 1),
                 *(_fmt(pooled.get(k), sc, d) for _, k, sc, d in _MAIN_ROWS[1:6])])
    lines += _table(["Scene", "Pairs", "Successes", "Matches / pair", *(r[0] for r in _MAIN_ROWS[1:6])], rows)
    if settings:
        lines += ["", "## Settings", ""]
        lines += [f"- {key}: `{json.dumps(_json_safe(value), sort_keys=True)}`" for key, value in settings.items()]
    return "\n".join(lines) + "\n"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _fmt(value: Any, scale: float, decimals: int) -> str:
    if value is None or not math.isfinite(float(value)):
        return "-"
    return f"{float(value) * scale:.{decimals}f}"


def _json_safe(obj: Any) -> Any:
    """Replace NaN/inf by None and numpy scalars/arrays by Python values, recursively."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy scalar or array
        return _json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj

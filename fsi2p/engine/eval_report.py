"""What ``fsi2p eval`` writes: the per-pair records of metrics.json and their npz arrays, the Markdown sections the
protocol's report (:mod:`fsi2p.geometry.report`) does not know, and the move of the finished outputs into place."""

from __future__ import annotations

import json
import math
import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.atomic import replace_folder
from fsi2p.engine.diagnostics import decision_markdown, depth_markdown, fmt, mmd_markdown
from fsi2p.engine.inference import Decision
from fsi2p.records import Correspondences, Registration

PAIRS_DIR = "pairs"



@dataclass
class PairOutcome:
    """One pair's evaluation: metrics of each PnP repeat (repeat 0 = seed S) and what the npz stores."""

    scene: str
    image_id: str
    cloud_id: str
    index: int
    metrics: list[dict[str, Any]]  # one evaluate_pair dict per repeat
    registrations: list[Registration]
    decisions: list[Decision]  # the registration decision of each repeat
    corr: Correspondences
    camera_points: np.ndarray
    T_gt: np.ndarray
    K: np.ndarray
    pir: float | None = None
    t_model: float = 0.0
    arrays: dict[str, np.ndarray] = field(default_factory=dict)  # optional model outputs kept for visualisation
    level_depths: list[int] | None = None  # interaction depth per level (FS-I2P); None without an interaction
    mmd: float | None = None  # image/point coarse-feature MMD; None without coarse features


def extra_markdown(summary: dict[str, Any]) -> str:
    """The sections :func:`fsi2p.geometry.report.render_markdown` does not know: PnP repeats, coarse PIR,
    interaction depths, MMD, the registration decision."""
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
        cells = [fmt(rep["scenes"][s][key], scale, dec) for s in order] + [fmt(rep["mean"][key], scale, dec)]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    pir = summary.get("coarse_pir")
    if pir is not None:
        lines += ["", "## Coarse matching", "", "PIR: precision of the coarse patch matches against every GT patch "
                  "pair with bilateral overlap > 0.", ""]
        lines.append("| Metric | " + " | ".join([*order, "Mean"]) + " |")
        lines.append("|" + "|".join(["---"] + ["---:"] * (len(order) + 1)) + "|")
        lines.append("| PIR (%) | " + " | ".join([fmt(pir["scenes"][s], 100.0, 1) for s in order]
                                                + [fmt(pir["mean"], 100.0, 1)]) + " |")
    if "depths" in summary:
        lines += depth_markdown(summary["depths"])
    if "mmd" in summary:
        lines += mmd_markdown(summary["mmd"])
    lines += decision_markdown(summary.get("decision"))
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
             rr_repeats=[float(x["rr"]) for x in o.metrics], num_inliers=o.registrations[0].num_inliers,
             accepted=o.decisions[0].registered, decision=o.decisions[0].reason,
             inlier_ratio=o.decisions[0].inlier_ratio, match_score=o.decisions[0].match_score,
             depth_agreement=o.decisions[0].depth_agreement)
    if o.pir is not None:
        m["pir"] = o.pir
    if o.level_depths is not None:
        m["level_depths"] = list(o.level_depths)
    if o.mmd is not None:
        m["mmd"] = o.mmd
    return m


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
    if regs[0].pnp_transform is not None:  # eval.depth_refinement changed the pose: the PnP one beside it
        arrays["T_pnp"] = regs[0].pnp_transform
    arrays.update(o.arrays)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def commit_outputs(staging: Path, out: Path) -> None:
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

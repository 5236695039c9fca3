"""Why registrations fail: how many of a model's correspondences are right, and what RANSAC made of them.

Reads the per-pair files of one or more ``fsi2p eval --out DIR`` folders (``DIR/pairs/<scene>/*.npz``) and counts
per pair the correspondences whose cloud point, moved by the ground-truth transform and projected with K, lands
within ``--px`` pixels of the matched pixel ("roughly right"), the RANSAC inliers, and how many of those inliers
are roughly right. Evaluations are compared side by side in one table (e.g. the checkpoints of one run):

    python benchmarks/match_quality.py --evals runs/s3/base-2t/eval-3315 runs/s3/base-2t/eval-4420-opencv \
        --out benchmarks/results/match-quality

A pair with many roughly-right matches that still fails (RMSE ≥ the RR threshold) points at imprecise or
clustered matches, i.e. the fine level, rather than at coarse matching; when the failed estimate is supported by
more matches than the ground-truth pose, the errors are systematic and no RANSAC search would find the GT pose.
Writes JSON + Markdown (``--out`` stem; ``--per-pair`` adds every pair's counts to the JSON).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.geometry import se3
from fsi2p.geometry.camera import project


def roughly_right(points: np.ndarray, pixels: np.ndarray, T_gt: np.ndarray, K: np.ndarray, px: float) -> np.ndarray:
    """points (M, 3) cloud frame, pixels (M, 2) (u, v) -> (M,) bool: the GT projection of the point is within px."""
    cam = se3.apply(T_gt, points)
    return (cam[:, 2] > 1e-9) & (np.linalg.norm(project(cam, K) - pixels, axis=1) < px)


def pair_row(path: Path, px: float) -> dict[str, Any]:
    """One pair's counts from its npz (as written by ``fsi2p eval``)."""
    d = np.load(path)
    ok = roughly_right(d["corr_points"], d["corr_pixels"], d["T_gt"], d["K"], px)
    by_est = roughly_right(d["corr_points"], d["corr_pixels"], d["T_est"], d["K"], px)  # the estimate's support
    inl = d["inliers"].astype(bool) if d["inliers"].size else np.zeros(len(ok), bool)
    m = json.loads(str(d["metrics"]))
    rmse = m.get("rmse")
    return {"pair": f"{path.parent.name}/{path.stem}", "matches": int(len(ok)), "right": int(ok.sum()),
            "inliers": int(inl.sum()), "inliers_right": int((inl & ok).sum()), "support_estimate": int(by_est.sum()),
            "ir": float(m.get("ir", 0.0)),
            "rmse": float("nan") if rmse is None else float(rmse), "success": bool(m.get("rr", False))}


def summarise(rows: list[dict[str, Any]], min_right: int) -> dict[str, Any]:
    many = [r for r in rows if r["right"] >= min_right]
    frac = [r["inliers_right"] / r["inliers"] for r in many if r["inliers"]]
    return {
        "pairs": len(rows),
        "median_matches": statistics.median(r["matches"] for r in rows) if rows else 0,
        "median_right": statistics.median(r["right"] for r in rows) if rows else 0,
        "mean_right_fraction": float(np.mean([r["right"] / max(r["matches"], 1) for r in rows])) if rows else 0.0,
        "pairs_with_many_right": len(many),
        "registered": sum(r["success"] for r in rows),
        "registered_among_many_right": sum(r["success"] for r in many),
        "inliers_right_fraction_among_many_right": float(np.mean(frac)) if frac else float("nan"),
        # failed pairs whose (wrong) estimate explains more matches within px than the GT pose: the matches' errors
        # are systematic, so a better RANSAC search would not help
        "failed_many_right_estimate_explains_more": sum(not r["success"] and r["support_estimate"] > r["right"]
                                                        for r in many),
        "max_right": max((r["right"] for r in rows), default=0),
    }


def analyse(eval_dir: Path, px: float, min_right: int) -> dict[str, Any]:
    files = sorted((eval_dir / "pairs").glob("*/*.npz"))
    if not files:
        raise SystemExit(f"error: {eval_dir}: no pairs/<scene>/*.npz (run fsi2p eval --out {eval_dir} first)")
    rows = [pair_row(f, px) for f in files]
    return {"eval": str(eval_dir), "summary": summarise(rows, min_right), "pairs": rows}


def markdown(results: list[dict[str, Any]], px: float, min_right: int, command: str) -> str:
    lines = ["# Match quality", "", f"`{command}`", "",
             f"'right' = the GT projection of the matched point is within {px:g} px of the matched pixel; "
             f"'many right' = at least {min_right} right matches in a pair.", "",
             "| eval | pairs | median matches | median right | mean right fraction | pairs with many right | "
             "registered (of them) | right share of RANSAC inliers (many-right pairs) | failed many-right pairs "
             "whose estimate explains more matches than the GT pose | max right |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        s = r["summary"]
        lines.append(f"| {r['eval']} | {s['pairs']} | {s['median_matches']:g} | {s['median_right']:g} | "
                     f"{s['mean_right_fraction']:.3f} | {s['pairs_with_many_right']} | {s['registered']} "
                     f"({s['registered_among_many_right']}) | {s['inliers_right_fraction_among_many_right']:.2f} | "
                     f"{s['failed_many_right_estimate_explains_more']} | {s['max_right']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evals", type=Path, nargs="+", required=True, help="fsi2p eval output folders")
    ap.add_argument("--px", type=float, default=8.0, help="pixel radius of a 'right' match (default 8)")
    ap.add_argument("--min-right", type=int, default=20, help="right matches that make a pair 'many right'")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "match-quality")
    ap.add_argument("--per-pair", action="store_true", help="also write every pair's counts into the JSON")
    args = ap.parse_args(argv)
    results = [analyse(e, args.px, args.min_right) for e in args.evals]
    if not args.per_pair:
        results = [{k: v for k, v in r.items() if k != "pairs"} for r in results]
    command = "python benchmarks/match_quality.py " + " ".join(sys.argv[1:] if argv is None else argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"command": command, "px": args.px,
                                                         "min_right": args.min_right, "results": results}, indent=1))
    text = markdown(results, args.px, args.min_right, command)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

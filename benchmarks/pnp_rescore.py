"""Which PnP-RANSAC: re-solve the saved correspondences of ``fsi2p eval`` folders with several estimators, side by side.

A registration's success depends on the matches *and* on the estimator that turns them into a pose. This script
holds the matches fixed (each evaluation's ``pairs/<scene>/*.npz``) and re-runs PnP-RANSAC with every estimator
given, using the evaluation's own iteration cap, confidence and seeds, scoring each pose with the RMSE cloud moments
``fsi2p eval`` keeps per pair. RR is scene-balanced as in the evaluation report (a scene's mean over its pairs, then
the mean over scenes), per seed, then mean ± population std over seeds:

    python benchmarks/pnp_rescore.py --evals runs/a/eval-val runs/b/eval-val \
        --estimators opencv@8 poselib@8 usac@8 --out benchmarks/results/pnp-rescore-val

An estimator is ``BACKEND@PX``: a backend of ``fsi2p.geometry.pnp.PNP_BACKENDS`` and its inlier threshold in pixels
at the evaluation's ``pixel_reference_width`` (scaled to the width it ran at, exactly as ``fsi2p eval`` scales
``eval.reprojection_error``). The first estimator is the reference column of the ratio. Writes JSON + Markdown.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fsi2p.engine.inference import solve_correspondences
from fsi2p.geometry.camera import pixel_scale, scaled_radius
from fsi2p.geometry.metrics import rmse_from_moments
from fsi2p.geometry.pnp import PNP_BACKENDS
from fsi2p.records import Correspondences


def parse_estimator(spec: str) -> tuple[str, float]:
    """``"usac@8"`` -> ("usac", 8.0); a bare backend keeps the evaluation's threshold (px = nan)."""
    backend, _, px = spec.partition("@")
    if backend not in PNP_BACKENDS:
        raise SystemExit(f"error: estimator {spec!r}: backend must be one of {', '.join(PNP_BACKENDS)}")
    try:
        value = float(px) if px else float("nan")
    except ValueError:
        raise SystemExit(f"error: estimator {spec!r}: threshold {px!r} is not a number") from None
    if px and not value > 0:
        raise SystemExit(f"error: estimator {spec!r}: threshold must be > 0 px")
    return backend, value


def eval_protocol(settings: dict[str, Any]) -> dict[str, Any]:
    """The PnP protocol an evaluation ran with: iterations, confidence, seeds, RR threshold, its pixel scale."""
    pnp, data = settings["pnp"], settings["data"]
    return {"max_iterations": int(pnp["max_iterations"]), "confidence": float(pnp["confidence"]),
            "seeds": [int(s) for s in settings.get("seeds") or [pnp["seed"]]],
            "rr_rmse_m": float(settings["thresholds"]["rr_rmse_m"]),
            "scale": pixel_scale(data["image_size"][1], data.get("pixel_reference_width")),
            "reprojection_error_px": float(pnp["reprojection_error_px"]), "backend": pnp["backend"]}


def pair_successes(d: Any, mask: np.ndarray, backend: str, threshold: float, protocol: dict[str, Any]
                   ) -> tuple[list[bool], float]:
    """PnP on the pair's matches under ``mask``, once per seed -> (success per seed, mean PnP seconds).

    Success is the evaluation's: the solver succeeded and the RMSE of the pair's cloud under (estimate vs GT) is below
    the RR threshold. Fewer than 4 matches fail without a solve. threshold: pixels at the width the evaluation ran at.
    """
    if mask.sum() < 4:
        return [False] * len(protocol["seeds"]), 0.0
    corr = Correspondences(pixels=d["corr_pixels"][mask].astype(np.float64),
                           points=d["corr_points"][mask].astype(np.float64),
                           scores=d["corr_scores"][mask].astype(np.float64))
    ok, seconds = [], []
    for seed in protocol["seeds"]:
        start = time.perf_counter()
        reg = solve_correspondences(corr, d["K"], pnp_backend=backend, iterations=protocol["max_iterations"],
                                    reprojection_error=threshold, confidence=protocol["confidence"], seed=seed)
        seconds.append(time.perf_counter() - start)
        ok.append(bool(reg.success) and rmse_from_moments(reg.transform, d["T_gt"], d["cloud_mean"],
                                                          d["cloud_second_moment"]) < protocol["rr_rmse_m"])
    return ok, float(np.mean(seconds))


def load_pairs(eval_dir: Path) -> tuple[list[tuple[str, Any]], dict[str, Any]]:
    """[(scene, arrays)] of an evaluation folder (sorted) and its settings; exits with one line when unusable."""
    metrics = eval_dir / "metrics.json"
    if not metrics.is_file():
        raise SystemExit(f"error: {eval_dir}: no metrics.json (not an fsi2p eval --out folder)")
    settings = json.loads(metrics.read_text())["settings"]
    pairs = []
    for f in sorted((eval_dir / "pairs").glob("*/*.npz")):
        with np.load(f) as z:  # read every array once: an NpzFile decompresses a member on each access
            d = {k: z[k] for k in z.files}
        if "cloud_mean" not in d:
            raise SystemExit(f"error: {f}: no cloud moments (evaluate again with this fsi2p version)")
        pairs.append((str(d["scene"]), d))
    if not pairs:
        raise SystemExit(f"error: {eval_dir}: no pairs/<scene>/*.npz")
    return pairs, settings


def rescore(eval_dir: Path, estimators: list[tuple[str, float]]) -> dict[str, Any]:
    """Every estimator on every pair of one evaluation -> scene-balanced RR per seed and its summary."""
    pairs, settings = load_pairs(eval_dir)
    protocol = eval_protocol(settings)
    rows = []
    for backend, px in estimators:
        px_ref = protocol["reprojection_error_px"] if np.isnan(px) else px
        threshold = scaled_radius(px_ref, protocol["scale"])
        per_scene: dict[str, list[list[bool]]] = {}
        seconds = []
        for scene, d in pairs:
            ok, sec = pair_successes(d, np.ones(len(d["corr_points"]), bool), backend, threshold, protocol)
            per_scene.setdefault(scene, []).append(ok)
            seconds.append(sec)
        rr_seeds = 100.0 * np.mean([np.mean(v, axis=0) for v in per_scene.values()], axis=0)  # (seeds,)
        rows.append({"estimator": f"{backend}@{px_ref:g}", "backend": backend, "px_at_reference": px_ref,
                     "px": threshold, "rr_seeds": rr_seeds.tolist(), "rr_mean": float(rr_seeds.mean()),
                     "rr_std": float(rr_seeds.std()),
                     "rr_scenes": {k: 100.0 * float(np.mean(v)) for k, v in sorted(per_scene.items())},
                     "pnp_seconds": float(np.mean(seconds))})
    return {"eval": str(eval_dir), "checkpoint": settings.get("checkpoint"), "split": settings.get("split"),
            "pairs": len(pairs), "scenes": len({s for s, _ in pairs}), "seeds": protocol["seeds"],
            "evaluated_with": f"{protocol['backend']}@{protocol['reprojection_error_px']:g}", "rows": rows}


def markdown(results: list[dict[str, Any]], command: str) -> str:
    lines = ["# Which PnP-RANSAC: the same correspondences, re-solved", "", f"`{command}`", "",
             "RR: scene-balanced, mean ± population std over the evaluation's RANSAC seeds. An estimator's threshold "
             "is in pixels at the reference width; the px column is that threshold at the width the evaluation ran "
             "at. Ratio: RR over the first estimator's.", ""]
    for r in results:
        lines += [f"## {r['eval']} ({r['split']}, {r['pairs']} pairs, {r['scenes']} scene(s), seeds "
                  f"{r['seeds'][0]}..{r['seeds'][-1]}; evaluated with {r['evaluated_with']})", "",
                  "| estimator | px (at width) | RR % | RR per seed | per scene | ratio | PnP ms |",
                  "|---|---:|---:|---|---|---:|---:|"]
        base = r["rows"][0]["rr_mean"]
        for row in r["rows"]:
            ratio = f"{row['rr_mean'] / base:.2f}" if base > 0 else "–"
            scenes = ", ".join(f"{k} {v:.1f}" for k, v in row["rr_scenes"].items())
            seeds = " ".join(f"{x:.1f}" for x in row["rr_seeds"])
            lines.append(f"| {row['estimator']} | {row['px']:.2f} | {row['rr_mean']:.1f} ± {row['rr_std']:.1f} | "
                         f"{seeds} | {scenes} | {ratio} | {1000 * row['pnp_seconds']:.0f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evals", type=Path, nargs="+", required=True, help="fsi2p eval output folders")
    ap.add_argument("--estimators", nargs="+", default=["opencv@8", "poselib@8", "usac@8"],
                    help="BACKEND@PX (px at the reference width); the first is the ratio's reference")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "pnp-rescore")
    args = ap.parse_args(argv)
    estimators = [parse_estimator(s) for s in args.estimators]
    results = [rescore(e, estimators) for e in args.evals]
    command = "python benchmarks/pnp_rescore.py " + " ".join(sys.argv[1:] if argv is None else argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"command": command, "results": results}, indent=1))
    text = markdown(results, command)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

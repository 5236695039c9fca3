"""PnP-RANSAC backends side by side: OpenCV (the paper's evaluation settings) vs PoseLib vs OpenCV USAC on the SAME
matches.

Each correspondence set: N cloud points 0.5-4 m in front of a 640x480 camera (K = 585/585/320/240) seen from a
random pose; inlier pixels get Gaussian noise, outliers get uniformly random pixels. All backends run with the
paper's settings (50000 iterations, 8 px, confidence 0.99, P3P for OpenCV) in alternating order on every set.

Reported per outlier level: median time per solve, success rate (RRE < 5 deg and RTE < 0.1 m), median RRE/RTE
over successes, and the PoseLib (USAC) speed-up = OpenCV median time / PoseLib (USAC) median time.

    python benchmarks/pnp.py            # 20 sets x 500 matches at 50/70/90 % outliers
    python benchmarks/pnp.py --quick    # 5 sets, for a smoke run

Writes benchmarks/results/pnp.json and benchmarks/results/pnp.md (or --out DIR).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from _machine import cpu_name
from fsi2p.geometry import se3
from fsi2p.geometry.camera import intrinsics
from fsi2p.geometry.metrics import relative_rotation_error, relative_translation_error
from fsi2p.geometry.pnp import PNP_BACKENDS, solve_pnp
from fsi2p.geometry.report import library_versions

K = intrinsics(585.0, 585.0, 320.0, 240.0)
WIDTH, HEIGHT = 640, 480
SUCCESS_RRE_DEG = 5.0
SUCCESS_RTE_M = 0.1


def make_set(rng: np.random.Generator, n: int, outlier_ratio: float, noise_px: float):
    """One correspondence set: pixels (n, 2) (u, v), cloud points (n, 3), T_gt (4, 4) cloud -> camera."""
    uv = rng.uniform([0.0, 0.0], [WIDTH - 1.0, HEIGHT - 1.0], (n, 2))
    z = rng.uniform(0.5, 4.0, n)
    cam = np.c_[(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z]
    T_gt = se3.make_transform(se3.rodrigues(rng.normal(size=3), rng.uniform(0.0, np.pi)), rng.normal(size=3))
    cloud = se3.apply(se3.inverse(T_gt), cam)
    pixels = uv + rng.normal(0.0, noise_px, uv.shape)
    num_out = int(round(outlier_ratio * n))
    out_idx = rng.choice(n, num_out, replace=False)
    pixels[out_idx] = rng.uniform([0.0, 0.0], [WIDTH - 1.0, HEIGHT - 1.0], (num_out, 2))
    return pixels, cloud, T_gt


def run_level(outlier_ratio: float, args: argparse.Namespace, rng: np.random.Generator) -> dict:
    """Every backend on ``args.sets`` sets at one outlier ratio; order alternates per set to share CPU noise."""
    raw = {b: {"time_s": [], "success": [], "rre": [], "rte": [], "inliers": []} for b in PNP_BACKENDS}
    sets = [make_set(rng, args.n, outlier_ratio, args.noise) for _ in range(args.sets)]
    bar = tqdm(sets, desc=f"{int(round(outlier_ratio * 100))}% outliers", disable=not sys.stderr.isatty())
    for i, (pixels, cloud, T_gt) in enumerate(bar):
        order = PNP_BACKENDS if i % 2 == 0 else PNP_BACKENDS[::-1]
        for backend in order:
            times = []
            for r in range(args.repeats):
                reg = solve_pnp(pixels, cloud, K, backend, max_iterations=args.iterations,
                                reprojection_error=args.threshold, confidence=args.confidence, seed=args.seed + r)
                times.append(reg.timings["pnp"])
            rre = relative_rotation_error(reg.transform[:3, :3], T_gt[:3, :3])
            rte = relative_translation_error(reg.transform[:3, 3], T_gt[:3, 3])
            d = raw[backend]
            d["time_s"].append(min(times))  # min over repeats: least disturbed by other processes
            d["success"].append(bool(rre < SUCCESS_RRE_DEG and rte < SUCCESS_RTE_M))
            d["rre"].append(rre)
            d["rte"].append(rte)
            d["inliers"].append(reg.num_inliers)
    out = {"outlier_ratio": outlier_ratio}
    for backend, d in raw.items():
        ok = np.array(d["success"])
        out[backend] = {
            "median_time_s": float(np.median(d["time_s"])),
            "mean_time_s": float(np.mean(d["time_s"])),
            "success_rate": float(ok.mean()),
            "median_rre_deg_success": float(np.median(np.array(d["rre"])[ok])) if ok.any() else None,
            "median_rte_m_success": float(np.median(np.array(d["rte"])[ok])) if ok.any() else None,
            "median_inliers": float(np.median(d["inliers"])),
            "times_s": d["time_s"],
        }
    out["poselib_speedup"] = out["opencv"]["median_time_s"] / out["poselib"]["median_time_s"]
    out["usac_speedup"] = out["opencv"]["median_time_s"] / out["usac"]["median_time_s"]
    return out


def _deg(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def render_markdown(result: dict) -> str:
    s = result["settings"]
    lines = ["# PnP-RANSAC: OpenCV (paper settings) vs PoseLib", "",
             f"{s['sets']} sets x {s['n']} matches per outlier level, {s['noise_px']} px noise on inliers, "
             f"{s['iterations']} max iterations, {s['threshold_px']} px, confidence {s['confidence']}. "
             f"Success = RRE < {SUCCESS_RRE_DEG:g} deg and RTE < {SUCCESS_RTE_M:g} m. Times are per solve "
             f"(min over {s['repeats']} repeat(s), median over sets). Machine: {result['machine']['cpu']} "
             f"({result['machine']['cpu_count']} logical CPUs, shared).", "",
             "| outliers | OpenCV median time (ms) | PoseLib median time (ms) | speed-up | OpenCV success | "
             "PoseLib success | OpenCV median RRE (deg) | PoseLib median RRE (deg) |",
             "|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for lv in result["levels"]:
        o, p = lv["opencv"], lv["poselib"]
        lines.append(f"| {lv['outlier_ratio'] * 100:.0f} % | {o['median_time_s'] * 1e3:.1f} | "
                     f"{p['median_time_s'] * 1e3:.1f} | {lv['poselib_speedup']:.1f}x | "
                     f"{o['success_rate'] * 100:.0f} % | {p['success_rate'] * 100:.0f} % | "
                     f"{_deg(o['median_rre_deg_success'])} | {_deg(p['median_rre_deg_success'])} |")
    lines += ["", "OpenCV's USAC (`usac`: MSAC score, inner + iterated local optimisation), same sets:", "",
              "| outliers | USAC median time (ms) | speed-up vs OpenCV | USAC success | USAC median RRE (deg) |",
              "|---:|---:|---:|---:|---:|"]
    for lv in result["levels"]:
        u = lv["usac"]
        lines.append(f"| {lv['outlier_ratio'] * 100:.0f} % | {u['median_time_s'] * 1e3:.1f} | "
                     f"{lv['usac_speedup']:.1f}x | {u['success_rate'] * 100:.0f} % | "
                     f"{_deg(u['median_rre_deg_success'])} |")
    t = result["target"]
    lines += ["", f"Target (issue 5): PoseLib >= 10x faster than OpenCV at {t['outlier_ratio'] * 100:.0f} % outliers "
              f"with success rate >= OpenCV's: **{'holds' if t['holds'] else 'does not hold'}** "
              f"(speed-up {t['speedup']:.1f}x, success {t['poselib_success'] * 100:.0f} % vs "
              f"{t['opencv_success'] * 100:.0f} %).", "",
              f"Command: `{result['command']}`", "",
              f"Versions: `{json.dumps(result['versions'], sort_keys=True)}`"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", type=int, default=20, help="correspondence sets per outlier level")
    parser.add_argument("--n", type=int, default=500, help="correspondences per set")
    parser.add_argument("--noise", type=float, default=2.0, help="pixel noise (sigma) on inliers")
    parser.add_argument("--outliers", type=str, default="0.5,0.7,0.9", help="comma-separated outlier ratios")
    parser.add_argument("--iterations", type=int, default=50000)
    parser.add_argument("--threshold", type=float, default=8.0, help="reprojection error threshold, px")
    parser.add_argument("--confidence", type=float, default=0.99)
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats per solve (min is kept)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="5 sets per level (smoke run)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = parser.parse_args(argv)
    if args.quick:
        args.sets, args.repeats = min(args.sets, 5), 1
    ratios = [float(x) for x in args.outliers.split(",") if x.strip()]

    rng = np.random.default_rng(args.seed)
    warm_pixels, warm_cloud, _ = make_set(np.random.default_rng(args.seed + 1), args.n, 0.5, args.noise)
    for backend in PNP_BACKENDS:  # first calls pay one-off set-up costs; keep them out of the timings
        solve_pnp(warm_pixels, warm_cloud, K, backend)
    start = time.perf_counter()
    levels = [run_level(r, args, rng) for r in ratios]
    top = max(levels, key=lambda lv: lv["outlier_ratio"])
    target = {"outlier_ratio": top["outlier_ratio"], "speedup": top["poselib_speedup"],
              "poselib_success": top["poselib"]["success_rate"], "opencv_success": top["opencv"]["success_rate"]}
    target["holds"] = bool(target["speedup"] >= 10.0 and target["poselib_success"] >= target["opencv_success"])
    result = {
        "settings": {"sets": args.sets, "n": args.n, "noise_px": args.noise, "iterations": args.iterations,
                     "threshold_px": args.threshold, "confidence": args.confidence, "repeats": args.repeats,
                     "seed": args.seed, "quick": args.quick,
                     "success": {"rre_deg_lt": SUCCESS_RRE_DEG, "rte_m_lt": SUCCESS_RTE_M}},
        "levels": levels, "target": target,
        "machine": {"cpu": cpu_name(), "cpu_count": os.cpu_count(),
                    "python": platform.python_version()},
        "versions": library_versions(),
        "command": " ".join(["python benchmarks/pnp.py", *(argv if argv is not None else sys.argv[1:])]),
        "wall_s": time.perf_counter() - start,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pnp.json").write_text(json.dumps(result, indent=2) + "\n")
    md = render_markdown(result)
    (args.out / "pnp.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

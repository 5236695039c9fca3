"""CPU time of the collate: KPConv point pyramid (grid subsampling + radius neighbours) and Pair -> Batch.

Clouds: an indoor-like room fragment (floor, two walls, a table with legs, two boxes), points area-uniform at ~1600
per m^2 (2.5 cm spacing, what a 2.5 cm-voxelised fused fragment holds) with 2 mm noise; the room grows with N so the
density stays. Neighbour limits come from ``calibrate_neighbor_limits`` on three other clouds of the same size, as
training does. Per size, after one warm-up run, ``--repeats`` runs (median and min reported) of

- ``pyramid``: ``build_pyramid`` with both cores (``workers=-1``, the default), wall and process-CPU time;
- ``pyramid 1 thread``: the same with ``workers=1`` (what each of many DataLoader workers would use);
- ``scipy tree defaults``: the same with cKDTree's default leafsize 16 / balanced tree instead of ours (32 / sliding
  midpoint), to show the choice;
- ``collate``: the whole ``collate`` of a 480x640 pair (image to grey tensor, pyramid, tensors);
- ``gt corr``: ``gt_correspondences`` for a 480x640 depth map (a tilted plane) and the N points seen in it.

The machine is shared (2 cores, other jobs): the load average is recorded, and CPU time is less noisy than wall time.

    python benchmarks/pyramid.py                 # 10k, 30k, 100k points, 7 repeats
    python benchmarks/pyramid.py --sizes 30000 --repeats 15

Writes benchmarks/results/pyramid.json and benchmarks/results/pyramid.md (or --out DIR).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np
import scipy
import torch

from fsi2p.data import neighbors
from fsi2p.data.collate import (CollateConfig, build_pyramid, calibrate_neighbor_limits, collate, pyramid_points)
from fsi2p.data.correspondences import gt_correspondences
from fsi2p.data.neighbors import build_tree, radius_search
from fsi2p.geometry.camera import back_project
from fsi2p.records import Pair

VOXEL, RADIUS_FACTOR, STAGES = 0.025, 2.5, 4
DENSITY = 1.0 / VOXEL ** 2  # points per m^2
GOAL_MS = 150.0  # issue goal: the whole pyramid of 30k points on this 2-core machine


def room_fragment(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points on a room's surfaces at DENSITY points / m^2, 2 mm noise."""
    rng = np.random.default_rng(seed)
    # unit room 4 x 3 x 2.5 m: floor, two walls, table (top 1.2 x 0.8 at 0.75 m, four 5 cm legs), two boxes
    faces = [((0, 0, 0), (4, 0, 0), (0, 3, 0)), ((0, 0, 0), (4, 0, 0), (0, 0, 2.5)),
             ((0, 0, 0), (0, 3, 0), (0, 0, 2.5)), ((1.5, 1.0, 0.75), (1.2, 0, 0), (0, 0.8, 0))]
    for x, y in ((1.5, 1.0), (2.65, 1.0), (1.5, 1.75), (2.65, 1.75)):
        faces += [((x, y, 0), (0.05, 0, 0), (0, 0, 0.75)), ((x, y, 0), (0, 0.05, 0), (0, 0, 0.75))]
    for o, s in (((3.0, 2.2, 0.0), 0.5), ((0.4, 2.3, 0.0), 0.35)):
        ox, oy, oz = o
        faces += [((ox, oy, s), (s, 0, 0), (0, s, 0)), ((ox, oy, 0), (s, 0, 0), (0, 0, s)),
                  ((ox, oy, 0), (0, s, 0), (0, 0, s)), ((ox + s, oy, 0), (0, s, 0), (0, 0, s))]
    unit = [tuple(np.asarray(v, dtype=np.float64) for v in f) for f in faces]
    areas = np.array([np.linalg.norm(np.cross(a, b)) for _, a, b in unit])
    scale = float(np.sqrt(n / DENSITY / areas.sum()))  # room size so that n points give DENSITY
    which = rng.choice(len(unit), size=n, p=areas / areas.sum())
    st = rng.random((n, 2))
    o, a, b = (np.stack([unit[i][k] for i in which]) * scale for k in range(3))
    pts = o + st[:, :1] * a + st[:, 1:] * b + rng.normal(scale=0.002, size=(n, 3))
    return pts.astype(np.float32)


def timed(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, dict[str, float]]:
    """Median / min wall ms and median process-CPU ms of each function over ``repeats`` runs after one warm-up.

    The functions run interleaved (A B C A B C ...) so a change in the machine's load hits all of them alike.
    """
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for fn in fns.values():
        fn()
    for _ in range(repeats):
        for name, fn in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn()
            wall[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name].append((time.process_time() - c0) * 1e3)
    return {k: {"median_ms": statistics.median(wall[k]), "min_ms": min(wall[k]),
                "cpu_median_ms": statistics.median(cpu[k]), "runs": repeats} for k in fns}


class _SciPyDefaultTree:
    """Context: cKDTree with scipy's default leafsize 16 and balanced (median) splits instead of ours."""

    def __enter__(self) -> None:
        self.saved = neighbors._LEAFSIZE, neighbors._BALANCED
        neighbors._LEAFSIZE, neighbors._BALANCED = 16, True

    def __exit__(self, *exc: object) -> None:
        neighbors._LEAFSIZE, neighbors._BALANCED = self.saved


def _with_default_tree(fn: Callable[[], object]) -> Callable[[], object]:
    def run() -> object:
        with _SciPyDefaultTree():
            return fn()

    return run


def breakdown(points: np.ndarray, limits: list[int]) -> dict[str, float]:
    """Process-CPU ms of each step of one ``build_pyramid`` (workers=-1), in its order (CPU: steadier than wall)."""
    out: dict[str, float] = {}

    def clock(name: str, fn: Callable[[], object]) -> object:
        t0 = time.process_time()
        res = fn()
        out[name] = out.get(name, 0.0) + (time.process_time() - t0) * 1e3
        return res

    stages = clock("grid subsampling", lambda: pyramid_points(points, STAGES, VOXEL))
    trees = clock("kd-tree builds", lambda: [build_tree(p) for p in stages])
    r = VOXEL * RADIUS_FACTOR
    for i in range(STAGES):
        clock(f"neighbors[{i}]", lambda: radius_search(stages[i], stages[i], r, limits[i], tree=trees[i], trim=True))
        if i < STAGES - 1:
            clock(f"subsampling[{i}]", lambda: radius_search(stages[i + 1], stages[i], r, limits[i], tree=trees[i],
                                                             trim=True))
            clock(f"upsampling[{i}]", lambda: radius_search(stages[i], stages[i + 1], 2 * r, limits[i + 1],
                                                            tree=trees[i + 1], trim=True))
        r *= 2
    return out


def depth_and_cloud(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 480x640 depth map of a tilted plane (1.5-3 m) and n of its back-projected points (+2 mm noise)."""
    rng = np.random.default_rng(seed)
    K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:480, 0:640]
    depth = (1.5 + 1.5 * u / 640 + 0.3 * v / 480).astype(np.float32)
    cam, valid = back_project(depth, K)
    pts = cam[valid]
    pts = pts[rng.permutation(len(pts))[:n]] + rng.normal(scale=0.002, size=(min(n, len(pts)), 3))
    return depth, pts.astype(np.float32), K


def bench_size(n: int, repeats: int) -> dict:
    limits = calibrate_neighbor_limits((room_fragment(n, seed=100 + k) for k in range(3)), STAGES, VOXEL,
                                       RADIUS_FACTOR)
    pts = room_fragment(n, seed=0)
    pyr = build_pyramid(pts, STAGES, VOXEL, RADIUS_FACTOR, limits)
    res: dict = {"points": n, "neighbor_limits": limits, "stage_points": pyr["lengths"],
                 "widths": {k: [int(a.shape[1]) for a in pyr[k]] for k in ("neighbors", "subsampling", "upsampling")}}
    rng = np.random.default_rng(1)
    pair = Pair(image=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
                K=np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]]), cloud=pts,
                depth=np.ones((480, 640), np.float32), transform=np.eye(4))
    cfg = CollateConfig(neighbor_limits=limits)
    depth, cloud, K = depth_and_cloud(n, seed=2)

    def pyramid() -> object:
        return build_pyramid(pts, STAGES, VOXEL, RADIUS_FACTOR, limits)

    res.update(timed({
        "pyramid": pyramid,
        "pyramid_1_thread": lambda: build_pyramid(pts, STAGES, VOXEL, RADIUS_FACTOR, limits, workers=1),
        "scipy_tree_defaults": _with_default_tree(pyramid),
        "collate": lambda: collate([pair], cfg),
        "gt_corr": lambda: gt_correspondences(depth, cloud, K, np.eye(4)),
    }, repeats))
    res["gt_corr_count"] = int(len(gt_correspondences(depth, cloud, K, np.eye(4))[1]))
    res["breakdown_ms"] = breakdown(pts, limits)
    return res


def to_markdown(report: dict) -> str:
    env = report["environment"]
    lines = ["# Collate / point-pyramid benchmark", "",
             f"`{report['command']}` on {env['machine']} ({env['cpus']} CPUs), python {env['python']}, "
             f"numpy {env['numpy']}, scipy {env['scipy']}, torch {env['torch']}; load average "
             f"{env['load_before'][0]:.2f} before, {env['load_after'][0]:.2f} after (shared machine).", "",
             f"Median wall ms of {report['repeats']} interleaved runs (min in brackets); process CPU ms (both threads "
             "summed). When the load average exceeds the core count, the two threads share about one core and wall "
             "time is close to CPU time; compare variants by their CPU ratio.",
             "", "| points | stage sizes | limits | pyramid | pyramid CPU | 1 thread | scipy tree defaults | "
                 "defaults / ours (CPU) | collate 480x640 | GT corr |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["results"]:
        def cell(key: str) -> str:
            return f"{r[key]['median_ms']:.1f} ({r[key]['min_ms']:.1f})"

        lines.append(f"| {r['points']} | {'/'.join(map(str, r['stage_points']))} | "
                     f"{'/'.join(map(str, r['neighbor_limits']))} | {cell('pyramid')} | "
                     f"{r['pyramid']['cpu_median_ms']:.1f} | {cell('pyramid_1_thread')} | "
                     f"{cell('scipy_tree_defaults')} | "
                     f"{r['scipy_tree_defaults']['cpu_median_ms'] / r['pyramid']['cpu_median_ms']:.2f} | "
                     f"{cell('collate')} | {cell('gt_corr')} |")
    goal = [r for r in report["results"] if r["points"] == 30000]
    if goal:
        g = goal[0]["pyramid"]
        verdict = "meets" if g["median_ms"] <= GOAL_MS else "misses"
        lines += ["", f"Goal: 30k-point pyramid <= {GOAL_MS:.0f} ms. Median {g['median_ms']:.1f} ms "
                      f"(min {g['min_ms']:.1f}, CPU {g['cpu_median_ms']:.1f}): {verdict} it on this run."]
    lines += ["", "One run's steps (process CPU ms, both threads summed):", "",
              "| step | " + " | ".join(str(r["points"]) for r in report["results"]) + " |",
              "|---|" + "---|" * len(report["results"])]
    for step in report["results"][0]["breakdown_ms"]:
        lines.append(f"| {step} | " + " | ".join(f"{r['breakdown_ms'][step]:.1f}" for r in report["results"]) + " |")
    return "\n".join(lines) + "\n"


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 30000, 100000])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = ap.parse_args()
    if args.repeats < 5:
        ap.error("--repeats must be >= 5 (medians of fewer runs mean little on a shared machine)")
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    env = {"machine": _cpu_model(), "cpus": os.cpu_count(),
           "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
           "torch": torch.__version__, "load_before": list(os.getloadavg())}
    results = []
    for n in args.sizes:
        r = bench_size(n, args.repeats)
        results.append(r)
        print(f"{n:>7} points: pyramid {r['pyramid']['median_ms']:7.1f} ms (min {r['pyramid']['min_ms']:.1f}, "
              f"CPU {r['pyramid']['cpu_median_ms']:.1f}) | 1 thread {r['pyramid_1_thread']['median_ms']:7.1f} | "
              f"scipy defaults {r['scipy_tree_defaults']['median_ms']:7.1f} | collate {r['collate']['median_ms']:7.1f}"
              f" | gt corr {r['gt_corr']['median_ms']:6.1f} ms | limits {r['neighbor_limits']}", flush=True)
    env["load_after"] = list(os.getloadavg())
    import sys

    report = {"command": "python benchmarks/pyramid.py " + " ".join(sys.argv[1:]), "repeats": args.repeats,
              "environment": env, "config": {"voxel_size": VOXEL, "radius_factor": RADIUS_FACTOR, "stages": STAGES,
                                             "density_per_m2": DENSITY}, "results": results}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pyramid.json").write_text(json.dumps(report, indent=2) + "\n")
    md = to_markdown(report)
    (args.out / "pyramid.md").write_text(md)
    print()
    print(md)


if __name__ == "__main__":
    main()

"""CPU time of the collate: KPConv point pyramid (grid subsampling + radius neighbours) and Pair -> Batch.

Clouds: an indoor-like room fragment (floor, two walls, a table with legs, two boxes), points area-uniform at ~1600
per m^2 (2.5 cm spacing, what a 2.5 cm-voxelised fused fragment holds) with 2 mm noise; the room grows with N so the
density stays. Neighbour limits come from ``calibrate_neighbor_limits`` on three other clouds of the same size, as
training does. Per size, after one warm-up run, ``--repeats`` runs (median and min reported) of

- ``pyramid scipy`` / ``pyramid numba``: ``build_pyramid`` with both cores (``workers=-1``, the default) on each
  neighbour backend (``backend="scipy"``: cKDTree; ``"numba"``: the voxel-grid kernel), wall and process-CPU time,
  and their ratio; the run checks first that both give the same arrays (up to the order among exactly equidistant
  neighbours, where numba follows the brute-force oracle and scipy its tree);
- ``1 thread``: the same with ``workers=1`` (what each of many DataLoader workers would use), both backends;
- ``scipy tree defaults``: the scipy backend with cKDTree's default leafsize 16 / balanced tree instead of ours
  (32 / sliding midpoint), to show the choice;
- ``collate``: the whole ``collate`` of a 480x640 pair (image to grey tensor, pyramid, tensors; default backend);
- ``gt corr``: ``gt_correspondences`` for a 480x640 depth map (a tilted plane) and the N points seen in it.

Also the numba kernel's first-call time in a fresh process: cold (empty ``NUMBA_CACHE_DIR``: compile) and cached.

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
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np
import scipy
import torch

from _machine import cpu_name
from fsi2p.data import neighbors
from fsi2p.data.collate import (CollateConfig, build_pyramid, calibrate_neighbor_limits, collate, pyramid_points)
from fsi2p.data.correspondences import gt_correspondences
from fsi2p.data.neighbors import build_grid, build_tree, radius_search, radius_search_ref, resolve_backend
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


def breakdown(points: np.ndarray, limits: list[int], backend: str) -> dict[str, float]:
    """Process-CPU ms of each step of one ``build_pyramid`` (workers=-1), in its order (CPU: steadier than wall)."""
    out: dict[str, float] = {}

    def clock(name: str, fn: Callable[[], object]) -> object:
        t0 = time.process_time()
        res = fn()
        out[name] = out.get(name, 0.0) + (time.process_time() - t0) * 1e3
        return res

    stages = clock("grid subsampling", lambda: pyramid_points(points, STAGES, VOXEL))
    radii = [VOXEL * RADIUS_FACTOR * 2.0 ** i for i in range(STAGES)]
    if backend == "numba":
        index = clock("index builds", lambda: [{"grid": build_grid(p, r)} for p, r in zip(stages, radii)])
    else:
        index = clock("index builds", lambda: [{"tree": build_tree(p)} for p in stages])
    for i in range(STAGES):
        r = radii[i]
        clock(f"neighbors[{i}]", lambda: radius_search(stages[i], stages[i], r, limits[i], trim=True, backend=backend,
                                                       **index[i]))
        if i < STAGES - 1:
            clock(f"subsampling[{i}]", lambda: radius_search(stages[i + 1], stages[i], r, limits[i], trim=True,
                                                             backend=backend, **index[i]))
            clock(f"upsampling[{i}]", lambda: radius_search(stages[i], stages[i + 1], 2 * r, limits[i + 1], trim=True,
                                                            backend=backend, **index[i + 1]))
    return out


def tie_canonical(idx: np.ndarray, queries: np.ndarray, supports: np.ndarray) -> np.ndarray:
    """(Nq, k) neighbour rows re-sorted by (oracle distance, index): removes the tree's order among exact ties."""
    s = np.asarray(supports, np.float64)
    valid = idx < len(s)
    diff = s[np.minimum(idx, len(s) - 1)] - np.asarray(queries, np.float64)[:, None]
    d = np.where(valid, np.sqrt((diff ** 2).sum(axis=-1)), np.inf)
    order = np.lexsort((idx, d), axis=-1)
    return np.take_along_axis(idx, order, axis=1)


def compare_backends(points: np.ndarray, limits: list[int]) -> dict[str, int]:
    """Assert that scipy and numba pyramids agree (up to the order within exact ties); count the rows with ties.

    numba must equal the brute-force oracle exactly on one stage-1 query block (the oracle is too slow for all).
    """
    a = build_pyramid(points, STAGES, VOXEL, RADIUS_FACTOR, limits, backend="scipy")
    b = build_pyramid(points, STAGES, VOXEL, RADIUS_FACTOR, limits, backend="numba")
    P = a["points"]
    for x, y in zip(P, b["points"]):
        np.testing.assert_array_equal(x, y)
    tie_rows: dict[str, int] = {}
    for key, qs, ss in (("neighbors", range(STAGES), range(STAGES)), ("subsampling", range(1, STAGES), range(STAGES)),
                        ("upsampling", range(STAGES - 1), range(1, STAGES))):
        for i, (x, y) in enumerate(zip(a[key], b[key])):
            assert x.shape == y.shape, (key, i, x.shape, y.shape)
            np.testing.assert_array_equal(tie_canonical(x, P[qs[i]], P[ss[i]]), y)
            tie_rows[f"{key}[{i}]"] = int((x != y).any(axis=1).sum())
    sub = b["subsampling"][0][:200]
    ref = radius_search_ref(P[1][:200], P[0], VOXEL * RADIUS_FACTOR, limits[0])
    np.testing.assert_array_equal(sub, ref[:, : sub.shape[1]])
    return tie_rows


def numba_first_call() -> dict[str, float]:
    """Seconds for ``import`` + the first search in a fresh process: cold (empty numba cache) and then cached."""
    code = ("import time; t0 = time.perf_counter(); from fsi2p.data import neighbors_numba as nn; "
            "t1 = time.perf_counter(); nn.warmup(); t2 = time.perf_counter(); print(t1 - t0, t2 - t1)")
    out: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for name in ("cold", "cached"):
            res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            imp, first = map(float, res.stdout.split())
            out["import_s"] = imp
            out[f"{name}_s"] = first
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


def bench_size(n: int, repeats: int, backends: list[str]) -> dict:
    limits = calibrate_neighbor_limits((room_fragment(n, seed=100 + k) for k in range(3)), STAGES, VOXEL,
                                       RADIUS_FACTOR)
    pts = room_fragment(n, seed=0)
    pyr = build_pyramid(pts, STAGES, VOXEL, RADIUS_FACTOR, limits)
    res: dict = {"points": n, "neighbor_limits": limits, "stage_points": pyr["lengths"],
                 "widths": {k: [int(a.shape[1]) for a in pyr[k]] for k in ("neighbors", "subsampling", "upsampling")}}
    if "numba" in backends:
        res["tie_rows"] = compare_backends(pts, limits)
    rng = np.random.default_rng(1)
    pair = Pair(image=rng.integers(0, 256, (480, 640, 3), dtype=np.uint8),
                K=np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]]), cloud=pts,
                depth=np.ones((480, 640), np.float32), transform=np.eye(4))
    cfg = CollateConfig(neighbor_limits=limits)
    depth, cloud, K = depth_and_cloud(n, seed=2)

    def pyramid(backend: str, workers: int = -1) -> Callable[[], object]:
        return lambda: build_pyramid(pts, STAGES, VOXEL, RADIUS_FACTOR, limits, workers=workers, backend=backend)

    fns: dict[str, Callable[[], object]] = {}
    for be in backends:
        fns[f"pyramid_{be}"] = pyramid(be)
        fns[f"pyramid_{be}_1_thread"] = pyramid(be, 1)
    fns["scipy_tree_defaults"] = _with_default_tree(pyramid("scipy"))
    fns["collate"] = lambda: collate([pair], cfg)
    fns["gt_corr"] = lambda: gt_correspondences(depth, cloud, K, np.eye(4))
    res.update(timed(fns, repeats))
    res["gt_corr_count"] = int(len(gt_correspondences(depth, cloud, K, np.eye(4))[1]))
    res["breakdown_ms"] = {be: breakdown(pts, limits, be) for be in backends}
    return res


def to_markdown(report: dict) -> str:
    env = report["environment"]
    backends = report["backends"]
    both = len(backends) == 2
    lines = ["# Collate / point-pyramid benchmark", "",
             f"`{report['command']}` on {env['machine']} ({env['cpus']} CPUs), python {env['python']}, "
             f"numpy {env['numpy']}, scipy {env['scipy']}, numba {env['numba']}, torch {env['torch']}; load average "
             f"{env['load_before'][0]:.2f} before, {env['load_after'][0]:.2f} after (shared machine: the 2 cores also "
             "ran other jobs, so wall times are inflated and noisy).", "",
             f"Median wall ms of {report['repeats']} interleaved runs (min in brackets); process CPU ms (both threads "
             "summed). When the load average exceeds the core count, the two threads share about one core and wall "
             "time is close to CPU time; compare variants by their CPU ratio. `collate` uses the default backend "
             f"(`auto` = {env['default_backend']}).", ""]
    head = "| points | stage sizes | limits |"
    rule = "|---|---|---|"
    for be in backends:
        head += f" {be} | {be} CPU | {be} 1 thread |"
        rule += "---|---|---|"
    if both:
        head += " scipy / numba (wall) | scipy / numba (CPU) |"
        rule += "---|---|"
    head += " scipy tree defaults | defaults / ours (CPU) | collate 480x640 | GT corr |"
    rule += "---|---|---|---|"
    lines += [head, rule]
    for r in report["results"]:
        def cell(key: str) -> str:
            return f"{r[key]['median_ms']:.1f} ({r[key]['min_ms']:.1f})"

        row = (f"| {r['points']} | {'/'.join(map(str, r['stage_points']))} | "
               f"{'/'.join(map(str, r['neighbor_limits']))} |")
        for be in backends:
            row += (f" {cell(f'pyramid_{be}')} | {r[f'pyramid_{be}']['cpu_median_ms']:.1f} | "
                    f"{cell(f'pyramid_{be}_1_thread')} |")
        if both:
            s, m = r["pyramid_scipy"], r["pyramid_numba"]
            row += f" {s['median_ms'] / m['median_ms']:.2f} | {s['cpu_median_ms'] / m['cpu_median_ms']:.2f} |"
        row += (f" {cell('scipy_tree_defaults')} | "
                f"{r['scipy_tree_defaults']['cpu_median_ms'] / r['pyramid_scipy']['cpu_median_ms']:.2f} | "
                f"{cell('collate')} | {cell('gt_corr')} |")
        lines.append(row)
    goal = [r for r in report["results"] if r["points"] == 30000]
    if goal:
        lines.append("")
        for be in backends:
            g = goal[0][f"pyramid_{be}"]
            verdict = "meets" if g["median_ms"] <= GOAL_MS else "misses"
            lines.append(f"Goal: 30k-point pyramid <= {GOAL_MS:.0f} ms. {be}: median {g['median_ms']:.1f} ms "
                         f"(min {g['min_ms']:.1f}, CPU {g['cpu_median_ms']:.1f}): {verdict} it on this run.")
        if both:
            s, m = goal[0]["pyramid_scipy"], goal[0]["pyramid_numba"]
            lines.append(f"30k scipy / numba: {s['median_ms'] / m['median_ms']:.2f}x wall, "
                         f"{s['cpu_median_ms'] / m['cpu_median_ms']:.2f}x CPU.")
    if "numba_first_call" in report:
        f = report["numba_first_call"]
        lines += ["", f"numba kernel, first call in a fresh process: {f['cold_s']:.2f} s cold (compile, empty cache), "
                      f"{f['cached_s']:.2f} s from the cache (`import fsi2p.data.neighbors_numba`: "
                      f"{f['import_s']:.2f} s)."]
    if both:
        lines += ["", "Both backends give the same arrays up to the order among exactly equidistant neighbours "
                      "(checked each run). numba orders ties by index, as the brute-force oracle; scipy by its tree. "
                      "Rows where the two orders differ (ties: mostly a 2-point voxel's mean, equidistant from both):",
                  "",
                  "| array | " + " | ".join(str(r["points"]) for r in report["results"]) + " |",
                  "|---|" + "---|" * len(report["results"])]
        for key in report["results"][0]["tie_rows"]:
            lines.append(f"| {key} | " + " | ".join(f"{r['tie_rows'][key]}" for r in report["results"]) + " |")
    cols = [(r["points"], be) for r in report["results"] for be in backends]
    lines += ["", "One run's steps (process CPU ms, both threads summed; index = KD-trees for scipy, voxel grids for "
                  "numba):", "",
              "| step | " + " | ".join(f"{n} {be}" for n, be in cols) + " |",
              "|---|" + "---|" * len(cols)]
    by_points = {r["points"]: r for r in report["results"]}
    for step in report["results"][0]["breakdown_ms"][backends[0]]:
        lines.append(f"| {step} | " + " | ".join(f"{by_points[n]['breakdown_ms'][be][step]:.1f}" for n, be in cols)
                     + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 30000, 100000])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = ap.parse_args()
    if args.repeats < 5:
        ap.error("--repeats must be >= 5 (medians of fewer runs mean little on a shared machine)")
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    default = resolve_backend("auto")
    backends = ["scipy", "numba"] if default == "numba" else ["scipy"]
    try:
        import numba

        numba_version = numba.__version__
    except ImportError:
        numba_version = "missing"
    env = {"machine": cpu_name(), "cpus": os.cpu_count(),
           "python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
           "numba": numba_version, "torch": torch.__version__, "default_backend": default,
           "load_before": list(os.getloadavg())}
    report: dict = {"command": "python benchmarks/pyramid.py " + " ".join(sys.argv[1:]), "repeats": args.repeats,
                    "backends": backends}
    if "numba" in backends:
        report["numba_first_call"] = numba_first_call()
        print(f"numba first call: {report['numba_first_call']}", flush=True)
    results = []
    for n in args.sizes:
        r = bench_size(n, args.repeats, backends)
        results.append(r)
        line = f"{n:>7} points:"
        for be in backends:
            p = r[f"pyramid_{be}"]
            line += (f" {be} {p['median_ms']:7.1f} ms (CPU {p['cpu_median_ms']:.1f}, 1 thread "
                     f"{r[f'pyramid_{be}_1_thread']['median_ms']:.1f}) |")
        print(line + f" collate {r['collate']['median_ms']:7.1f} | gt corr {r['gt_corr']['median_ms']:6.1f} ms | "
              f"limits {r['neighbor_limits']}", flush=True)
    env["load_after"] = list(os.getloadavg())
    report.update({"environment": env, "config": {"voxel_size": VOXEL, "radius_factor": RADIUS_FACTOR,
                                                  "stages": STAGES, "density_per_m2": DENSITY},
                   "results": results})
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pyramid.json").write_text(json.dumps(report, indent=2) + "\n")
    md = to_markdown(report)
    (args.out / "pyramid.md").write_text(md)
    print()
    print(md)


if __name__ == "__main__":
    main()

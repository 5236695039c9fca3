"""Parameter counts and CPU forward times of the 2D3D-MATR network blocks, at paper size and at a small size.

Modules: ImageBackbone, PointBackbone (KPConv-FPN), FusionModule (6 shared self/cross layers), FeaturePyramid.

- paper: 480x640 grayscale image, base 128 / out 128; a 20k-point synthetic room corner, init 64 / out 128;
  fusion 512 / 1024 -> 256, 4 heads, grid 24x32; pyramid d = 256.
- small: 192x256 image, base 32 / out 64; 5k points, init 32 / out 64; fusion 128 / 512 -> 64, 4 heads, grid 12x16;
  pyramid d = 64.

The point pyramid is built here with scipy (voxel 0.025 m doubling per stage, radius 0.0625 m doubling, neighbour
limits = the 80 % quantile of this cloud's own neighbour counts, as the baseline's calibration does over a data set).
Forward times are under ``torch.no_grad()``, ``--repeats`` runs after one warm-up run (median reported).

    python benchmarks/backbones.py               # both sizes, 1 timed run each
    python benchmarks/backbones.py --backward    # also time forward + backward
    python benchmarks/backbones.py --sizes small --threads 1

Writes benchmarks/results/backbones.json and benchmarks/results/backbones.md (or --out DIR).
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
import torch
from scipy.spatial import cKDTree

from fsi2p.models.image_backbone import ImageBackbone
from fsi2p.models.layers import count_parameters
from fsi2p.models.point_backbone import PointBackbone
from fsi2p.models.transformer import FeaturePyramid, FusionModule, tokens_to_map

SIZES = {
    "paper": dict(image=(480, 640), base=128, img_out=128, points=20000, init=64, pcd_out=128, d=256, grid=(24, 32)),
    "small": dict(image=(192, 256), base=32, img_out=64, points=5000, init=32, pcd_out=64, d=64, grid=(12, 16)),
}


def room_corner(n: int, seed: int = 0) -> np.ndarray:
    """n points on a 1.6 x 1.6 m floor, two 1.6 x 1.2 m walls and a 0.4 m box (6.9 m^2, ~2900 points / m^2 at
    n = 20000), area-uniform, 2 mm noise; the scene shrinks by sqrt(n / 20000) so the density stays. (n, 3)."""
    rng = np.random.default_rng(seed)
    scale = float(np.sqrt(n / 20000.0))
    faces = [  # (origin, edge a, edge b)
        ((0, 0, 0), (1.6, 0, 0), (0, 1.6, 0)), ((0, 0, 0), (1.6, 0, 0), (0, 0, 1.2)),
        ((0, 0, 0), (0, 1.6, 0), (0, 0, 1.2)), ((0.6, 0.6, 0.4), (0.4, 0, 0), (0, 0.4, 0)),
        ((0.6, 0.6, 0), (0.4, 0, 0), (0, 0, 0.4)), ((0.6, 0.6, 0), (0, 0.4, 0), (0, 0, 0.4)),
    ]
    faces = [tuple(scale * np.asarray(v, dtype=np.float64) for v in f) for f in faces]
    areas = np.array([np.linalg.norm(np.cross(a, b)) for _, a, b in faces])
    which = rng.choice(len(faces), size=n, p=areas / areas.sum())
    st = rng.random((n, 2))
    o = np.stack([faces[i][0] for i in which])
    a = np.stack([faces[i][1] for i in which])
    b = np.stack([faces[i][2] for i in which])
    pts = o + st[:, :1] * a + st[:, 1:] * b + rng.normal(scale=0.002, size=(n, 3))
    return pts.astype(np.float32)


def grid_subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    origin = np.floor(points.min(0) / voxel) * voxel
    keys = np.floor((points - origin) / voxel).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((inverse.max() + 1, 3))
    np.add.at(sums, inverse, points)
    return (sums / np.bincount(inverse)[:, None]).astype(np.float32)


def radius_table(q: np.ndarray, s: np.ndarray, radius: float, limit: int) -> np.ndarray:
    """(M, limit) sorted neighbours of q in s within radius, padded with len(s)."""
    _, idx = cKDTree(s).query(q, k=limit, distance_upper_bound=radius)
    return np.asarray(idx, dtype=np.int64).reshape(len(q), limit)


def build_pyramid(points: np.ndarray, stages: int = 4, voxel: float = 0.025, radius: float = 0.0625):
    pts = [points]
    vs = voxel
    for _ in range(1, stages):
        vs *= 2
        pts.append(grid_subsample(pts[-1], vs))
    limits, r = [], radius
    for i in range(stages):  # the 80 % quantile of the neighbour counts, the baseline's calibration rule
        counts = cKDTree(pts[i]).query_ball_point(pts[i], r, return_length=True)
        limits.append(max(1, int(np.quantile(counts, 0.8))))
        r *= 2
    nbr, sub, up, r = [], [], [], radius
    for i in range(stages):
        nbr.append(radius_table(pts[i], pts[i], r, limits[i]))
        if i < stages - 1:
            sub.append(radius_table(pts[i + 1], pts[i], r, limits[i]))
            up.append(radius_table(pts[i], pts[i + 1], 2 * r, limits[i + 1]))
        r *= 2
    t = lambda xs: [torch.from_numpy(x) for x in xs]  # noqa: E731
    return t(pts), t(nbr), t(sub), t(up), limits


def timed(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up (allocator, oneDNN primitive cache)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_size(name: str, cfg: dict, repeats: int, backward: bool) -> list[dict]:
    torch.manual_seed(0)
    h, w = cfg["image"]
    image = torch.randn(1, 1, h, w)
    pts, nbr, sub, up, limits = build_pyramid(room_corner(cfg["points"]))
    feats = torch.ones(pts[0].shape[0], 1)
    print(f"[{name}] pyramid sizes {[p.shape[0] for p in pts]}, neighbour limits {limits}")

    img_net = ImageBackbone(1, cfg["base"], cfg["img_out"])
    pcd_net = PointBackbone(1, cfg["init"], cfg["pcd_out"])
    fusion = FusionModule(4 * cfg["base"], 16 * cfg["init"], cfg["d"], 4, grid_size=cfg["grid"])
    pyramid = FeaturePyramid(cfg["d"])
    with torch.no_grad():
        img_feats = img_net(image)
        pcd_feats = pcd_net(feats, pts, nbr, sub, up)
        img_tok, _ = fusion(img_feats[-1], pcd_feats[-1], pts[-1])
    grid_map = tokens_to_map(img_tok, cfg["grid"])

    cases = [
        ("ImageBackbone", img_net, lambda: img_net(image), f"image 1x1x{h}x{w}, base {cfg['base']}"),
        ("PointBackbone", pcd_net, lambda: pcd_net(feats, pts, nbr, sub, up),
         f"{pts[0].shape[0]} points (stages {[p.shape[0] for p in pts]}, limits {limits}), init {cfg['init']}"),
        ("FusionModule", fusion, lambda: fusion(img_feats[-1], pcd_feats[-1], pts[-1]),
         f"{cfg['grid'][0]}x{cfg['grid'][1]} image + {pts[-1].shape[0]} point tokens, d {cfg['d']}"),
        ("FeaturePyramid", pyramid, lambda: pyramid(grid_map), f"1x{cfg['d']}x{cfg['grid'][0]}x{cfg['grid'][1]}"),
    ]
    rows = []
    for mod_name, module, fn, what in cases:
        with torch.no_grad():
            fwd = timed(fn, repeats)
        row = dict(size=name, module=mod_name, input=what, params=count_parameters(module), forward_s=fwd)
        if backward:
            def step() -> None:
                module.zero_grad(set_to_none=True)
                out = fn()
                out = out if isinstance(out, (list, tuple)) else [out]
                flat = [o for x in out for o in (x if isinstance(x, list) else [x])]
                sum(o.float().mean() for o in flat).backward()
            row["forward_backward_s"] = timed(step, repeats)
        rows.append(row)
        print(f"[{name}] {mod_name:15s} params {row['params']:>10,d}  forward {fwd:8.3f} s"
              + (f"  fwd+bwd {row['forward_backward_s']:8.3f} s" if backward else "") + f"   ({what})")
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--backward", action="store_true")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()

    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for name in args.sizes:
        rows += run_size(name, SIZES[name], args.repeats, args.backward)

    env = dict(torch=torch.__version__, threads=torch.get_num_threads(), cpu=platform.processor() or platform.machine(),
               cores=os.cpu_count())
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "backbones.json").write_text(json.dumps(dict(env=env, rows=rows), indent=2))
    cols = ["size", "module", "input", "params", "forward_s"] + (["forward_backward_s"] if args.backward else [])
    lines = [f"# Backbone blocks on CPU (torch {env['torch']}, {env['threads']} threads, {env['cores']} cores)", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[c]:,}" if c == "params" else f"{r[c]:.3f}" if c.endswith("_s")
                                       else str(r[c]) for c in cols) + " |")
    (args.out / "backbones.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

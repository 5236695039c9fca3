"""Seconds per training iteration and per inference for model configs, side by side in one run.

    python benchmarks/iteration.py --data PREPARED [--configs baseline-cpu-small baseline-7scenes] [--repeats 3]
    python benchmarks/iteration.py --data PREPARED --configs baseline-cpu-small \
        'baseline-cpu-small+data.image_size=[96,128]+model.patches.coarse_size=[12,16]'   # a variant beside it

Each config runs on the same prepared pairs (resized to the config's image size; ``train_max_points`` points for
training, ``test_max_points`` for inference — the paper-size run uses 20 000). A training iteration is forward +
loss + backward + Adam step on augmented data; inference is the eval-mode forward (coarse + fine matching) plus
PnP. Writes benchmarks/results/iteration.{json,md}. Timings are medians after one warm-up; the machine is a
shared 2-core VM, so compare the ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from fsi2p.config import apply_overrides, load_config
from fsi2p.data.collate import CollateConfig, calibrate_neighbor_limits, collate
from fsi2p.data.dataset import PairDataset
from fsi2p.engine.inference import register_batch
from fsi2p.models.layers import count_parameters
from fsi2p.models.model import build_model

PAPER_POINTS = 20000


def parse_spec(spec: str) -> tuple[str, list[str]]:
    """``NAME[+key=value+...]`` -> (config name, overrides): variants of one config side by side in one run."""
    name, *overrides = spec.split("+")
    return name, overrides


def bench_config(name: str, data: str, repeats: int, overrides: list[str]) -> dict:
    cfg = apply_overrides(load_config(name), overrides)
    d = cfg.data
    train_ds = PairDataset(data, "train", image_size=d.image_size, max_points=d.train_max_points, augment=True)
    test_ds = PairDataset(data, "test", image_size=d.image_size, max_points=d.test_max_points, augment=False)
    limits = calibrate_neighbor_limits((train_ds[i].cloud for i in range(0, len(train_ds), 25)),
                                       d.num_stages, d.voxel_size, d.radius_factor)
    cc = CollateConfig(grayscale=d.grayscale, num_stages=d.num_stages, voxel_size=d.voxel_size,
                       radius_factor=d.radius_factor, neighbor_limits=limits)
    torch.manual_seed(0)
    model = build_model(cfg.model)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    train_t, infer_t, collate_t = [], [], []
    for i in range(repeats + 1):
        t0 = time.perf_counter()
        batch = collate([train_ds[(37 * i) % len(train_ds)]], cc)
        t1 = time.perf_counter()
        model.train()
        loss = model.compute_loss(batch, model(batch))["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        t2 = time.perf_counter()
        tb = collate([test_ds[(29 * i) % len(test_ds)]], cc)
        corr, reg = register_batch(model, tb, pnp_backend=cfg.eval.pnp_backend)
        t3 = time.perf_counter()
        if i > 0:  # the first round warms allocators and kernels
            collate_t.append(t1 - t0)
            train_t.append(t2 - t1)
            infer_t.append(t3 - t2)
    return {"config": name, "overrides": overrides, "image_size": list(batch.image_size),
            "points": int(batch.points[0].shape[0]), "parameters": count_parameters(model),
            "collate_s": statistics.median(collate_t), "train_iteration_s": statistics.median(train_t),
            "inference_s": statistics.median(infer_t), "repeats": repeats}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="prepared dataset (e.g. the synthetic benchmark)")
    ap.add_argument("--configs", nargs="+", default=["baseline-cpu-small", "baseline-7scenes"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    rows = []
    for spec in args.configs:
        name, extra = parse_spec(spec)
        paper = "cpu-small" not in name
        overrides = ["data.image_size=[480,640]", f"data.train_max_points={PAPER_POINTS}",
                     f"data.test_max_points={PAPER_POINTS}"] if paper else []
        row = bench_config(name, args.data, 1 if paper else args.repeats, overrides + extra)
        row["label"] = spec
        rows.append(row)
        print(json.dumps(row), flush=True)
    base = rows[0]
    meta = {"command": "python " + " ".join([sys.argv[0]] + (argv or sys.argv[1:])), "torch": torch.__version__,
            "threads": torch.get_num_threads(), "cpus": os.cpu_count(), "machine": platform.machine(),
            "load_average": os.getloadavg()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "iteration.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    lines = ["# Training-iteration and inference time", "", f"`{meta['command']}` — torch {meta['torch']}, "
             f"{meta['threads']} threads, {meta['cpus']} CPUs, load average {meta['load_average']}", "",
             "| config | image | points | params | collate (s) | train iter (s) | inference (s) | vs first |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r['image_size'][0]}x{r['image_size'][1]} | {r['points']} | "
                     f"{r['parameters'] / 1e6:.2f} M | {r['collate_s']:.3f} | {r['train_iteration_s']:.2f} | "
                     f"{r['inference_s']:.2f} | {r['train_iteration_s'] / base['train_iteration_s']:.1f}x |")
    (out / "iteration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

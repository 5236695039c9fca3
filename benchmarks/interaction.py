"""Seconds per training iteration (forward + loss + backward) of the FS-I2P interaction configs on real pairs.

    OMP_NUM_THREADS=1 python benchmarks/interaction.py --data data/bench --pairs 6 \
        --threads 1 --configs baseline-cpu-small fsi2p-cpu-small \
        "fsi2p-cpu-small:model.interaction.depth=2,model.policy.enabled=false"

Each config runs on the same pre-collated pairs (train split, augmented as in training; neighbour limits from the
first config's calibration); the first iteration is a warm-up (numba compile, allocator) and not timed. Prints a
Markdown table (median / mean seconds, mean depth per level, coarse points) and writes JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch


def parse_spec(spec: str) -> tuple[str, list[str]]:
    """``name`` or ``name:key=value,key=value`` -> (config name, overrides)."""
    name, _, rest = spec.partition(":")
    return name, [o for o in rest.split(",") if o]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--pairs", type=int, default=6)
    ap.add_argument("--configs", nargs="+", default=["baseline-cpu-small", "fsi2p-cpu-small"])
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: OMP_NUM_THREADS)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    threads = args.threads or torch.get_num_threads()

    def pin_threads() -> None:
        """numba's prange pool (fused scan backward) can raise torch's intra-op count; pin both every step."""
        torch.set_num_threads(threads)
        try:
            import numba

            numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
        except Exception:  # numba missing: nothing to pin
            pass

    from fsi2p.config import apply_overrides, load_config
    from fsi2p.data.collate import CollateConfig, Collator, calibrate_neighbor_limits
    from fsi2p.engine.sources import default_dataset
    from fsi2p.models.model import build_model

    base = apply_overrides(load_config(parse_spec(args.configs[0])[0]), [f"data.root={args.data}"])
    dataset = default_dataset(base, base.data.train_split)
    items = [dataset[i] for i in range(min(args.pairs + 1, len(dataset)))]
    d = base.data
    limits = calibrate_neighbor_limits([it.cloud for it in items], voxel_size=d.voxel_size,
                                       num_stages=d.num_stages, radius_factor=d.radius_factor)
    collate = Collator(CollateConfig(grayscale=d.grayscale, num_stages=d.num_stages, voxel_size=d.voxel_size,
                                     radius_factor=d.radius_factor, neighbor_limits=list(limits)))
    batches = [collate([it]).to(torch.device(args.device)) for it in items]
    rows = []
    for spec in args.configs:
        name, overrides = parse_spec(spec)
        cfg = apply_overrides(load_config(name), overrides)
        torch.manual_seed(0)
        model = build_model(cfg.model, depth_limit=cfg.data.depth_limit).to(args.device).train()
        times, depths = [], []
        for i, batch in enumerate(batches):
            pin_threads()
            t0 = time.perf_counter()
            out = model(batch)
            losses = model.compute_loss(batch, out)
            losses["loss"].backward()
            model.zero_grad(set_to_none=True)
            if args.device.startswith("cuda"):
                torch.cuda.synchronize()
            if i > 0:
                times.append(time.perf_counter() - t0)
                if "level_depths" in out:
                    depths.append(out["level_depths"].float().cpu())
        row = {"config": spec, "median_s": statistics.median(times), "mean_s": statistics.fmean(times),
               "iterations": len(times), "threads": torch.get_num_threads(),
               "coarse_points": statistics.fmean(float(b.points[-1].shape[0]) for b in batches[1:]),
               "mean_depths": torch.stack(depths).mean(0).tolist() if depths else None,
               "params": sum(p.numel() for p in model.parameters())}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    print(f"| config | s/iter median | mean | mean depth per level | params | ({torch.get_num_threads()} threads, "
          f"{rows[0]['iterations']} pairs, ~{rows[0]['coarse_points']:.0f} coarse points) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        dep = "-" if r["mean_depths"] is None else ", ".join(f"{x:.2f}" for x in r["mean_depths"])
        print(f"| {r['config']} | {r['median_s']:.3f} | {r['mean_s']:.3f} | {dep} | {r['params'] / 1e6:.2f}M | |")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

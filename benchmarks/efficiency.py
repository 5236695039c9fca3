"""The paper's Table 3 analogue: inference time, peak memory and parameters of Base (M1), the
Transformer-substituted FS model and FS-I2P, each variant in its own process, compared in one run.

    python benchmarks/efficiency.py --data PREPARED [--size cpu-small|paper] [--repeats 5] [--pairs 3]

``cpu-small``: baseline-cpu-small vs fsi2p-cpu-small with layer_type=transformer vs fsi2p-cpu-small.
``paper``: the same three on the paper configs at 480x640 with <= 20 000 points. Inference = eval-mode forward
(coarse + fine matching) on the same test pairs, median over repeats after one warm-up; DLAS variants run the
policy's greedy depths, so fixed-depth interaction (``model.interaction.depth``, policy off) is timed too.
Peak memory is the process's maximum resident set (CPU) or ``torch.cuda.max_memory_allocated`` (GPU).
Writes benchmarks/results/efficiency.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

VARIANTS = {
    "cpu-small": [
        ("Base (M1)", "baseline-cpu-small", []),
        ("Transformer", "fsi2p-cpu-small", ["model.interaction.layer_type=transformer", "model.policy.enabled=false",
                                            "model.interaction.depth=2"]),
        ("FS-I2P (depth 2)", "fsi2p-cpu-small", ["model.policy.enabled=false", "model.interaction.depth=2"]),
    ],
    "paper": [
        ("Base (M1)", "baseline-7scenes", []),
        ("Transformer", "fsi2p-7scenes", ["model.interaction.layer_type=transformer", "model.policy.enabled=false",
                                          "model.interaction.depth=2"]),
        ("FS-I2P (depth 2)", "fsi2p-7scenes", ["model.policy.enabled=false", "model.interaction.depth=2"]),
    ],
}
PAPER_OVERRIDES = ["data.image_size=[480,640]", "data.test_max_points=20000"]


def child(config: str, overrides: list[str], data: str, repeats: int, pairs: int, device: str) -> dict:
    """Runs inside the variant's own process; returns timings and memory."""
    import torch

    from fsi2p.config import apply_overrides, load_config
    from fsi2p.data.collate import CollateConfig, calibrate_neighbor_limits, collate
    from fsi2p.data.dataset import PairDataset
    from fsi2p.models.layers import count_parameters
    from fsi2p.models.model import build_model

    cfg = apply_overrides(load_config(config), overrides)
    d = cfg.data
    ds = PairDataset(data, "test", image_size=d.image_size, max_points=d.test_max_points, augment=False)
    limits = calibrate_neighbor_limits((ds[i].cloud for i in range(0, len(ds), 20)), d.num_stages, d.voxel_size,
                                       d.radius_factor)
    cc = CollateConfig(grayscale=d.grayscale, num_stages=d.num_stages, voxel_size=d.voxel_size,
                       radius_factor=d.radius_factor, neighbor_limits=limits)
    torch.manual_seed(0)
    model = build_model(cfg.model).to(device).eval()
    batches = [collate([ds[(41 * i) % len(ds)]], cc).to(device) for i in range(pairs)]
    times = []
    with torch.no_grad():
        for r in range(repeats + 1):
            for b in batches:
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                model(b)
                if device.startswith("cuda"):
                    torch.cuda.synchronize()
                if r > 0:
                    times.append(time.perf_counter() - t0)
    peak = (torch.cuda.max_memory_allocated() / 2**20 if device.startswith("cuda")
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return {"inference_s": statistics.median(times), "peak_mb": peak, "parameters": count_parameters(model),
            "timed": len(times), "image_size": list(batches[0].image_size)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--size", choices=sorted(VARIANTS), default="cpu-small")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        spec = json.loads(args.child)
        print(json.dumps(child(spec["config"], spec["overrides"], args.data, args.repeats, args.pairs,
                               args.device)))
        return 0
    rows = []
    for label, config, overrides in VARIANTS[args.size]:
        overrides = overrides + (PAPER_OVERRIDES if args.size == "paper" else [])
        spec = json.dumps({"config": config, "overrides": overrides})
        cmd = [sys.executable, __file__, "--data", args.data, "--repeats", str(args.repeats), "--pairs",
               str(args.pairs), "--device", args.device, "--child", spec]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        row = {"variant": label, "config": config, "overrides": overrides, **json.loads(res.stdout.splitlines()[-1])}
        rows.append(row)
        print(json.dumps(row), flush=True)
    base, trans, ours = rows
    ratios = {"fs_over_transformer_time": ours["inference_s"] / trans["inference_s"],
              "fs_over_transformer_memory": ours["peak_mb"] / trans["peak_mb"],
              "fs_over_base_time": ours["inference_s"] / base["inference_s"]}
    meta = {"command": "python benchmarks/efficiency.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "threads": os.environ.get("OMP_NUM_THREADS", "default"), "load_average": os.getloadavg()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = f"efficiency-{args.size}"
    (out / f"{name}.json").write_text(json.dumps({"meta": meta, "rows": rows, "ratios": ratios}, indent=2))
    lines = [f"# Table 3 analogue ({args.size}, {args.device})", "", f"`{meta['command']}` — OMP threads "
             f"{meta['threads']}, load average {tuple(round(x, 2) for x in meta['load_average'])}; each variant in "
             "its own process, median eval-mode forward over the same test pairs.", "",
             "| module | inference (s) | peak memory (MB) | parameters |", "|---|---|---|---|"]
    lines += [f"| {r['variant']} | {r['inference_s']:.3f} | {r['peak_mb']:.0f} | {r['parameters'] / 1e6:.2f} M |"
              for r in rows]
    lines += ["", f"FS-I2P / Transformer time {ratios['fs_over_transformer_time']:.2f} (target <= 0.5), memory "
              f"{ratios['fs_over_transformer_memory']:.2f} (target <= 0.75); FS-I2P / Base time "
              f"{ratios['fs_over_base_time']:.2f} (target <= 1.10)."]
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

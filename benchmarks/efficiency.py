"""The paper's Table 3 analogue: inference time, peak memory and parameters of Base (M1), the
Transformer-substituted FS model and FS-I2P, each variant in its own process, compared in one run.

    python benchmarks/efficiency.py --data PREPARED [--size cpu-small|paper] [--repeats 5] [--pairs 3]

``cpu-small``: baseline-cpu-small vs fsi2p-cpu-small with layer_type=transformer vs fsi2p-cpu-small.
``paper``: the same three on the paper configs at 480x640 with <= 20 000 points. Inference = eval-mode forward
(coarse + fine matching) on the same test pairs, median over repeats after one warm-up; DLAS variants run the
policy's greedy depths, so fixed-depth interaction (``model.interaction.depth``, policy off) is timed too.
Peak memory is the process's maximum resident set (CPU) or ``torch.cuda.max_memory_allocated`` (GPU).

The whole network's numbers are dominated by the backbones all three variants share (at paper size the image
backbone's full-resolution decoder), so the interaction module is also measured **alone**: its time inside the
full forward (hooks), and in a third process per variant that builds only the module, feeds it the inputs
captured from the full model (saved as safetensors) and reports its median time and its peak-RSS increase (on
Linux the peak is reset through ``/proc/self/clear_refs`` after loading, so loading does not count).
Writes benchmarks/results/efficiency-SIZE.{json,md}.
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


def _rss_mb(field: str) -> float:
    """VmRSS / VmHWM of this process in MB (Linux), NaN elsewhere."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def _reset_peak_rss() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def module_child(config: str, overrides: list[str], inputs: str, repeats: int, device: str) -> dict:
    """Only the interaction module, on inputs captured from the full model: time and peak-RSS increase."""
    import json as _json

    import torch
    from safetensors import safe_open

    from fsi2p.config import apply_overrides, load_config
    from fsi2p.models.layers import count_parameters
    from fsi2p.models.model import build_interaction

    cfg = apply_overrides(load_config(config), overrides)
    with safe_open(inputs, "pt") as f:
        meta = f.metadata()
        n = int(meta["levels"])
        maps = [f.get_tensor(f"level{i}").to(device) for i in range(n)]
        pcd = f.get_tensor("pcd").to(device)
    torch.manual_seed(0)
    module = build_interaction(cfg.model, [tuple(x) for x in _json.loads(meta["level_sizes"])]).to(device).eval()
    times = []
    with torch.no_grad():
        module(maps, pcd)  # warm-up (numba kernels load from their cache here)
        before = _rss_mb("VmRSS")
        reset = _reset_peak_rss()
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
            base_alloc = torch.cuda.memory_allocated()
        for _ in range(repeats):
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            module(maps, pcd)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
    if device.startswith("cuda"):
        extra = (torch.cuda.max_memory_allocated() - base_alloc) / 2**20
    else:
        extra = _rss_mb("VmHWM") - before if reset else float("nan")
    return {"module_s": statistics.median(times), "module_peak_extra_mb": extra,
            "module_parameters": count_parameters(module)}


def child(config: str, overrides: list[str], data: str, repeats: int, pairs: int, device: str,
          capture: str | None = None) -> dict:
    """Runs inside the variant's own process; returns timings and memory (and saves the interaction's inputs of
    the first pair to ``capture`` for :func:`module_child`)."""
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
    times, module_times, captured = [], [], {}
    hooks = []
    if model.interaction is not None:
        def pre(mod, args):
            captured["t0"] = time.perf_counter()
            if capture and "inputs" not in captured:
                maps = [m.detach().cpu().contiguous() for m in args[0]]
                captured["inputs"] = (maps, args[1].detach().cpu().contiguous())

        def post(mod, args, out):
            module_times.append(time.perf_counter() - captured["t0"])

        hooks = [model.interaction.register_forward_pre_hook(pre), model.interaction.register_forward_hook(post)]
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
    for h in hooks:
        h.remove()
    if capture and "inputs" in captured:
        from safetensors.torch import save_file

        maps, pcd = captured["inputs"]
        tensors = {f"level{i}": m for i, m in enumerate(maps)} | {"pcd": pcd}
        save_file(tensors, capture, metadata={"levels": str(len(maps)),
                                              "level_sizes": json.dumps([list(x) for x in model.level_sizes])})
    k = len(batches)  # the warm-up pass is not timed
    return {"inference_s": statistics.median(times), "peak_mb": peak, "parameters": count_parameters(model),
            "timed": len(times), "image_size": list(batches[0].image_size),
            "interaction_in_model_s": statistics.median(module_times[k:]) if module_times[k:] else 0.0}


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
        if spec.get("inputs"):
            res = module_child(spec["config"], spec["overrides"], spec["inputs"], args.repeats, args.device)
        else:
            res = child(spec["config"], spec["overrides"], args.data, args.repeats, args.pairs, args.device,
                        spec.get("capture"))
        print(json.dumps(res))
        return 0
    import tempfile

    def run_child(spec: dict) -> dict:
        cmd = [sys.executable, __file__, "--data", args.data, "--repeats", str(args.repeats), "--pairs",
               str(args.pairs), "--device", args.device, "--child", json.dumps(spec)]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(f"variant {spec['config']} failed:\n{res.stderr[-3000:]}")
        return json.loads(res.stdout.splitlines()[-1])

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, (label, config, overrides) in enumerate(VARIANTS[args.size]):
            overrides = overrides + (PAPER_OVERRIDES if args.size == "paper" else [])
            capture = str(Path(tmp) / f"inputs{i}.safetensors")
            row = {"variant": label, "config": config, "overrides": overrides,
                   **run_child({"config": config, "overrides": overrides, "capture": capture})}
            if Path(capture).is_file():  # a variant with an interaction module: measure it alone too
                row.update(run_child({"config": config, "overrides": overrides, "inputs": capture}))
            else:
                row.update(module_s=0.0, module_peak_extra_mb=0.0, module_parameters=0)
            rows.append(row)
            print(json.dumps(row), flush=True)
    base, trans, ours = rows
    ratios = {"fs_over_transformer_time": ours["inference_s"] / trans["inference_s"],
              "fs_over_transformer_memory": ours["peak_mb"] / trans["peak_mb"],
              "fs_over_base_time": ours["inference_s"] / base["inference_s"],
              "module_fs_over_transformer_time": ours["module_s"] / trans["module_s"],
              "module_fs_over_transformer_memory": ours["module_peak_extra_mb"] / trans["module_peak_extra_mb"]}
    meta = {"command": "python benchmarks/efficiency.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "threads": os.environ.get("OMP_NUM_THREADS", "default"), "load_average": os.getloadavg()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = f"efficiency-{args.size}"
    (out / f"{name}.json").write_text(json.dumps({"meta": meta, "rows": rows, "ratios": ratios}, indent=2))
    lines = [f"# Table 3 analogue ({args.size}, {args.device})", "", f"`{meta['command']}` — OMP threads "
             f"{meta['threads']}, load average {tuple(round(x, 2) for x in meta['load_average'])}; each variant in "
             "its own process, median eval-mode forward over the same test pairs.", "",
             "| model | inference (s) | peak memory (MB) | parameters | interaction alone (s) "
             "| its peak-RSS increase (MB) "
             "| its parameters | interaction inside the model (s) |", "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['variant']} | {r['inference_s']:.3f} | {r['peak_mb']:.0f} | {r['parameters'] / 1e6:.2f} M | "
              f"{r['module_s']:.3f} | {r['module_peak_extra_mb']:.0f} | {r['module_parameters'] / 1e6:.2f} M | "
              f"{r['interaction_in_model_s']:.3f} |" for r in rows]
    lines += ["", f"FS-I2P / Transformer time {ratios['fs_over_transformer_time']:.2f} (target <= 0.5), memory "
              f"{ratios['fs_over_transformer_memory']:.2f} (target <= 0.75); FS-I2P / Base time "
              f"{ratios['fs_over_base_time']:.2f} (target <= 1.10).",
              f"Interaction module alone: FS-I2P / Transformer time {ratios['module_fs_over_transformer_time']:.2f}, "
              f"peak-memory increase {ratios['module_fs_over_transformer_memory']:.2f}."]
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

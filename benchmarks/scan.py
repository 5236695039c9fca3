"""Selective-scan backends at FS-I2P's sizes: time, scaling in L, and error against the fp64 oracle.

Runs every backend available here at L ∈ {768, 2304, 4368, 8736}, E=512, N=16, B=1, fp32, with Mamba's inputs
(softplus(delta + dt_bias) with the dt init, A = −(1..N), D = 1, z gate) and times the forward and the
forward+backward (gradients of u, delta, A, B, C, D, z, delta_bias). Reports the median of ``--reps`` runs
(``--fast-reps`` for fused) after one warm-up run — wall clock, with process CPU time beside it since this VM's
2 cores are shared —, speed-ups against ``torch``, time(8736) / time(4368), the error of every backend against
``ref`` in fp64 at L=4368, and numba's compile time (cold, in a fresh cache, and cached). Writes
benchmarks/results/scan.json and scan.md.

    python benchmarks/scan.py                # full run (~10 min on 2 shared vCPUs)
    python benchmarks/scan.py --quick        # L ∈ {768, 2304}, 1 rep (smoke test)
    python benchmarks/scan.py --device cuda  # on a GPU: torch / chunked / mamba_ssm, with peak memory

Targets (fsi2p issue 5): fused fwd+bwd ≥ 20× faster than torch at L=4368, error ≤ 1e-5,
time(8736)/time(4368) ≤ 2.2.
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

import torch
from tqdm import tqdm

from fsi2p.models.ssm import fused
from fsi2p.models.ssm.blocks import inverse_softplus_dt
from fsi2p.models.ssm.ops import available_backends, selective_scan

RESULTS = Path(__file__).resolve().parent / "results"
E, N = 512, 16
SLOW = ("ref", "torch", "chunked")  # one timed run (after the warm-up) at the largest L


def make_inputs(L: int, seed: int = 0, device: str = "cpu") -> dict[str, torch.Tensor]:
    """Mamba-like scan inputs for (B=1, E, L, N), fp32."""
    g = torch.Generator().manual_seed(seed)
    inputs = dict(
        u=torch.randn(1, E, L, generator=g),
        delta=torch.randn(1, E, L, generator=g) * 0.5,  # dt_proj output before the bias
        A=-torch.arange(1, N + 1, dtype=torch.float32).repeat(E, 1),
        B=torch.randn(1, N, L, generator=g),
        C=torch.randn(1, N, L, generator=g),
        D=torch.ones(E),
        z=torch.randn(1, E, L, generator=g),
        delta_bias=inverse_softplus_dt(E, generator=g),
    )
    return {k: v.to(device) for k, v in inputs.items()}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_once(backend: str, inputs: dict[str, torch.Tensor], weight: torch.Tensor, dtype=torch.float32):
    """One forward + backward; returns (fwd_s, total_s, cpu_total_s, y, grads)."""
    leaves = {k: v.to(dtype).clone().requires_grad_(True) for k, v in inputs.items()}
    dev = weight.device
    _sync(dev)
    c0, t0 = time.process_time(), time.perf_counter()
    y = selective_scan(**leaves, delta_softplus=True, backend=backend)
    _sync(dev)
    t1 = time.perf_counter()
    grads = torch.autograd.grad((y * weight.to(dtype)).sum(), list(leaves.values()))
    _sync(dev)
    t2, c2 = time.perf_counter(), time.process_time()
    return t1 - t0, t2 - t0, c2 - c0, y.detach(), dict(zip(leaves, grads))


def rel_err(x: torch.Tensor, ref: torch.Tensor) -> float:
    return ((x.double() - ref).abs().max() / ref.abs().max()).item()


def numba_compile_times() -> dict:
    """Kernel compile time in a fresh cache (subprocess) and the warm-cache load time here."""
    if not fused.AVAILABLE:
        return {"available": False, "error": fused.IMPORT_ERROR}
    code = (
        "import json, torch; from fsi2p.models.ssm import fused; "
        "print(json.dumps(fused.warmup((torch.float32, torch.float64))))"
    )
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    cold = json.loads(out.stdout.strip().splitlines()[-1])
    fused.warmup((torch.float32, torch.float64))  # make sure this process's cache is filled
    code_warm = code  # second process, default (now populated) cache
    out = subprocess.run([sys.executable, "-c", code_warm], capture_output=True, text=True, check=True)
    warm = json.loads(out.stdout.strip().splitlines()[-1])
    return {"available": True, "cold_s": cold, "cached_s": warm, "cache_dir": fused.cache_dir()}


def time_backend(b: str, lengths: list[int], reps: int, fast_reps: int, device: torch.device) -> dict:
    """Median timings of one backend at every L (run inside a worker process)."""
    out = {}
    for L in lengths:
        inputs = make_inputs(L, device=str(device))
        weight = torch.randn(1, E, L, generator=torch.Generator().manual_seed(1)).to(device)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        last = b in SLOW and L == max(lengths)
        n = 1 if (last or b == "ref") else (reps if b in SLOW else max(reps, fast_reps))
        # Warm-up at the same size, always: on this VM the first touch of memory the guest never used costs up
        # to ~100x the compute (torch at L=8736 measured 149 s cold vs a few s warm), which is no property of
        # the algorithm.
        run_once(b, inputs, weight)
        runs = [run_once(b, inputs, weight)[:3] for _ in range(n)]
        fwd, tot, cpu = (statistics.median(r[i] for r in runs) for i in range(3))
        out[L] = {"fwd_s": fwd, "fwd_bwd_s": tot, "fwd_bwd_cpu_s": cpu, "reps": n}
        if device.type == "cuda":
            out[L]["peak_gpu_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
        print(f"{b:8s} L={L:5d}  fwd {fwd:8.4f} s  fwd+bwd {tot:8.4f} s  (cpu {cpu:.3f} s, {n} runs)",
              file=sys.stderr, flush=True)
    return out


def backend_errors(backends: list[str], L: int, device: torch.device) -> dict:
    """Max normwise relative error of y and every gradient against ref in fp64 (run inside a worker)."""
    inputs = make_inputs(L, device=str(device))
    weight = torch.randn(1, E, L, generator=torch.Generator().manual_seed(1)).to(device)
    _, _, _, y_ref, g_ref = run_once("ref", inputs, weight, dtype=torch.float64)
    errors = {}
    for b in backends:
        _, _, _, y, g = run_once(b, inputs, weight)
        per = {"y": rel_err(y, y_ref), **{f"d{k}": rel_err(g[k], g_ref[k]) for k in g}}
        errors[b] = {"max": max(per.values()), "per_tensor": per}
        print(f"{b:8s} error vs fp64 ref at L={L}: max {errors[b]['max']:.2e}", file=sys.stderr, flush=True)
    return errors


def _worker(args: argparse.Namespace, threads: int) -> list[str]:
    """Command line that re-runs this script as a worker with the same settings and ``threads`` threads."""
    return [
        sys.executable, str(Path(__file__).resolve()), "--device", args.device, "--lengths", *map(str, args.lengths),
        "--reps", str(args.reps), "--fast-reps", str(args.fast_reps), "--error-length", str(args.error_length),
        "--threads", str(threads),
    ]


def _set_threads(n: int) -> None:
    torch.set_num_threads(n)
    if fused.AVAILABLE:
        fused.numba.set_num_threads(min(n, fused.numba.config.NUMBA_NUM_THREADS))


def _run_worker(cmd: list[str]):
    """Run a worker process; its last stdout line is JSON (progress goes to stderr, shown live)."""
    out = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lengths", type=int, nargs="+", default=[768, 2304, 4368, 8736])
    ap.add_argument("--reps", type=int, default=3, help="runs per point (median); slow backends run once at max L")
    ap.add_argument("--fast-reps", type=int, default=9, help="runs per point for fused / mamba_ssm (cheap)")
    ap.add_argument("--backends", nargs="+", default=None, help="default: every backend available on CPU")
    ap.add_argument("--error-length", type=int, default=4368, help="L of the error check against fp64 ref")
    ap.add_argument("--quick", action="store_true", help="L ∈ {768, 2304}, 1 rep, error at L=768")
    ap.add_argument("--device", default="cpu", help="cpu, or cuda to time torch/chunked/mamba_ssm on a GPU")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                    help="thread counts to time (torch and numba alike); each gets its own table")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--worker-time", default=None, help=argparse.SUPPRESS)  # internal: time one backend
    ap.add_argument("--worker-errors", nargs="+", default=None, help=argparse.SUPPRESS)  # internal: error check
    args = ap.parse_args(argv)
    if args.quick:
        args.lengths, args.reps, args.fast_reps, args.error_length = [768, 2304], 1, 3, 768
    device = torch.device(args.device)
    if args.worker_time or args.worker_errors:
        _set_threads(args.threads[0])
    if args.worker_time:
        print(json.dumps(time_backend(args.worker_time, args.lengths, args.reps, args.fast_reps, device)))
        return 0
    if args.worker_errors:
        print(json.dumps(backend_errors(args.worker_errors, args.error_length, device)))
        return 0

    backends = args.backends or available_backends(device)
    backends = [b for b in ["fused", "torch", "chunked", "ref", "mamba_ssm"] if b in backends]
    load_start = os.getloadavg()
    compile_info = numba_compile_times() if device.type == "cpu" else {"available": False, "error": "GPU run"}
    # One fresh process per backend: no allocator state, first-touch memory or idle OpenMP/numba worker threads
    # (spinning after their last parallel region) carried from one backend's timing into the next.
    runs: dict[int, dict[str, dict[int, dict]]] = {}
    jobs = [(n, b) for n in args.threads for b in backends]
    for n, b in tqdm(jobs, desc="scan benchmark", disable=not sys.stderr.isatty()):
        print(f"-- {b}, {n} thread(s)", file=sys.stderr, flush=True)
        raw = _run_worker(_worker(args, n) + ["--worker-time", b])
        runs.setdefault(n, {})[b] = {int(L): v for L, v in raw.items()}
    errors = _run_worker(_worker(args, max(args.threads)) + ["--worker-errors", *backends])

    report = build_report(runs, errors, compile_info, args, backends, load_start)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "scan" if device.type == "cpu" else f"scan_{device.type}"
    (args.out / f"{stem}.json").write_text(json.dumps(report, indent=2))
    (args.out / f"{stem}.md").write_text(markdown(report))
    print(markdown(report))
    return 0


def _ratios(results: dict[str, dict[int, dict]], Ls: list[int]) -> dict:
    """Speed-ups vs torch (wall and CPU time) and t(8736)/t(4368) for every backend of one thread setting."""
    ratios: dict[str, dict] = {}
    for b, res in results.items():
        r = {}
        for L in Ls:
            t = results.get("torch", {}).get(L)
            if t is not None and L in res:
                r[str(L)] = {
                    "speedup_fwd": t["fwd_s"] / res[L]["fwd_s"],
                    "speedup_fwd_bwd": t["fwd_bwd_s"] / res[L]["fwd_bwd_s"],
                    "speedup_fwd_bwd_cpu": t["fwd_bwd_cpu_s"] / res[L]["fwd_bwd_cpu_s"],
                }
        scaling = None
        if 8736 in res and 4368 in res:
            scaling = {
                "fwd": res[8736]["fwd_s"] / res[4368]["fwd_s"],
                "fwd_bwd": res[8736]["fwd_bwd_s"] / res[4368]["fwd_bwd_s"],
                "fwd_bwd_cpu": res[8736]["fwd_bwd_cpu_s"] / res[4368]["fwd_bwd_cpu_s"],
            }
        ratios[b] = {"vs_torch": r, "t8736_over_t4368": scaling}
    return ratios


def build_report(runs, errors, compile_info, args, backends, load_start) -> dict:
    Ls = args.lengths
    per_threads = {}
    for n, results in runs.items():
        ratios = _ratios(results, Ls)
        targets = {}
        if "fused" in results and "torch" in results and 4368 in results["fused"]:
            sp = ratios["fused"]["vs_torch"]["4368"]
            sc = ratios["fused"]["t8736_over_t4368"]
            targets = {
                "fused_speedup_fwd_bwd_4368": {
                    "value": sp["speedup_fwd_bwd"], "cpu_time_value": sp["speedup_fwd_bwd_cpu"],
                    "target": ">= 20", "met": sp["speedup_fwd_bwd"] >= 20,
                },
                "fused_t8736_over_t4368": {
                    "value": None if sc is None else sc["fwd_bwd"], "target": "<= 2.2",
                    "met": None if sc is None else sc["fwd_bwd"] <= 2.2,
                },
            }
        per_threads[str(n)] = {
            "results": {b: {str(L): v for L, v in r.items()} for b, r in results.items()},
            "ratios": ratios,
            "targets": targets,
        }
    err_target = None
    if "fused" in errors:
        err_target = {"value": errors["fused"]["max"], "target": "<= 1e-5", "met": errors["fused"]["max"] <= 1e-5}
    return {
        "command": "python benchmarks/scan.py " + " ".join(sys.argv[1:]),
        "device": args.device,
        "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None,
        "machine": {
            "platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "torch": torch.__version__,
            "numba": getattr(fused, "numba", None) and fused.numba.__version__,
            "loadavg_start": load_start, "loadavg_end": os.getloadavg(),
        },
        "shape": {"B": 1, "E": E, "N": N, "dtype": "float32", "lengths": Ls, "reps": args.reps,
                  "fast_reps": args.fast_reps},
        "threads": per_threads,
        "errors": {"L": args.error_length, "vs": "ref in float64", **errors},
        "fused_error_target": err_target,
        "numba_compile": compile_info,
    }


def markdown(rep: dict) -> str:
    Ls = rep["shape"]["lengths"]
    m = rep["machine"]
    lines = [
        "# Selective scan benchmark",
        "",
        f"`{rep['command']}` — B=1, E={E}, N={N}, fp32, Mamba inputs (softplus dt, z gate, D), device "
        f"{rep['device']}{' (' + rep['gpu'] + ')' if rep['gpu'] else ''}. {m['cpus']} CPUs ({m['processor']}), "
        f"torch {m['torch']}, numba {m['numba']}. Load average at start / end: "
        f"{', '.join(f'{x:.1f}' for x in m['loadavg_start'])} / {', '.join(f'{x:.1f}' for x in m['loadavg_end'])} "
        "(on a shared VM wall times are noisy); each backend ran in its own process, after one warm-up run per "
        "length. Each table gives both backends the same thread count. With 2 threads on 2 cores both use the "
        "whole machine — the comparison to read on a quiet machine; when other jobs share the cores, torch's "
        "OpenMP workers wait for them (its CPU time then far exceeds its 1-thread time for the same work) and "
        "the 1-thread table is the like-for-like one.",
    ]
    for n, part in rep["threads"].items():
        res, rat = part["results"], part["ratios"]
        lines += [
            "",
            f"## {n} thread(s) (torch and numba)",
            "",
            "Median wall seconds, forward / forward+backward; in brackets the speed-up vs `torch` (forward / "
            "forward+backward):",
            "",
            "| backend | " + " | ".join(f"L={L}" for L in Ls) + " | t(8736)/t(4368) fwd+bwd |",
            "|---|" + "---|" * len(Ls) + "---|",
        ]
        for b, r in res.items():
            cells = []
            for L in Ls:
                v = r.get(str(L))
                if v is None:
                    cells.append("–")
                    continue
                sp = rat[b]["vs_torch"].get(str(L))
                tag = f" ({sp['speedup_fwd']:.1f}× / {sp['speedup_fwd_bwd']:.1f}×)" if sp and b != "torch" else ""
                cells.append(f"{v['fwd_s']:.3f} / {v['fwd_bwd_s']:.3f}{tag}")
            sc = rat[b]["t8736_over_t4368"]
            scs = "–" if sc is None else f"{sc['fwd_bwd']:.2f}"
            lines.append(f"| {b} | " + " | ".join(cells) + f" | {scs} |")
        cpu = {b: r.get("4368", {}).get("fwd_bwd_cpu_s") for b, r in res.items()}
        if all(v is not None for v in cpu.values()):
            lines += ["", "Process CPU seconds, forward+backward at L=4368: "
                      + ", ".join(f"`{b}` {v:.3f}" for b, v in cpu.items()) + "."]
        for k, v in part["targets"].items():
            val = "–" if v["value"] is None else f"{v['value']:.3g}"
            extra = f" (by CPU time {v['cpu_time_value']:.3g})" if "cpu_time_value" in v else ""
            lines.append(f"- target {k}: {val}{extra}, wanted {v['target']} — {'met' if v['met'] else 'NOT met'}")
    err = rep["errors"]
    lines += ["", f"## Error against `ref` in float64 at L={err['L']}", "",
              "Max normwise relative error max|x − ref| / max|ref| over y and every gradient:", ""]
    lines += [f"- `{b}`: {v['max']:.2e}" for b, v in err.items() if isinstance(v, dict)]
    if rep["fused_error_target"]:
        t = rep["fused_error_target"]
        verdict = "met" if t["met"] else "NOT met"
        lines.append(f"- target fused error: {t['value']:.2e}, wanted {t['target']} — {verdict}")
    nc = rep["numba_compile"]
    if nc.get("available"):
        cold, cached = json.dumps(nc["cold_s"]), json.dumps(nc["cached_s"])
        lines += ["", f"numba kernels (fwd + bwd) compile per dtype: cold {cold} s, loaded from cache {cached} s."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())

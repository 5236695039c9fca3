"""Optimizer steps per hour inside real ``fsi2p train`` runs, variants side by side, rounds interleaved.

    python benchmarks/train_throughput.py --data PREPARED --steps 60 --rounds 2 \\
        --variant before 'train.precompute_geometry=false' \\
        --variant after '' \\
        --variant after-1thread 'OMP_NUM_THREADS=1'

Each variant is a label and a space-separated list of ``key=value`` config overrides; an upper-case ``NAME=value``
item is an environment variable of that run instead (``OMP_NUM_THREADS=1``). Every round runs every variant once,
in order, as a fresh ``fsi2p train`` process on the same data, seed and data order (``--config``, default
``baseline-cpu-small`` with the RGB recipe of docs/results.md), for ``--steps`` steps. A run's time per step is
the mean of its metrics.csv windows after the first (the first holds start-up and worker spin-up); a variant's is
the median over rounds. Also checks that every variant logged the same losses as the first one (the switches must
not change what is computed). Writes benchmarks/results/train_throughput.{json,md}.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _machine import table, write_report

RECIPE = ["train.seed=1", "data.grayscale=false", "model.backbone.image_in_channels=3", "train.lr_schedule=iteration",
          "train.lr_step=1000", "model.loss.fine.max_samples=1024", "train.keep_epoch_checkpoints=false",
          "train.val_every=100000", "train.max_val_pairs=1"]


def split_variant(items: str) -> tuple[list[str], dict[str, str]]:
    """'a.b=1 OMP_NUM_THREADS=1' -> (config overrides, environment)."""
    overrides, env = [], {}
    for item in items.split():
        key, _, value = item.partition("=")
        (env.__setitem__(key, value) if key.isupper() else overrides.append(item))
    return overrides, env


def window_times(metrics: Path) -> tuple[list[float], list[str]]:
    """(seconds per step of each train window after the first, the logged losses of every window)."""
    rows = [r for r in csv.DictReader(metrics.open()) if r["split"] == "train"]
    return [float(r["sec_per_iter"]) for r in rows[1:]], [r["loss"] for r in rows]


def run_once(data: str, config: str, steps: int, log_every: int, overrides: list[str], env: dict[str, str],
             limits: str | None, workdir: Path) -> tuple[float, list[str]]:
    out = Path(tempfile.mkdtemp(dir=workdir))
    cmd = [sys.executable, "-m", "fsi2p.cli", "train", "--config", config, "--data", data, "--out", str(out / "run"),
           *RECIPE, f"train.max_iterations={steps}", f"train.log_every={log_every}", *overrides]
    if limits:
        cmd.append(f"data.neighbor_limits={limits}")
    subprocess.run(cmd, check=True, env={**os.environ, **env}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    times, losses = window_times(out / "run" / "metrics.csv")
    return statistics.fmean(times), losses


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="prepared dataset")
    ap.add_argument("--config", default="baseline-cpu-small")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--log-every", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--limits", default=None, help="data.neighbor_limits for every run (skips calibration)")
    ap.add_argument("--variant", nargs=2, action="append", metavar=("LABEL", "ITEMS"), required=True)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args(argv)
    if args.steps < 2 * args.log_every:
        ap.error("--steps must cover at least two --log-every windows")
    work = Path(tempfile.mkdtemp(prefix="fsi2p-throughput-"))
    per: dict[str, list[float]] = {label: [] for label, _ in args.variant}
    losses: dict[str, list[str]] = {}
    t0 = time.perf_counter()
    for r in range(args.rounds):
        for label, items in args.variant:
            overrides, env = split_variant(items)
            sec, logged = run_once(args.data, args.config, args.steps, args.log_every, overrides, env, args.limits, work)
            per[label].append(sec)
            losses.setdefault(label, logged)
            print(f"round {r + 1} {label}: {sec:.3f} s/step", flush=True)
    first = args.variant[0][0]
    rows = []
    for label, items in args.variant:
        med = statistics.median(per[label])
        rows.append({"label": label, "items": items, "sec_per_step": med, "runs": per[label],
                     "steps_per_hour": 3600.0 / med, "speedup": statistics.median(per[first]) / med,
                     "same_losses_as_first": losses[label] == losses[first]})
    meta = {"command": "python " + " ".join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:])),
            "cpus": os.cpu_count(), "load_average_at_end": os.getloadavg(), "seconds": time.perf_counter() - t0}
    lines = ["# Steps per hour inside `fsi2p train`", "", f"`{meta['command']}` — {meta['cpus']} CPUs, "
             f"{args.rounds} interleaved rounds of {args.steps} steps per variant", ""]
    lines += table(["variant", "overrides / environment", "s/step (median)", "runs", "steps/h", "vs first",
                    "same losses"],
                   [[row["label"], f"`{row['items'] or '(defaults)'}`", f"{row['sec_per_step']:.3f}",
                     ", ".join(f"{x:.3f}" for x in row["runs"]), f"{row['steps_per_hour']:.0f}",
                     f"{row['speedup']:.2f}x", "yes" if row["same_losses_as_first"] else "NO"] for row in rows])
    write_report(args.out, "train_throughput", {"meta": meta, "rows": rows}, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

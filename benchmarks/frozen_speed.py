"""Training speed on frozen, cached backbone features against full training: steps per hour of the baseline (M1)
and of FS-I2P (M7), side by side in one run, one thread each.

    python benchmarks/frozen_speed.py --init fsi2p/assets/demo.safetensors --data data/seen12 \
        --work ../runs/frozen-speed --steps 60 --out benchmarks/results/frozen-speed

Each comparison runs its two arms at the same time (two processes, one thread each: how the two cores of a CPU
machine are used), so both see the same load: M1 full beside M1 frozen + cached, then M7 full beside M7 frozen +
cached. The cached arms read a warm cache: a first pass of the same steps and seed (the "cold" arms, also timed)
stores the entries they read. Full arms train every module from ``--init``; cached arms train the modules after
the backbones (as ``benchmarks/matchers.py`` does). Seconds per step = median of the logged windows after the first.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from matchers import RECIPE, arm_overrides, launch, variant_overrides, write_backbone_init

from fsi2p.config import save_config
from fsi2p.engine.logging import read_metrics


def sec_per_step(run: Path) -> float:
    rows = [r for r in read_metrics(run / "metrics.csv") if r["split"] == "train"]
    values = [float(r["sec_per_iter"]) for r in rows[1:]] or [float(r["sec_per_iter"]) for r in rows]
    return statistics.median(values)


def full_overrides(args: argparse.Namespace, variant: str) -> list[str]:
    keep = [o for o in RECIPE if not o.startswith(("train.freeze=", "train.init_strict="))]
    return [*keep, *variant_overrides(variant), f"train.init_checkpoint={args.init}", "train.init_strict=false",
            "train.seed=0", f"train.max_iterations={args.steps}", "train.log_every=10"]


def train_cmd(args: argparse.Namespace, base_yaml: Path, run: Path, overrides: list[str]) -> list[str]:
    if run.exists():
        shutil.rmtree(run)
    return [sys.executable, "-m", "fsi2p.cli", "train", "--config", str(base_yaml), "--data", str(args.data),
            "--out", str(run), *overrides, "data.val_split=null"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--init", type=Path, required=True)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--work", type=Path, required=True, help="scratch folder for the runs and the cache")
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    args.cache, args.draws = args.work / "cache", 1
    init_file, init_cfg = write_backbone_init(args.init, args.work)
    base_yaml = args.work / "init-config.yaml"
    save_config(init_cfg, base_yaml)

    def cached(variant: str) -> list[str]:
        return [*arm_overrides(args, init_file, init_cfg, variant, 0), "train.log_every=10"]

    phases = [[("m1", "cold", cached("m1")), ("m7", "cold", cached("m7"))],
              [("m1", "full", full_overrides(args, "m1")), ("m1", "cached", cached("m1"))],
              [("m7", "full", full_overrides(args, "m7")), ("m7", "cached", cached("m7"))]]
    rows: dict[str, dict[str, float]] = {}
    for phase in phases:
        cmds = [train_cmd(args, base_yaml, args.work / f"{v}-{arm}", o) for v, arm, o in phase]
        with ThreadPoolExecutor(len(cmds)) as pool:
            results = list(pool.map(lambda c: launch(c, args.work / "runs.log"), cmds))
        for (v, arm, _), result in zip(phase, results):
            if result["rc"]:
                print(f"error: {v}-{arm} failed (see {args.work / 'runs.log'})", file=sys.stderr)
                return 1
            s = sec_per_step(args.work / f"{v}-{arm}")
            rows.setdefault(v, {})[arm] = s
            rows[v][f"{arm}_max_rss_mib"] = result["max_rss_mib"]
    write(args, rows)
    return 0


def _rel(path: Path) -> str:
    """``path`` relative to the repository root (results name no machine's folders)."""
    return os.path.relpath(os.path.abspath(path), Path(__file__).resolve().parent.parent)


def write(args: argparse.Namespace, rows: dict[str, dict[str, float]]) -> None:
    command = (f"python benchmarks/frozen_speed.py --init {_rel(args.init)} --data {_rel(args.data)} --work "
               f"{_rel(args.work)} --steps {args.steps} --out {_rel(args.out)}")
    lines = [f"`{command}`", "", f"{args.steps} steps per arm, one thread each, two arms at a time; seconds per step "
             "= median of the 10-step windows after the first.", "",
             "| variant | full s/step | frozen + cached s/step (warm) | cold cache s/step | steps/hour full → cached | "
             "speed-up | peak RSS full / cached MiB |", "|---|---:|---:|---:|---:|---:|---:|"]
    for v, r in rows.items():
        r["speedup"] = r["full"] / r["cached"]
        lines.append(f"| {v.upper()} | {r['full']:.2f} | {r['cached']:.2f} | {r['cold']:.2f} | "
                     f"{3600 / r['full']:.0f} → {3600 / r['cached']:.0f} | **{r['speedup']:.1f}×** | "
                     f"{r['full_max_rss_mib']:.0f} / {r['cached_max_rss_mib']:.0f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"command": command, "steps": args.steps, "rows": rows},
                                                        indent=1) + "\n")
    args.out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    raise SystemExit(main())

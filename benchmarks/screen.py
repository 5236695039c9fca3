"""The recipe screen (issue 13, item 2): `baseline-cpu-small` from scratch against one switch at a time, side by side
on the same data, data order (``train.seed``) and step count, two seeds each. Writes JSON + Markdown.

    # one (variant, seed) per call; two calls side by side on a 2-core machine (one thread each)
    OMP_NUM_THREADS=1 python benchmarks/screen.py train --variant base --seed 1 --data data/seen --runs runs/screen
    python benchmarks/screen.py report --runs runs/screen --out benchmarks/results/screen/screen-1500 \
        --previous benchmarks/results/screen/screen-1500.json

``train`` trains ``RUNS/VARIANT-sSEED`` for ``--steps`` optimizer steps (``--resume`` where a checkpoint exists, so a
stopped call continues exactly) and then evaluates it on the validation split with the quick check (poselib, one
RANSAC seed, 8 px at the run's image width: 20 px at 640 for the screen's 256-px images, whatever pixel
reference the run's config stores, see ``quick_eval_args``). ``report`` reads every finished run under ``--runs`` and, with ``--previous``, keeps the
rows of an earlier report whose run folders are gone (runs are kept outside the repository; the report is not), so
the screen can be filled in over several sittings. Judged as the issue asks: training fine recall and coarse loss
(mean of the logged windows in the last ``--window`` steps), the trainer's validation losses, and the validation
split's IR / PIR / FMR / RR, each variant against ``base`` at the same seed (paired differences, mean ± sd); and,
since a switch may change the cost per step, the training fine recall at equal CPU time (``add_equal_time``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

from runs_table import _float, script_command, write_table

from fsi2p.engine.checkpoint import find_last_checkpoint, read_state

# Each variant is `baseline-cpu-small` plus SCREEN_BASE plus these overrides. `base` is baseline-cpu-small as the
# screen found it (scaled pixel radii, greyscale, 8000-point subsets, coarse negatives by overlap, lr 1e-4 with StepLR
# per epoch, 256 fine samples); SCREEN_BASE pins what the screen has since changed in the config (RGB became the
# default), so every run of the screen stays comparable with the ones before.
SCREEN_BASE = ["data.grayscale=true", "model.backbone.image_in_channels=1"]
DENSE = ["data.train_max_points=30000", "data.test_max_points=30000"]     # the reference's subset size
RGB = ["data.grayscale=false", "model.backbone.image_in_channels=3"]
PER_STEP_DECAY = ["train.lr_schedule=iteration", "train.lr_step=1000"]    # x0.95 per 1000 steps
VARIANTS: dict[str, list[str]] = {
    "base": [],
    "unscaled-radii": ["data.pixel_reference_width=null"],      # (1) the pixel radii as numbers at 256 px
    "dense-30k": DENSE,                                          # (2)
    "ref-negatives": ["model.loss.reference_overlap_bug=true"],  # (3) the reference code's coarse negatives
    "lr3e-4": ["train.lr=3e-4", "train.warmup_iterations=100", *PER_STEP_DECAY],   # (4) with a warm-up
    "lr1e-3": ["train.lr=1e-3", "train.warmup_iterations=100", *PER_STEP_DECAY],
    "rgb": RGB,                                                  # (5) colour input
    # the recipe the shipped models were trained with (docs/training.md): (2) + (5) + per-step decay, 1024 samples
    "recipe": [*RGB, *PER_STEP_DECAY, "model.loss.fine.max_samples=1024", *DENSE],
}
# A combination is also read against its best single switch, at the same seed (is it ahead of what is adopted?).
ALSO_AGAINST: dict[str, str] = {"recipe": "rgb"}
COMMON = ["train.checkpoint_every=250", "train.log_every=20", "train.keep_epoch_checkpoints=false"]
QUICK_PNP = ["--pnp", "poselib"]
QUICK_PX = 8.0  # the quick check's RANSAC threshold in pixels of the run's own images (256 wide here)
EVAL_DIR = "eval-val-quick"


def run_name(variant: str, seed: int) -> str:
    return f"{variant}-s{seed}"


def fsi2p(*args: str) -> None:
    """The `fsi2p` command of this interpreter's environment; a failure stops the screen with its exit status."""
    cmd = [sys.executable, "-c", "import sys; from fsi2p.cli import main; sys.exit(main(sys.argv[1:]))", *args]
    res = subprocess.run(cmd)
    if res.returncode != 0:
        raise SystemExit(res.returncode)


def train_command(variant: str, seed: int, steps: int, data: Path, run: Path) -> list[str]:
    """Arguments of `fsi2p train`: a fresh run, or ``--resume`` where the run folder holds a checkpoint."""
    if find_last_checkpoint(run) is not None:
        return ["train", "--resume", "--out", str(run)]
    return ["train", "--config", "baseline-cpu-small", "--data", str(data), "--out", str(run),
            f"train.seed={seed}", f"train.max_iterations={steps}", *SCREEN_BASE, *COMMON, *VARIANTS[variant]]


def last_step(run: Path) -> int:
    last = find_last_checkpoint(run)
    return 0 if last is None else int(read_state(last)["progress"].get("step", 0))


def quick_eval_args(run: Path) -> list[str]:
    """The quick check's overrides for ``run``: ``eval.reprojection_error`` is read at the config's pixel reference
    width and scaled to the image, so the same QUICK_PX at the image needs a value per config (20 at the reference's
    640 px; 8 for a run that stores ``data.pixel_reference_width=null``, which scales nothing)."""
    from fsi2p.config import load_config
    from fsi2p.geometry.camera import pixel_scale

    data = load_config(run / "config.yaml").data
    scale = pixel_scale(int(data.image_size[1]), data.pixel_reference_width)
    return [*QUICK_PNP, f"eval.reprojection_error={QUICK_PX / scale:g}"]


def train_one(args: argparse.Namespace) -> int:
    run = args.runs / run_name(args.variant, args.seed)
    if last_step(run) < args.steps:
        fsi2p(*train_command(args.variant, args.seed, args.steps, args.data, run))
    if not (run / EVAL_DIR / "metrics.json").is_file():
        fsi2p("eval", "--checkpoint", str(run), "--data", str(args.data), "--split", "val",
              "--out", str(run / EVAL_DIR), *quick_eval_args(run))
    return 0


def run_row(run: Path, window: int) -> dict[str, Any]:
    """One finished run: the last ``window`` steps' training means, the last validation, the val-split check."""
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    train = [r for r in rows if r["split"] == "train"]
    steps = int(train[-1]["step"])
    late = [r for r in train if int(r["step"]) > steps - window]
    val = [r for r in rows if r["split"] == "val"]
    summary = json.loads((run / EVAL_DIR / "metrics.json").read_text())["summary"]
    variant, seed = run.name.rsplit("-s", 1)
    return {
        "run": run.name, "variant": variant, "seed": int(seed), "steps": steps,
        "sec_per_iter": statistics.median(_float(r["sec_per_iter"]) for r in train),
        "train_fine_recall": statistics.fmean(_float(r["fine_recall"]) for r in late),
        "train_coarse_loss": statistics.fmean(_float(r["coarse_loss"]) for r in late),
        "val_coarse_loss": _float(val[-1]["coarse_loss"]) if val else math.nan,
        "val_fine_recall": _float(val[-1]["fine_recall"]) if val else math.nan,
        "val_ir": summary["mean"]["ir"], "val_fmr": summary["mean"]["fmr"], "val_rr": summary["mean"]["rr"],
        "val_pir": (summary.get("coarse_pir") or {}).get("mean", math.nan),
        "val_pairs": summary["mean"]["num_pairs"],
        "fine_recall_curve": [[int(r["step"]), _float(r["fine_recall"])] for r in train],
    }


def add_equal_time(rows: list[dict[str, Any]], window: int) -> None:
    """Per run, ``train_fine_recall_equal_time``: its training fine recall when it has spent the step time ``base``
    spent at the same seed (median s/iter x steps), averaged over the same share of its steps as ``base``'s window
    (a run costing 2.7x per step is read at step ~560 of 1500, over steps ~467-560; a cheaper one at its last step).
    nan without ``base`` or a curve (rows of old reports)."""
    base = {r["seed"]: r for r in rows if r["variant"] == "base"}
    for r in rows:
        b, curve = base.get(r["seed"]), r.get("fine_recall_curve")
        if b is None or not curve:
            r["train_fine_recall_equal_time"] = math.nan
            continue
        end = min(r["steps"], b["sec_per_iter"] * b["steps"] / r["sec_per_iter"])
        start = end * (1 - window / b["steps"])
        late = [fr for step, fr in curve if start < step <= end]
        r["train_fine_recall_equal_time"] = statistics.fmean(late) if late else math.nan


# (key, heading, scale, digits)
COLUMNS = [("train_fine_recall", "train fine recall", 1, 4),
           ("train_fine_recall_equal_time", "train fine recall at base's time", 1, 4),
           ("train_coarse_loss", "train coarse loss", 1, 4),
           ("val_coarse_loss", "val coarse loss", 1, 4), ("val_fine_recall", "val fine recall", 1, 4),
           ("val_ir", "val IR %", 100, 1), ("val_pir", "val PIR %", 100, 1), ("val_fmr", "val FMR %", 100, 1),
           ("val_rr", "val RR %", 100, 1)]


def _mean_sd(xs: list[float]) -> tuple[float, float]:
    xs = [x for x in xs if math.isfinite(x)]
    if not xs:
        return math.nan, math.nan
    return statistics.fmean(xs), (statistics.stdev(xs) if len(xs) > 1 else math.nan)


def _paired(mine: list[dict[str, Any]], ref: dict[int, dict[str, Any]], key: str) -> tuple[float, float]:
    """Mean ± sd of ``key``'s differences to the reference run of the same seed (seeds without one are left out)."""
    return _mean_sd([r[key] - ref[r["seed"]][key] for r in mine if r["seed"] in ref])


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per variant: seeds, mean ± sd of every column, and the paired difference to ``base`` at the same seed
    (``delta_<key>``); a variant of ALSO_AGAINST also gets its paired difference to that variant
    (``against`` and ``delta_against_<key>``)."""
    by_variant = {v: {r["seed"]: r for r in rows if r["variant"] == v} for v in VARIANTS}
    out = []
    for variant in [v for v in VARIANTS if by_variant[v]]:
        mine = [by_variant[variant][s] for s in sorted(by_variant[variant])]
        entry: dict[str, Any] = {"variant": variant, "seeds": [r["seed"] for r in mine],
                                 "sec_per_iter": _mean_sd([r["sec_per_iter"] for r in mine])}
        other = ALSO_AGAINST.get(variant)
        if other is not None:
            entry["against"] = other
        for key, *_ in COLUMNS:
            entry[key] = _mean_sd([r[key] for r in mine])
            entry["delta_" + key] = _paired(mine, by_variant["base"], key)
            if other is not None:
                entry["delta_against_" + key] = _paired(mine, by_variant[other], key)
        out.append(entry)
    return out


def _fmt(pair: tuple[float, float], scale: float, digits: int, sign: bool = False) -> str:
    m, s = pair
    if not math.isfinite(m):
        return "–"
    text = f"{m * scale:+.{digits}f}" if sign else f"{m * scale:.{digits}f}"
    return text + (f" ± {s * scale:.{digits}f}" if math.isfinite(s) else "")


def markdown(rows: list[dict[str, Any]], summary: list[dict[str, Any]], command: str, window: int) -> str:
    head = "| " + " | ".join(h for _, h, *_ in COLUMNS) + " |"
    rule = "|---" * (len(COLUMNS) + 3) + "|"
    lines = [f"`{command}`", "", f"Every run: `baseline-cpu-small` from scratch plus the variant's overrides "
             f"(benchmarks/screen.py); training means over the last {window} steps; the trainer's last validation "
             "(24 pairs); the validation split with the quick check (poselib, 1 RANSAC seed, 8 px at the 256-px "
             "images).", "",
             "Per run:", "", "| run | steps | s/iter |" + head[1:], rule]
    for r in sorted(rows, key=lambda r: (list(VARIANTS).index(r["variant"]), r["seed"])):
        cells = [_fmt((r[k], math.nan), sc, d) for k, _, sc, d in COLUMNS]
        lines.append(f"| {r['run']} | {r['steps']} | {r['sec_per_iter']:.2f} | " + " | ".join(cells) + " |")
    lines += ["", "Per variant, mean ± sd over seeds, and below each the paired difference to `base` (same seed; a "
              "combination also to its best single switch):", "",
              "| variant | seeds | s/iter |" + head[1:], rule]
    for e in summary:
        cells = [_fmt(e[k], sc, d) for k, _, sc, d in COLUMNS]
        seeds = ", ".join(str(s) for s in e["seeds"])
        lines.append(f"| {e['variant']} | {seeds} | {_fmt(e['sec_per_iter'], 1, 2)} | " + " | ".join(cells) + " |")
        if e["variant"] != "base":
            deltas = [_fmt(e["delta_" + k], sc, d, sign=True) for k, _, sc, d in COLUMNS]
            lines.append("| Δ vs base | | | " + " | ".join(deltas) + " |")
        if "against" in e:
            deltas = [_fmt(e["delta_against_" + k], sc, d, sign=True) for k, _, sc, d in COLUMNS]
            lines.append(f"| Δ vs {e['against']} | | | " + " | ".join(deltas) + " |")
    return "\n".join(lines) + "\n"


def report(args: argparse.Namespace, argv: list[str] | None) -> int:
    found = {}
    if args.previous is not None and args.previous.is_file():
        found = {r["run"]: r for r in json.loads(args.previous.read_text())["rows"]}
    for run in sorted(p for p in args.runs.glob("*-s*") if (p / EVAL_DIR / "metrics.json").is_file()):
        found[run.name] = run_row(run, args.window)
    if not found:
        print(f"screen: no finished runs in {args.runs}", file=sys.stderr)
        return 2
    rows = list(found.values())
    add_equal_time(rows, args.window)
    summary = summarise(rows)
    command = script_command("screen.py", argv)
    write_table(args.out, {"command": command, "window": args.window, "rows": rows, "summary": summary},
                markdown(rows, summary, command, args.window))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    tr = sub.add_parser("train", help="train and check one (variant, seed)")
    tr.add_argument("--variant", required=True, choices=list(VARIANTS))
    tr.add_argument("--seed", type=int, required=True)
    tr.add_argument("--steps", type=int, default=1500)
    tr.add_argument("--data", type=Path, required=True)
    tr.add_argument("--runs", type=Path, required=True)
    rp = sub.add_parser("report", help="table of the finished runs")
    rp.add_argument("--runs", type=Path, required=True)
    rp.add_argument("--out", type=Path, required=True, help="output path without suffix (.json and .md are written)")
    rp.add_argument("--previous", type=Path, default=None, help="an earlier report whose rows are kept")
    rp.add_argument("--window", type=int, default=250)
    args = ap.parse_args(argv)
    if args.cmd == "train":
        return train_one(args)
    return report(args, argv)


if __name__ == "__main__":
    raise SystemExit(main())

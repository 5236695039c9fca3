"""Side-by-side table of finished training runs (Table 2 style): validation losses from ``metrics.csv`` and test
metrics from each run's ``fsi2p eval`` output, plus seconds per iteration. Writes JSON + Markdown.

    python benchmarks/runs_table.py --runs runs/m1-s0 runs/m7-s0 ... --eval eval-test \
        --out benchmarks/results/table2

Each run folder must hold ``metrics.csv`` (the trainer's) and ``EVAL/metrics.json`` (``fsi2p eval --out RUN/EVAL``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path
from typing import Any


def _float(x: str) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def run_row(run: Path, eval_name: str, steps: int | None = None) -> dict[str, Any]:
    """One run's numbers: name, config, steps, s/iter (median of the logged windows), last validation, test.
    ``steps``: only the metrics.csv rows up to this step (a run that went on after the evaluated checkpoint)."""
    rows = [r for r in csv.DictReader((run / "metrics.csv").open())
            if steps is None or int(r["step"]) <= steps]
    train = [r for r in rows if r["split"] == "train"]
    val = [r for r in rows if r["split"] == "val"]
    cfg_name = ""
    cfg_file = run / "config.yaml"
    if cfg_file.is_file():
        for line in cfg_file.read_text().splitlines():
            if line.startswith("name:"):
                cfg_name = line.split(":", 1)[1].strip()
    summary = json.loads((run / eval_name / "metrics.json").read_text())["summary"]
    mean = summary["mean"]
    # with --repeats N, RR is the mean over the N RANSAC seeds (mean["rr"] is the first seed's)
    repeats = (summary.get("repeats") or {}).get("mean") or {}
    last_val = val[-1] if val else {}
    return {
        "run": run.name, "config": cfg_name, "steps": int(train[-1]["step"]) if train else 0,
        "sec_per_iter": statistics.median(_float(r["sec_per_iter"]) for r in train) if train else math.nan,
        "val_matching_loss": _float(last_val.get("coarse_loss")) + _float(last_val.get("fine_loss")),
        "val_coarse_loss": _float(last_val.get("coarse_loss")),
        "val_fine_loss": _float(last_val.get("fine_loss")), "val_fine_recall": _float(last_val.get("fine_recall")),
        "test_ir": mean["ir"], "test_fmr": mean["fmr"], "test_rr": repeats.get("rr_mean", mean["rr"]),
        "test_rre": mean.get("rre_mean"), "test_rte": mean.get("rte_mean"),
        "test_pir": (summary.get("coarse_pir") or {}).get("mean"),
        "test_pairs": mean["num_pairs"], "test_corr_per_pair": mean["num_corr"],
    }


def _fmt(x: Any, scale: float = 1.0, digits: int = 1) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x * scale:.{digits}f}"


def markdown(rows: list[dict[str, Any]], command: str) -> str:
    lines = [f"`{command}`", "",
             "| run | config | steps | s/iter | val coarse+fine | val coarse | val fine recall | test IR % | FMR % "
             "| RR % | "
             "PIR % | RRE ° | RTE m |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['config']} | {r['steps']} | {_fmt(r['sec_per_iter'], 1, 2)} | "
                     f"{_fmt(r['val_matching_loss'], 1, 4)} | {_fmt(r['val_coarse_loss'], 1, 4)} | "
                     f"{_fmt(r['val_fine_recall'], 1, 4)} | {_fmt(r['test_ir'], 100)} | {_fmt(r['test_fmr'], 100)} | "
                     f"{_fmt(r['test_rr'], 100)} | {_fmt(r['test_pir'], 100)} | {_fmt(r['test_rre'], 1, 2)} | "
                     f"{_fmt(r['test_rte'], 1, 3)} |")
    return "\n".join(lines) + "\n"


def parse_run_args(description: str, argv: list[str] | None) -> argparse.Namespace:
    """The run-report scripts' shared arguments: --runs, --eval, --steps, --out."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--runs", nargs="+", required=True, type=Path)
    ap.add_argument("--eval", default="eval", help="name of each run's eval folder")
    ap.add_argument("--steps", type=int, default=None, help="use metrics.csv rows up to this step only")
    ap.add_argument("--out", required=True, type=Path, help="output path without suffix (.json and .md are written)")
    return ap.parse_args(argv)


def missing_evals(prog: str, args: argparse.Namespace) -> bool:
    """True (after a one-line message on stderr) when a run lacks ``EVAL/metrics.json``."""
    missing = [str(r) for r in args.runs if not (r / args.eval / "metrics.json").is_file()]
    if missing:
        print(f"{prog}: no {args.eval}/metrics.json in {', '.join(missing)}", file=sys.stderr)
    return bool(missing)


def script_command(script: str, argv: list[str] | None) -> str:
    """The command line as the report prints it (relative script path, the given arguments)."""
    return f"python benchmarks/{script} " + " ".join(argv if argv is not None else sys.argv[1:])


def write_table(out: Path, payload: dict[str, Any], text: str) -> None:
    """OUT.json (``payload``) and OUT.md (``text``), and the Markdown on stdout."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(payload, indent=1) + "\n")
    out.with_suffix(".md").write_text(text)
    print(text)


def main(argv: list[str] | None = None) -> int:
    args = parse_run_args(__doc__.splitlines()[0], argv)
    if missing_evals("runs_table", args):
        return 2
    rows = [run_row(r, args.eval, args.steps) for r in args.runs]
    command = script_command("runs_table.py", argv)
    write_table(args.out, {"command": command, "rows": rows}, markdown(rows, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

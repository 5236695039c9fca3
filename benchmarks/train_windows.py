"""Training runs side by side at equal steps: the means of the trainer's logged windows (``metrics.csv``) over
windows of ``--window`` steps, one column per run and metric, and each run's difference from the first run.
Writes JSON + Markdown.

    python benchmarks/train_windows.py --runs ft-u57=docs/runs/ft-u57 fs-u=runs/fs-u --window 250 \
        --metrics fine_recall coarse_loss --out benchmarks/results/train-windows/fs-u

For runs that differ in one switch on the same data, data order and seed (docs/training.md): the training measures
at equal steps are what the recipe questions are decided on, beside the evaluations. A window appears only where
every run has logged all of it (a run that stopped earlier ends the table).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from runs_table import _float, script_command, write_table  # noqa: E402

from fsi2p.engine.logging import read_metrics  # noqa: E402


def parse_run(spec: str) -> tuple[str, Path]:
    """``LABEL=PATH`` or ``PATH`` (label: the folder's name); PATH is a run folder or its ``metrics.csv``."""
    label, _, path = spec.rpartition("=")
    p = Path(path)
    csv_path = p if p.suffix == ".csv" else p / "metrics.csv"
    return (label or (p.parent.name if p.suffix == ".csv" else p.name)), csv_path


def train_rows(metrics_csv: Path) -> dict[int, dict[str, Any]]:
    """step -> the logged training window ending there (``read_metrics``'s row; a step logged twice: the last row)."""
    return {r["step"]: r for r in read_metrics(metrics_csv) if r["split"] == "train"}


def window_means(rows: dict[int, dict[str, Any]], window: int, metrics: list[str]) -> dict[int, dict[str, float]]:
    """Window end step -> the mean of each metric over the logged rows in (end - window, end].

    Only windows the run has logged to the end (its last row reaches ``end``); metrics it lacks are nan."""
    if not rows:
        return {}
    last = max(rows)
    out = {}
    for end in range(window, last + 1, window):
        inside = [rows[s] for s in rows if end - window < s <= end]
        if inside:
            # an empty cell (None) or a missing column is nan
            out[end] = {m: statistics.fmean(_float(r.get(m)) for r in inside) for m in metrics}
    return out


def compare(runs: list[tuple[str, dict[int, dict[str, float]]]], metrics: list[str]) -> list[dict[str, Any]]:
    """Rows at the window ends every run has: each run's means and (from the second run on) minus the first's."""
    common = sorted(set.intersection(*(set(w) for _, w in runs)))
    first_label, first = runs[0]
    table = []
    for end in common:
        row: dict[str, Any] = {"step": end}
        for label, w in runs:
            for m in metrics:
                row[f"{label}:{m}"] = w[end][m]
                if label != first_label:
                    row[f"{label}-{first_label}:{m}"] = w[end][m] - first[end][m]
        table.append(row)
    return table


def _fmt(x: float, sign: bool = False) -> str:
    return "–" if not math.isfinite(x) else (f"{x:+.4f}" if sign else f"{x:.4f}")


def markdown(table: list[dict[str, Any]], labels: list[str], metrics: list[str], window: int, command: str) -> str:
    heads = [(f"{lb}:{m}", f"{lb} {m}", False) for m in metrics for lb in labels]
    heads += [(f"{lb}-{labels[0]}:{m}", f"{lb} − {labels[0]} {m}", True) for m in metrics for lb in labels[1:]]
    lines = [f"`{command}`", "", f"Means of the logged training windows over {window}-step windows ending at each step.",
             "", "| step | " + " | ".join(h for _, h, _ in heads) + " |", "|---" * (len(heads) + 1) + "|"]
    for row in table:
        lines.append(f"| {row['step']} | " + " | ".join(_fmt(row[k], s) for k, _, s in heads) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", required=True, help="LABEL=RUN or RUN (a run folder or its metrics.csv)")
    ap.add_argument("--window", type=int, default=250, help="steps per window")
    ap.add_argument("--metrics", nargs="+", default=["fine_recall", "coarse_loss"], help="metrics.csv columns")
    ap.add_argument("--until", type=int, default=None, help="leave out windows ending after this step")
    ap.add_argument("--out", required=True, type=Path, help="output path without suffix (.json and .md are written)")
    args = ap.parse_args(argv)
    if args.window <= 0:
        print("train_windows: --window must be positive", file=sys.stderr)
        return 2
    specs = [parse_run(s) for s in args.runs]
    missing = [str(p) for _, p in specs if not p.is_file()]
    if missing:
        print(f"train_windows: no metrics.csv at {', '.join(missing)}", file=sys.stderr)
        return 2
    if len({lb for lb, _ in specs}) != len(specs):
        print("train_windows: two runs share a label; name them LABEL=RUN", file=sys.stderr)
        return 2
    runs = []
    for label, path in specs:
        w = window_means(train_rows(path), args.window, args.metrics)
        runs.append((label, {s: v for s, v in w.items() if args.until is None or s <= args.until}))
    table = compare(runs, args.metrics)
    command = script_command("train_windows.py", argv)
    labels = [lb for lb, _ in runs]
    payload = {"command": command, "window": args.window, "metrics": args.metrics,
               "runs": {lb: str(p) for lb, p in specs}, "rows": table}
    write_table(args.out, payload, markdown(table, labels, args.metrics, args.window, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

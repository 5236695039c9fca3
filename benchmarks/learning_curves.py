"""Learning curves of training runs: test RR / IR / FMR / coarse PIR of evaluated checkpoints against optimizer steps
and CPU hours. Writes JSON + Markdown + PNG. RR is the mean over the evaluation's RANSAC seeds (``--repeats``).

    python benchmarks/learning_curves.py --runs runs/a runs/b --evals 'eval-[0-9]*' \
        --out benchmarks/results/learning-curves

A run may be given as ``LABEL=RUN:GLOB`` to plot one run's evaluations twice under two labels, e.g. its live and its
averaged weights: ``--runs live=runs/x:'eval-*-model-rp8' ema=runs/x:'eval-*-ema-rp8'``.

Each run folder holds the trainer's ``metrics.csv`` and evaluation folders (``fsi2p eval --out RUN/eval-STEP``) whose
``metrics.json`` names the checkpoint step. CPU hours are the training time up to that step, summed from the logged
``sec_per_iter`` windows (so they count the machine as it was while the run trained, shared or not). A window more
than ``PAUSE_FACTOR`` times the run's median is a pause (a process stopped while its checkpoints were evaluated, a
suspended machine) and counts at the median.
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

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

PAUSE_FACTOR = 3.0  # one training window runs within 1.5x of the median here; a stopped process is 5-60x


def training_hours(metrics_csv: Path) -> list[tuple[int, float]]:
    """(step, hours of training up to that step) at every logged train row.

    The first row's window is taken as long as the second's, so a fork (whose log starts at its source's step)
    counts its own hours only, and a run from step 0 counts its first window as before. A paused window (slower than
    ``PAUSE_FACTOR`` x the median) counts at the median: wall time while stopped is not training time."""
    rows = [(int(r["step"]), float(r["sec_per_iter"] or 0.0)) for r in csv.DictReader(metrics_csv.open())
            if r["split"] == "train"]
    timed = [sec for _, sec in rows if sec > 0]
    median = statistics.median(timed) if timed else 0.0
    out, total = [], 0.0
    for k, (step, sec) in enumerate(rows):
        sec = median if sec > PAUSE_FACTOR * median else sec
        if k == 0:
            window = min(step, rows[1][0] - step) if len(rows) > 1 else step
        else:
            window = step - rows[k - 1][0]
        total += max(window, 0) * sec
        out.append((step, total / 3600.0))
    return out


def hours_at(curve: list[tuple[int, float]], step: int) -> float:
    """Hours at ``step`` (linear between logged rows; nan beyond the log)."""
    prev_s, prev_h = 0, 0.0
    for s, h in curve:
        if s >= step:
            return prev_h + (h - prev_h) * (step - prev_s) / max(s - prev_s, 1)
        prev_s, prev_h = s, h
    return math.nan


def eval_point(folder: Path, curve: list[tuple[int, float]]) -> dict[str, Any]:
    payload = json.loads((folder / "metrics.json").read_text())
    s, settings = payload["summary"], payload["settings"]
    step = int(settings.get("checkpoint_step") or 0)
    rep = s.get("repeats", {}).get("mean", {})
    data = settings.get("data") or {}
    return {"eval": folder.name, "step": step, "cpu_hours": hours_at(curve, step),
            "rr": rep.get("rr_mean", s["mean"]["rr"]), "rr_std": rep.get("rr_std", 0.0),
            "repeats": len(rep.get("rr_values", [1])),
            "ir": s["mean"]["ir"], "fmr": s["mean"]["fmr"], "pir": (s.get("coarse_pir") or {}).get("mean"),
            "rre": s["mean"].get("rre_mean"), "rte": s["mean"].get("rte_mean"), "pairs": s["mean"]["num_pairs"],
            "ransac_px_at_reference": settings.get("pnp", {}).get("reprojection_error_px"),
            "pixel_reference_width": data.get("pixel_reference_width", "unrecorded"), "split": settings.get("split")}


def collect(run: Path, pattern: str) -> list[dict[str, Any]]:
    curve = training_hours(run / "metrics.csv")
    points = [eval_point(f, curve) for f in sorted(run.glob(pattern)) if (f / "metrics.json").is_file()]
    return sorted(points, key=lambda p: (p["step"], p["eval"]))


def parse_series(item: str, default_glob: str) -> tuple[str, Path, str]:
    """``RUN``, ``LABEL=RUN`` or ``LABEL=RUN:GLOB`` -> (label, run folder, glob of its evaluation folders)."""
    label, _, rest = item.partition("=") if "=" in item else ("", "", item)
    run, _, pattern = rest.partition(":") if label else (rest, "", "")
    return (label or Path(run).name), Path(run), (pattern or default_glob)


def _pct(x: Any) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{100 * x:.1f}"


def markdown(runs: dict[str, list[dict[str, Any]]], command: str) -> str:
    lines = [f"`{command}`", "",
             "| run | eval | split | steps | CPU h | RR % | IR % | FMR % | PIR % | RRE ° | RTE m | RANSAC px (at width) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, points in runs.items():
        for p in points:
            rr = _pct(p["rr"]) + (f" ± {100 * p['rr_std']:.1f} ({p['repeats']} seeds)" if p["repeats"] > 1 else "")
            width = p["pixel_reference_width"]
            at = "model width" if width is None else (f"{width:g} px" if isinstance(width, (int, float)) else width)
            px = f"{p['ransac_px_at_reference']:g} ({at})"
            rre = "–" if p["rre"] is None else f"{p['rre']:.2f}"
            rte = "–" if p["rte"] is None else f"{p['rte']:.3f}"
            lines.append(f"| {name} | {p['eval']} | {p['split']} | {p['step']} | {p['cpu_hours']:.2f} | {rr} | "
                         f"{_pct(p['ir'])} | {_pct(p['fmr'])} | {_pct(p['pir'])} | {rre} | {rte} | {px} |")
    return "\n".join(lines) + "\n"


def plot(runs: dict[str, list[dict[str, Any]]], path: Path) -> None:
    """One panel per metric (RR, IR, FMR, PIR in %) against steps, one colour per run (``fsi2p.viz``-style PNG)."""
    import cv2
    import numpy as np

    from fsi2p.engine.logging import draw_panel

    colors = [(200, 80, 30), (30, 60, 200), (40, 160, 40), (150, 40, 150), (0, 140, 200)]
    panels = []
    for key, title in (("rr", "RR %"), ("ir", "IR %"), ("fmr", "FMR %"), ("pir", "coarse PIR %")):
        series = []
        for k, points in enumerate(runs.values()):
            pts = [(p["step"], 100 * p[key]) for p in points if p[key] is not None]
            if pts:
                x, y = np.array(pts, dtype=float).T
                series.append((x, y, colors[k % len(colors)], True))
        panels.append(draw_panel(title, series))
    grid = np.hstack(panels)
    legend = np.full((22, grid.shape[1], 3), 255, np.uint8)
    x = 8
    for k, name in enumerate(runs):
        cv2.putText(legend, name, (x, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colors[k % len(colors)], 1, cv2.LINE_AA)
        x += 12 + 9 * len(name)
    from fsi2p.atomic import write_bytes

    ok, buf = cv2.imencode(".png", np.vstack([legend, grid]))
    if ok:
        write_bytes(path, buf.tobytes())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", nargs="+", required=True,
                    help="run folders; LABEL=RUN:GLOB names a series and its own evaluation glob")
    ap.add_argument("--evals", default="eval-*", help="glob of evaluation folders inside each run")
    ap.add_argument("--out", required=True, help="output stem: OUT.json, OUT.md, OUT.png")
    args = ap.parse_args(argv)
    runs = {}
    for item in args.runs:
        label, run, pattern = parse_series(item, args.evals)
        runs[label] = collect(run, pattern)
    command = "python benchmarks/learning_curves.py " + " ".join(sys.argv[1:] if argv is None else argv)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from fsi2p.atomic import write_text

    write_text(out.with_suffix(".json"), json.dumps({"command": command, "runs": runs}, indent=1) + "\n")
    write_text(out.with_suffix(".md"), markdown(runs, command))
    plot(runs, out.with_suffix(".png"))
    print(markdown(runs, command))
    return 0


if __name__ == "__main__":
    sys.exit(main())

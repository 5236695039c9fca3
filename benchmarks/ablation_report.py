"""The paper's ablation tables with our numbers beside the paper's: Table 2 (M1-M7), the fixed-depth table, the
Mamba / Transformer / Swin substitution and the Sweep token orders, mean ± spread over seeds, plus the depth
distribution DLAS picked, the image/point coarse-feature MMD and the seconds per training step of each variant.

    python benchmarks/ablation_report.py --runs runs/abl/* --eval eval-1500 --steps 1500 \
        --out benchmarks/results/table2-seen

Each run folder holds ``config.yaml`` and ``metrics.csv`` (the trainer's) and ``EVAL/metrics.json`` (``fsi2p eval
--out RUN/EVAL``). Runs are grouped into variants by their config alone (interaction on/off, Focus, Sweep, HTS,
DLAS, fixed depth, layer type, token order), so the folder names are free; the runs of one variant are its seeds.
Other config differences (learning rate, data, steps) are not told apart: pass the runs of one recipe.
A variant may appear in several tables (M4 is also "fixed depth 2" and the Mamba row of the substitution table).
Spread = sample standard deviation over the seeds (n ≥ 2), shown as ``mean ± sd (n)``.
"""

from __future__ import annotations

import json
import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runs_table import missing_evals, parse_run_args, run_row, script_command, write_table

from fsi2p.config import Config, load_config

# The paper's numbers (RGB-D Scenes V2): Table 2 (IR, FMR, RR), the fixed-depth table (RR), the substitution table
# (RR, memory MB, time s; fixed depth 2).
PAPER_TABLE2 = {"M1": (32.4, 90.8, 56.4), "M2": (31.3, 85.6, 49.5), "M3": (36.8, 92.5, 62.4),
                "M4": (38.5, 93.8, 68.2), "M5": (35.1, 91.2, 59.7), "M6": (36.2, 92.4, 56.2),
                "M7": (40.1, 94.4, 72.9)}
TABLE2_FLAGS = {"M1": (False, False, True, False), "M2": (False, False, False, False),
                "M3": (False, True, True, False), "M4": (True, True, True, False),
                "M5": (True, False, True, False), "M6": (True, True, False, True),
                "M7": (True, True, True, True)}  # (Focus, Sweep, HTS, DLAS)
PAPER_FIXED_DEPTH = {0: 56.4, 1: 63.2, 2: 68.2, 3: 67.7, "dynamic": 72.9}
PAPER_LAYER_TYPE = {"mamba": (69.9, 6327, 0.312), "transformer": (65.8, 8134, 0.502), "swin": (69.7, 7932, 0.481)}
METRICS = ("test_ir", "test_fmr", "test_rr")


@dataclass(frozen=True)
class Variant:
    """What distinguishes the ablation rows; runs with equal variants are seeds of one row."""

    interaction: bool
    focus: bool
    sweep: bool
    hts: bool
    dlas: bool
    depth: int | None  # fixed interaction depth; None under DLAS (the policy picks it) or without interaction
    layer_type: str
    token_order: str

    @property
    def flags(self) -> tuple[bool, bool, bool, bool]:
        """(Focus, Sweep, HTS, DLAS) as Table 2 marks them (Focus/Sweep count only with the interaction on)."""
        return (self.interaction and self.focus, self.interaction and self.sweep, self.hts, self.dlas)


def variant_of(cfg: Config) -> Variant:
    ic, pc = cfg.model.interaction, cfg.model.policy
    on = bool(ic.enabled)
    dlas = on and bool(pc.enabled)
    return Variant(interaction=on, focus=on and bool(ic.focus), sweep=on and bool(ic.sweep), hts=bool(ic.hts),
                   dlas=dlas, depth=(int(ic.depth) if on and not dlas else None),
                   layer_type=ic.layer_type if on else "mamba", token_order=ic.token_order if on else "paper")


def table2_label(v: Variant) -> str | None:
    """M1..M7 for a Mamba, paper-order variant whose flags are a Table 2 row (fixed-depth rows at depth 2)."""
    if v.layer_type != "mamba" or v.token_order != "paper" or (v.depth is not None and v.depth != 2):
        return None
    for label, flags in TABLE2_FLAGS.items():
        if v.flags == flags:
            return label
    return None


def fixed_depth_key(v: Variant) -> int | str | None:
    """0 (no interaction, HTS), 1..3 (Focus+Sweep+HTS at that fixed depth) or "dynamic" (M7), Mamba, paper order."""
    if v.layer_type != "mamba" or v.token_order != "paper" or not v.hts:
        return None
    if not v.interaction:
        return 0
    if v.focus and v.sweep:
        return "dynamic" if v.dlas else v.depth
    return None


def layer_type_key(v: Variant) -> str | None:
    """The substitution rows: Focus+Sweep+HTS at fixed depth 2, paper order, by layer type."""
    if v.interaction and v.focus and v.sweep and v.hts and not v.dlas and v.depth == 2 and v.token_order == "paper":
        return v.layer_type
    return None


def token_order_key(v: Variant) -> str | None:
    """Full FS-I2P (M7 flags, Mamba) by Sweep token order."""
    if v.layer_type == "mamba" and v.flags == TABLE2_FLAGS["M7"]:
        return v.token_order
    return None


def mean_sd(values: list[float]) -> dict[str, Any]:
    """{"mean", "sd" (None for one value), "n", "values"} over the finite values."""
    xs = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    if not xs:
        return {"mean": None, "sd": None, "n": 0, "values": []}
    return {"mean": statistics.fmean(xs), "sd": statistics.stdev(xs) if len(xs) > 1 else None, "n": len(xs),
            "values": xs}


def _eval_extras(run: Path, eval_name: str) -> dict[str, Any]:
    """The eval's DLAS depth distribution and coarse-feature MMD (None where the eval has none)."""
    summary = json.loads((run / eval_name / "metrics.json").read_text())["summary"]
    mmd = summary.get("mmd") or {}
    return {"depths": summary.get("depths"), "mmd": mmd.get("mean")}


def pooled_depths(depths: list[dict[str, Any] | None]) -> list[list[float]] | None:
    """Per-level depth percentages pooled over the seeds' evals (counts added), or None without DLAS records."""
    records = [d for d in depths if d]
    if not records:
        return None
    width = max(len(lv["counts"]) for d in records for lv in d["levels"])
    levels = len(records[0]["levels"])
    counts = [[0] * width for _ in range(levels)]
    for d in records:
        for k, lv in enumerate(d["levels"][:levels]):
            for n, c in enumerate(lv["counts"]):
                counts[k][n] += int(c)
    return [[100.0 * c / max(1, sum(row)) for c in row] for row in counts]


def collect(runs: list[Path], eval_name: str, steps: int | None) -> list[dict[str, Any]]:
    """One entry per variant: its runs, and mean/sd of IR, FMR, RR, RRE, RTE, PIR, MMD, s/step over them."""
    groups: dict[Variant, list[dict[str, Any]]] = {}
    for run in runs:
        cfg = load_config(run / "config.yaml")
        row = run_row(run, eval_name, steps)
        row.update(_eval_extras(run, eval_name))
        row["seed"] = cfg.train.seed
        groups.setdefault(variant_of(cfg), []).append(row)
    out = []
    for v, rows in groups.items():
        entry: dict[str, Any] = {"variant": v.__dict__ | {"flags": list(v.flags)}, "runs": [r["run"] for r in rows],
                                 "seeds": [r["seed"] for r in rows], "steps": sorted({r["steps"] for r in rows}),
                                 "table2": table2_label(v), "fixed_depth": fixed_depth_key(v),
                                 "layer_type": layer_type_key(v), "token_order": token_order_key(v),
                                 "depths_percent": pooled_depths([r["depths"] for r in rows])}
        for key in METRICS + ("test_rre", "test_rte", "test_pir", "mmd", "sec_per_iter"):
            entry[key] = mean_sd([r.get(key) for r in rows])
        out.append(entry)
    return out


def _cell(stat: dict[str, Any], scale: float = 100.0, digits: int = 1) -> str:
    if stat["mean"] is None:
        return "not run"
    text = f"{stat['mean'] * scale:.{digits}f}"
    if stat["sd"] is not None:
        text += f" ± {stat['sd'] * scale:.{digits}f}"
    return text + f" ({stat['n']})"


def _mark(flag: bool) -> str:
    return "✓" if flag else "✗"


def _find(entries: list[dict[str, Any]], field: str, key: Any) -> dict[str, Any] | None:
    found = [e for e in entries if e[field] == key]
    return found[0] if found else None


_EMPTY = {"mean": None, "sd": None, "n": 0, "values": []}


def _stat(entry: dict[str, Any] | None, key: str) -> dict[str, Any]:
    return entry[key] if entry is not None else _EMPTY


def table2_markdown(entries: list[dict[str, Any]]) -> list[str]:
    lines = ["## Table 2: modules (ours: mean ± sd (seeds); paper: RGB-D Scenes V2)", "",
             "| Exp. | Focus | Sweep | HTS | DLAS | IR % | FMR % | RR % | s/step | MMD | paper IR / FMR / RR |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, flags in TABLE2_FLAGS.items():
        e = _find(entries, "table2", label)
        ir, fmr, rr = PAPER_TABLE2[label]
        lines.append(f"| {label} | " + " | ".join(_mark(f) for f in flags) + " | "
                     + " | ".join(_cell(_stat(e, k)) for k in METRICS)
                     + f" | {_cell(_stat(e, 'sec_per_iter'), 1.0, 2)} | {_cell(_stat(e, 'mmd'), 1.0, 3)}"
                     + f" | {ir} / {fmr} / {rr} |")
    return lines


def fixed_depth_markdown(entries: list[dict[str, Any]]) -> list[str]:
    lines = ["## Fixed depths vs DLAS (Focus + Sweep + HTS; depth 0 = M1)", "",
             "| depth | IR % | RR % | s/step | paper RR |", "|---|---|---|---|---|"]
    for key, paper in PAPER_FIXED_DEPTH.items():
        e = _find(entries, "fixed_depth", key)
        name = "dynamic (DLAS)" if key == "dynamic" else str(key)
        lines.append(f"| {name} | {_cell(_stat(e, 'test_ir'))} | {_cell(_stat(e, 'test_rr'))} | "
                     f"{_cell(_stat(e, 'sec_per_iter'), 1.0, 2)} | {paper} |")
    return lines


def layer_type_markdown(entries: list[dict[str, Any]]) -> list[str]:
    lines = ["## Interaction layers: Mamba vs Transformer vs Swin (fixed depth 2)", "",
             "| layers | IR % | RR % | s/step | paper RR / memory MB / time s |", "|---|---|---|---|---|"]
    for key, (rr, mem, t) in PAPER_LAYER_TYPE.items():
        e = _find(entries, "layer_type", key)
        lines.append(f"| {key} | {_cell(_stat(e, 'test_ir'))} | {_cell(_stat(e, 'test_rr'))} | "
                     f"{_cell(_stat(e, 'sec_per_iter'), 1.0, 2)} | {rr} / {mem} / {t} |")
    return lines


def token_order_markdown(entries: list[dict[str, Any]]) -> list[str]:
    found = sorted((e for e in entries if e["token_order"] is not None), key=lambda e: e["token_order"] != "paper")
    lines = ["## Sweep token order (full FS-I2P)", "", "| token order | IR % | RR % | s/step |", "|---|---|---|---|"]
    if not found:
        return lines + ["| – | not run | not run | not run |"]
    for e in found:
        lines.append(f"| {e['token_order']} | {_cell(e['test_ir'])} | {_cell(e['test_rr'])} | "
                     f"{_cell(e['sec_per_iter'], 1.0, 2)} |")
    return lines


def depth_markdown(entries: list[dict[str, Any]]) -> list[str]:
    lines = ["## Depths DLAS picked (% of test pairs per level, seeds pooled)", ""]
    found = [e for e in entries if e["depths_percent"]]
    if not found:
        return lines + ["No DLAS variant was evaluated."]
    width = max(len(row) for e in found for row in e["depths_percent"])
    lines += ["| variant | level | " + " | ".join(f"depth={n}" for n in range(width)) + " |",
              "|---|---|" + "---|" * width]
    for e in found:
        name = e["table2"] or f"order {e['token_order']}"
        for k, row in enumerate(e["depths_percent"]):
            cells = [f"{p:.1f}" for p in row] + ["–"] * (width - len(row))
            lines.append(f"| {name} | {k + 1} | " + " | ".join(cells) + " |")
    return lines


def markdown(entries: list[dict[str, Any]], command: str) -> str:
    steps = sorted({s for e in entries for s in e["steps"]})
    lines = [f"`{command}`", "", f"Training steps of the runs: {', '.join(map(str, steps)) or '–'}. "
             "Cells: mean ± sample sd over the seeds (number of seeds); \"not run\" where no run has that variant.",
             ""]
    for part in (table2_markdown, fixed_depth_markdown, layer_type_markdown, token_order_markdown,
                 depth_markdown):
        lines += part(entries) + [""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_run_args(__doc__.splitlines()[0], argv)
    if missing_evals("ablation_report", args):
        return 2
    entries = collect(args.runs, args.eval, args.steps)
    command = script_command("ablation_report.py", argv)
    write_table(args.out, {"command": command, "variants": entries}, markdown(entries, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

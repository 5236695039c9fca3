"""The paper's ablation tables with our numbers beside the paper's: Table 2 (M1-M7), the fixed-depth table, the
Mamba / Transformer / Swin substitution and the Sweep token orders, mean ± spread over seeds, the paired difference
to a reference row with a 95 % interval over seeds, a verdict per claim of the paper, plus the depth distribution
DLAS picked, the image/point coarse-feature MMD, the seconds per training step and peak memory of each variant.

    python benchmarks/ablation_report.py --runs runs/abl/* --eval eval-1500 --steps 1500 \
        --out benchmarks/results/table2-seen

Each run folder holds ``config.yaml`` and ``metrics.csv`` (the trainer's) and ``EVAL/metrics.json`` (``fsi2p eval
--out RUN/EVAL``). Runs are grouped into variants by their config alone (interaction on/off, Focus, Sweep, HTS,
DLAS, fixed depth, layer type, token order), so the folder names are free; the runs of one variant are its seeds.
Other config differences (learning rate, data, steps) are not told apart: pass the runs of one recipe.
A variant may appear in several tables (M4 is also "fixed depth 2" and the Mamba row of the substitution table).
Spread = sample standard deviation over the seeds (n ≥ 2), shown as ``mean ± sd (n)``. Paired difference: the
runs of two variants with the same ``train.seed`` share their initialisation and data order (benchmarks/matchers.py),
so the difference is taken per seed; its interval is the t interval of the per-seed differences (n - 1 degrees of
freedom). Peak memory: the training process's peak resident set, from ``runner.json`` (benchmarks/matchers.py).
"""

from __future__ import annotations

import json
import math
import statistics
from collections.abc import Callable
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
PAIRED = ("test_pir", "test_ir", "test_fmr", "test_rr")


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


def _peak_memory(run: Path) -> float | None:
    """The largest peak resident set (MiB) of the run's training invocations (runner.json), or None."""
    path = run / "runner.json"
    if not path.is_file():
        return None
    values = [r.get("max_rss_mib") for r in json.loads(path.read_text()).get("train", [])]
    values = [float(v) for v in values if v is not None]
    return max(values) if values else None


def paired_difference(entry: dict[str, Any] | None, ref: dict[str, Any] | None, key: str) -> dict[str, Any]:
    """``entry`` minus ``ref`` on ``key``, seed by seed (seeds both have): mean, 95 % t interval, n, values."""
    empty = {"mean": None, "lo": None, "hi": None, "n": 0, "values": []}
    if entry is None or ref is None:
        return empty
    diffs = []
    for seed, row in sorted(entry["by_seed"].items()):
        other = ref["by_seed"].get(seed)
        a, b = row.get(key), None if other is None else other.get(key)
        if a is not None and b is not None and math.isfinite(float(a)) and math.isfinite(float(b)):
            diffs.append(float(a) - float(b))
    if not diffs:
        return empty
    mean = statistics.fmean(diffs)
    if len(diffs) < 2:
        return {"mean": mean, "lo": None, "hi": None, "n": 1, "values": diffs}
    from scipy.stats import t

    half = float(t.ppf(0.975, len(diffs) - 1)) * statistics.stdev(diffs) / math.sqrt(len(diffs))
    return {"mean": mean, "lo": mean - half, "hi": mean + half, "n": len(diffs), "values": diffs}


def _diff_cell(d: dict[str, Any], scale: float = 100.0) -> str:
    if d["mean"] is None:
        return "–"
    text = f"{d['mean'] * scale:+.1f}"
    if d["lo"] is not None:
        text += f" [{d['lo'] * scale:+.1f}, {d['hi'] * scale:+.1f}]"
    return text + f" ({d['n']})"


def verdict(d: dict[str, Any], claim: str, effect: str = "RR") -> str:
    """One sentence: the claim is supported (interval above 0), contradicted (below 0) or inconclusive."""
    if d["mean"] is None:
        return f"{claim}: not run."
    size = f"{effect} {d['mean'] * 100:+.1f} points"
    if d["lo"] is None:
        return f"{claim}: inconclusive at this scale ({size}, one seed, no interval)."
    ci = f"95 % interval [{d['lo'] * 100:+.1f}, {d['hi'] * 100:+.1f}] over {d['n']} seeds"
    if d["lo"] > 0:
        return f"{claim}: supported ({size}, {ci})."
    if d["hi"] < 0:
        return f"{claim}: not supported, the opposite holds ({size}, {ci})."
    return f"{claim}: inconclusive at this scale ({size}, {ci} includes 0)."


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
        row["max_rss_mib"] = _peak_memory(run)
        groups.setdefault(variant_of(cfg), []).append(row)
    out = []
    for v, rows in groups.items():
        entry: dict[str, Any] = {"variant": v.__dict__ | {"flags": list(v.flags)}, "runs": [r["run"] for r in rows],
                                 "seeds": [r["seed"] for r in rows], "steps": sorted({r["steps"] for r in rows}),
                                 "table2": table2_label(v), "fixed_depth": fixed_depth_key(v),
                                 "layer_type": layer_type_key(v), "token_order": token_order_key(v),
                                 "depths_percent": pooled_depths([r["depths"] for r in rows]),
                                 "by_seed": {int(r["seed"]): {k: r.get(k) for k in PAIRED} for r in rows}}
        for key in METRICS + ("test_rre", "test_rte", "test_pir", "mmd", "sec_per_iter", "max_rss_mib"):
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
             "| Exp. | Focus | Sweep | HTS | DLAS | IR % | FMR % | RR % | ΔRR vs M1 [95 %] | s/step | MMD | "
             "paper IR / FMR / RR |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    m1 = _find(entries, "table2", "M1")
    for label, flags in TABLE2_FLAGS.items():
        e = _find(entries, "table2", label)
        ir, fmr, rr = PAPER_TABLE2[label]
        lines.append(f"| {label} | " + " | ".join(_mark(f) for f in flags) + " | "
                     + " | ".join(_cell(_stat(e, k)) for k in METRICS)
                     + f" | {_diff_cell(paired_difference(e, m1, 'test_rr'))}"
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


def headline_markdown(entries: list[dict[str, Any]]) -> list[str]:
    """M1 against M7 with every column of the comparison."""
    m1, m7 = _find(entries, "table2", "M1"), _find(entries, "table2", "M7")
    lines = ["## Headline: the baseline (M1) against FS-I2P (M7)", "",
             "| | coarse PIR % | IR % | FMR % | RR % | ΔIR vs M1 [95 %] | ΔRR vs M1 [95 %] | s/step | peak MiB | "
             "paper IR / FMR / RR |", "|---|---|---|---|---|---|---|---|---|---|"]
    for label, e in (("M1", m1), ("M7", m7)):
        ir, fmr, rr = PAPER_TABLE2[label]
        lines.append(f"| {label} | " + " | ".join(_cell(_stat(e, k)) for k in ("test_pir", *METRICS))
                     + f" | {_diff_cell(paired_difference(e, m1, 'test_ir'))}"
                     + f" | {_diff_cell(paired_difference(e, m1, 'test_rr'))}"
                     + f" | {_cell(_stat(e, 'sec_per_iter'), 1.0, 2)} | {_cell(_stat(e, 'max_rss_mib'), 1.0, 0)}"
                     + f" | {ir} / {fmr} / {rr} |")
    return lines


def _best_fixed_depth(entries: list[dict[str, Any]]) -> dict[str, Any] | None:
    fixed = [e for e in entries if isinstance(e["fixed_depth"], int) and e["fixed_depth"] > 0
             and e["test_rr"]["mean"] is not None]
    return max(fixed, key=lambda e: e["test_rr"]["mean"]) if fixed else None


def claims(entries: list[dict[str, Any]]) -> list[tuple[str, dict[str, Any] | None, dict[str, Any] | None]]:
    """(claim, variant, reference): the claim holds when the variant's RR exceeds the reference's."""
    t2: Callable[[str], dict[str, Any] | None] = lambda label: _find(entries, "table2", label)  # noqa: E731
    depth: Callable[[int | str], dict[str, Any] | None] = lambda k: _find(entries, "fixed_depth", k)  # noqa: E731
    best = _best_fixed_depth(entries)
    return [
        ("FS-I2P beats the baseline (M7 > M1)", t2("M7"), t2("M1")),
        ("HTS helps the baseline (M1 > M2)", t2("M1"), t2("M2")),
        ("Sweep helps (M3 > M1)", t2("M3"), t2("M1")),
        ("Focus helps on top of Sweep (M4 > M3)", t2("M4"), t2("M3")),
        ("Sweep helps on top of Focus (M4 > M5)", t2("M4"), t2("M5")),
        ("HTS helps under DLAS (M7 > M6)", t2("M7"), t2("M6")),
        ("DLAS beats fixed depth 2 (M7 > M4)", t2("M7"), t2("M4")),
        ("the fixed depths peak at 2 (depth 2 > depth 1)", depth(2), depth(1)),
        ("the fixed depths peak at 2 (depth 2 > depth 3)", depth(2), depth(3)),
        (f"DLAS beats the best fixed depth ({'depth ' + str(best['fixed_depth']) if best else 'none run'})",
         t2("M7"), best),
        ("Mamba beats a Transformer at depth 2", _find(entries, "layer_type", "mamba"),
         _find(entries, "layer_type", "transformer")),
        ("Mamba beats Swin at depth 2", _find(entries, "layer_type", "mamba"), _find(entries, "layer_type", "swin")),
    ]


def verdict_markdown(entries: list[dict[str, Any]]) -> list[str]:
    lines = ["## Verdicts (test RR, paired by seed)", ""]
    for claim, entry, ref in claims(entries):
        if entry is None or ref is None:
            continue
        lines.append(f"- {verdict(paired_difference(entry, ref, 'test_rr'), claim)}")
    return lines if len(lines) > 2 else lines + ["No claim has both of its variants run."]


def markdown(entries: list[dict[str, Any]], command: str) -> str:
    steps = sorted({s for e in entries for s in e["steps"]})
    lines = [f"`{command}`", "", f"Training steps of the runs: {', '.join(map(str, steps)) or '–'}. "
             "Cells: mean ± sample sd over the seeds (number of seeds); \"not run\" where no run has that variant.",
             ""]
    for part in (headline_markdown, verdict_markdown, table2_markdown, fixed_depth_markdown, layer_type_markdown,
                 token_order_markdown, depth_markdown):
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

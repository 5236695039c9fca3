"""The registration decision, chosen and tested: which rule on (PnP inliers, inlier ratio, mean inlier match score)
says "registered" with a precision of at least 95 % (RMSE < 0.1 m) at the best recall.

    python benchmarks/decision.py --choose EVAL [EVAL ...] --test EVAL [EVAL ...] \
        --out benchmarks/results/decision

Each EVAL is an ``fsi2p eval --out`` folder (metrics.json + pairs/*.npz), given as ``NAME=FOLDER``; run them the
way ``fsi2p register`` solves (``--pnp poselib`` at each model's own threshold). The rule is chosen on the
``--choose`` folders pooled (validation splits, and pairs where the model cannot be right: another domain's frames,
real frames for a synthetic model), then reported on every ``--test`` folder. Precision = right among accepted;
recall = accepted among right; a pair whose PnP found no pose is never accepted.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

MIN_INLIERS = (0, 4, 6, 8, 10, 12, 15, 20, 25, 30, 40, 50, 60, 80, 100, 150)
MIN_RATIOS = tuple(round(x, 2) for x in np.arange(0.0, 0.61, 0.05))
MIN_SCORES = (0.0, 0.3, 0.4, 0.5, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85)
TARGET_PRECISION = 0.95


def pair_features(folder: Path) -> dict[str, np.ndarray]:
    """Per pair: inliers, inlier ratio, mean inlier match score, whether PnP found a pose, whether it is right."""
    payload = json.loads((folder / "metrics.json").read_text())
    threshold = float(payload.get("settings", {}).get("rr_threshold", 0.1))
    rows: dict[str, list[float]] = {k: [] for k in ("inliers", "ratio", "score", "posed", "right")}
    for p in payload["summary"]["pairs"]:
        with np.load(folder / p["file"]) as z:
            inl = np.asarray(z["inliers"], dtype=bool)
            scores = np.asarray(z["corr_scores"], dtype=np.float64)
        n, m = int(inl.sum()), len(inl)
        rmse = p.get("rmse")
        rows["inliers"].append(n)
        rows["ratio"].append(n / m if m else 0.0)
        rows["score"].append(float(scores[inl].mean()) if n else 0.0)
        rows["posed"].append(rmse is not None)
        rows["right"].append(rmse is not None and float(rmse) < threshold)
    return {k: np.asarray(v) for k, v in rows.items()}


def accepted(f: dict[str, np.ndarray], rule: tuple[int, float, float]) -> np.ndarray:
    n, ratio, score = rule
    return (f["posed"] > 0) & (f["inliers"] >= n) & (f["ratio"] >= ratio) & (f["score"] >= score)


def rates(f: dict[str, np.ndarray], rule: tuple[int, float, float]) -> dict[str, Any]:
    acc, right = accepted(f, rule), f["right"] > 0
    tp = int((acc & right).sum())
    return {"pairs": int(len(acc)), "right": int(right.sum()), "accepted": int(acc.sum()), "accepted_right": tp,
            "precision": tp / int(acc.sum()) if acc.any() else None,
            "recall": tp / int(right.sum()) if right.any() else None}


def pooled(sets: dict[str, dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([f[k] for f in sets.values()]) for k in ("inliers", "ratio", "score", "posed", "right")}


def choose(sets: dict[str, dict[str, np.ndarray]]) -> tuple[tuple[int, float, float], list[dict[str, Any]]]:
    """The rule of best pooled recall among those with pooled precision >= the target and, within each set, no
    precision below it where it accepts 5 or more pairs; ties go to the smallest thresholds."""
    everything = pooled(sets)
    candidates = []
    for rule in itertools.product(MIN_INLIERS, MIN_RATIOS, MIN_SCORES):
        r = rates(everything, rule)
        if r["precision"] is None or r["precision"] < TARGET_PRECISION:
            continue
        per_set = [rates(f, rule) for f in sets.values()]
        if any(x["precision"] is not None and x["accepted"] >= 5 and x["precision"] < TARGET_PRECISION
               for x in per_set):
            continue
        candidates.append((r["recall"] or 0.0, tuple(-x for x in rule), rule, r))
    if not candidates:
        raise SystemExit(f"error: no rule reaches a precision of {TARGET_PRECISION:.0%} on the chosen sets")
    candidates.sort(reverse=True)
    best = candidates[0][2]
    return best, [{"rule": list(c[2]), **c[3]} for c in candidates[:10]]


def _named(items: list[str]) -> dict[str, Path]:
    out = {}
    for item in items:
        name, _, folder = item.partition("=")
        if not folder:
            raise SystemExit(f"error: {item!r}: give NAME=FOLDER")
        out[name] = Path(folder)
    return out


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def markdown(rule: tuple[int, float, float], chosen: dict[str, Any], tests: dict[str, Any], top: list) -> str:
    lines = [f"Rule: **registered** when PnP found a pose with ≥ {rule[0]} inliers, inlier ratio ≥ {rule[1]:g} and "
             f"mean inlier match score ≥ {rule[2]:g} (chosen for precision ≥ {TARGET_PRECISION:.0%} at the best "
             "recall on the pooled choice sets).", "",
             "| set | role | pairs | right (RMSE < 0.1 m) | accepted | precision % | recall % |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for role, rows in (("choice", chosen), ("test", tests)):
        for name, r in rows.items():
            lines.append(f"| {name} | {role} | {r['pairs']} | {r['right']} | {r['accepted']} | "
                         f"{_pct(r['precision'])} | {_pct(r['recall'])} |")
    lines += ["", "Next best rules on the choice sets (pooled):", "", "| inliers | ratio | score | precision % | "
              "recall % |", "|---:|---:|---:|---:|---:|"]
    for t in top[1:6]:
        lines.append(f"| {t['rule'][0]} | {t['rule'][1]:g} | {t['rule'][2]:g} | {_pct(t['precision'])} | "
                     f"{_pct(t['recall'])} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--choose", nargs="+", required=True, metavar="NAME=EVAL")
    p.add_argument("--test", nargs="*", default=[], metavar="NAME=EVAL")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    choice = {name: pair_features(folder) for name, folder in _named(args.choose).items()}
    rule, top = choose(choice)
    chosen = {name: rates(f, rule) for name, f in choice.items()}
    chosen["pooled"] = rates(pooled(choice), rule)
    tests = {name: rates(pair_features(folder), rule) for name, folder in _named(args.test).items()}
    text = markdown(rule, chosen, tests, top)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(
        {"command": "python benchmarks/decision.py " + " ".join(sys.argv[1:] if argv is None else argv),
         "rule": {"min_inliers": rule[0], "min_inlier_ratio": rule[1], "min_match_score": rule[2]},
         "choice": chosen, "test": tests, "top": top}, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

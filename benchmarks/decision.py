"""The registration decision, chosen and tested: thresholds on the PnP inliers, inlier ratio and mean inlier match
score, and (with the image's depth) on the share of the cloud the pose puts on the measured depth, that say
"registered" with a precision of at least 95 % (RMSE < 0.1 m) at the best recall.

    python benchmarks/decision.py --choose NAME=EVAL ... --test NAME=EVAL ... --out benchmarks/results/decision/rule

Each EVAL is an ``fsi2p eval --out`` folder (metrics.json + pairs/*.npz), run the way ``fsi2p register`` solves
(``--pnp poselib --repeats 1 eval.depth_refinement=true``: PoseLib at each model's own threshold, the pose refined
on the image's depth). One rule for every model is chosen on the ``--choose`` folders
(validation splits, and pairs where the model cannot be right: another domain's frames, an unseen real office):
the best pooled recall among the rules whose pooled precision reaches 95 % and that keep 95 % within each set where
they accept 5 or more pairs. With depth the four thresholds apply; without depth, the three match thresholds and a
larger inlier count (chosen second, the same way). Reported on every ``--test`` folder. Precision = right among
accepted; recall = accepted among right; a pair whose PnP found no pose is never accepted.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

MIN_INLIERS = (0, 10, 30, 60, 100, 200, 300, 500, 800, 1000)
MIN_RATIOS = (0.0, 0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95)
MIN_SCORES = (-1.0, 0.5, 0.6, 0.62, 0.64, 0.65)
MIN_AGREEMENTS = (0.0, 0.2, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.7)
MIN_INLIERS_WITHOUT_DEPTH = (0, 30, 60, 100, 200, 300, 500, 800, 1000, 1200, 1500, 2000, 2500, 3000)
TARGET_PRECISION = 0.95


FEATURES = ("inliers", "ratio", "score", "agreement", "posed", "right", "right_pnp")


def _dataset(settings: dict[str, Any]):
    """The evaluated split as the evaluation read it (the model's image size, point subset and seed)."""
    from fsi2p.data.dataset import PairDataset
    from fsi2p.engine import checkpoint as ckpt

    cfg = ckpt.read_config(ckpt.find_weights(settings["weights"]))
    d = cfg.data
    return PairDataset(settings["data"]["root"], settings["split"], image_size=d.image_size,
                       max_points=d.test_max_points, seed=cfg.train.seed, overlap_threshold=d.overlap_threshold,
                       pixel_reference_width=d.pixel_reference_width, depth_scale=d.depth_scale), cfg


def pair_features(folder: Path) -> dict[str, np.ndarray]:
    """Per pair: inliers, inlier ratio, mean inlier match score, depth agreement of the pose (the decision's
    :func:`fsi2p.geometry.metrics.depth_agreement`), whether PnP found a pose, whether it is right."""
    from fsi2p.geometry.metrics import depth_agreement, rmse_from_moments

    payload = json.loads((folder / "metrics.json").read_text())
    settings = payload["settings"]
    threshold = float(settings.get("rr_threshold", 0.1))
    dataset, cfg = _dataset(settings)
    rows: dict[str, list[float]] = {k: [] for k in FEATURES}
    for p in payload["summary"]["pairs"]:
        with np.load(folder / p["file"]) as z:
            inl = np.asarray(z["inliers"], dtype=bool)
            scores = np.asarray(z["corr_scores"], dtype=np.float64)
            T_est, K = np.asarray(z["T_est"]), np.asarray(z["K"])
            # with eval.depth_refinement the PnP pose is kept beside the refined one: without depth it is the answer
            rmse_pnp = (rmse_from_moments(np.asarray(z["T_pnp"]), np.asarray(z["T_gt"]), np.asarray(z["cloud_mean"]),
                                          np.asarray(z["cloud_second_moment"])) if "T_pnp" in z.files else None)
        pair = dataset[int(p["index"])]
        n, m = int(inl.sum()), len(inl)
        rmse = p.get("rmse")
        rows["inliers"].append(n)
        rows["ratio"].append(n / m if m else 0.0)
        rows["score"].append(float(scores[inl].mean()) if n else 0.0)
        rows["agreement"].append(depth_agreement(T_est, pair.cloud, pair.depth, K, cfg.eval.inlier_radius)
                                 if rmse is not None else 0.0)
        rows["posed"].append(rmse is not None)
        rows["right"].append(rmse is not None and float(rmse) < threshold)
        rows["right_pnp"].append(rows["right"][-1] if rmse_pnp is None else rmse_pnp < threshold)
    return {k: np.asarray(v) for k, v in rows.items()}


def accepted(f: dict[str, np.ndarray], rule: tuple[float, ...]) -> np.ndarray:
    """Pairs the decision keeps under ``rule`` = (inliers, inlier ratio, match score, depth agreement) with depth, or
    (inliers, inlier ratio, match score, inliers without depth) when its name says ``without``: see :data:`GRIDS`."""
    n, ratio, score, last = rule[:4]
    keep = (f["posed"] > 0) & (f["inliers"] >= n) & (f["ratio"] >= ratio) & (f["score"] >= score)
    return keep & ((f["inliers"] >= last) if len(rule) == 5 else (f["agreement"] >= last))


def rates(f: dict[str, np.ndarray], rule: tuple[float, ...]) -> dict[str, Any]:
    acc, right = accepted(f, rule), f["right"] > 0
    tp = int((acc & right).sum())
    return {"pairs": int(len(acc)), "right": int(right.sum()), "accepted": int(acc.sum()), "accepted_right": tp,
            "precision": tp / int(acc.sum()) if acc.any() else None,
            "recall": tp / int(right.sum()) if right.any() else None}


def pooled(sets: dict[str, dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([f[k] for f in sets.values()]) for k in FEATURES}


def choose(sets: dict[str, dict[str, np.ndarray]], grid: list[tuple[float, ...]]
           ) -> tuple[tuple[float, ...] | None, list[dict[str, Any]]]:
    """The rule of ``grid`` with the best pooled recall among those whose pooled precision reaches the target and
    that keep it within each set where they accept 5 or more pairs; among rules of equal recall, the strictest (the
    margin that costs no validation recall). None when no rule reaches the target."""
    everything = pooled(sets)
    ranks = [{v: k for k, v in enumerate(sorted({g[i] for g in grid}))} for i in range(len(grid[0]))]
    candidates = []
    for rule in grid:
        r = rates(everything, rule)
        if r["precision"] is None or r["precision"] < TARGET_PRECISION:
            continue
        if any(x["precision"] is not None and x["accepted"] >= 5 and x["precision"] < TARGET_PRECISION
               for x in (rates(f, rule) for f in sets.values())):
            continue
        strictness = sum(rank[v] for rank, v in zip(ranks, rule))  # the sum of the thresholds' ranks in the grid
        candidates.append((r["recall"] or 0.0, strictness, rule, r))
    if not candidates:
        return None, []
    candidates.sort(key=lambda c: (c[0], c[1]), reverse=True)  # best recall; among equals the strictest rule:
    top = [{"rule": list(c[2]), **c[3]} for c in candidates[:6]]  # the margin that costs no validation recall
    return candidates[0][2], top


GRIDS = {"with depth": list(itertools.product(MIN_INLIERS, MIN_RATIOS, MIN_SCORES, MIN_AGREEMENTS))}
RULE_KEYS = {"with depth": ("min_inliers", "min_inlier_ratio", "min_match_score", "min_depth_agreement"),
             "without depth": ("min_inliers", "min_inlier_ratio", "min_match_score", "min_inliers_without_depth")}


def without_depth_grid(with_depth: tuple[float, ...]) -> list[tuple[float, ...]]:
    """Rules without depth: the chosen match thresholds, and an inlier count in place of the depth check (the
    trailing 1 marks the variant for :func:`accepted`)."""
    return [(*with_depth[:3], n, 1) for n in MIN_INLIERS_WITHOUT_DEPTH]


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


def markdown(results: dict[str, Any]) -> str:
    lines = []
    for mode, res in results.items():
        rule = res["rule"]
        what = ("none reaches the target: nothing is accepted" if rule is None else
                ", ".join(f"{k} ≥ {v:g}" for k, v in rule.items()))
        lines += [f"### {mode}: {what}", "", "| set | role | pairs | right (RMSE < 0.1 m) | accepted | precision % | "
                  "recall % |", "|---|---|---:|---:|---:|---:|---:|"]
        for role in ("choice", "test"):
            for name, r in res[role].items():
                lines.append(f"| {name} | {role} | {r['pairs']} | {r['right']} | {r['accepted']} | "
                             f"{_pct(r['precision'])} | {_pct(r['recall'])} |")
        lines.append("")
    return "\n".join(lines)


def _result(mode: str, rule: tuple[float, ...] | None, top: list, choice: dict, tests: dict) -> dict[str, Any]:
    """The rule of ``mode`` and its rates on every set (a mode with no rule accepts nothing)."""
    used = rule if rule is not None else (float("inf"),) * 4 + (() if mode == "with depth" else (1,))
    return {"rule": None if rule is None else dict(zip(RULE_KEYS[mode], rule[:4])),
            "choice": {**{n: rates(f, used) for n, f in choice.items()}, "pooled": rates(pooled(choice), used)},
            "test": {n: rates(f, used) for n, f in tests.items()}, "top": top}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--choose", nargs="+", required=True, metavar="NAME=EVAL")
    p.add_argument("--test", nargs="*", default=[], metavar="NAME=EVAL")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    choice = {name: pair_features(folder) for name, folder in _named(args.choose).items()}
    tests = {name: pair_features(folder) for name, folder in _named(args.test).items()}
    with_depth, top = choose(choice, GRIDS["with depth"])
    # without depth nothing refines the pose: its rule is chosen and scored on the PnP poses
    choice_pnp, tests_pnp = ({n: {**f, "right": f["right_pnp"]} for n, f in sets.items()} for sets in (choice, tests))
    without, top_without = (choose(choice_pnp, without_depth_grid(with_depth)) if with_depth is not None
                            else (None, []))
    results = {"with depth": _result("with depth", with_depth, top, choice, tests),
               "without depth": _result("without depth", without, top_without, choice_pnp, tests_pnp)}
    text = markdown(results)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    root = Path(__file__).resolve().parent.parent  # the command names folders relative to the repository
    given = [a.split("=", 1)[0] + "=" + os.path.relpath(os.path.abspath(a.split("=", 1)[1]), root) if "=" in a else a
             for a in (sys.argv[1:] if argv is None else argv)]
    command = "python benchmarks/decision.py " + " ".join(given)
    args.out.with_suffix(".json").write_text(json.dumps({"command": command, **results}, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

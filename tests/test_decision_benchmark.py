"""benchmarks/decision.py: the rule chosen reaches 95 % precision at the best recall, and the rule without depth is
chosen and scored on the PnP poses when the evaluation refined them with depth."""

from __future__ import annotations

import numpy as np

from bench_scripts import load_benchmark

D = load_benchmark("decision")


def features(n: int, seed: int) -> dict[str, np.ndarray]:
    """Pairs whose inlier count separates right from wrong above 300; depth agreement tracks rightness."""
    rng = np.random.default_rng(seed)
    right = rng.random(n) < 0.5
    inliers = np.where(right, rng.integers(300, 2000, n), rng.integers(0, 320, n))
    return {"inliers": inliers, "ratio": np.where(right, 0.6, 0.2) + rng.uniform(-0.05, 0.05, n),
            "score": np.full(n, 0.7), "agreement": np.where(right, 0.8, 0.1), "posed": np.ones(n, bool),
            "right": right, "right_pnp": right & (inliers > 1000)}


def test_the_chosen_rule_keeps_the_target_precision_and_the_pnp_view_scores_without_depth():
    sets = {"a": features(200, 0), "b": features(150, 1)}
    rule, top = D.choose(sets, D.GRIDS["with depth"])
    assert rule is not None and top[0]["precision"] >= D.TARGET_PRECISION and top[0]["recall"] > 0.95
    for f in sets.values():
        r = D.rates(f, rule)
        assert r["precision"] >= D.TARGET_PRECISION
    pnp = {n: {**f, "right": f["right_pnp"]} for n, f in sets.items()}
    without, _ = D.choose(pnp, D.without_depth_grid(rule))
    assert without is not None and without[3] >= 1000  # only the PnP poses it can trust without depth
    assert D.rates(D.pooled(pnp), without)["precision"] >= D.TARGET_PRECISION

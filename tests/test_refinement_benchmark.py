"""benchmarks/refinement.py: the PnP pose and the refined pose of each pair are scored alike, from the files an
``fsi2p eval`` with ``eval.depth_refinement`` writes."""

from __future__ import annotations

import json

import numpy as np

from bench_scripts import load_benchmark
from fsi2p.geometry.se3 import make_transform, rodrigues

R = load_benchmark("refinement")


def write_eval(folder, poses: list[tuple[np.ndarray | None, np.ndarray | None]]) -> None:
    """An eval folder of pairs with ground truth identity over a 1 m cube: (PnP pose, refined pose or None)."""
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.5, 0.5, (500, 3))
    mean, second = cloud.mean(0), cloud.T @ cloud / len(cloud)
    (folder / "pairs").mkdir(parents=True)
    rows = []
    for i, (pnp, refined) in enumerate(poses):
        if pnp is None:
            rows.append({"file": f"pairs/{i}.npz", "rmse": None})
            continue
        extra = {} if refined is None else {"T_pnp": pnp}
        T_est = pnp if refined is None else refined
        np.savez(folder / "pairs" / f"{i}.npz", T_est=T_est, T_gt=np.eye(4), cloud_mean=mean,
                 cloud_second_moment=second, **extra)
        rows.append({"file": f"pairs/{i}.npz", "rmse": 0.0})
    (folder / "metrics.json").write_text(json.dumps({"settings": {"rr_threshold": 0.1}, "summary": {"pairs": rows}}))


def test_each_pose_is_scored_on_its_own_and_the_changes_are_counted(tmp_path):
    near = make_transform(rodrigues(np.array([0.0, 0.0, 1.0]), np.deg2rad(1.0)), np.array([0.15, 0.0, 0.0]))
    right = make_transform(np.eye(3), np.array([0.02, 0.0, 0.0]))
    exact = np.eye(4)
    # made right, right both (refined closer), kept as is, PnP failed, made wrong
    write_eval(tmp_path, [(near, exact), (right, exact), (right, None), (None, None), (right, near)])
    s = R.compare(tmp_path)
    assert s["pairs"] == 5 and s["made_right"] == 1 and s["made_wrong"] == 1 and s["refined_pairs"] == 3
    assert s["rr_pnp"] == 3 / 5 and s["rr_refined"] == 3 / 5 and s["right_both"] == 2
    assert s["rte_m"][0] == 0.02 and s["rte_m"][1] == 0.01  # medians over (0.02, 0.02) and (0.0, 0.02)
    R.main(["--evals", f"a={tmp_path}", "--out", str(tmp_path / "out" / "t")])
    assert "| a | 5 | 60.0 | 60.0 | 1 | 1 |" in (tmp_path / "out" / "t.md").read_text()

"""benchmarks/pnp_rescore.py on a constructed evaluation folder: known registrable and hopeless pairs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench_scripts import load_benchmark
from fsi2p.geometry import se3
from fsi2p.geometry.camera import intrinsics
from fsi2p.geometry.metrics import cloud_moments

K = intrinsics(234.0, 234.0, 127.5, 95.5)
SETTINGS = {"pnp": {"backend": "opencv", "max_iterations": 2000, "confidence": 0.99, "reprojection_error_px": 8.0,
                    "seed": 0},
            "thresholds": {"rr_rmse_m": 0.1}, "seeds": [0, 1],
            "data": {"image_size": [192, 256], "pixel_reference_width": 640.0}, "split": "val", "checkpoint": "x"}


def _write_pair(path: Path, rng: np.random.Generator, outlier_ratio: float) -> None:
    """150 matches of a random pose (points 1-4 m deep); ``outlier_ratio`` of them get random pixels."""
    n = 150
    uv = rng.uniform([0.0, 0.0], [255.0, 191.0], (n, 2))
    z = rng.uniform(1.0, 4.0, n)
    cam = np.c_[(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z]
    T = se3.make_transform(se3.rodrigues(rng.normal(size=3), rng.uniform(0.0, 1.0)), rng.normal(size=3))
    cloud = se3.apply(se3.inverse(T), cam)
    bad = rng.random(n) < outlier_ratio
    uv[bad] = rng.uniform([0.0, 0.0], [255.0, 191.0], (int(bad.sum()), 2))
    mean, second = cloud_moments(cloud)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, corr_pixels=uv.astype(np.float32), corr_points=cloud.astype(np.float32),
             corr_scores=np.ones(n, np.float32), T_gt=T, K=K, cloud_mean=mean, cloud_second_moment=second,
             scene=np.array(path.parent.name))


@pytest.fixture()
def eval_dir(tmp_path: Path) -> Path:
    rng = np.random.default_rng(3)
    ev = tmp_path / "eval"
    _write_pair(ev / "pairs" / "s1" / "a.npz", rng, 0.5)  # registrable
    _write_pair(ev / "pairs" / "s1" / "b.npz", rng, 1.0)  # hopeless: every pixel random
    _write_pair(ev / "pairs" / "s2" / "c.npz", rng, 0.3)  # registrable
    (ev / "metrics.json").write_text(json.dumps({"settings": SETTINGS}))
    return ev


def test_rr_is_scene_balanced_per_seed_for_every_estimator(eval_dir):
    pr = load_benchmark("pnp_rescore")
    res = pr.rescore(eval_dir, [("opencv", 8.0), ("usac", 8.0), ("poselib", float("nan"))])
    assert (res["pairs"], res["scenes"], res["seeds"]) == (3, 2, [0, 1])
    for row in res["rows"]:
        # s1: 1 of 2 pairs, s2: 1 of 1 -> (50 + 100) / 2 = 75 % at every seed
        assert row["rr_seeds"] == [75.0, 75.0] and row["rr_std"] == 0.0, row["estimator"]
        assert row["rr_scenes"] == {"s1": 50.0, "s2": 100.0}
        assert abs(row["px"] - 3.2) < 1e-9  # 8 px at 640 -> 3.2 px at 256, as fsi2p eval scales it
    assert res["rows"][2]["estimator"] == "poselib@8"  # a bare backend keeps the evaluation's threshold


def test_writes_json_and_markdown_with_ratios(eval_dir, tmp_path):
    pr = load_benchmark("pnp_rescore")
    out = tmp_path / "res" / "pr"
    assert pr.main(["--evals", str(eval_dir), "--estimators", "opencv@8", "usac@8", "--out", str(out)]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    assert [r["estimator"] for r in data["results"][0]["rows"]] == ["opencv@8", "usac@8"]
    row = "| usac@8 | 3.20 | 75.0 ± 0.0 | 75.0 75.0 | s1 50.0, s2 100.0 | 1.00 |"
    assert row in out.with_suffix(".md").read_text()


@pytest.mark.parametrize("spec", ["ransac@8", "usac@x", "usac@-1"])
def test_bad_estimator_is_one_line_error(spec):
    pr = load_benchmark("pnp_rescore")
    with pytest.raises(SystemExit, match="error: estimator"):
        pr.parse_estimator(spec)


def test_folder_without_metrics_is_refused(tmp_path):
    pr = load_benchmark("pnp_rescore")
    with pytest.raises(SystemExit, match="no metrics.json"):
        pr.rescore(tmp_path, [("opencv", 8.0)])

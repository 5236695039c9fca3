"""Registration metrics, scene-balanced aggregation and the report files, against hand-computed numbers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fsi2p.errors import FsI2PError
from fsi2p.geometry import metrics, se3
from fsi2p.geometry.report import default_settings, library_versions, render_markdown, write_report

T_GT = se3.make_transform(se3.rodrigues(np.array([0.2, -1.0, 0.4]), 0.7), np.array([0.1, -0.2, 1.5]))
DEG2 = math.radians(2.0)


def _perturbed(T_gt: np.ndarray) -> np.ndarray:
    """R_est = R_gt Rz(2 deg), t_est = t_gt + (0.03, 0, 0): RRE = 2 deg and RTE = 0.03 m by construction."""
    return se3.make_transform(T_gt[:3, :3] @ se3.rodrigues(np.array([0.0, 0.0, 1.0]), DEG2),
                              T_gt[:3, 3] + np.array([0.03, 0.0, 0.0]))


def _matches(T: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    cloud = rng.uniform(-1.0, 1.0, (n, 3))
    return cloud, se3.apply(T, cloud)


def test_ground_truth_estimate_is_perfect():
    rng = np.random.default_rng(0)
    cloud, cam = _matches(T_GT, 20, rng)
    r = metrics.evaluate_pair(T_GT, T_GT.copy(), cloud, cam, rng.normal(size=(100, 3)))
    assert r["rr"] == 1.0 and r["ir"] == 1.0 and r["fmr"] == 1.0 and r["num_corr"] == 20
    assert r["rre"] == pytest.approx(0.0, abs=1e-5) and r["rte"] == 0.0 and r["rmse"] == pytest.approx(0.0, abs=1e-12)


def test_known_perturbation_hand_computed():
    # R_gt = I so that T_gt p - T_est p = p - Rz p - d with d = (0.03, 0, 0), per point by hand:
    c, s, d = math.cos(DEG2), math.sin(DEG2), 0.03
    T_gt = se3.make_transform(np.eye(3), np.array([0.1, -0.2, 1.5]))
    cloud = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    sq = [d ** 2, d ** 2, (1 - c - d) ** 2 + s ** 2, (s - d) ** 2 + (1 - c) ** 2]
    expected = math.sqrt(sum(sq) / 4)
    assert expected == pytest.approx(0.031250, abs=2e-6)
    T_est = _perturbed(T_gt)
    assert metrics.registration_rmse(T_est, T_gt, cloud) == pytest.approx(expected, rel=1e-12)
    # Any R_gt: rotation and translation errors are exactly the perturbation.
    T_est = _perturbed(T_GT)
    assert metrics.relative_rotation_error(T_est[:3, :3], T_GT[:3, :3]) == pytest.approx(2.0, abs=1e-9)
    assert metrics.relative_translation_error(T_est[:3, 3], T_GT[:3, 3]) == pytest.approx(0.03, abs=1e-12)
    rng = np.random.default_rng(1)
    cloud_m, cam_m = _matches(T_GT, 10, rng)
    r = metrics.evaluate_pair(T_GT, T_est, cloud_m, cam_m, rng.uniform(-0.5, 0.5, (200, 3)))
    assert r["rr"] == 1.0 and r["rre"] == pytest.approx(2.0) and r["rte"] == pytest.approx(0.03)
    r_far = metrics.evaluate_pair(T_GT, _perturbed(T_GT) @ se3.make_transform(np.eye(3), [0.2, 0, 0]),
                                  cloud_m, cam_m, rng.uniform(-0.5, 0.5, (200, 3)))
    assert r_far["rmse"] > 0.1 and r_far["rr"] == 0.0


def test_rmse_matches_plain_formula():
    rng = np.random.default_rng(2)
    for _ in range(5):
        T_gt, T_est = se3.random_small_transform(rng, 1.0, 1.0), se3.random_small_transform(rng, 1.0, 1.0)
        pts = rng.normal(size=(500, 3))
        plain = np.sqrt(np.mean(np.sum((se3.apply(T_gt, pts) - se3.apply(T_est, pts)) ** 2, axis=1)))
        assert metrics.registration_rmse(T_est, T_gt, pts) == pytest.approx(plain, rel=1e-10)
        # the same from the cloud's moments alone (what an evaluation's pair file keeps)
        mean, second = metrics.cloud_moments(pts + [2.0, -1.0, 3.0])
        plain = metrics.registration_rmse(T_est, T_gt, pts + [2.0, -1.0, 3.0])
        assert metrics.rmse_from_moments(T_est, T_gt, mean, second) == pytest.approx(plain, rel=1e-9)


def test_inlier_ratio_counts_depthless_pixels_as_outliers():
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-1.0, 1.0, (10, 3))
    cam = se3.apply(T_GT, cloud)
    cam[5:7] += np.array([0.04, 0.0, 0.0])  # 4 cm off: inliers at 5 cm
    cam[7] += np.array([0.0, 0.06, 0.0])  # 6 cm off: outlier
    cam[8:10] = 0.0  # no depth
    assert metrics.inlier_ratio(cloud, cam, T_GT) == pytest.approx(0.7)
    assert metrics.inlier_ratio(cloud, cam, T_GT, threshold=0.03) == pytest.approx(0.5)
    # A depthless pixel stays an outlier even if its cloud point lands next to the camera centre.
    p_near = se3.apply(se3.inverse(T_GT), np.array([[0.0, 0.0, 0.01]]))
    assert metrics.inlier_ratio(p_near, np.zeros((1, 3)), T_GT) == 0.0
    assert metrics.inlier_ratio(np.zeros((0, 3)), np.zeros((0, 3)), T_GT) == 0.0
    with pytest.raises(FsI2PError):
        metrics.inlier_ratio(cloud, cam[:3], T_GT)


def test_fmr_threshold_and_too_few_correspondences():
    rng = np.random.default_rng(4)
    cloud, cam = _matches(T_GT, 10, rng)
    cam[1:] = 0.0  # IR = 1/10 exactly: FMR uses >=
    r = metrics.evaluate_pair(T_GT, T_GT, cloud, cam, cloud)
    assert r["ir"] == pytest.approx(0.1) and r["fmr"] == 1.0
    cam[0] = 0.0
    assert metrics.evaluate_pair(T_GT, T_GT, cloud, cam, cloud)["fmr"] == 0.0
    # Fewer than 4 matches: RR = 0 even with a perfect estimate, no RRE/RTE.
    r3 = metrics.evaluate_pair(T_GT, T_GT, cloud[:3], se3.apply(T_GT, cloud[:3]), cloud, scene="x", median_depth=1.2)
    assert r3["rr"] == 0.0 and r3["ir"] == 1.0 and math.isnan(r3["rre"]) and math.isnan(r3["rmse"])
    assert r3["scene"] == "x" and r3["median_depth"] == 1.2
    r_none = metrics.evaluate_pair(T_GT, None, cloud, se3.apply(T_GT, cloud), cloud)
    assert r_none["rr"] == 0.0 and r_none["ir"] == 1.0 and math.isnan(r_none["rte"])


def _pair(scene: str, ir: float, rr: float, rre: float, rte: float, depth: float, n: int = 100) -> dict:
    return {"scene": scene, "num_corr": n, "ir": ir, "fmr": float(ir >= 0.1), "rr": rr, "rmse": 0.05 if rr else 0.5,
            "rre": rre, "rte": rte, "median_depth": depth}


PAIRS = [
    _pair("b_scene", 0.5, 1.0, 1.0, 0.01, 1.0),
    _pair("b_scene", 0.3, 1.0, 3.0, 0.05, 2.0),
    _pair("b_scene", 0.05, 0.0, 50.0, 1.0, 4.0),  # failure: its RRE/RTE must not count
    _pair("a_scene", 0.2, 1.0, 4.0, 0.02, 1.5),
]


def test_aggregate_is_scene_balanced_and_uses_successes_only():
    s = metrics.aggregate(PAIRS)
    assert s["scene_order"] == ["a_scene", "b_scene"]
    b, a = s["scenes"]["b_scene"], s["scenes"]["a_scene"]
    assert (b["num_pairs"], b["num_success"], a["num_pairs"], a["num_success"]) == (3, 2, 1, 1)
    assert b["ir"] == pytest.approx(0.85 / 3) and b["fmr"] == pytest.approx(2 / 3) and b["rr"] == pytest.approx(2 / 3)
    assert b["rre_mean"] == pytest.approx(2.0) and b["rre_median"] == pytest.approx(2.0)
    assert b["rte_mean"] == pytest.approx(0.03) and b["mdpt"] == pytest.approx(2.0)
    m = s["mean"]
    assert m["ir"] == pytest.approx((0.85 / 3 + 0.2) / 2)  # 0.2417
    assert m["rr"] == pytest.approx((2 / 3 + 1.0) / 2)  # 0.8333
    assert m["rre_mean"] == pytest.approx((2.0 + 4.0) / 2) and m["rte_mean"] == pytest.approx((0.03 + 0.02) / 2)
    assert m["mdpt"] == pytest.approx((2.0 + 1.5) / 2) and m["num_pairs"] == 4 and m["num_success"] == 3
    p = s["pair_average"]
    assert p["ir"] == pytest.approx(1.05 / 4) and p["rr"] == pytest.approx(0.75)  # differs from the scene mean
    assert p["rre_mean"] == pytest.approx(8.0 / 3) and p["rre_median"] == pytest.approx(3.0)
    assert p["rte_mean"] == pytest.approx(0.08 / 3) and p["num_corr"] == 100


def test_aggregate_scene_without_successes():
    pairs = PAIRS + [_pair("c_scene", 0.01, 0.0, 90.0, 2.0, float("nan"))]
    s = metrics.aggregate(pairs)
    c = s["scenes"]["c_scene"]
    assert c["rr"] == 0.0 and math.isnan(c["rre_mean"]) and math.isnan(c["mdpt"])
    assert s["mean"]["rr"] == pytest.approx((2 / 3 + 1.0 + 0.0) / 3)
    assert s["mean"]["rre_mean"] == pytest.approx(3.0)  # NaN scene left out
    with pytest.raises(FsI2PError):
        metrics.aggregate([])


def test_evaluate_pair_feeds_aggregate():
    rng = np.random.default_rng(5)
    results = []
    for scene, T_est in [("s1", T_GT), ("s1", _perturbed(T_GT)), ("s2", None)]:
        cloud, cam = _matches(T_GT, 8, rng)
        results.append(metrics.evaluate_pair(T_GT, T_est, cloud, cam, cloud, scene=scene, median_depth=1.0))
    s = metrics.aggregate(results)
    assert s["scenes"]["s1"]["rr"] == 1.0 and s["scenes"]["s2"]["rr"] == 0.0
    assert s["scenes"]["s1"]["rre_median"] == pytest.approx(1.0)  # median of 0 and 2 degrees
    assert s["mean"]["rr"] == pytest.approx(0.5) and s["pair_average"]["rr"] == pytest.approx(2 / 3)


def test_report_round_trip(tmp_path):
    summary = metrics.aggregate(PAIRS + [_pair("c_scene", 0.01, 0.0, 90.0, 2.0, float("nan"))])
    settings = default_settings(pnp_backend="poselib", seed=3, split="test")
    json_path, md_path = write_report(summary, tmp_path / "out", title="Toy eval", settings=settings)
    data = json.loads(json_path.read_text())
    assert data["title"] == "Toy eval"
    assert data["settings"]["pnp"] == {"backend": "poselib", "max_iterations": 50000, "reprojection_error_px": 8.0,
                                       "confidence": 0.99, "seed": 3}
    assert data["settings"]["thresholds"]["ir_m"] == 0.05 and data["settings"]["split"] == "test"
    assert set(data["settings"]["versions"]) == {"numpy", "cv2", "poselib", "torch"}
    assert data["settings"]["versions"]["numpy"] == np.__version__
    assert data["summary"]["scenes"]["b_scene"]["ir"] == pytest.approx(0.85 / 3)
    assert data["summary"]["scenes"]["c_scene"]["rre_mean"] is None  # NaN -> null
    md = md_path.read_text()
    assert "| Metric | a_scene | b_scene | c_scene | Mean |" in md
    assert "| IR (%) | 20.0 | 28.3 | 1.0 | 16.4 |" in md
    assert "| RR (%) | 100.0 | 66.7 | 0.0 | 55.6 |" in md
    assert "| RRE (°) | 4.00 | 2.00 | - | 3.00 |" in md
    assert "| Mdpt (m) | 1.50 | 2.00 | - | 1.75 |" in md
    assert "| All pairs | 5 | 3 |" in md
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["metrics.json", "metrics.md"]  # no temp files
    assert md == render_markdown(summary, title="Toy eval", settings=data["settings"])


def test_library_versions_are_strings():
    v = library_versions()
    assert v["poselib"] and v["cv2"] and v["torch"]

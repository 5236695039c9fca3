"""benchmarks/match_quality.py on a constructed evaluation folder with known right / wrong matches."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bench_scripts import load_benchmark


def _write_pair(path: Path, offsets_px: list[float], inliers: list[bool], rr: bool,
                scores: list[float] | None = None) -> None:
    """Points 2 m in front of an identity camera; pixel i is shifted by offsets_px[i] (in u) from its true
    projection; its back-projected camera point is the true one moved by offset_px / 100 m (1 px = 1 cm)."""
    K = np.array([[200.0, 0, 128], [0, 200.0, 96], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.0]  # cloud -> camera: a 10 cm shift, so the GT transform is not the identity
    n = len(offsets_px)
    pts = np.stack([np.linspace(-0.5, 0.5, n), np.linspace(-0.3, 0.3, n), np.full(n, 2.0)], 1)
    cam = pts + T[:3, 3]
    pix = (cam @ K.T)[:, :2] / cam[:, 2:] + np.array(offsets_px)[:, None] * [1.0, 0.0]
    metrics = {"ir": 0.0, "rmse": 0.05 if rr else 0.7, "rr": rr}
    path.parent.mkdir(parents=True, exist_ok=True)
    T_est = T.copy()
    T_est[:3, 3] += [0.0, 0.3, 0.0]  # a wrong estimate: 30 px off in v, so it supports none of the matches
    camera_points = cam + np.array(offsets_px)[:, None] * [0.01, 0.0, 0.0]
    scores = np.linspace(1.0, 0.1, n) if scores is None else np.array(scores)
    np.savez(path, corr_points=pts, corr_pixels=pix, T_gt=T, T_est=T_est, K=K, inliers=np.array(inliers),
             camera_points=camera_points, corr_scores=scores, metrics=np.array(json.dumps(metrics)))


def test_counts_right_matches_and_inliers(tmp_path):
    mq = load_benchmark("match_quality")
    ev = tmp_path / "eval"
    # pair a: 3 right (0, 2, 7.9 px), 2 wrong (8.1, 30 px); RANSAC kept one right and one wrong; failed
    _write_pair(ev / "pairs" / "s1" / "a.npz", [0.0, 2.0, 7.9, 8.1, 30.0], [True, False, False, False, True], False)
    # pair b: 2 right, both inliers; registered
    _write_pair(ev / "pairs" / "s1" / "b.npz", [0.5, 1.0], [True, True], True)
    res = mq.analyse(ev, px=8.0, min_right=2)
    rows = {r["pair"]: r for r in res["pairs"]}
    assert (rows["s1/a"]["right"], rows["s1/a"]["inliers"], rows["s1/a"]["inliers_right"]) == (3, 2, 1)
    assert (rows["s1/b"]["right"], rows["s1/b"]["inliers_right"], rows["s1/b"]["success"]) == (2, 2, True)
    s = res["summary"]
    assert s["pairs_with_many_right"] == 2 and s["registered"] == 1 and s["registered_among_many_right"] == 1
    assert abs(s["inliers_right_fraction_among_many_right"] - 0.75) < 1e-12  # mean of 1/2 and 2/2
    assert s["max_right"] == 3
    assert rows["s1/a"]["support_estimate"] == 0 and s["failed_many_right_estimate_explains_more"] == 0


def test_writes_json_and_markdown(tmp_path):
    mq = load_benchmark("match_quality")
    ev = tmp_path / "eval"
    _write_pair(ev / "pairs" / "s1" / "a.npz", [0.0, 20.0], [True, True], False)
    out = tmp_path / "res" / "mq"
    assert mq.main(["--evals", str(ev), "--out", str(out), "--min-right", "1"]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["results"][0]["summary"]["median_right"] == 1
    assert "| 1 | 2 | 1 |" in out.with_suffix(".md").read_text()


def test_flags_failures_that_the_estimate_explains_better(tmp_path):
    """A failed pair whose wrong estimate is supported by more matches than the GT pose is counted."""
    mq = load_benchmark("match_quality")
    ev = tmp_path / "eval"
    path = ev / "pairs" / "s1" / "a.npz"
    _write_pair(path, [0.0, 1.0, 30.0, 40.0], [True] * 4, False)  # GT pose supports 2 of the 4 matches
    d = dict(np.load(path))
    cam_est = d["corr_points"] + d["T_gt"][:3, 3] + [0.0, 0.05, 0.0]  # the estimate: 5 px off in v for all
    d["corr_pixels"][2:] = (cam_est[2:] @ d["K"].T)[:, :2] / cam_est[2:, 2:]  # make it explain matches 2, 3 exactly
    d["T_est"] = d["T_gt"].copy()
    d["T_est"][:3, 3] += [0.0, 0.05, 0.0]
    np.savez(path, **d)
    row = mq.analyse(ev, px=8.0, min_right=2)["pairs"][0]
    assert (row["right"], row["support_estimate"]) == (4, 4)  # 5 px: both poses explain all four -> not "more"
    assert mq.analyse(ev, px=3.0, min_right=2)["summary"]["failed_many_right_estimate_explains_more"] == 0
    d["corr_pixels"][:2, 1] += 5.0  # matches 0, 1 now sit on the estimate's projection too
    np.savez(path, **d)
    res = mq.analyse(ev, px=3.0, min_right=0)
    assert (res["pairs"][0]["right"], res["pairs"][0]["support_estimate"]) == (0, 4)
    assert res["summary"]["failed_many_right_estimate_explains_more"] == 1


def test_residuals_offsets_and_score_ranking(tmp_path):
    """Residuals are matched pixel minus GT projection; IR of the top-scored matches uses the 5-cm test."""
    mq = load_benchmark("match_quality")
    ev = tmp_path / "eval"
    # 4 matches 1, 2, 6, 10 px off in u (1, 2, 6, 10 cm in 3D): two within 5 cm; the best-scored ones are the far ones
    _write_pair(ev / "pairs" / "s1" / "a.npz", [1.0, 2.0, 6.0, 10.0], [True] * 4, False, scores=[0.1, 0.2, 0.9, 0.8])
    q = mq.analyse(ev, px=8.0, min_right=1)["residuals"]
    assert q["matches"] == 4 and abs(q["median_px"] - 4.0) < 1e-6
    assert q["share_under_px"] == {"3": 0.5, "5": 0.5, "8": 0.75}
    assert np.allclose(q["mean_offset_uv"], [4.75, 0.0], atol=1e-6)
    assert q["ir_of_top_by_score"]["0.5"] == 0.0 and q["ir_of_top_by_score"]["1"] == 0.5


def test_a_match_behind_the_camera_is_wrong_and_leaves_the_offsets_alone(tmp_path):
    """A matched point the GT pose puts behind the camera has no projection: it counts as over every radius and
    stays out of the mean offset (its clamped projection, ~1e8 px away, used to swamp it)."""
    mq = load_benchmark("match_quality")
    ev = tmp_path / "eval"
    path = ev / "pairs" / "s1" / "a.npz"
    _write_pair(path, [1.0, 2.0, 6.0, 10.0], [True] * 4, False)
    d = dict(np.load(path))
    d["corr_points"][3] = [0.3, 0.1, -2.1]  # z = -2.0 in the camera
    np.savez(path, **d)
    q = mq.analyse(ev, px=8.0, min_right=1)["residuals"]
    assert q["matches"] == 4 and q["behind_camera"] == 1
    assert q["share_under_px"] == {"3": 0.5, "5": 0.5, "8": 0.75}
    assert np.allclose(q["mean_offset_uv"], [3.0, 0.0], atol=1e-6)  # mean of 1, 2, 6 px
    assert np.isfinite(q["median_px"]) and abs(q["median_px"] - 4.0) < 1e-6  # 1, 2, 6, inf


def test_reference_frames_re_render_the_prepared_images(tmp_path):
    """The noise-free re-render of a pair's image frame has the prepared depth (so families come from that view)."""
    import cv2

    from fsi2p.data.dataset import PairDataset
    from fsi2p.data.prepare import prepare
    from fsi2p.data.synth import generate

    mq = load_benchmark("match_quality")
    generate(tmp_path / "raw", scenes=1, frames=20, seed=3, height=96, width=128, sequences=1, progress=False)
    prepare("7scenes", tmp_path / "raw", tmp_path / "prep", frames_per_fragment=10, min_overlap=0.3, verbose=False)
    entry = PairDataset(tmp_path / "prep", "train").entries[-1]
    name, seq, image = entry["image_file"].split("/")
    image_id = f"{seq.split('-')[1]}-{image.split('_')[1].split('.')[0]}"
    frames = mq.ReferenceFrames(tmp_path / "raw", tmp_path / "prep")
    depth = frames.render(name, image_id).depth_true
    stored = cv2.imread(str(tmp_path / "prep" / "data" / entry["depth_file"]), cv2.IMREAD_UNCHANGED) / 1000.0
    both = (stored > 0) & (depth > 0)
    assert both.mean() > 0.5 and np.median(np.abs(stored[both] - depth[both])) < 0.01
    other = frames.render(name, f"{seq.split('-')[1]}-{1 - int(image_id.split('-')[1]):03d}").depth_true
    assert np.median(np.abs(stored[both] - other[both])) > 0.01  # the other fragment's frame differs


def test_oracle_registers_on_true_inliers_what_all_matches_do_not(tmp_path):
    """30 exact matches under the GT pose and 60 that agree on a pose 40 cm off: RANSAC on all of them takes the
    wrong pose (RR 0); on the 5-cm inliers only it finds the GT pose (RR 1), scored from the cloud moments."""
    from fsi2p.geometry.metrics import cloud_moments

    mq = load_benchmark("match_quality")
    rng = np.random.default_rng(0)
    K = np.array([[234.0, 0, 127.5], [0, 234.0, 95.5], [0, 0, 1]])
    T_gt, T_bad = np.eye(4), np.eye(4)
    T_bad[:3, 3] = [0.4, 0.0, 0.0]
    pts = rng.uniform([-1.0, -0.7, 2.0], [1.0, 0.7, 3.0], (90, 3))
    pose = [T_gt] * 30 + [T_bad] * 60
    cam = np.stack([T[:3, :3] @ p + T[:3, 3] for T, p in zip(pose, pts)])
    pix = (cam @ K.T)[:, :2] / cam[:, 2:]
    ev = tmp_path / "eval"
    (ev / "pairs" / "s1").mkdir(parents=True)
    mean, second = cloud_moments(pts)
    np.savez(ev / "pairs" / "s1" / "a.npz", corr_points=pts, corr_pixels=pix, corr_scores=np.ones(90), K=K,
             T_gt=T_gt, T_est=T_bad, inliers=np.ones(90, bool), camera_points=cam,
             metrics=np.array(json.dumps({"ir": 1 / 3, "rmse": 0.4, "rr": False})),
             cloud_mean=mean, cloud_second_moment=second)
    settings = {"pnp": {"backend": "opencv", "max_iterations": 2000, "reprojection_error_px": 8.0,
                        "confidence": 0.99, "seed": 0}, "seeds": [0, 1], "thresholds": {"rr_rmse_m": 0.1},
                "data": {"image_size": [192, 256], "pixel_reference_width": 640.0}}
    (ev / "metrics.json").write_text(json.dumps({"settings": settings}))
    o = mq.analyse(ev, px=8.0, min_right=1, oracle=True)["oracle"]
    assert o["threshold_px"] == 8.0 * 256 / 640 and o["seeds"] == [0, 1]
    assert o["rr_all"] == 0.0 and o["rr_inliers_only"] == 1.0
    out = tmp_path / "res" / "mq"
    assert mq.main(["--evals", str(ev), "--out", str(out), "--oracle"]) == 0
    assert "| 0.0 | 100.0 |" in out.with_suffix(".md").read_text()


def test_affine_distortion_recovers_a_vertical_squeeze(tmp_path):
    """Matches squeezed 10 % towards the principal row and shifted 1 px in u give J = diag(1, 0.9), shift (1, 0);
    a scene of unbiased matches gives the identity; a pair with too few near matches is left out."""
    mq = load_benchmark("match_quality")
    ev = tmp_path / "eval"
    K = np.array([[200.0, 0, 128], [0, 200.0, 96], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for scene, squeeze, n in (("sq", 0.9, 60), ("id", 1.0, 60), ("few", 0.9, 10)):
        gt = np.c_[rng.uniform(20, 236, n), rng.uniform(56, 136, n)]  # |v - 96| <= 40: every squeeze < 8 px
        pts = np.c_[(gt - K[:2, 2]) / 200.0 * 2.0, np.full(n, 2.0)]  # 2 m in front of an identity camera
        pix = gt.copy()
        pix[:, 1] = K[1, 2] + squeeze * (gt[:, 1] - K[1, 2])
        pix[:, 0] += 1.0 if squeeze != 1.0 else 0.0
        path = ev / "pairs" / scene / "a.npz"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, corr_points=pts, corr_pixels=pix, K=K, T_gt=np.eye(4))
    dist = mq.distortion_summary(sorted((ev / "pairs").glob("*/*.npz")))
    assert set(dist) == {"sq", "id"}
    np.testing.assert_allclose(dist["sq"]["J"], [[1.0, 0.0], [0.0, 0.9]], atol=1e-9)
    np.testing.assert_allclose(dist["sq"]["shift"], [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(dist["id"]["J"], np.eye(2), atol=1e-9)
    assert dist["sq"]["median_px"] > 1.0 and dist["sq"]["median_px_after"] < 1e-9


def test_structure_pull_tells_a_pull_towards_an_edge_from_errors_in_any_direction():
    """Two surfaces meet at column 128 of a 192x256 view (its first pixel is the edge). Matches 10 px to the right
    of their GT pixels at columns 40..100 (the left surface) are all nearer the edge than their GT pixel; the same
    errors turned at random are so about half of the time or less; distances are exact."""
    mq = load_benchmark("match_quality")
    surface = np.zeros((240, 320), np.int32)
    surface[:, 160:] = 7  # the edge at render column 160 = model column 128
    dist = mq.structure_distance(surface, 192, 256)
    assert dist.shape == (192, 256) and dist[50, 128] == 0.0 and dist[50, 100] == 28.0
    rng = np.random.default_rng(0)
    gt = np.c_[rng.uniform(40, 100, 400), rng.uniform(10, 180, 400)]
    r = np.tile([[10.0, 0.0]], (400, 1))  # matched pixel = GT + 10 px in u: towards the edge
    v = mq.structure_pull(dist, gt + r, r, rng)
    assert np.all(v["d_match"] < v["d_gt"]) and np.allclose(v["residual"], 10.0)
    assert np.mean(v["d_null"] < v["d_gt"]) < 0.6
    away = mq.structure_pull(dist, gt - r, -r, rng)
    assert not np.any(away["d_match"] < away["d_gt"])
    off = mq.structure_pull(dist, np.array([[5.0, 5.0]]), np.array([[30.0, 0.0]]), rng)  # GT at u = -25
    assert len(off["residual"]) == 0

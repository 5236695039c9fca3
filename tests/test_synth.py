"""Synthetic benchmark renderer (fsi2p.data.synth): ray caster vs oracle, sensor model, layouts, determinism, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fsi2p.cli import main
from fsi2p.data import synth as S
from fsi2p.data.synth import benchmark as B
from fsi2p.data.synth import textures as tx
from fsi2p.data.io import read_depth, read_image, read_intrinsics, read_pose
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import back_project, project, scale_intrinsics
from fsi2p.geometry import se3
from fsi2p.geometry.se3 import apply, inverse, quaternion_to_matrix

H, W = 60, 80


@pytest.fixture(scope="module")
def scene_and_path():
    scene = S.make_scene([7, 1, 0], "t")
    poses, exposure = S.make_trajectory(scene, 60, [7, 2, 0, 0])
    return scene, poses, exposure


def _reproject_error(depth_a, depth_b, pose_a, pose_b, K):
    """Back-project a's depth, move it into b with T_b⁻¹·T_a, compare its z with b's depth interpolated bilinearly
    at the projected pixel (on one surface: the 4 neighbours valid and within 3 cm + 10 %).

    Returns (median |Δz| in metres, fraction of a's valid pixels compared).
    """
    pts, valid = back_project(depth_a, K)
    q = apply(inverse(pose_b) @ pose_a, pts[valid].astype(np.float64))
    uv = project(q, K)
    h, w = depth_b.shape
    u0, v0 = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = (q[:, 2] > 0.1) & (u0 >= 0) & (u0 < w - 1) & (v0 >= 0) & (v0 < h - 1)
    u0, v0, q, uv = u0[inside], v0[inside], q[inside], uv[inside]
    nb = np.stack([depth_b[v0, u0], depth_b[v0, u0 + 1], depth_b[v0 + 1, u0], depth_b[v0 + 1, u0 + 1]], 1)
    ok = np.all(nb > 0, 1) & (nb.max(1) - nb.min(1) < 0.03 + 0.1 * nb.mean(1))
    a, b = (uv[:, 0] - u0)[ok], (uv[:, 1] - v0)[ok]
    nb = nb[ok]
    zb = (nb[:, 0] * (1 - a) + nb[:, 1] * a) * (1 - b) + (nb[:, 2] * (1 - a) + nb[:, 3] * a) * b
    dz = np.abs(zb - q[ok, 2])
    return float(np.median(dz)), ok.sum() / max(valid.sum(), 1)


# ---------------------------------------------------------------------------------------------------------------
# kernels against their oracles


def test_cast_image_matches_plain_cast_and_reference(scene_and_path):
    scene, poses, _ = scene_and_path
    K = S.scene_intrinsics("7scenes", H, W)
    rng = np.random.default_rng(0)
    checked = 0
    for i in (0, 20, 40, 59):
        fast = S.cast_image(scene, poses[i], K, H, W)
        dirs = S.camera_rays(poses[i], K, H, W).reshape(-1, 3)
        plain = S.cast_rays(scene, poses[i][:3, 3], dirs)
        np.testing.assert_array_equal(fast.obj, plain.obj)  # culling changes nothing
        np.testing.assert_allclose(fast.t, plain.t, rtol=0, atol=2e-5)  # float32 rounding only
        S.surface_attributes(scene, fast, poses[i][:3, 3], dirs)
        for k in rng.choice(H * W, 150, replace=False):
            t, obj, face = S.cast_ray_reference(scene, poses[i][:3, 3], dirs[k])
            assert (obj, face) == (fast.obj[k], fast.face[k])
            assert abs(t - fast.t[k]) < 1e-4 * max(t, 1.0)
            checked += 1
    assert checked == 600
    assert len(np.unique(fast.obj)) >= 2  # the views see furniture, not only walls


def test_cast_rays_random_directions_match_reference(scene_and_path):
    scene = scene_and_path[0]
    rng = np.random.default_rng(1)
    origins = np.array([rng.uniform(0, scene.size[k], 400) for k in range(3)]).T
    origins = origins[S.free_space(scene, origins, 0.05)][:100]
    dirs = rng.standard_normal((len(origins), 3))
    hits = S.surface_attributes(scene, S.cast_rays(scene, origins, dirs), origins, dirs)
    faces = set()
    for k in range(len(origins)):
        t, obj, face = S.cast_ray_reference(scene, origins[k], dirs[k])
        assert (obj, face) == (hits.obj[k], hits.face[k])
        assert abs(t - hits.t[k]) < 1e-4 * max(t, 1.0)
        faces.add((obj, face))
        # the hit point lies on the face and the normal faces the ray
        assert hits.normal[k] @ dirs[k] < 0
    assert len(faces) > 10


def test_bilinear_matches_reference():
    rng = np.random.default_rng(2)
    img = rng.random((7, 9, 3)).astype(np.float32)
    s = rng.uniform(-20, 30, 200)
    t = rng.uniform(-20, 30, 200)
    for wrap in (True, False):
        fast = tx.sample_bilinear(img, s, t, wrap)
        ref = np.stack([tx.sample_bilinear_reference(img, a, b, wrap) for a, b in zip(s, t)])
        np.testing.assert_allclose(fast, ref, atol=1e-5)
    # texel centres are exact
    np.testing.assert_allclose(tx.sample_bilinear(img, np.array([3.0]), np.array([2.0]), False)[0], img[2, 3])


def test_quaternion_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(50):
        q = rng.standard_normal(4)
        R = quaternion_to_matrix(q)
        q2 = se3.matrix_to_quaternion(R)
        assert q2[0] >= 0
        np.testing.assert_allclose(quaternion_to_matrix(q2), R, atol=1e-12)
    np.testing.assert_allclose(se3.matrix_to_quaternion(np.diag([1.0, -1.0, -1.0])), [0, 1, 0, 0], atol=1e-12)


# ---------------------------------------------------------------------------------------------------------------
# geometry and sensor model


def test_depth_consistent_with_poses(scene_and_path):
    scene, poses, _ = scene_and_path
    K = S.scene_intrinsics("7scenes", H, W)
    rng = np.random.default_rng(4)
    for a, b in ((0, 3), (20, 24), (40, 45)):
        fa = S.render_frame(scene, poses[a], K, H, W, noise=False)
        fb = S.render_frame(scene, poses[b], K, H, W, noise=False)
        assert np.all(fa.depth > 0)
        err, frac = _reproject_error(fa.depth, fb.depth, poses[a], poses[b], K)
        assert err < 0.01 and frac > 0.5
        na = S.render_frame(scene, poses[a], K, H, W, noise=True, rng=rng)
        nb = S.render_frame(scene, poses[b], K, H, W, noise=True, rng=rng)
        err, frac = _reproject_error(na.depth, nb.depth, poses[a], poses[b], K)
        assert err < 0.02 and frac > 0.3
        # the sensor only perturbs: valid noisy depth stays near the true depth
        v = na.depth > 0
        assert 0.5 < v.mean() < 1.0
        assert np.median(np.abs(na.depth[v] - na.depth_true[v])) < 0.02


def test_sensor_depth_model():
    rng = np.random.default_rng(5)
    z = np.full((200, 200), 2.0, np.float32)
    ones = np.ones_like(z)
    d = S.sensor_depth(z, ones, 0.5 * ones, 7.0, rng)
    v = d > 0
    assert v.mean() > 0.7  # only dropout blobs
    std = float(np.std(d[v] - 2.0))
    assert abs(std - S.depth_sigma(np.float32(2.0))) < 0.1 * S.depth_sigma(2.0)  # 1.2 mm + 1.9 mm·1.6² ≈ 6.1 mm
    assert np.all(S.sensor_depth(z, 0.05 * ones, 0.5 * ones, 7.0, rng) == 0)  # grazing: all holes
    dark = S.sensor_depth(z, ones, 0.01 * ones, 7.0, rng)
    assert 0.8 < (dark == 0).mean() < 0.97  # dark: 90 % holes
    assert np.all(S.sensor_depth(z * 4, ones, 0.5 * ones, 7.0, rng) == 0)  # 8 m > max range
    assert np.all(S.sensor_depth(z * 0.1, ones, 0.5 * ones, 7.0, rng) == 0)  # 0.2 m < min range


def test_trajectory_is_handheld_and_overlapping():
    scene = S.make_scene([11, 1, 0], "t")
    n = 100
    poses, exposure = S.make_trajectory(scene, n, [11, 2, 0, 0])
    assert poses.shape == (n, 4, 4) and exposure.shape == (n,)
    assert np.all((exposure > 0.8) & (exposure < 1.2)) and exposure.std() > 0
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    angles = [np.degrees(np.arccos(np.clip((np.trace(poses[i, :3, :3].T @ poses[i + 1, :3, :3]) - 1) / 2, -1, 1)))
              for i in range(n - 1)]
    assert steps.max() < 0.06 and 0.005 < steps.mean() < 0.035
    assert max(angles) < 4.0 and 0.1 < np.mean(angles) < 2.0
    assert S.free_space(scene, poses[:, :3, 3], 0.2).all()
    K = S.scene_intrinsics("7scenes", 30, 40)
    frames = {i: S.render_frame(scene, poses[i], K, 30, 40, noise=False) for i in range(0, n, 25)}
    med = np.median([np.median(f.depth) for f in frames.values()])
    assert 0.8 < med < 3.5
    overlaps = [_reproject_error(frames[i].depth, frames[i + 25].depth, poses[i], poses[i + 25], K)[1]
                for i in range(0, n - 25, 25)]
    assert 0.3 < np.median(overlaps) < 0.98


def test_focus_trajectories_revisit_one_region():
    """The seen-rooms preset's sequences stay in the room's viewing region and look at its part of the room, so two
    sequences of a room see the same surfaces; free walks of the same room do not stay together."""
    scene = S.make_scene([20250101, 1, 0], "f")
    focus = S.make_focus(scene, [20250101, 4, 0])
    assert S.free_space(scene, focus.station, 0.6)[0] and 1.5 < np.linalg.norm(focus.target - focus.station) < 3.0
    K = S.scene_intrinsics("7scenes", 30, 40)

    def seen_target(P):  # fraction of frames whose image contains the focus target in front of the camera
        p = np.einsum("nij,j->ni", np.linalg.inv(P)[:, :3, :3], focus.target) + np.linalg.inv(P)[:, :3, 3]
        uv = (p @ K.T)[:, :2] / p[:, 2:3]
        return np.mean((p[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < 40) & (uv[:, 1] >= 0) & (uv[:, 1] < 30))

    for q in range(3):
        P, _ = S.make_trajectory(scene, 150, [20250101, 2, 0, q], focus=focus)
        d = np.hypot(*(P[:, :2, 3] - focus.station[:2]).T)
        assert d.max() < focus.radius + 0.05  # spline overshoot and hand shake stay within a few cm
        assert S.free_space(scene, P[:, :3, 3], 0.2).all()
        assert seen_target(P) > 0.8
    walks = [S.make_trajectory(scene, 150, [20250101, 2, 0, q])[0] for q in range(3)]
    assert np.mean([seen_target(P) for P in walks]) < 0.5


def test_texture_families_and_scales():
    fams_seen = set()
    for s in range(3):
        scene = S.make_scene([s, 1, 0], "t")
        mats = scene.arrays()["surface_material"]
        used = {int(m) for m in mats}
        fams = {scene.textures[scene.materials[m].texture].family for m in used}
        fams_seen |= fams
        # one repetitive pattern placed at two or more physical scales in the same room
        scales: dict[int, set] = {}
        for m in used:
            mat = scene.materials[m]
            if scene.textures[mat.texture].family == "repetitive":
                scales.setdefault(mat.texture, set()).add(round(mat.texel_m[0], 6))
        assert max(len(v) for v in scales.values()) >= 2
        kinds = {scene.textures[scene.materials[m].texture].kind for m in used}
        assert len(kinds) >= 5
    assert fams_seen == {"distinctive", "repetitive", "plain"}
    # a repetitive texture really repeats: its autocorrelation at one period equals 1
    tex = tx.texture_repetitive(np.random.default_rng(0), "checker", 16)
    img = np.tile(tex.levels[0][..., 0], (3, 3)) - tex.levels[0][..., 0].mean()
    assert np.allclose(img[:, 16:], img[:, :-16]) and not np.allclose(img[:, 8:], img[:, :-8])


def test_rendered_views_mix_texture_families(scene_and_path):
    scene, poses, _ = scene_and_path
    K = S.scene_intrinsics("7scenes", H, W)
    counts: dict[str, int] = {}
    for i in range(0, 60, 10):
        f = S.render_frame(scene, poses[i], K, H, W, noise=False)
        fam, n = np.unique(scene.surface_family(f.surface.reshape(-1)), return_counts=True)
        for a, b in zip(fam, n):
            counts[str(a)] = counts.get(str(a), 0) + int(b)
    total = sum(counts.values())
    assert {"distinctive", "repetitive", "plain"} <= set(counts)
    assert all(counts[k] / total > 0.02 for k in ("distinctive", "repetitive", "plain"))


# ---------------------------------------------------------------------------------------------------------------
# files


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_7scenes_layout_and_files(tmp_path):
    out = tmp_path / "raw"
    S.generate(out, fmt="7scenes", scenes=2, frames=30, seed=3, height=H, width=W, progress=False)
    files = set(_tree(out))
    expected = {"synth.json"}
    for s in ("synth_00", "synth_01"):
        expected |= {f"{s}/TrainSplit.txt", f"{s}/TestSplit.txt", f"{s}/ValSplit.txt", f"{s}/camera-intrinsics.txt"}
        for q in ("seq-01", "seq-02"):
            for i in range(15):
                expected |= {f"{s}/{q}/frame-{i:06d}.{k}" for k in ("color.png", "depth.png", "pose.txt")}
    assert files == expected
    assert (out / "synth_00/TrainSplit.txt").read_text() == "sequence1\n"
    assert (out / "synth_00/TestSplit.txt").read_text() == "sequence2\n"
    assert (out / "synth_00/ValSplit.txt").read_text() == ""
    K = read_intrinsics(out / "synth_01/camera-intrinsics.txt")
    np.testing.assert_allclose(K, scale_intrinsics(S.K_7SCENES, W / 640, H / 480), atol=1e-8)
    img = read_image(out / "synth_00/seq-01/frame-000000.color.png")
    assert img.shape == (H, W, 3) and img.dtype == np.uint8 and 40 < img.mean() < 200
    seq = out / "synth_01/seq-02"
    da, db = read_depth(seq / "frame-000004.depth.png"), read_depth(seq / "frame-000007.depth.png")
    assert da.shape == (H, W) and da.max() < 8.0
    Ta, Tb = read_pose(seq / "frame-000004.pose.txt"), read_pose(seq / "frame-000007.pose.txt")
    err, frac = _reproject_error(da, db, Ta, Tb, K)
    assert err < 0.02 and frac > 0.3
    desc = json.loads((out / "synth.json").read_text())
    assert desc["synth_version"] == S.SYNTH_VERSION and desc["height"] == H and desc["format"] == "7scenes"
    assert [s["name"] for s in desc["scene_list"]] == ["synth_00", "synth_01"]
    assert desc["sequence_splits"] == {"train": ["synth_00/seq-01", "synth_01/seq-01"], "val": [],
                                       "test": ["synth_00/seq-02", "synth_01/seq-02"]}


def test_rgbdv2_layout_and_poses(tmp_path):
    out = tmp_path / "raw"
    S.generate(out, fmt="rgbdv2", scenes=2, frames=12, seed=4, height=H, width=W, progress=False)
    expected = {"synth.json", "camera-intrinsics.txt", "pc/01.pose", "pc/02.pose"}
    for s in ("scene_01", "scene_02"):
        expected |= {f"imgs/{s}/{i:05d}-{k}.png" for i in range(12) for k in ("color", "depth")}
    assert set(_tree(out)) == expected
    K = read_intrinsics(out / "camera-intrinsics.txt")
    np.testing.assert_allclose(K, scale_intrinsics(S.K_RGBDV2, W / 640, H / 480), atol=1e-8)
    lines = (out / "pc/02.pose").read_text().splitlines()
    assert len(lines) == 12 and all(len(line.split()) == 7 for line in lines)
    # the pose file reproduces the trajectory the frames were rendered from
    poses, _ = S.make_trajectory(S.make_scene([4, 1, 1], "x"), 12, [4, 2, 1, 0])
    for i, line in enumerate(lines):
        v = np.array([float(x) for x in line.split()])
        np.testing.assert_allclose(quaternion_to_matrix(v[:4]), poses[i][:3, :3], atol=1e-8)
        np.testing.assert_allclose(v[4:], poses[i][:3, 3], atol=1e-8)
    T = []
    for i in (2, 5):
        v = np.array([float(x) for x in lines[i].split()])
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = quaternion_to_matrix(v[:4]), v[4:]
        T.append(M)
    d = [read_depth(out / f"imgs/scene_02/{i:05d}-depth.png") for i in (2, 5)]
    err, frac = _reproject_error(d[0], d[1], T[0], T[1], K)
    assert err < 0.02 and frac > 0.3


def test_deterministic_for_a_seed(tmp_path):
    kw = dict(fmt="7scenes", scenes=1, frames=6, height=30, width=40, progress=False)
    S.generate(tmp_path / "a", seed=5, **kw)
    S.generate(tmp_path / "b", seed=5, workers=2, **kw)  # process count does not matter
    S.generate(tmp_path / "c", seed=6, **kw)
    a, b, c = _tree(tmp_path / "a"), _tree(tmp_path / "b"), _tree(tmp_path / "c")
    assert a == b
    assert set(a) == set(c)
    color = "synth_00/seq-01/frame-000000.color.png"
    assert a[color] != c[color] and a["synth_00/seq-01/frame-000000.pose.txt"] != c[
        "synth_00/seq-01/frame-000000.pose.txt"]


def test_output_is_atomic(tmp_path, monkeypatch):
    calls = {"n": 0}
    real = B._render_job

    def flaky(job):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("disk full")
        real(job)

    monkeypatch.setattr(B, "_render_job", flaky)
    with pytest.raises(RuntimeError):
        S.generate(tmp_path / "out", scenes=1, frames=6, height=30, width=40, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither OUT nor the temporary folder
    (tmp_path / "empty").mkdir()
    monkeypatch.setattr(B, "_render_job", real)
    S.generate(tmp_path / "empty", scenes=1, frames=2, height=30, width=40, progress=False)  # empty OUT is fine
    assert (tmp_path / "empty/synth.json").is_file()


def test_benchmark_preset_splits(tmp_path, monkeypatch, capsys):
    # the real preset renders minutes; here the same code path at a toy size
    small = dict(S.BENCHMARK, scenes=4, frames_per_sequence=3, height=24, width=32, train_scenes=[0, 1],
                 val_scenes=[2], test_scenes=[3])
    monkeypatch.setattr(B, "BENCHMARK", small)
    assert main(["synth", "--out", str(tmp_path / "bench"), "--preset", "benchmark"]) == 0
    out = tmp_path / "bench"
    desc = json.loads((out / "benchmark.json").read_text())
    assert desc == json.loads((out / "synth.json").read_text())
    assert desc["preset"] == "benchmark" and desc["seed"] == S.BENCHMARK["seed"]
    assert desc["splits"] == {"train": ["synth_00", "synth_01"], "val": ["synth_02"], "test": ["synth_03"]}
    assert desc["sequence_splits"]["val"] == ["synth_02/seq-01", "synth_02/seq-02"]
    assert len(desc["sequence_splits"]["train"]) == 4 and len(desc["sequence_splits"]["test"]) == 2
    both = "sequence1\nsequence2\n"
    for name, split in (("synth_00", "train"), ("synth_02", "val"), ("synth_03", "test")):
        for f, k in (("TrainSplit.txt", "train"), ("ValSplit.txt", "val"), ("TestSplit.txt", "test")):
            assert (out / name / f).read_text() == (both if k == split else "")
    assert "wrote 4 scenes" in capsys.readouterr().out


def test_seen_rooms_preset_holds_out_sequences_of_shared_rooms(tmp_path, monkeypatch):
    # toy size of the real preset: every room has train, val and test sequences; prepare keeps them apart
    from fsi2p.data.io import load_metadata
    from fsi2p.data.prepare import prepare

    small = dict(S.SEEN_ROOMS, scenes=2, frames_per_sequence=8, height=48, width=64)
    monkeypatch.setattr(B, "SEEN_ROOMS", small)
    assert main(["synth", "--out", str(tmp_path / "seen"), "--preset", "seen-rooms"]) == 0
    out = tmp_path / "seen"
    desc = json.loads((out / "seen-rooms.json").read_text())
    assert desc["preset"] == "seen-rooms" and "splits" not in desc
    for name in ("synth_00", "synth_01"):
        assert (out / name / "TrainSplit.txt").read_text() == "sequence1\nsequence2\nsequence3\n"
        assert (out / name / "ValSplit.txt").read_text() == "sequence4\n"
        assert (out / name / "TestSplit.txt").read_text() == "sequence5\n"
    summary = prepare("7scenes", out, tmp_path / "prep", frames_per_fragment=4, min_overlap=0.1, verbose=False)
    assert summary["sequence_splits"]["synth_01/seq-05"] == "test"
    rooms, sequences = {}, {}
    for split in ("train", "val", "test"):
        entries = load_metadata(tmp_path / "prep" / "metadata" / f"{split}.pkl")
        assert entries, split
        rooms[split] = {e["scene_name"] for e in entries}
        sequences[split] = {(e["scene_name"], e[k].split("/")[1]) for e in entries for k in ("image_file", "cloud_file")}
    assert rooms["train"] == rooms["val"] == rooms["test"] == {"synth_00", "synth_01"}  # rooms are shared
    assert not sequences["train"] & sequences["test"] and not sequences["train"] & sequences["val"]
    assert not sequences["val"] & sequences["test"]  # whole sequences are held out
    # the demo renders just a test sequence: byte-identical to the preset's own
    S.generate(tmp_path / "one", scenes=1, frames=small["frames_per_sequence"], seed=small["seed"], height=48,
               width=64, sequences=1, first_sequence=5, trajectories="focus", progress=False)
    assert desc["trajectories"] == "focus" and desc["preset_version"] == 2
    assert {"station", "target"} <= set(desc["scene_list"][0]["focus"])
    for f in sorted((out / "synth_00" / "seq-05").iterdir()):
        assert (tmp_path / "one" / "synth_00" / "seq-05" / f.name).read_bytes() == f.read_bytes(), f.name


def test_extra_train_sequences_keep_the_preset_test_and_val_sequences(tmp_path, monkeypatch):
    # more training views of the same rooms: sequences 6, 7 go to TrainSplit.txt, sequences 1-5 are unchanged
    small = dict(S.SEEN_ROOMS, scenes=1, frames_per_sequence=3, height=24, width=32)
    monkeypatch.setattr(B, "SEEN_ROOMS", small)
    assert main(["synth", "--out", str(tmp_path / "plain"), "--preset", "seen-rooms"]) == 0
    assert main(["synth", "--out", str(tmp_path / "more"), "--preset", "seen-rooms",
                 "--extra-train-sequences", "2"]) == 0
    plain, more = tmp_path / "plain" / "synth_00", tmp_path / "more" / "synth_00"
    assert (more / "TrainSplit.txt").read_text() == "sequence1\nsequence2\nsequence3\nsequence6\nsequence7\n"
    for f in ("ValSplit.txt", "TestSplit.txt"):
        assert (more / f).read_text() == (plain / f).read_text()
    for seq in ("seq-01", "seq-04", "seq-05"):
        files = sorted((plain / seq).iterdir())
        assert files and all((more / seq / f.name).read_bytes() == f.read_bytes() for f in files), seq
    assert len(list((more / "seq-07").iterdir())) == len(list((plain / "seq-05").iterdir()))
    desc = json.loads((tmp_path / "more" / "synth.json").read_text())
    assert desc["extra_train_sequences"] == 2 and desc["sequences_per_scene"] == 7
    assert "extra_train_sequences" not in json.loads((tmp_path / "plain" / "synth.json").read_text())


def test_extra_train_rooms_keep_the_preset_rooms_and_its_val_and_test_rooms(tmp_path, monkeypatch):
    # more rooms to generalise from: rooms 3, 4 go to training, rooms 0-2 (train, val, test) are unchanged
    small = dict(S.BENCHMARK, scenes=3, frames_per_sequence=2, height=24, width=32, train_scenes=[0],
                 val_scenes=[1], test_scenes=[2])
    monkeypatch.setattr(B, "BENCHMARK", small)
    assert main(["synth", "--out", str(tmp_path / "plain"), "--preset", "benchmark"]) == 0
    assert main(["synth", "--out", str(tmp_path / "more"), "--preset", "benchmark", "--extra-train-rooms", "2"]) == 0
    plain, more = tmp_path / "plain", tmp_path / "more"
    for room in ("synth_00", "synth_01", "synth_02"):
        files = sorted(f for f in (plain / room).rglob("*") if f.is_file())
        assert files and all((more / f.relative_to(plain)).read_bytes() == f.read_bytes() for f in files), room
    desc = json.loads((more / "synth.json").read_text())
    split_of = {sc["name"]: sc["split"] for sc in desc["scene_list"]}
    assert split_of == {"synth_00": "train", "synth_01": "val", "synth_02": "test", "synth_03": "train",
                        "synth_04": "train"}
    assert desc["extra_train_rooms"] == 2 and desc["scenes"] == 5
    assert (more / "synth_04" / "TrainSplit.txt").read_text() == (plain / "synth_00" / "TrainSplit.txt").read_text()
    assert "extra_train_rooms" not in json.loads((plain / "synth.json").read_text())


@pytest.mark.parametrize("argv, message", [
    (["--preset", "benchmark", "--extra-train-sequences", "1"], "needs --preset seen-rooms"),
    (["--extra-train-sequences", "1"], "needs --preset seen-rooms"),
    (["--preset", "seen-rooms", "--extra-train-sequences", "-1"], "non-negative"),
    (["--preset", "seen-rooms", "--extra-train-rooms", "1"], "needs --preset benchmark"),
    (["--extra-train-rooms", "1"], "needs --preset benchmark"),
    (["--preset", "benchmark", "--extra-train-rooms", "-1"], "non-negative"),
])
def test_extra_train_sequences_refused_where_they_do_not_apply(tmp_path, capsys, argv, message):
    out = tmp_path / "x"
    assert main(["synth", "--out", str(out)] + argv) != 0
    assert message in capsys.readouterr().err and not out.exists()


def test_real_seen_rooms_preset_is_fixed():
    p = S.SEEN_ROOMS
    assert p["seed"] == S.BENCHMARK["seed"] and p["scenes"] == 4 and p["sequences"] == 5
    held = p["train_sequences"] + p["val_sequences"] + p["test_sequences"]
    assert sorted(held) == list(range(1, p["sequences"] + 1))
    assert set(range(p["scenes"])) <= set(S.BENCHMARK["train_scenes"])  # never the unseen benchmark's test rooms


def test_real_benchmark_preset_is_fixed():
    b = S.BENCHMARK
    assert b["synth_version"] == S.SYNTH_VERSION == 3
    assert b["format"] == "7scenes" and b["height"] % 24 == 0 and b["width"] % 32 == 0
    splits = b["train_scenes"] + b["val_scenes"] + b["test_scenes"]
    assert sorted(splits) == list(range(b["scenes"]))  # disjoint, covering every room


# ---------------------------------------------------------------------------------------------------------------
# user errors


@pytest.mark.parametrize("extra, message", [
    (["--frames", "0"], "--frames"),
    (["--height", "-4"], "--height"),
    (["--width", "0"], "--width"),
    (["--format", "kitti"], "unknown synth format"),
    (["--scenes", "0"], "--scenes"),
    (["--seed", "-1"], "--seed"),
    (["--preset", "benchmark", "--frames", "3"], "fixes --frames"),
    (["--preset", "huge"], "unknown --preset"),
])
def test_cli_bad_arguments(tmp_path, capsys, extra, message):
    assert main(["synth", "--out", str(tmp_path / "o")] + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert not (tmp_path / "o").exists()


def test_cli_refuses_non_empty_out(tmp_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert main(["synth", "--out", str(out), "--frames", "2", "--height", "24", "--width", "32"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    with pytest.raises(FsI2PError):
        S.generate(out, frames=2, height=24, width=32, progress=False)
    with pytest.raises(FsI2PError, match="not a folder"):
        S.generate(out / "keep.txt", frames=2, height=24, width=32, progress=False)


def test_cli_writes_rgbdv2(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["synth", "--out", str(out), "--format", "rgbdv2", "--scenes", "1", "--frames", "3",
                 "--height", "24", "--width", "32", "--seed", "9", "--no-noise"]) == 0
    assert sorted(p.name for p in (out / "imgs/scene_01").iterdir())[:2] == ["00000-color.png", "00000-depth.png"]
    d = read_depth(out / "imgs/scene_01/00001-depth.png")
    assert np.all(d > 0)  # ideal sensor: no holes
    assert json.loads((out / "synth.json").read_text())["noise"] is False


def _render_digest(out: Path) -> str:
    """sha256 over every file's name and content (PNG pixels decoded, so the encoder version does not matter)."""
    import hashlib

    import cv2

    h = hashlib.sha256()
    for f in sorted(out.rglob("*")):
        if f.is_file():
            h.update(str(f.relative_to(out)).encode())
            h.update(cv2.imread(str(f), cv2.IMREAD_UNCHANGED).tobytes() if f.suffix == ".png" else f.read_bytes())
    return h.hexdigest()


@pytest.mark.parametrize("fmt, digest", [
    ("7scenes", "db8872fcdad745560738479015c55b0da42d9d7b07b9e05104b3be9c34e4da85"),
    ("rgbdv2", "d1af97b4e94146fa8a433ad8e349edbefaa9c0b0c2a63cc3b75926d4e5f01dee"),
])
def test_rendered_output_is_unchanged(tmp_path, fmt, digest):
    """Scenes, trajectories, sensor model and both disk layouts render exactly what they rendered when the
    benchmark (SYNTH_VERSION 3) was fixed: a refactor must not move one pixel."""
    S.generate(tmp_path / "o", fmt=fmt, scenes=2, frames=6, seed=5, height=24, width=32, sequences=2, progress=False)
    assert _render_digest(tmp_path / "o") == digest

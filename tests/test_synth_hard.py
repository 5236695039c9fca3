"""The hard single-room preset (fsi2p.data.synth): large plain rooms, the Kinect's disparity steps, one walk cut into
consecutive train / val / test parts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fsi2p.cli import main
from fsi2p.data import synth as S
from fsi2p.data.io import read_depth, read_pose
from fsi2p.data.synth import benchmark as B
from fsi2p.data.synth.render import DISPARITY_STEP_PX, KINECT_FB_PX_M
from fsi2p.errors import FsI2PError


def test_disparity_steps_round_depth_to_the_kinect_grid():
    z = np.array([0.0, 0.8, 2.0, 3.5, 3.5001, 4.0], np.float32)
    q = S.disparity_steps(z)
    assert q[0] == 0.0
    disparity = KINECT_FB_PX_M / q[1:]
    np.testing.assert_allclose(disparity / DISPARITY_STEP_PX, np.round(disparity / DISPARITY_STEP_PX), atol=1e-3)
    step = z[1:] ** 2 * DISPARITY_STEP_PX / KINECT_FB_PX_M  # the depth step at each depth: 3.5 cm at 3.5 m
    assert 0.034 < step[2] < 0.036 and step[0] < 0.002
    assert np.all(np.abs(q[1:] - z[1:]) <= 0.51 * step + 1e-6)
    assert q[3] == q[4]  # 0.1 mm apart at 3.5 m: the same step


def _plain_share(scene: S.Scene) -> float:
    walls = scene.room_materials[:4]
    return float(np.mean([scene.textures[scene.materials[m].texture].family == "plain" for m in walls]))


def test_hard_rooms_are_larger_plainer_and_seen_from_further():
    std = [S.make_scene([3, 1, i], "s") for i in range(6)]
    hard = [S.make_scene([3, 1, i], "h", S.HARD) for i in range(6)]
    assert min(s.size[0] * s.size[1] for s in hard) > np.mean([s.size[0] * s.size[1] for s in std])
    assert all(_plain_share(s) == 1.0 for s in hard) and np.mean([_plain_share(s) for s in std]) < 0.75
    assert all(5.0 <= s.max_range <= 5.5 for s in hard)
    K = S.scene_intrinsics("7scenes", 48, 64)
    depths = []
    for scene in hard[:2]:
        poses, _ = S.make_trajectory(scene, 21, [3, 2, 0, 0])
        frame = S.render_frame(scene, poses[10], K, 48, 64, noise=True, rng=np.random.default_rng(0))
        d = frame.depth[frame.depth > 0]
        np.testing.assert_allclose(S.disparity_steps(d), d, rtol=1e-5)  # the sensor's depth is on the grid
        depths.append(np.median(frame.depth_true))
    assert np.median(depths) > 2.5  # aimed at surfaces 3-4 m away (the standard rooms: 0.8-3.2 m)


def test_hard_room_preset_cuts_one_walk_into_train_val_test(tmp_path, monkeypatch):
    small = dict(S.HARD_ROOM, scenes=1, cut_frames=[6, 2, 4], height=24, width=32)
    monkeypatch.setattr(B, "HARD_ROOM", small)
    out = tmp_path / "hard"
    assert main(["synth", "--out", str(out), "--preset", "hard-room"]) == 0
    desc = json.loads((out / "hard-room.json").read_text())
    assert desc["style"] == "hard" and desc["cut_frames"] == [6, 2, 4] and desc["frames_per_scene"] == 12
    room = out / "synth_00"
    for f, text in (("TrainSplit.txt", "sequence1\n"), ("ValSplit.txt", "sequence2\n"), ("TestSplit.txt", "sequence3\n")):
        assert (room / f).read_text() == text
    poses = [read_pose(room / f"seq-{q:02d}" / f"frame-{i:06d}.pose.txt") for q, n in ((1, 6), (2, 2), (3, 4))
             for i in range(n)]
    walk, _ = S.make_trajectory(S.room_scene(small["seed"], 0, "synth_00", "hard"), 12, [small["seed"], 2, 0, 0])
    np.testing.assert_allclose(np.stack(poses), walk, atol=1e-8)  # the three parts are one walk, in order
    steps = [np.linalg.norm(poses[i + 1][:3, 3] - poses[i][:3, 3]) for i in range(11)]
    assert max(steps) < 0.06  # no jump where the walk is cut
    depth = read_depth(room / "seq-03" / "frame-000000.depth.png")
    assert depth.shape == (24, 32) and (depth > 0).mean() > 0.5


def test_cut_frames_and_style_are_checked(tmp_path):
    with pytest.raises(FsI2PError, match="cut_frames"):
        S.generate(tmp_path / "a", scenes=1, frames=10, sequences=2, cut_frames=[4, 5], progress=False)
    with pytest.raises(FsI2PError, match="room style"):
        S.generate(tmp_path / "b", scenes=1, frames=4, sequences=1, style="cosy", progress=False)
    with pytest.raises(FsI2PError, match="cuts one walk"):
        S.generate_benchmark(tmp_path / "c", preset="hard-room", extra_train_sequences=1)
    assert not any(tmp_path.iterdir())

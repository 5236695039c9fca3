"""A TUM RGB-D recording read as downloaded (``fsi2p prepare --format tum``): association by timestamp, quaternion
poses, interpolation, contiguous held-out blocks; checked end to end on a tiny recording made from synthetic
frames whose ground truth is known."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from fsi2p.data import tum
from fsi2p.errors import FsI2PError
from fsi2p.geometry import se3


def test_tum_quaternions_are_scalar_last():
    quarter_turn_about_z = [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)]
    np.testing.assert_allclose(tum.quaternion_xyzw_to_matrix(quarter_turn_about_z),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    q = np.random.default_rng(0).normal(size=4)
    w_first = se3.quaternion_to_matrix(np.array([q[3], q[0], q[1], q[2]]))
    np.testing.assert_allclose(tum.quaternion_xyzw_to_matrix(q), w_first, atol=1e-12)


def test_poses_are_interpolated_between_the_samples_around_a_frame():
    times = np.array([0.0, 0.05, 0.5])
    trans = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    quats = np.array([[0, 0, 0, 1.0], [0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], [0, 0, 0, 1.0]])
    mid = tum.pose_at(0.025, times, trans, quats)
    np.testing.assert_allclose(mid[:3, 3], [0.5, 0, 0])
    np.testing.assert_allclose(mid[:3, :3], se3.rodrigues(np.array([0, 0, 1.0]), np.pi / 4), atol=1e-9)
    assert tum.pose_at(0.3, times, trans, quats) is None  # samples 0.45 s apart: no pose
    np.testing.assert_allclose(tum.pose_at(0.05, times, trans, quats)[:3, 3], [1.0, 0, 0])


def test_holdout_blocks_are_contiguous_and_in_time_order():
    assert tum.holdout_blocks(20, 0.15, 0.15) == [("train", range(0, 14)), ("val", range(14, 17)),
                                                   ("test", range(17, 20))]
    assert tum.holdout_blocks(10, 0.0, 0.3) == [("train", range(0, 7)), ("test", range(7, 10))]
    with pytest.raises(FsI2PError, match="summing below 1"):
        tum.holdout_blocks(10, 0.5, 0.5)


def make_recording(tmp: Path, frames: int = 24) -> tuple[Path, list[np.ndarray]]:
    """A TUM-layout recording of rendered frames: colour 4 ms after depth, depth in 1/5000 m, each pose written
    5 ms before and after its frame (so the interpolated pose is exact), one depth frame without colour."""
    from fsi2p.data import synth
    from fsi2p.data.io import read_pose

    src = tmp / "src"
    synth.generate(src, fmt="7scenes", scenes=1, frames=frames, seed=4, height=96, width=128, sequences=1,
                   progress=False)
    seq = src / "synth_00" / "seq-01"
    rec = tmp / "rgbd_dataset_desk"
    (rec / "rgb").mkdir(parents=True)
    (rec / "depth").mkdir()
    shutil.copy(src / "synth_00" / "camera-intrinsics.txt", rec / "camera-intrinsics.txt")
    rgb, depth, gt, poses = ["# colour"], ["# depth"], ["# timestamp tx ty tz qx qy qz qw"], []
    for k in range(frames):
        t = 1305031102.0 + k / 30
        shutil.copy(seq / f"frame-{k:06d}.color.png", rec / "rgb" / f"{t + 0.004:.6f}.png")
        mm = cv2.imread(str(seq / f"frame-{k:06d}.depth.png"), cv2.IMREAD_UNCHANGED).astype(np.uint32)
        cv2.imwrite(str(rec / "depth" / f"{t:.6f}.png"), np.clip(mm * 5, 0, 65535).astype(np.uint16))
        rgb.append(f"{t + 0.004:.6f} rgb/{t + 0.004:.6f}.png")
        depth.append(f"{t:.6f} depth/{t:.6f}.png")
        T = read_pose(seq / f"frame-{k:06d}.pose.txt")
        poses.append(T)
        w, x, y, z = se3.matrix_to_quaternion(T[:3, :3])
        for dt in (-0.005, 0.005):
            gt.append(f"{t + dt:.6f} " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], x, y, z, w)))
    depth.append(f"{1305031102.0 + frames / 30 + 1.0:.6f} depth/{1305031102.0:.6f}.png")  # no colour within 20 ms
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (rec / name).write_text("\n".join(lines) + "\n")
    return rec, poses


def test_a_tum_recording_prepares_into_held_out_blocks_whose_ground_truth_checks(tmp_path, capsys):
    from fsi2p.data.check import check
    from fsi2p.data.prepare import prepare

    rec, poses = make_recording(tmp_path)
    frames = tum.associate(rec)
    assert len(frames) == 24 and "1 depth frame(s) without a colour frame" in capsys.readouterr().out
    np.testing.assert_allclose(frames[5].pose, poses[5], atol=1e-6)
    summary = prepare("tum", rec, tmp_path / "prepared", frames_per_fragment=4, min_overlap=0.1,
                      splits="val=0.25;test=0.25", verbose=False)
    assert summary["sequence_splits"] == {"rgbd_dataset_desk/seq-01": "train", "rgbd_dataset_desk/seq-02": "val",
                                          "rgbd_dataset_desk/seq-03": "test"}
    assert summary["fragments"] == 3 + 1 + 1 and summary["arguments"]["depth_scale"] == 5000.0
    assert summary["counts"]["train"] > 0 and summary["counts"]["test"] > 0
    report = check(tmp_path / "prepared", split="train", output=tmp_path / "check.json", verbose=False)
    assert report["total"]["median_abs_dz"] < 0.02 and report["total"]["median_rre_deg"] < 0.5


def test_a_folder_without_the_lists_is_a_one_line_error(tmp_path):
    from fsi2p.cli import main

    (tmp_path / "raw").mkdir()
    assert main(["prepare", "--format", "tum", "--raw", str(tmp_path / "raw"), "--out", str(tmp_path / "o")]) == 2

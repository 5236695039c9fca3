"""fsi2p prepare / check: fusion and overlap kernels, both raw layouts, resume, determinism, bad inputs, real data.

The raw datasets here are rendered analytically (a camera moving inside a box room, 60x80 pixels), so every
number has an exact expectation. The real-data test reads ../shared/data/sun3d-office and skips without it.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from fsi2p import cli
from fsi2p.data import fusion
from fsi2p.data.check import check, depth_residuals, projection_depth_error, rotation_error_deg
from fsi2p.data.io import load_metadata, read_depth
from fsi2p.data.prepare import prepare
from fsi2p.data.raw import auto_rgbd_splits, parse_splits
from fsi2p.geometry.se3 import inverse, make_transform, rodrigues

H, W = 60, 80
K_TOY = np.array([[80.0, 0.0, 39.5], [0.0, 80.0, 29.5], [0.0, 0.0, 1.0]])
ROOM_LO, ROOM_HI = np.array([-1.5, -1.0, -0.5]), np.array([1.5, 1.0, 2.5])
SUN3D = Path(__file__).resolve().parents[2] / "shared" / "data" / "sun3d-office"
KEYS = ["scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image"]


# ---------------------------------------------------------------------------------------------------------------
# A procedural raw dataset


def render(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) metres and colour (H, W, 3) uint8 of the inside of the box room seen from camera->world pose."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([(u - K_TOY[0, 2]) / K_TOY[0, 0], (v - K_TOY[1, 2]) / K_TOY[1, 1], np.ones_like(u)], -1)
    R, c = pose[:3, :3], pose[:3, 3]
    dw = rays @ R.T
    with np.errstate(divide="ignore"):
        t_axes = np.where(dw > 0, (ROOM_HI - c) / dw, (ROOM_LO - c) / dw)
    t = t_axes.min(axis=-1)  # inside a box the nearest wall along the ray is the hit; rays have z = 1, so z = t
    hit = c + dw * t[..., None]
    checker = (np.floor(hit * 3).astype(int).sum(-1) % 2).astype(np.uint8)
    color = np.stack([60 + 120 * checker, (hit[..., 1] * 50 + 100).clip(0, 255), (hit[..., 2] * 40 + 80).clip(0, 255)],
                     -1).astype(np.uint8)
    return t.astype(np.float32), color


def trajectory(n: int, seed: int, yaw_step: float = 0.08) -> list[np.ndarray]:
    """Camera->world poses: slow drift and a steady yaw, so far-apart fragments overlap less."""
    start = np.array([0.1 * seed - 0.2, 0.05 * seed, 0.0])
    return [make_transform(rodrigues([0.0, 1.0, 0.0], yaw_step * k - 0.3) @ rodrigues([1.0, 0.0, 0.0], 0.02 * k),
                           start + np.array([0.02 * k, 0.005 * k, 0.015 * k])) for k in range(n)]


def write_depth_mm(path: Path, depth: np.ndarray) -> None:
    cv2.imwrite(str(path), np.round(depth * 1000).astype(np.uint16))


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def make_7scenes(root: Path, num_frames: int = 12, scene: str = "toyroom") -> Path:
    """raw/<scene>/seq-0{1,2,3}/frame-*.{color.png,depth.png,pose.txt}; seq 1,2 train, 3 test."""
    sd = root / scene
    for s in (1, 2, 3):
        seq = sd / f"seq-{s:02d}"
        seq.mkdir(parents=True)
        for k, pose in enumerate(trajectory(num_frames, s)):
            depth, color = render(pose)
            write_depth_mm(seq / f"frame-{k:06d}.depth.png", depth)
            write_rgb(seq / f"frame-{k:06d}.color.png", color)
            np.savetxt(seq / f"frame-{k:06d}.pose.txt", pose)
    (sd / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
    (sd / "TestSplit.txt").write_text("sequence3\n")
    np.savetxt(sd / "camera-intrinsics.txt", K_TOY)
    return root


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (w, x, y, z) (Shepperd; fine for the toy poses, whose trace is > 0)."""
    w = np.sqrt(max(1e-12, 1.0 + np.trace(R))) / 2.0
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def make_rgbdv2(root: Path, num_scenes: int = 3, num_frames: int = 12) -> Path:
    """raw/imgs/scene_XX/NNNNN-{color,depth}.png, raw/pc/XX.pose, raw/camera-intrinsics.txt."""
    (root / "pc").mkdir(parents=True)
    for n in range(1, num_scenes + 1):
        sd = root / "imgs" / f"scene_{n:02d}"
        sd.mkdir(parents=True)
        lines = []
        for k, pose in enumerate(trajectory(num_frames, n)):
            depth, color = render(pose)
            write_depth_mm(sd / f"{k:05d}-depth.png", depth)
            write_rgb(sd / f"{k:05d}-color.png", color)
            q = matrix_to_quaternion(pose[:3, :3])
            lines.append(" ".join(f"{x:.9f}" for x in [*q, *pose[:3, 3]]))
        (root / "pc" / f"{n:02d}.pose").write_text("\n".join(lines) + "\n")
    np.savetxt(root / "camera-intrinsics.txt", K_TOY)
    return root


@pytest.fixture(scope="module")
def raw7(tmp_path_factory) -> Path:
    return make_7scenes(tmp_path_factory.mktemp("raw7"))


@pytest.fixture(scope="module")
def rawrgbd(tmp_path_factory) -> Path:
    return make_rgbdv2(tmp_path_factory.mktemp("rawrgbd"))


@pytest.fixture(scope="module")
def prepared7(raw7, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("out7")
    code = cli.main(["prepare", "--format", "7scenes", "--raw", str(raw7), "--out", str(out),
                     "--frames-per-fragment", "4"])
    assert code == 0
    return out


def run_cli(argv: list[str]) -> int:
    try:
        return cli.main(argv)
    except SystemExit as exc:  # argparse errors
        return int(exc.code)


def load_split(out: Path, split: str) -> list[dict]:
    with open(out / "metadata" / f"{split}.pkl", "rb") as f:
        return pickle.load(f)


# ---------------------------------------------------------------------------------------------------------------
# Kernels against their references


def test_voxel_downsample_matches_reference_and_is_batch_invariant():
    rng = np.random.default_rng(0)
    pts = (rng.normal(size=(3000, 3)) * [0.3, 0.2, 0.1] + [1.0, -2.0, 3.0]).astype(np.float32)
    fast = fusion.voxel_downsample_mean(pts, 0.05)
    ref = fusion.voxel_downsample_mean_reference(pts, 0.05)
    assert fast.shape == ref.shape and fast.dtype == np.float32
    np.testing.assert_allclose(fast, ref, atol=1e-6)
    acc = fusion.VoxelAccumulator(0.05)
    for chunk in np.array_split(pts, 11):  # 11 > 8 also exercises the intermediate merge
        acc.add(chunk)
    np.testing.assert_allclose(acc.result(), ref, atol=1e-6)
    # every mean lies inside its voxel, and one voxel per occupied cell
    assert len(np.unique(np.floor(ref / 0.05), axis=0)) == len(ref)


def test_fuse_fragment_puts_points_on_the_surfaces():
    poses = trajectory(4, 0)
    frames = [render(p)[0] for p in poses]
    cloud = fusion.fuse_fragment(frames, poses, K_TOY, poses[2], voxel_size=0.025)
    world = cloud.astype(np.float64) @ poses[2][:3, :3].T + poses[2][:3, 3]
    # distance to the nearest wall of the room: the voxel mean of points on a plane is on the plane
    wall = np.minimum(np.abs(world - ROOM_LO), np.abs(world - ROOM_HI)).min(axis=1)
    assert np.median(wall) < 1e-3 and np.quantile(wall, 0.95) < 0.01
    res, frac = depth_residuals(cloud, np.eye(4), K_TOY, frames[2])
    assert frac > 0.6 and np.median(np.abs(res)) < 0.005


def test_overlap_matches_reference_and_pruning_keeps_decisions():
    poses = trajectory(10, 1, yaw_step=0.15)
    depth0 = render(poses[0])[0]
    img = fusion.sample_image_points(depth0, K_TOY, stride=4)
    assert img.shape == (15 * 20, 3)
    for j in range(0, 10, 3):
        cloud = fusion.fuse_fragment([render(poses[j])[0]], [poses[j]], K_TOY, poses[j], 0.025)
        T = inverse(poses[0]) @ poses[j]
        tree = cKDTree(cloud.astype(np.float64))
        ov = fusion.image_cloud_overlap(img, T, tree)
        assert ov == pytest.approx(fusion.image_cloud_overlap_reference(img, T, cloud), abs=1e-12)
        for thr in (0.2, 0.5, 0.8):
            pruned = fusion.image_cloud_overlap(img, T, tree, prune_below=thr)
            assert (pruned >= thr) == (ov >= thr)
    # identical view -> 1; cloud moved far away -> 0
    cloud0 = fusion.fuse_fragment([depth0], [poses[0]], K_TOY, poses[0], 0.025)
    tree0 = cKDTree(cloud0.astype(np.float64))
    assert fusion.image_cloud_overlap(img, np.eye(4), tree0) == 1.0
    far = make_transform(np.eye(3), [0.0, 0.0, 10.0])
    assert fusion.image_cloud_overlap(img, far, tree0) == 0.0


def test_projection_depth_error_flags_wrong_conventions():
    pose = trajectory(1, 0)[0]
    depth = render(pose)[0]
    cloud = fusion.fuse_fragment([depth], [pose], K_TOY, pose, 0.01)
    T_other = inverse(pose) @ make_transform(rodrigues([0, 1, 0], 0.1), [0.05, 0.0, 0.02])  # some other frame
    cloud_w = cloud.astype(np.float64)
    # express the cloud in another frame and give the matching transform
    pts_other = (cloud_w - T_other[:3, 3]) @ T_other[:3, :3]  # = inverse(T_other) applied
    dz, frac = projection_depth_error(pts_other, T_other, K_TOY, depth)
    assert dz < 1e-3 and frac == pytest.approx(1.0, abs=0.02)
    dz_bad, frac_bad = projection_depth_error(pts_other, inverse(T_other), K_TOY, depth)  # inverted pose
    assert not (dz_bad < 0.05 and frac_bad > 0.9)
    dz_mm, _ = projection_depth_error(cloud * 1000, np.eye(4), K_TOY, depth)  # mm instead of m
    assert dz_mm > 100
    assert projection_depth_error(np.zeros((0, 3)), np.eye(4), K_TOY, depth)[1] == 0.0
    assert rotation_error_deg(np.eye(3), rodrigues([0, 0, 1], np.radians(0.01))) == pytest.approx(0.01, rel=1e-6)


# ---------------------------------------------------------------------------------------------------------------
# 7-Scenes layout


def test_prepare_7scenes_layout_keys_and_pairs(prepared7, raw7):
    out = prepared7
    data = out / "data"
    assert sorted(p.name for p in (out / "metadata").iterdir()) == ["fragments.json", "test.pkl", "train.pkl",
                                                                         "val.pkl"]
    np.testing.assert_allclose(np.loadtxt(data / "toyroom" / "camera-intrinsics.txt"), K_TOY)
    summary = json.loads((out / "prepare.json").read_text())
    assert summary["sequence_splits"] == {"toyroom/seq-01": "train", "toyroom/seq-02": "val", "toyroom/seq-03": "test"}
    assert summary["fragments"] == 9  # 3 sequences x 12 frames / 4
    for split in ("train", "val", "test"):
        entries = load_split(out, split)
        assert summary["counts"][split] == len(entries) > 0
        assert len(load_metadata(out / "metadata" / f"{split}.pkl")) == len(entries)  # the safe reader loads it
        seq = {"train": "seq-01", "val": "seq-02", "test": "seq-03"}[split]
        for e in entries:
            assert list(e) == KEYS
            assert e["scene_name"] == "toyroom" and isinstance(e["overlap"], float) and e["overlap"] >= 0.5
            T = e["cloud_to_image"]
            assert isinstance(T, np.ndarray) and T.shape == (4, 4) and T.dtype == np.float64
            # reference id parsing: scene/seq-XX/<name>_<NNN>
            parts = e["image_file"].split(".")[0].split("/")
            assert len(parts) == 3 and parts[:2] == ["toyroom", seq] and parts[2].startswith("color_")
            assert e["cloud_file"].split(".")[0].split("/")[2].startswith("cloud_")
            i = int(parts[2].split("_")[1])
            j = int(e["cloud_file"].split(".")[0].split("_")[-1])
            assert e["depth_file"] == f"toyroom/{seq}/depth_{i:03d}.png"
            # GT: reference frames are the middle of each 4-frame fragment (frame 4k + 2)
            poses = trajectory(12, int(seq[-1]))
            np.testing.assert_allclose(T, inverse(poses[4 * i + 2]) @ poses[4 * j + 2], atol=1e-6)
            cloud = np.load(data / e["cloud_file"])
            assert cloud.dtype == np.float32 and cloud.ndim == 2 and cloud.shape[1] == 3
            raw_depth = cv2.imread(str(data / e["depth_file"]), cv2.IMREAD_UNCHANGED)
            assert raw_depth.dtype == np.uint16 and raw_depth.shape == (H, W)
            img = cv2.imread(str(data / e["image_file"]), cv2.IMREAD_UNCHANGED)
            assert img.shape == (H, W, 3)
            dz, frac = projection_depth_error(cloud, T, K_TOY, read_depth(data / e["depth_file"]))
            assert dz < 0.01 and frac > 0.3  # pixel rounding on slanted walls at 80 px focal
        # the own fragment is always a pair, with the identity transform
        own = [e for e in entries
               if e["image_file"].replace("color", "cloud").replace(".png", ".npy") == e["cloud_file"]]
        assert len(own) == 3 and all(np.allclose(e["cloud_to_image"], np.eye(4), atol=1e-9) for e in own)
    colour = cv2.imread(str(data / "toyroom/seq-01/color_001.png"))
    np.testing.assert_array_equal(colour, cv2.imread(str(raw7 / "toyroom/seq-01/frame-000006.color.png")))


def test_prepare_keeps_exactly_the_pairs_above_threshold(prepared7):
    """Recompute every (image, fragment) overlap by brute force: the kept set is exactly those >= 0.5."""
    data = prepared7 / "data"
    kept = {(e["image_file"], e["cloud_file"]) for e in load_split(prepared7, "train")}
    poses = trajectory(12, 1)
    n_below = 0
    for i in range(3):
        img = fusion.sample_image_points(read_depth(data / f"toyroom/seq-01/depth_{i:03d}.png"), K_TOY, 4)
        for j in range(3):
            cloud = np.load(data / f"toyroom/seq-01/cloud_{j:03d}.npy")
            ov = fusion.image_cloud_overlap_reference(img, inverse(poses[4 * i + 2]) @ poses[4 * j + 2], cloud)
            key = (f"toyroom/seq-01/color_{i:03d}.png", f"toyroom/seq-01/cloud_{j:03d}.npy")
            assert (key in kept) == (ov >= 0.5), (key, ov)
            n_below += ov < 0.5
    assert n_below > 0  # the toy trajectory does produce pairs that are filtered out


def test_prepare_resume_and_determinism(raw7, prepared7, tmp_path, capsys):
    argv = ["prepare", "--format", "7scenes", "--raw", str(raw7), "--frames-per-fragment", "4"]
    before = {s: (prepared7 / "metadata" / f"{s}.pkl").read_bytes() for s in ("train", "val", "test")}
    clouds = {p: p.stat().st_mtime_ns for p in (prepared7 / "data").rglob("cloud_*.npy")}
    assert run_cli(argv + ["--out", str(prepared7)]) == 0
    assert json.loads((prepared7 / "prepare.json").read_text())["fragments_reused"] == 9
    assert {p: p.stat().st_mtime_ns for p in (prepared7 / "data").rglob("cloud_*.npy")} == clouds  # not rewritten
    for s, b in before.items():
        assert (prepared7 / "metadata" / f"{s}.pkl").read_bytes() == b
    # a fresh run elsewhere, with 2 workers, gives byte-identical metadata and clouds
    other = tmp_path / "other"
    assert run_cli(argv + ["--out", str(other), "--workers", "2"]) == 0
    for s, b in before.items():
        assert (other / "metadata" / f"{s}.pkl").read_bytes() == b
    for p in clouds:
        assert (other / p.relative_to(prepared7)).read_bytes() == p.read_bytes()
    # changed settings rebuild the fragments instead of reusing them
    assert run_cli(argv + ["--out", str(other), "--voxel-size", "0.03"]) == 0
    assert json.loads((other / "prepare.json").read_text())["fragments_reused"] == 0
    printed = capsys.readouterr().out
    assert "toyroom" in printed and "train" in printed and "total" in printed


def test_check_command_reports_small_errors(prepared7, tmp_path, capsys):
    report_path = tmp_path / "check.json"
    assert run_cli(["check", "--data", str(prepared7), "--split", "train", "--output", str(report_path)]) == 0
    report = json.loads(report_path.read_text())
    total = report["total"]
    assert total["pairs"] == len(load_split(prepared7, "train"))
    assert total["median_abs_dz"] < 0.005 and abs(total["median_dz"]) < 0.002
    assert total["suspect"] == 0
    if "median_rre_deg" in total:  # fsi2p.geometry.pnp present
        assert total["pnp_success"] == total["pairs"]
        assert total["median_rre_deg"] < 0.5 and total["median_rte_m"] < 0.02
    assert "total" in capsys.readouterr().out
    # 2D3D-MATR's 7-Scenes metadata names ({split}-full.pkl) load too
    (prepared7 / "metadata" / "test.pkl").rename(prepared7 / "metadata" / "test-full.pkl")
    try:
        rep = check(prepared7, split="test", max_pairs=2, pnp=False, output=tmp_path / "c2.json", verbose=False)
        assert rep["total"]["pairs"] == 2 and rep["metadata"].endswith("test-full.pkl")
    finally:
        (prepared7 / "metadata" / "test-full.pkl").rename(prepared7 / "metadata" / "test.pkl")


def test_scene_folder_as_raw_and_default_intrinsics_guard(raw7, tmp_path):
    out = tmp_path / "o"
    summary = prepare("7scenes", raw7 / "toyroom", out, frames_per_fragment=6, scenes=["toyroom"], verbose=False)
    assert summary["fragments"] == 6 and set(summary["per_scene"]) == {"toyroom"}
    # without camera-intrinsics.txt the 640x480 default does not fit 80x60 images
    scene = tmp_path / "noK" / "toyroom"
    scene.mkdir(parents=True)
    (scene / "seq-01").symlink_to(raw7 / "toyroom" / "seq-01", target_is_directory=True)
    with pytest.raises(Exception, match="camera-intrinsics.txt"):
        prepare("7scenes", scene, tmp_path / "o2", frames_per_fragment=4, verbose=False)


# ---------------------------------------------------------------------------------------------------------------
# RGB-D Scenes V2 layout


def test_prepare_rgbdv2_layout_and_splits(rawrgbd, tmp_path):
    out = tmp_path / "rgbd"
    assert run_cli(["prepare", "--format", "rgbdv2", "--raw", str(rawrgbd), "--out", str(out),
                    "--frames-per-fragment", "4"]) == 0
    summary = json.loads((out / "prepare.json").read_text())
    assert summary["sequence_splits"] == {"rgbd-scenes-v2-scene_01": "train", "rgbd-scenes-v2-scene_02": "val",
                                          "rgbd-scenes-v2-scene_03": "test"}
    assert summary["arguments"]["min_overlap"] == 0.3
    for split, n in (("train", 1), ("val", 2), ("test", 3)):
        entries = load_split(out, split)
        assert len(entries) == summary["counts"][split] > 0
        poses = trajectory(12, n)
        for e in entries:
            assert list(e) == KEYS and e["scene_name"] == f"rgbd-scenes-v2-scene_{n:02d}" and e["overlap"] >= 0.3
            assert e["image_file"].startswith(f"rgbd-scenes-v2-scene_{n:02d}/color_")
            i = int(Path(e["image_file"]).name.split(".")[0].split("_")[1])  # the reference's id parsing
            j = int(Path(e["cloud_file"]).name.split(".")[0].split("_")[1])
            np.testing.assert_allclose(e["cloud_to_image"], inverse(poses[4 * i + 2]) @ poses[4 * j + 2], atol=1e-6)
            cloud = np.load(out / "data" / e["cloud_file"])
            depth = read_depth(out / "data" / e["depth_file"])
            dz, _ = projection_depth_error(cloud, e["cloud_to_image"], K_TOY, depth)
            assert dz < 0.01
        np.testing.assert_allclose(np.loadtxt(out / "data" / f"rgbd-scenes-v2-scene_{n:02d}/camera-intrinsics.txt"),
                                   K_TOY)
    # --splits override; scenes left out of it are skipped
    out2 = tmp_path / "rgbd2"
    s2 = prepare("rgbdv2", rawrgbd, out2, frames_per_fragment=6, splits="train=1,2;test=3", verbose=False)
    assert s2["sequence_splits"] == {"rgbd-scenes-v2-scene_01": "train", "rgbd-scenes-v2-scene_02": "train",
                                     "rgbd-scenes-v2-scene_03": "test"} and s2["counts"]["val"] == 0
    s3 = prepare("rgbdv2", rawrgbd, tmp_path / "rgbd3", frames_per_fragment=6, scenes=["2"], verbose=False)
    assert list(s3["sequence_splits"].items()) == [("rgbd-scenes-v2-scene_02", "val")]  # split from all 3 scenes


def test_split_rules():
    std, rule = auto_rgbd_splits(list(range(1, 15)))
    assert [n for n in std if std[n] == "val"] == [9, 10] and [n for n in std if std[n] == "test"] == [11, 12, 13, 14]
    assert "paper" in rule
    few, _ = auto_rgbd_splits([1, 2, 3, 4, 5])
    assert list(few.values()) == ["train", "train", "train", "val", "test"]
    assert parse_splits("train=1-3,5;val=4;test=6-7") == {1: "train", 2: "train", 3: "train", 5: "train", 4: "val",
                                                          6: "test", 7: "test"}


# ---------------------------------------------------------------------------------------------------------------
# Bad inputs: exit 2, one line on stderr starting with "error:", no metadata/


def _corrupt_depth(raw: Path) -> None:
    (raw / "toyroom/seq-02/frame-000003.depth.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")


def _nan_pose(raw: Path) -> None:
    (raw / "toyroom/seq-01/frame-000005.pose.txt").write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")


def _nonrigid_pose(raw: Path) -> None:
    np.savetxt(raw / "toyroom/seq-03/frame-000001.pose.txt", np.diag([2.0, 1.0, 1.0, 1.0]))


def _size_mismatch(raw: Path) -> None:
    cv2.imwrite(str(raw / "toyroom/seq-01/frame-000007.depth.png"), np.full((30, 40), 1000, np.uint16))


def _rgbd_nan_line(raw: Path) -> None:
    p = raw / "pc" / "02.pose"
    lines = p.read_text().splitlines()
    lines[4] = "nan 0 0 0 0 0 0"
    p.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("case", ["missing_raw", "no_scenes", "unreadable_png", "nan_pose", "nonrigid_pose",
                                  "size_mismatch", "wrong_format", "rgbd_nan_pose", "rgbd_no_imgs"])
def test_bad_inputs_exit_2_with_one_line(case, raw7, rawrgbd, tmp_path, capsys):
    import shutil

    fmt = "rgbdv2" if case.startswith("rgbd") else "7scenes"
    raw = tmp_path / "raw"
    if case == "no_scenes":
        raw.mkdir()
        (raw / "empty-folder").mkdir()
    elif case == "rgbd_no_imgs":
        raw.mkdir()
    elif case != "missing_raw":
        shutil.copytree(rawrgbd if fmt == "rgbdv2" else raw7, raw)
        {"unreadable_png": _corrupt_depth, "nan_pose": _nan_pose, "nonrigid_pose": _nonrigid_pose,
         "size_mismatch": _size_mismatch, "wrong_format": lambda r: None, "rgbd_nan_pose": _rgbd_nan_line}[case](raw)
    out = tmp_path / "out"
    argv = ["prepare", "--format", "kitti" if case == "wrong_format" else fmt, "--raw", str(raw), "--out", str(out),
            "--frames-per-fragment", "4"]
    capsys.readouterr()
    assert run_cli(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1, err
    assert not (out / "metadata").exists() and not (out / "prepare.json").exists()


# ---------------------------------------------------------------------------------------------------------------
# Real data


def test_sun3d_office_gt_passes_projection_check(tmp_path):
    if not (SUN3D / "seq-02").is_dir():
        pytest.skip(f"real RGB-D sample data not found at {SUN3D} (see shared/data/README.md)")
    # 20 frames of each sequence, linked (never copied), keeps the test a few seconds long
    scene = tmp_path / "raw" / "sun3d-office"
    scene.mkdir(parents=True)
    (scene / "camera-intrinsics.txt").symlink_to(SUN3D / "camera-intrinsics.txt")
    for seq in ("seq-01", "seq-02"):
        (scene / seq).mkdir()
        for f in sorted((SUN3D / seq).glob("frame-*.depth.png"))[:20]:
            stem = f.name[: -len(".depth.png")]
            for suffix in (".depth.png", ".color.png", ".pose.txt"):
                (scene / seq / f"{stem}{suffix}").symlink_to(SUN3D / seq / f"{stem}{suffix}")
    out = tmp_path / "out"
    summary = prepare("7scenes", scene, out, frames_per_fragment=10, verbose=False)
    assert summary["fragments"] == 4 and summary["sequence_splits"] == {"sun3d-office/seq-01": "train",
                                                                         "sun3d-office/seq-02": "val"}
    K = np.loadtxt(out / "data/sun3d-office/camera-intrinsics.txt")
    assert K[0, 0] == pytest.approx(570.342205)
    for split in ("train", "val"):
        entries = load_split(out, split)
        assert len(entries) == 4  # 2 images x 2 fragments, all overlapping
        for e in entries:
            cloud = np.load(out / "data" / e["cloud_file"])
            assert 30_000 < len(cloud) < 200_000
            depth = read_depth(out / "data" / e["depth_file"])
            res, frac = depth_residuals(cloud, e["cloud_to_image"], K, depth)
            # no bias, and |dz| at Kinect noise + pose-noise level (far range: seq-01 is 2.4-3.9 m away)
            assert abs(np.median(res)) < 0.015 and np.median(np.abs(res)) < 0.07 and frac > 0.8, (e, frac)
            # an inverted pose is caught
            dz_bad, frac_bad = projection_depth_error(cloud, inverse(e["cloud_to_image"]), K, depth)
            if not np.allclose(e["cloud_to_image"], np.eye(4), atol=1e-3):
                assert not (dz_bad < np.median(np.abs(res)) and frac_bad >= frac)
    rep = check(out, split="val", pnp=True, output=tmp_path / "check.json", verbose=False)
    assert rep["total"]["median_abs_dz"] < 0.05
    if "median_rre_deg" in rep["total"]:
        assert rep["total"]["median_rre_deg"] < 0.5 and rep["total"]["median_rte_m"] < 0.03


# ---------------------------------------------------------------------------------------------------------------
# Round trip with the synthetic renderer (fsi2p synth -> fsi2p prepare -> projection check)


def _synth():
    try:
        from fsi2p.data import synth
    except ImportError:
        pytest.skip("fsi2p.data.synth is not available")
    if not hasattr(synth, "generate"):
        pytest.skip("fsi2p.data.synth has no generate()")
    return synth


def _median_dz(out: Path, split: str) -> list[float]:
    vals = []
    for e in load_split(out, split):
        K = np.loadtxt(out / "data" / e["scene_name"] / "camera-intrinsics.txt")
        dz, _ = projection_depth_error(np.load(out / "data" / e["cloud_file"]), e["cloud_to_image"], K,
                                       read_depth(out / "data" / e["depth_file"]))
        vals.append(dz)
    return vals


def test_synth_round_trip_7scenes(tmp_path):
    synth = _synth()
    raw = tmp_path / "raw"
    synth.generate(raw, fmt="7scenes", scenes=2, frames=16, seed=11, height=60, width=80, progress=False,
                   splits={"train": [0], "val": [1]})
    summary = prepare("7scenes", raw, tmp_path / "out", frames_per_fragment=4, verbose=False)
    # ValSplit.txt is honoured, and then no training sequence is moved to validation
    assert summary["sequence_splits"] == {"synth_00/seq-01": "train", "synth_00/seq-02": "train",
                                          "synth_01/seq-01": "val", "synth_01/seq-02": "val"}
    for split in ("train", "val"):
        dz = _median_dz(tmp_path / "out", split)
        assert len(dz) > 0 and np.median(dz) < 0.02 and max(dz) < 0.05


def test_synth_round_trip_rgbdv2(tmp_path):
    synth = _synth()
    raw = tmp_path / "raw"
    synth.generate(raw, fmt="rgbdv2", scenes=3, frames=8, seed=12, height=60, width=80, progress=False,
                   splits={"train": [0, 1], "test": [2]})
    summary = prepare("rgbdv2", raw, tmp_path / "out", frames_per_fragment=4, verbose=False)
    assert summary["sequence_splits"] == {"rgbd-scenes-v2-scene_01": "train", "rgbd-scenes-v2-scene_02": "train",
                                          "rgbd-scenes-v2-scene_03": "test"}  # from synth.json
    for split in ("train", "test"):
        dz = _median_dz(tmp_path / "out", split)
        assert len(dz) > 0 and np.median(dz) < 0.02 and max(dz) < 0.05


def test_prepared_data_loads_in_pair_dataset(prepared7):
    try:
        from fsi2p.data.dataset import PairDataset
    except ImportError:
        pytest.skip("fsi2p.data.dataset is not available")
    ds = PairDataset(prepared7, "test")
    assert len(ds) == len(load_split(prepared7, "test"))
    pair = ds[0]
    assert pair.image.shape == (H, W, 3) and pair.cloud.shape[1] == 3
    np.testing.assert_allclose(pair.K, K_TOY)
    assert pair.image_id.startswith("03-") and pair.corr_indices is not None and len(pair.corr_indices) > 50

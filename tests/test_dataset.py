"""GT correspondences and PairDataset on a tiny prepared layout built here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fsi2p.data.collate import CollateConfig, collate
from fsi2p.data.correspondences import gt_correspondences, gt_correspondences_ref
from fsi2p.data.dataset import PairDataset, augment_pair, color_jitter, parse_frame_id
from fsi2p.data.io import save_npy, save_pickle, write_depth, write_image
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import back_project, project, scale_intrinsics
from fsi2p.geometry.se3 import apply, inverse, make_transform, rodrigues, rotation_angle_deg

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])


def pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_transform(rodrigues(rng.normal(size=3), rng.uniform(0.2, 1.0)), rng.uniform(-1, 1, 3))


def plane_scene(seed: int = 0, depth_value: float = 2.0, spacing: float = 0.01):
    """Fronto-parallel plane at z = depth_value seen by K; cloud = the plane on a 1 cm grid, in a random frame."""
    depth = np.full((H, W), depth_value, dtype=np.float32)
    half_w, half_h = 0.6 * W / 60.0 * depth_value, 0.6 * H / 60.0 * depth_value
    gx, gy = np.meshgrid(np.arange(-half_w, half_w, spacing), np.arange(-half_h, half_h, spacing))
    cam = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, depth_value)], axis=1)
    T = pose(seed)
    cloud = apply(inverse(T), cam).astype(np.float32)
    return depth, cloud, T


def test_gt_correspondences_plane_exact_and_wrong_pose() -> None:
    depth, cloud, T = plane_scene()
    pixels, idx = gt_correspondences(depth, cloud, K, T)
    assert pixels.dtype == np.int64 and idx.dtype == np.int64 and pixels.shape == (len(idx), 2)
    # a 1 cm cloud grid under 3.3 cm pixels: nearly every pixel finds its mutual nearest point
    assert len(idx) > 0.9 * H * W
    assert len(np.unique(idx)) == len(idx) and len(np.unique(pixels[:, 1] * W + pixels[:, 0])) == len(idx)
    cam = apply(T, cloud.astype(np.float64))[idx]
    img_pts, _ = back_project(depth, K)
    d3 = np.linalg.norm(img_pts[pixels[:, 1], pixels[:, 0]] - cam, axis=1)
    assert d3.max() < 0.0375
    d2 = np.linalg.norm(pixels - np.trunc(project(cam, K)), axis=1)
    assert d2.max() < 8.0
    # pixel (u, v) really is (column, row): the exact projection is within a pixel of it
    assert np.abs(project(cam, K) - pixels).max() < 1.0
    np.testing.assert_array_equal(np.argsort(pixels[:, 1] * W + pixels[:, 0], kind="stable"), np.arange(len(idx)))

    wrong = make_transform(np.eye(3), [0.1, 0.0, 0.1]) @ T  # 10 cm off along x and z
    assert len(gt_correspondences(depth, cloud, K, wrong)[1]) < 0.01 * len(idx)
    # a pose that slides the plane along itself still pairs pixels with points, but with the wrong points
    slid = make_transform(np.eye(3), [0.3, 0.0, 0.0]) @ T
    pix_s, idx_s = gt_correspondences(depth, cloud, K, slid)
    true_pairs = set(zip(pixels[:, 1] * W + pixels[:, 0], idx))
    assert sum((p, i) in true_pairs for p, i in zip(pix_s[:, 1] * W + pix_s[:, 0], idx_s)) < 0.01 * len(idx)
    far = np.full((H, W), 7.0, np.float32)  # beyond depth_limit: no valid pixel
    assert len(gt_correspondences(far, cloud, K, T)[1]) == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gt_correspondences_match_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    h, w = 12, 16
    k = np.array([[60.0, 0, 7.5], [0, 60.0, 5.5], [0, 0, 1]])
    depth = rng.uniform(0.5, 3.0, (h, w)).astype(np.float32)
    depth[rng.random((h, w)) < 0.2] = 0.0
    cam, valid = back_project(depth, k)
    pts = cam[valid] + rng.normal(0, 0.01, (int(valid.sum()), 3))
    pts = np.concatenate([pts, rng.uniform(-1, 3, (60, 3))])
    T = pose(seed + 10)
    cloud = apply(inverse(T), pts).astype(np.float32)
    fast = gt_correspondences(depth, cloud, k, T, r2d=1.0, r3d=0.03)
    ref = gt_correspondences_ref(depth, cloud, k, T, r2d=1.0, r3d=0.03)
    loose = gt_correspondences_ref(depth, cloud, k, T, r2d=1e9, r3d=0.03)
    assert 20 < len(ref[1]) < len(loose[1])  # both tests bind: the 3D one and (1 px ~ 1-5 cm here) the 2D one
    assert len(gt_correspondences_ref(depth, cloud, k, T, r2d=1e9, r3d=1.0)[1]) > len(loose[1])
    np.testing.assert_array_equal(fast[0], ref[0])
    np.testing.assert_array_equal(fast[1], ref[1])


def test_parse_frame_id() -> None:
    assert parse_frame_id("chess/seq-03/color_019.png") == "03-019"
    assert parse_frame_id("chess/seq-03/cloud_019.npy") == "03-019"
    assert parse_frame_id("rgbd-scenes-v2-scene_01/image_00123.png") == "00123"
    assert parse_frame_id("x/y/frame.png") == "frame"


def build_layout(root: Path, full_suffix: bool = False) -> list[dict]:
    """Two pairs of one scene: a tilted plane seen from two poses; metadata/train.pkl (or train-full.pkl)."""
    scene = root / "data" / "chess"
    (scene / "seq-01").mkdir(parents=True)
    np.savetxt(scene / "camera-intrinsics.txt", K)
    rng = np.random.default_rng(0)
    entries = []
    for n in range(2):
        v, u = np.mgrid[0:H, 0:W]
        depth = (1.5 + 0.01 * u + 0.005 * v + 0.2 * n).astype(np.float32)
        depth[:4, :4] = 0.0  # a hole
        write_depth(scene / "seq-01" / f"depth_{n:03d}.png", depth)
        write_image(scene / "seq-01" / f"color_{n:03d}.png", rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        cam, valid = back_project(np.round(depth * 1000) / 1000, K)
        T = pose(n)
        save_npy(scene / "seq-01" / f"cloud_{n:03d}.npy", apply(inverse(T), cam[valid]).astype(np.float32))
        entries.append({"scene_name": "chess", "image_file": f"chess/seq-01/color_{n:03d}.png",
                        "depth_file": f"chess/seq-01/depth_{n:03d}.png", "cloud_file": f"chess/seq-01/cloud_{n:03d}.npy",
                        "overlap": 0.8 - 0.5 * n, "cloud_to_image": T})
    save_pickle(root / "metadata" / ("train-full.pkl" if full_suffix else "train.pkl"), entries)
    return entries


def test_dataset_reads_pairs(tmp_path: Path) -> None:
    entries = build_layout(tmp_path)
    ds = PairDataset(tmp_path, "train")
    assert len(ds) == 2
    pair = ds[1]
    assert pair.image.shape == (H, W, 3) and pair.image.dtype == np.uint8
    assert pair.depth.shape == (H, W) and pair.depth.dtype == np.float32
    assert pair.depth[0, 0] == 0.0 and abs(pair.depth[10, 20] - (1.5 + 0.2 + 0.01 * 20 + 0.005 * 10)) < 1e-3  # metres
    np.testing.assert_allclose(pair.K, K)
    np.testing.assert_allclose(pair.transform, entries[1]["cloud_to_image"])
    assert pair.scene == "chess" and pair.image_id == "01-001" and pair.cloud_id == "01-001"
    assert pair.overlap == pytest.approx(0.3) and pair.meta["files"]["cloud_file"].endswith("cloud_001.npy")
    assert len(pair.corr_indices) > 0.9 * (H * W - 16)  # the cloud is the back-projected depth itself
    cam = apply(pair.transform, pair.cloud.astype(np.float64))[pair.corr_indices]
    assert np.linalg.norm(project(cam, pair.K) - pair.corr_pixels, axis=1).max() < 1.0

    assert len(PairDataset(tmp_path, "train", overlap_threshold=0.5)) == 1
    sub = PairDataset(tmp_path, "train", max_points=500)[0]
    assert len(sub.cloud) == 500 and sub.corr_indices.max() < 500
    batch = collate([pair], CollateConfig(neighbor_limits=[30, 30, 30, 30]))
    assert batch.image.shape == (1, 1, H, W) and batch.depth.shape == (1, H, W)
    assert batch.corr_indices.shape[0] == batch.corr_pixels.shape[0] > 0


def test_dataset_resize_scales_intrinsics(tmp_path: Path) -> None:
    build_layout(tmp_path)
    pair = PairDataset(tmp_path, "train", image_size=(24, 32))[0]
    assert pair.image.shape == (24, 32, 3) and pair.depth.shape == (24, 32)
    np.testing.assert_allclose(pair.K, scale_intrinsics(K, 0.5, 0.5))
    assert pair.K[0, 0] == 30.0 and pair.K[0, 2] == pytest.approx(15.5)
    # correspondences live on the resized grid and project onto their pixels with the scaled K
    assert len(pair.corr_indices) > 0.8 * 24 * 32 and pair.corr_pixels[:, 0].max() < 32
    cam = apply(pair.transform, pair.cloud.astype(np.float64))[pair.corr_indices]
    assert np.linalg.norm(project(cam, pair.K) - pair.corr_pixels, axis=1).max() < 1.0


def test_augmentation_keeps_projection_and_is_deterministic(tmp_path: Path) -> None:
    build_layout(tmp_path)
    plain = PairDataset(tmp_path, "train")[0]
    ds = PairDataset(tmp_path, "train", augment=True, seed=3)
    aug = ds[0]
    moved = np.linalg.norm(aug.cloud - plain.cloud, axis=1)
    assert np.median(moved) > 0.005  # the cloud really moved (not just jitter)
    # with the updated T the camera sees the same points, up to the uncompensated ±2.5 mm jitter
    before = apply(plain.transform, plain.cloud.astype(np.float64))
    after = apply(aug.transform, aug.cloud.astype(np.float64))
    err = np.linalg.norm(after - before, axis=1)  # the jitter is a cube of half-width 2.5 mm, rotated
    assert err.max() <= 0.0025 * np.sqrt(3) + 1e-5 and err.mean() > 0.001
    assert len(aug.corr_indices) > 0.8 * len(plain.corr_indices)

    again = PairDataset(tmp_path, "train", augment=True, seed=3)[0]
    np.testing.assert_array_equal(again.cloud, aug.cloud)
    np.testing.assert_array_equal(again.transform, aug.transform)
    np.testing.assert_array_equal(again.corr_indices, aug.corr_indices)
    assert not np.array_equal(ds[1].cloud[:10], PairDataset(tmp_path, "train", augment=True, seed=4)[1].cloud[:10])
    ds.set_epoch(1)
    assert not np.allclose(ds[0].cloud, aug.cloud)
    ds.set_epoch(0)
    np.testing.assert_array_equal(ds[0].cloud, aug.cloud)
    # the subset is part of the same stream
    a = PairDataset(tmp_path, "train", max_points=300, augment=True, seed=9)[1]
    b = PairDataset(tmp_path, "train", max_points=300, augment=True, seed=9)[1]
    np.testing.assert_array_equal(a.cloud, b.cloud)


def test_color_jitter_changes_colour_not_geometry(tmp_path: Path) -> None:
    import cv2
    red = np.zeros((H, W, 3), dtype=np.uint8)
    red[..., 0] = 200
    # strength 0 is the identity (up to the HSV round trip's rounding)
    assert np.abs(color_jitter(red, 0.0, np.random.default_rng(0)).astype(int) - red).max() <= 1
    hues = []
    for seed in range(20):
        out = color_jitter(red, 1.0, np.random.default_rng(seed))
        assert out.shape == red.shape and out.dtype == np.uint8
        hues.append(float(cv2.cvtColor(out[:1, :1], cv2.COLOR_RGB2HSV_FULL)[0, 0, 0]) * 360.0 / 256.0)
    assert np.ptp(hues) > 180.0  # strength 1: hues spread over the circle
    assert max(min(h, 360.0 - h) for h in hues) > 90.0
    # a grey image stays grey (saturation is scaled, not added)
    grey = np.random.default_rng(1).integers(0, 255, (H, W, 1), dtype=np.uint8).repeat(3, axis=2)
    g = color_jitter(grey, 1.0, np.random.default_rng(2)).astype(int)
    assert np.abs(g[..., 0] - g[..., 1]).max() <= 1 and np.abs(g[..., 0] - g[..., 2]).max() <= 1
    # through the dataset: only the image changes; the cloud, pose and GT are the run's without it
    build_layout(tmp_path)
    plain = PairDataset(tmp_path, "train", augment=True, seed=3, image_size=(H, W))[0]
    jit = PairDataset(tmp_path, "train", augment=True, seed=3, image_size=(H, W), color=0.5)[0]
    np.testing.assert_array_equal(jit.cloud, plain.cloud)
    np.testing.assert_array_equal(jit.transform, plain.transform)
    np.testing.assert_array_equal(jit.corr_indices, plain.corr_indices)
    assert jit.image.shape == plain.image.shape and np.abs(jit.image.astype(int) - plain.image).mean() > 1.0
    off = PairDataset(tmp_path, "train", augment=False, seed=3, image_size=(H, W), color=0.5)[0]
    np.testing.assert_array_equal(off.image, PairDataset(tmp_path, "train", seed=3, image_size=(H, W))[0].image)
    with pytest.raises(FsI2PError, match="color"):
        PairDataset(tmp_path, "train", color=1.5)


def test_augment_pair_formula() -> None:
    rng = np.random.default_rng(1)
    cloud = rng.random((200, 3)).astype(np.float32)
    T = pose(5)
    new, T2 = augment_pair(cloud, T, np.random.default_rng(2))
    # the centroid moves only by the translation part (and jitter): the rotation is about the centroid
    assert np.linalg.norm(new.mean(0) - cloud.mean(0)) < 0.5
    err = np.linalg.norm(apply(T2, new.astype(np.float64)) - apply(T, cloud.astype(np.float64)), axis=1)
    assert err.max() <= 0.0025 * np.sqrt(3) + 1e-6 and err.mean() > 0.001
    assert not np.allclose(T2, T)
    # recover A' = T2^-1 T: a small rotation (<= 10.39 deg) about the centroid; the rest is uniform ±2.5 mm jitter
    A_c = inverse(T2) @ T
    assert rotation_angle_deg(A_c[:3, :3]) <= 10.4
    jitter = new - apply(A_c, cloud.astype(np.float64))
    assert np.abs(jitter).max() <= 0.0025 + 1e-6
    assert abs(jitter.std() - 0.005 / np.sqrt(12)) < 0.0002


def test_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(FsI2PError, match="not found"):
        PairDataset(tmp_path / "missing", "train")
    (tmp_path / "data").mkdir()
    with pytest.raises(FsI2PError, match="no metadata"):
        PairDataset(tmp_path, "train")
    root = tmp_path / "r"
    build_layout(root, full_suffix=True)
    assert len(PairDataset(root, "train")) == 2  # the 7-Scenes "-full" name is found
    with pytest.raises(FsI2PError, match="splits found: train"):
        PairDataset(root, "test")
    save_pickle(root / "metadata" / "val.pkl", [{"scene_name": "chess"}])
    with pytest.raises(FsI2PError, match="lacks image_file"):
        PairDataset(root, "val")

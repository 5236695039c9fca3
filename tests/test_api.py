"""The user-facing API (``fsi2p.api.Registrator``), ``fsi2p register`` and the PNG figures (``fsi2p.viz``).

A tiny random-weight checkpoint of the toy model (tests/toy.py) is written once per module; its matching thresholds
are opened up so random features still give correspondences. A stand-in model that returns the exact projections of
the cloud under the GT pose checks the geometry end to end (resize, K scaling, pixel mapping back, PnP).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from fsi2p import cli
from fsi2p.api import (Registrator, RegistrationResult, cloud_scale_warning, map_pixels_back, model_image_size,
                       subsample_indices)
from fsi2p.config import Config, DataConfig, EvalConfig
from fsi2p.data.collate import calibrate_neighbor_limits
from fsi2p.data.io import save_npy, write_depth, write_image
from fsi2p.engine.checkpoint import save_weights
from fsi2p.geometry.camera import project, scale_intrinsics
from fsi2p.geometry.metrics import relative_rotation_error, relative_translation_error
from fsi2p.geometry.se3 import apply, is_rigid
from fsi2p.models.model import build_model
from fsi2p.viz import draw_matches, draw_overlay, match_quality, splat_depth, splat_depth_ref
from toy import toy_model_config, toy_pair

IMAGE_SIZE = (96, 128)
VOXEL = 0.05


def toy_config(*, grayscale: bool = True, limits: bool = True, test_max_points: int | None = None,
               min_inliers: int = 0) -> Config:
    """Config of the toy model: 96x128 images, 5 cm voxels, limits calibrated on the toy cloud, loose thresholds
    (a registration decision that accepts any pose PnP finds with ``min_inliers``)."""
    model = toy_model_config()
    model.matching.coarse_threshold = 4.0  # feature distance <= 4: every mutual pair (random weights)
    model.matching.fine_threshold = -1.0
    model.backbone.image_in_channels = 1 if grayscale else 3
    lim = calibrate_neighbor_limits([toy_pair().cloud], voxel_size=VOXEL) if limits else None
    data = DataConfig(image_size=IMAGE_SIZE, voxel_size=VOXEL, neighbor_limits=lim, grayscale=grayscale,
                      test_max_points=test_max_points)
    rule = EvalConfig(min_inliers=min_inliers, min_inlier_ratio=0.0, min_match_score=-1.0, min_depth_agreement=0.0,
                      min_inliers_without_depth=min_inliers)
    return Config(name="toy", data=data, model=model, eval=rule)


def make_checkpoint(path: Path, **kwargs) -> Path:
    """Random-weight toy checkpoint (seeded) at ``path`` (a .safetensors file)."""
    cfg = toy_config(**kwargs)
    torch.manual_seed(0)
    return save_weights(path, build_model(cfg.model), cfg)


def write_inputs(folder: Path, pair, *, scale: int = 1) -> dict[str, Path]:
    """image.png / depth.png / cloud.npy / K.txt / T.txt of ``pair`` (image and depth enlarged ``scale`` x)."""
    folder.mkdir(parents=True, exist_ok=True)
    image = np.repeat(np.repeat(pair.image, scale, 0), scale, 1)
    depth = np.repeat(np.repeat(pair.depth, scale, 0), scale, 1)
    files = {k: folder / n for k, n in (("image", "image.png"), ("depth", "depth.png"), ("cloud", "cloud.npy"),
                                          ("K", "K.txt"), ("T", "T.txt"))}
    write_image(files["image"], image)
    write_depth(files["depth"], depth)
    save_npy(files["cloud"], pair.cloud)
    np.savetxt(files["K"], scale_intrinsics(pair.K, scale, scale))
    np.savetxt(files["T"], pair.transform)
    return files


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "toy.safetensors")


@pytest.fixture(scope="module")
def reg(checkpoint) -> Registrator:
    return Registrator.from_checkpoint(checkpoint, device="cpu")


@pytest.fixture(scope="module")
def pair():
    return toy_pair()


def upsample(image: np.ndarray, k: int) -> np.ndarray:
    return np.repeat(np.repeat(image, k, 0), k, 1)


# --------------------------------------------------------------------------------------------------------------------
# Result fields


def test_result_fields_have_documented_shapes(reg, pair):
    res = reg(pair.image, pair.cloud, pair.K)
    assert isinstance(res, RegistrationResult)
    m = len(res.inliers)
    assert m > 4 and res.success
    assert res.transform.shape == (4, 4) and is_rigid(res.transform, atol=1e-6)
    assert res.pixels.shape == (m, 2) and res.points.shape == (m, 3) and res.scores.shape == (m,)
    assert res.inliers.dtype == bool and res.point_indices.shape == (m,)
    np.testing.assert_array_equal(res.points, pair.cloud[res.point_indices].astype(np.float64))
    assert res.num_inliers == int(res.inliers.sum()) and res.num_inliers >= 4
    assert res.score == pytest.approx(res.num_inliers / m)
    assert set(res.timings) == {"preprocess", "model", "pnp", "total"} and not res.refined
    assert all(v >= 0 for v in res.timings.values())
    assert res.timings["total"] >= res.timings["model"] + res.timings["pnp"]
    assert res.image_size == res.model_image_size == IMAGE_SIZE and res.num_points == len(pair.cloud)
    assert (res.pixels >= 0).all() and (res.pixels[:, 0] <= 127).all() and (res.pixels[:, 1] <= 95).all()
    np.testing.assert_allclose(res.camera_pose() @ res.transform, np.eye(4), atol=1e-9)
    d = json.loads(json.dumps(res.to_dict()))
    assert d["num_inliers"] == res.num_inliers and len(d["correspondences"]["pixels"]) == m
    # same inputs and seed -> same result; a grey (H, W) array is the same image to a grayscale model
    again = reg(pair.image[:, :, 0], pair.cloud.astype(np.float64), pair.K)
    np.testing.assert_array_equal(again.transform, res.transform)
    np.testing.assert_array_equal(again.pixels, res.pixels)


def test_pixels_map_back_to_the_input_resolution(reg, pair):
    """A 2x image (nearest-upsampled, so the area-resized model input is identical) with 2x K gives the same pose
    and pixels u = 2 u' + 0.5 (pixel-centre mapping)."""
    base = reg(pair.image, pair.cloud, pair.K)
    big = reg(upsample(pair.image, 2), pair.cloud, scale_intrinsics(pair.K, 2, 2), depth=None)
    assert big.image_size == (192, 256) and big.model_image_size == IMAGE_SIZE
    np.testing.assert_allclose(big.pixels, 2.0 * base.pixels + 0.5, atol=1e-9)
    np.testing.assert_array_equal(big.inliers, base.inliers)
    np.testing.assert_allclose(big.transform, base.transform, atol=1e-6)


def test_map_pixels_back_is_pixel_centre_exact():
    """A ray seen at p' in the resized image (K') is seen at map_pixels_back(p') in the original (K)."""
    rng = np.random.default_rng(3)
    K = np.array([[500.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
    for size, model in (((480, 640), (96, 128)), ((301, 403), (240, 320)), ((100, 90), (240, 320))):
        Km = scale_intrinsics(K, model[1] / size[1], model[0] / size[0])
        cam = np.column_stack([rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 3, 50)])
        np.testing.assert_allclose(map_pixels_back(project(cam, Km), model, size), project(cam, K), atol=1e-9)


def test_model_image_size_native_config_rounds_to_the_patch_grid():
    cfg = toy_config()
    assert model_image_size(cfg, 480, 640) == IMAGE_SIZE  # fixed size in the config
    cfg.data.image_size = None  # native: nearest multiple of lcm(8, 12, 6, 3) x lcm(8, 16, 8, 4) = 24 x 16
    assert model_image_size(cfg, 96, 128) == (96, 128)
    assert model_image_size(cfg, 100, 130) == (96, 128)
    assert model_image_size(cfg, 5, 5) == (24, 16)


def test_register_many_equals_repeated_calls(reg):
    pairs = [toy_pair(seed=0), toy_pair(seed=1)]
    pairs[0].depth = None  # a Pair's depth is used when present
    many = reg.register_many([pairs[0], {"image": pairs[1].image, "cloud": pairs[1].cloud, "K": pairs[1].K}],
                             seed=3)
    single = [reg(p.image, p.cloud, p.K, seed=3) for p in pairs]
    assert len(many) == 2
    for a, b in zip(many, single):
        np.testing.assert_array_equal(a.transform, b.transform)
        np.testing.assert_array_equal(a.pixels, b.pixels)
        np.testing.assert_array_equal(a.inliers, b.inliers)
    assert not np.array_equal(many[0].points, many[1].points)  # really two different pairs


def test_cloud_subsampling_is_seeded_and_deterministic(checkpoint, pair):
    small = Registrator.from_checkpoint(checkpoint, device="cpu", max_points=1000)
    a, b, c = (small(pair.image, pair.cloud, pair.K, seed=s) for s in (5, 5, 6))
    assert a.num_points == b.num_points == 1000
    np.testing.assert_array_equal(a.point_indices, b.point_indices)
    np.testing.assert_array_equal(a.transform, b.transform)
    np.testing.assert_array_equal(a.points, pair.cloud[a.point_indices].astype(np.float64))
    assert not np.array_equal(subsample_indices(len(pair.cloud), 1000, 5), subsample_indices(len(pair.cloud), 1000, 6))
    keep = subsample_indices(len(pair.cloud), 1000, 5)
    assert len(np.unique(keep)) == 1000 and (np.diff(keep) > 0).all()
    np.testing.assert_array_equal(subsample_indices(10, 1000, 5), np.arange(10))
    assert c.num_points == 1000


def test_checkpoint_max_points_is_used(tmp_path, pair):
    ck = make_checkpoint(tmp_path / "m.safetensors", test_max_points=500)
    res = Registrator.from_checkpoint(ck, device="cpu")(pair.image, pair.cloud, pair.K)
    assert res.num_points == 500


# --------------------------------------------------------------------------------------------------------------------
# Exact correspondences -> the pose


class ExactProjection(nn.Module):
    """Stand-in model: every stage-0 point with its exact projection under ``T`` through ``batch.K``."""

    def __init__(self, T: np.ndarray) -> None:
        super().__init__()
        self.T = torch.as_tensor(T, dtype=torch.float64)

    def forward(self, batch) -> dict[str, torch.Tensor]:
        pts = batch.points[0].double()
        cam = pts @ self.T[:3, :3].T + self.T[:3, 3]
        uv = (cam / cam[:, 2:]) @ batch.K.double().T
        n = len(pts)
        return {"corr_pixels": uv[:, :2], "corr_point_indices": torch.arange(n), "corr_scores": torch.ones(n)}


@pytest.mark.parametrize("scale", [1, 2])
def test_exact_correspondences_recover_the_pose(pair, scale):
    cfg = toy_config()
    reg = Registrator(ExactProjection(pair.transform), cfg, "cpu")
    K = scale_intrinsics(pair.K, scale, scale)
    res = reg(upsample(pair.image, scale), pair.cloud, K, depth=upsample(pair.depth, scale), pnp="opencv")
    assert res.success and res.num_inliers == len(pair.cloud) and res.score == 1.0
    assert relative_rotation_error(res.transform[:3, :3], pair.transform[:3, :3]) < 1e-3
    assert relative_translation_error(res.transform[:3, 3], pair.transform[:3, 3]) < 1e-4
    # the returned pixels are the projections in the INPUT image (float32 cloud -> ~1e-4 px)
    expected = project(apply(pair.transform, res.points), K)
    np.testing.assert_allclose(res.pixels, expected, atol=1e-3)
    # the same through solve_correspondences directly (what the API calls), at the model's resolution
    from fsi2p.engine.inference import solve_correspondences
    from fsi2p.records import Correspondences

    corr = Correspondences(project(apply(pair.transform, pair.cloud.astype(float)), pair.K),
                           pair.cloud.astype(float), np.ones(len(pair.cloud)))
    direct = solve_correspondences(corr, pair.K, pnp_backend="poselib", seed=0)
    assert relative_rotation_error(direct.transform[:3, :3], pair.transform[:3, :3]) < 1e-3


def test_with_depth_a_near_miss_is_refined_onto_the_depth_and_the_pnp_pose_is_kept(pair):
    """Matches exact under a pose 2 deg / 4 cm off the truth: PnP finds that near miss; with the image's depth the
    register path moves it onto the depth (``refine=True``, the default) and keeps the PnP pose beside it."""
    from fsi2p.geometry.metrics import registration_rmse
    from fsi2p.geometry.se3 import make_transform, rodrigues

    off = make_transform(rodrigues(np.array([0.3, 1.0, -0.2]), np.deg2rad(2.0)), np.array([0.04, -0.02, 0.0]))
    near = off @ pair.transform
    reg = Registrator(ExactProjection(near), toy_config(), "cpu")
    kept = reg(pair.image, pair.cloud, pair.K, depth=pair.depth, pnp="opencv", refine=False)
    res = reg(pair.image, pair.cloud, pair.K, depth=pair.depth, pnp="opencv")
    blind = reg(pair.image, pair.cloud, pair.K, pnp="opencv")
    for r in (kept, blind):
        assert not r.refined and r.pnp_transform is None and "refine" not in r.timings
        assert registration_rmse(r.transform, near, pair.cloud) < 1e-3
    assert res.refined and "refine" in res.timings and res.to_dict()["refined"] is True
    np.testing.assert_allclose(res.pnp_transform, kept.transform, atol=1e-9)
    before = registration_rmse(kept.transform, pair.transform, pair.cloud)
    after = registration_rmse(res.transform, pair.transform, pair.cloud)
    assert before > 0.03 and after < before / 3, (before, after)


# --------------------------------------------------------------------------------------------------------------------
# Scale heuristic


def test_scale_warning(reg, pair, capsys):
    assert cloud_scale_warning(pair.cloud, VOXEL, 2.5) is None
    mm = cloud_scale_warning(pair.cloud * 1000.0, VOXEL, 2.5)
    assert mm is not None and "extent" in mm and "metres" in mm
    rng = np.random.default_rng(0)
    sparse = cloud_scale_warning(rng.uniform(0, 5, (100, 3)), VOXEL, 2.5)  # ~1 m apart, r0 = 12.5 cm
    assert sparse is not None and "spacing" in sparse and "extent" not in sparse
    capsys.readouterr()
    res = reg(pair.image, pair.cloud * 1000.0, pair.K)  # mm: coarse voxels of 40 cm still leave nodes
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: ") and res.warnings == [err[0][len("warning: "):]]
    assert reg(pair.image, pair.cloud, pair.K).warnings == []
    wrong_k = reg(pair.image, pair.cloud, scale_intrinsics(pair.K, 2, 2))  # K of a 2x image
    assert len(wrong_k.warnings) == 1 and "principal point (127.5, 95.5)" in wrong_k.warnings[0]
    km = reg(pair.image, pair.cloud / 1000.0, pair.K)  # a cloud in kilometres: warned about, still registered
    assert len(km.warnings) == 1 and "extent 0.00" in km.warnings[0]


# --------------------------------------------------------------------------------------------------------------------
# CLI and figures


def test_cli_writes_pose_json_and_pngs(tmp_path, checkpoint, pair, capsys):
    files = write_inputs(tmp_path / "in", pair, scale=2)  # the PNGs must come back at the INPUT size (192x256)
    out = tmp_path / "out" / "reg"
    argv = ["register", "--image", str(files["image"]), "--cloud", str(files["cloud"]), "--intrinsics",
            str(files["K"]), "--depth", str(files["depth"]), "--checkpoint", str(checkpoint),
            "--gt-pose", str(files["T"]), "--out", str(out), "--device", "cpu", "--pnp", "opencv"]
    assert cli.main(argv) == 0
    stdout = capsys.readouterr().out
    assert "RRE" in stdout and "inliers:" in stdout and "timings:" in stdout
    assert sorted(p.name for p in out.iterdir()) == ["matches.png", "overlay.png", "pose.txt", "result.json"]
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]
    result = json.loads((out / "result.json").read_text())
    pose = np.loadtxt(out / "pose.txt")
    np.testing.assert_allclose(pose, np.array(result["transform"]), rtol=1e-8, atol=1e-9)
    assert result["gt"]["rre_deg"] == pytest.approx(
        relative_rotation_error(pose[:3, :3], pair.transform[:3, :3]), abs=1e-4)
    assert result["image_size"] == [192, 256] and result["model_image_size"] == list(IMAGE_SIZE)
    for name in ("matches.png", "overlay.png"):
        img = cv2.imread(str(out / name), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape == (192, 256, 3) and img.dtype == np.uint8
    # a second run into the same folder is refused without --overwrite; with it, it replaces our files only
    (out / "notes.txt").write_text("mine")
    assert cli.main(argv[:-4] + ["--device", "cpu", "--pnp", "poselib"]) == 2
    assert "not empty" in capsys.readouterr().err and json.loads((out / "result.json").read_text())["pnp"] == "opencv"
    assert cli.main(argv[:-4] + ["--device", "cpu", "--pnp", "poselib", "--overwrite"]) == 0
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "result.json").read_text())["pnp"] == "poselib"


def test_draw_matches_colours_by_reprojection_error(pair):
    pixels = np.array([[20.0, 30.0], [60.0, 40.0], [100.0, 80.0]])
    projected = pixels + np.array([[5.0, 0.0], [0.0, 70.0], [np.nan, np.nan]])
    np.testing.assert_array_equal(match_quality(pixels, projected, None), [True, False, False])
    np.testing.assert_array_equal(match_quality(pixels, None, np.array([False, True, True])), [False, True, True])
    img = draw_matches(pair.image, pixels, projected, None, radius=2)
    assert img.shape == pair.image.shape and img.dtype == np.uint8
    g, r, r2 = img[30, 20], img[40, 60], img[80, 100]  # dots (v, u): good (green), 70 px off and no GT (red)
    assert g[1] > 150 and g[0] < 100 and r[0] > 150 and r[1] < 100 and r2[0] > 150 and r2[1] < 100
    img2 = draw_matches(pair.image, pixels, None, np.array([False, True, True]), radius=2)
    assert img2[30, 20][0] > 150 and img2[40, 60][1] > 150


def test_splat_depth_matches_reference_on_random_inputs():
    rng = np.random.default_rng(1)
    K = np.array([[40.0, 0, 15.5], [0, 42.0, 11.5], [0, 0, 1]])
    for radius in (0, 1, 2):
        cloud = rng.uniform(-1, 1, (300, 3)) + [0, 0, 1.5]
        cloud[:10, 2] = -1.0  # behind the camera
        T = np.eye(4)
        T[:3, 3] = rng.normal(0, 0.1, 3)
        fast = splat_depth(cloud, T, K, 24, 32, radius)
        ref = splat_depth_ref(cloud, T, K, 24, 32, radius)
        np.testing.assert_array_equal(fast, ref)
        assert np.isfinite(fast).any() and not np.isfinite(fast).all()


def test_overlay_with_gt_pose_reproduces_the_depth_map(pair):
    """Projection self-check: the toy cloud seen through its GT pose lands on the depth map it came from."""
    z = splat_depth(pair.cloud, pair.transform, pair.K, *pair.depth.shape, radius=0)
    hit = np.isfinite(z)
    assert hit.mean() > 0.2
    assert np.median(np.abs(z[hit] - pair.depth[hit])) < 1e-3
    img = draw_overlay(pair.image, pair.cloud, pair.transform, pair.K)
    assert img.shape == pair.image.shape and img.dtype == np.uint8
    empty = draw_overlay(pair.image, pair.cloud, np.diag([1.0, 1.0, -1.0, 1.0]) @ pair.transform, pair.K)
    assert empty.shape == pair.image.shape  # nothing in front of the camera: only the label is drawn


def test_api_rejects_bad_arrays_with_one_line_errors(reg, pair):
    from fsi2p.errors import FsI2PError

    img, cloud, K = pair.image, pair.cloud, pair.K
    bad_cloud = cloud.copy()
    bad_cloud[0, 0] = np.nan
    cases = [
        (dict(image=img[:, :, :2]), r"image must be \(H, W\) grey or \(H, W, 3\) RGB"),
        (dict(image=img[:0]), r"image is empty"),
        (dict(image=img / 100.0), r"float image must hold values in \[0, 1\]"),
        (dict(K=K[:2]), r"K must be 3x3"),
        (dict(K=np.zeros((3, 3))), r"K is singular"),
        (dict(cloud=bad_cloud), r"cloud: 1 of 2944 points have NaN or inf"),
        (dict(cloud=cloud[:3]), r"cloud has 3 points; registration needs at least 16"),
        (dict(cloud=cloud[:, :2]), r"cloud must be an \(N, 3\) array"),
        (dict(depth=pair.depth[:50]), r"depth is 128x50 \(WxH\) but the image is 128x96"),
        (dict(depth=np.zeros_like(pair.depth)), r"depth has no valid pixel"),
        (dict(depth=np.stack([pair.depth] * 3, -1)), r"depth must be a single-channel"),
        (dict(pnp="ransac"), r"unknown PnP backend 'ransac'; choose one of opencv, poselib"),
    ]
    for change, pattern in cases:
        kwargs = dict(image=img, cloud=cloud, K=K, depth=None, pnp="poselib")
        kwargs.update(change)
        pnp = kwargs.pop("pnp")
        with pytest.raises(FsI2PError, match=pattern) as info:
            reg(**kwargs, pnp=pnp)
        assert "\n" not in str(info.value)
    with pytest.raises(FsI2PError, match="a pair must be a Pair, a dict or"):
        reg.register_many([img])
    with pytest.raises(FsI2PError, match="a pair dict lacks K"):
        reg.register_many([{"image": img, "cloud": cloud}])

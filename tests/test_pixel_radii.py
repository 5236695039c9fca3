"""Every pixel radius is given at the reference's 640-px width and scaled with the width the model runs at."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fsi2p.config import load_config
from fsi2p.data import dataset as dataset_module
from fsi2p.data.collate import CollateConfig, calibrate_neighbor_limits, collate
from fsi2p.engine.schedule import learning_rate
from fsi2p.geometry.camera import MIN_RADIUS_PX, pixel_scale, scaled_radius
from fsi2p.models import losses as losses_module
from fsi2p.models import model as model_module
from fsi2p.models.model import build_model
from toy import toy_model_config, toy_pair


@pytest.mark.parametrize("width, expect", [(640, 8.0), (320, 4.0), (256, 3.2), (128, 1.6), (64, MIN_RADIUS_PX)])
def test_scaled_radius_is_the_reference_at_640_px(width, expect):
    assert scaled_radius(8.0, pixel_scale(width)) == pytest.approx(expect)
    assert scaled_radius(12.0, pixel_scale(width)) == pytest.approx(max(12.0 * width / 640, MIN_RADIUS_PX))
    assert scaled_radius(8.0, pixel_scale(width, None)) == 8.0  # no reference width: radii as given
    assert scaled_radius(1.0, pixel_scale(64)) == 1.0  # the floor never widens a radius beyond its own value


def test_paper_and_cpu_small_configs_keep_the_reference_numbers():
    for name in ("baseline-7scenes", "baseline-rgbdv2", "fsi2p-7scenes", "baseline-cpu-small"):
        cfg = load_config(name)
        assert cfg.data.pixel_reference_width == 640 and cfg.data.gt_radius_2d == 8.0
        lc = cfg.model.loss
        assert (lc.coarse.radius_2d, lc.fine.positive_radius_2d, lc.fine.negative_radius_2d) == (8.0, 8.0, 12.0)
        assert cfg.eval.reprojection_error == 8.0


def _capture(monkeypatch, module, name):
    seen: list[dict] = []
    original = getattr(module, name)

    def spy(*args, **kwargs):
        seen.append(kwargs)
        return original(*args, **kwargs)

    monkeypatch.setattr(module, name, spy)
    return seen


@pytest.mark.parametrize("width", [128, 256, 640])
def test_dataset_ground_truth_radius_scales_with_the_image(tmp_path, monkeypatch, width):
    from test_dataset import build_layout  # the dataset tests' tiny prepared layout

    build_layout(tmp_path)
    seen = _capture(monkeypatch, dataset_module, "gt_correspondences")
    size = (width * 3 // 4, width)
    dataset_module.PairDataset(tmp_path, "train", image_size=size)[0]
    assert seen[-1]["r2d"] == pytest.approx(scaled_radius(8.0, width / 640))
    dataset_module.PairDataset(tmp_path, "train", image_size=size, pixel_reference_width=None)[0]
    assert seen[-1]["r2d"] == 8.0


@pytest.mark.parametrize("width", [128, 256])
def test_loss_and_coarse_ground_truth_radii_scale_with_the_image(monkeypatch, width):
    pair = toy_pair(height=width * 3 // 4, width=width)
    limits = calibrate_neighbor_limits([pair.cloud], voxel_size=0.05)
    batch = collate([pair], CollateConfig(voxel_size=0.05, neighbor_limits=limits))
    assert batch.pixel_scale == pytest.approx(width / 640)
    fine = _capture(monkeypatch, losses_module, "fine_loss")
    coarse = _capture(monkeypatch, model_module, "node_correspondences")
    torch.manual_seed(0)
    cfg = toy_model_config()
    cfg.patches = dataclasses.replace(cfg.patches, coarse_size=[width * 3 // 32, width // 8])  # = the 1/8 map
    model = build_model(cfg)
    model.compute_loss(batch, model(batch))
    s = width / 640
    assert fine[-1]["pos_radius_2d"] == pytest.approx(scaled_radius(8.0, s))
    assert fine[-1]["neg_radius_2d"] == pytest.approx(scaled_radius(12.0, s))
    assert coarse[-1]["r2d"] == pytest.approx(scaled_radius(8.0, s))
    assert coarse[-1]["r3d"] == 0.0375 and fine[-1]["pos_radius_3d"] == 0.0375


def test_learning_rate_schedules():
    cfg = load_config("base").train
    ep = dataclasses.replace(cfg, lr=1e-3, lr_gamma=0.5, lr_step=2)
    assert [learning_rate(ep, s, e) for s, e in ((0, 0), (999, 1), (5, 2), (0, 5))] == [1e-3, 1e-3, 5e-4, 2.5e-4]
    it = dataclasses.replace(ep, lr_schedule="iteration", lr_step=100, warmup_iterations=10)
    assert learning_rate(it, 0, 7) == pytest.approx(1e-4)  # warm-up: (step + 1) / 10
    assert learning_rate(it, 9, 0) == pytest.approx(1e-3)
    assert learning_rate(it, 150, 0) == pytest.approx(5e-4) and learning_rate(it, 250, 9) == pytest.approx(2.5e-4)
    assert np.isclose(learning_rate(cfg, 0, 3), 1e-4 * 0.95 ** 3)  # the reference's StepLR per epoch


def test_old_flat_loss_keys_read_as_their_nested_names():
    from fsi2p.config import apply_overrides, config_from_dict, config_to_dict

    old = config_to_dict(load_config("base"))
    loss = old["model"]["loss"]
    flat = {"reference_overlap_bug": True, "coarse_scale": 30.0, "fine_max_samples": 1024, "fine_weight": 0.5,
            "coarse_positive_overlap": 0.25}
    old["model"]["loss"] = flat
    cfg = config_from_dict(old)  # a run or checkpoint written before the loss sections were nested
    assert cfg.model.loss.coarse.scale == 30.0 and cfg.model.loss.fine.max_samples == 1024
    assert cfg.model.loss.fine.weight == 0.5 and cfg.model.loss.coarse.positive_overlap == 0.25
    assert cfg.model.loss.reference_overlap_bug and cfg.model.loss.fine.scale == loss["fine"]["scale"]
    cfg = apply_overrides(load_config("base"), ["model.loss.fine_max_samples=512", "model.loss.coarse.weight=2"])
    assert cfg.model.loss.fine.max_samples == 512 and cfg.model.loss.coarse.weight == 2.0

"""A toy image/cloud pair with exact ground truth, for model tests (no files needed).

A textured box-corner scene (floor + two walls) seen by a 96x128 camera; the cloud is the back-projected depth of
the same view, moved into a cloud frame by a known transform.
"""

from __future__ import annotations

import numpy as np

from fsi2p.data.correspondences import gt_correspondences
from fsi2p.geometry import se3
from fsi2p.geometry.camera import back_project, intrinsics
from fsi2p.records import Pair


def toy_pair(height: int = 96, width: int = 128, seed: int = 0) -> Pair:
    """(H, W) image of a corner made of three planes, depth, cloud (cloud frame) and the GT transform."""
    rng = np.random.default_rng(seed)
    K = intrinsics(0.9 * width, 0.9 * width, width / 2 - 0.5, height / 2 - 0.5)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    # planes n.x = d in camera coordinates: back wall z = 2.0, floor y = 0.6, left wall x = -0.8
    depth = np.full((height, width), np.inf)
    for n, d in (((0, 0, 1), 2.0), ((0, 1, 0), 0.6), ((1, 0, 0), -0.8)):
        denom = rays @ np.array(n, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(np.abs(denom) > 1e-6, d / denom, np.inf)
        z[z <= 0.1] = np.inf
        depth = np.minimum(depth, z)
    depth[~np.isfinite(depth)] = 0.0
    # bumps give the cloud local geometry (the point branch sees geometry only), shading ties the image to it
    for _ in range(12):
        cu, cv, r = rng.uniform(0, width), rng.uniform(0, height), rng.uniform(4, 14)
        depth -= rng.uniform(0.05, 0.2) * np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * r * r)) * (depth > 0)
    depth[: height // 6, : width // 4] = 0.0  # a sensor hole: these patches have no depth
    pts, valid = back_project(depth.astype(np.float32), K)
    gy, gx = np.gradient(depth)
    normal = np.stack([-gx * K[0, 0] / np.maximum(depth, 1e-3), -gy * K[1, 1] / np.maximum(depth, 1e-3),
                       np.ones_like(depth)], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    shade = np.clip(normal @ np.array([0.4, -0.5, -0.77]) * -1, 0, 1)
    p = pts.reshape(-1, 3)
    tex = (np.sin(17 * p[:, 0]) * np.cos(13 * p[:, 1])).reshape(height, width) * 30
    image = np.clip(60 + 170 * shade + tex, 0, 255)
    image = np.repeat(image[..., None], 3, axis=2).astype(np.uint8)
    T = se3.make_transform(se3.rodrigues(rng.normal(size=3), 0.3), rng.normal(size=3) * 0.2)  # cloud -> camera
    cloud_cam = pts[valid][::4]
    cloud = se3.apply(se3.inverse(T), cloud_cam.astype(np.float64)).astype(np.float32)
    pix, idx = gt_correspondences(depth.astype(np.float32), cloud, K, T)
    return Pair(image=image, K=K, cloud=cloud, depth=depth.astype(np.float32), transform=T, scene="toy",
                image_id="0", cloud_id="0", overlap=1.0, corr_pixels=pix, corr_indices=idx)


def toy_model_config(**interaction):
    """A tiny ModelConfig for a 96x128 image and 5 cm voxels (coarse grid 12x16 = the 1/8 map)."""
    from fsi2p.config import BackboneConfig, ModelConfig, PatchConfig, TransformerConfig

    cfg = ModelConfig(
        backbone=BackboneConfig(image_base_channels=16, image_out_channels=32, point_init_channels=16,
                                point_out_channels=32, init_radius=0.125, init_sigma=0.1),
        transformer=TransformerConfig(d_model=32, heads=2),
        patches=PatchConfig(coarse_size=(12, 16), point_limit=64))
    for key, value in interaction.items():
        section, name = key.split("__")
        setattr(getattr(cfg, section), name, value)
    return cfg


def toy_batch(seed: int = 0, with_depth: bool = True):
    """Collated toy pair (5 cm voxels, limits calibrated on the pair itself)."""
    from fsi2p.data.collate import CollateConfig, calibrate_neighbor_limits, collate

    pair = toy_pair(seed=seed)
    if not with_depth:
        pair.depth = None
    limits = calibrate_neighbor_limits([pair.cloud], voxel_size=0.05)
    return collate([pair], CollateConfig(voxel_size=0.05, neighbor_limits=limits))


def toy_named_config(name: str, **fields):
    """The ModelConfig of a shipped config (e.g. ``"ablation-m7"``) shrunk to the toy pair's size.

    Keeps the config's interaction / policy switches (focus, sweep, hts, depth, token order, layer type, DLAS) and
    replaces the widths by :func:`toy_model_config`'s, the windows by (4, 2, 1) (levels 12x16, 6x8, 3x4: 12 windows
    each) and the SSM / policy sizes by tiny ones. ``fields`` set more fields as in :func:`toy_model_config`.
    """
    import dataclasses

    from fsi2p.config import load_config

    model = load_config(name).model
    cfg = toy_model_config()
    interaction = dataclasses.replace(model.interaction, window_sizes=(4, 2, 1), d_state=4, expand=1.0, heads=2,
                                      scan_backend="torch")
    policy = dataclasses.replace(model.policy, hidden=16)
    cfg = dataclasses.replace(cfg, interaction=interaction, policy=policy)
    for key, value in fields.items():
        section, field_name = key.split("__")
        setattr(getattr(cfg, section), field_name, value)
    return cfg


TINY_LEVELS = [(6, 8), (3, 4), (2, 2)]  # levels of a 6x8 coarse grid (ceil halves)


def tiny_interaction_config(**fields):
    """ModelConfig for module tests of the FS-I2P interaction: d_model 16, levels 6x8, 3x4, 2x2, windows 2/1/1,
    SSM d_state 4 and expand 1, policy hidden 8, torch scan backend. ``fields``: ``name=value`` sets
    ``interaction.name``; ``section__name=value`` sets any section."""
    from fsi2p.config import ModelConfig

    cfg = ModelConfig()
    cfg.transformer.d_model, cfg.transformer.heads = 16, 2
    cfg.patches.coarse_size = (6, 8)
    ic = cfg.interaction
    ic.enabled, ic.window_sizes, ic.d_state, ic.expand, ic.heads = True, (2, 1, 1), 4, 1.0, 2
    ic.scan_backend = "torch"
    cfg.policy.hidden = 8
    for key, value in fields.items():
        section, name = key.split("__") if "__" in key else ("interaction", key)
        setattr(getattr(cfg, section), name, value)
    return cfg


def tiny_interaction_inputs(seed: int = 0, points: int = 5, width: int = 16):
    """Level maps [(1, width, h, w) for TINY_LEVELS] and (points, width) point tokens, seeded."""
    import torch

    g = torch.Generator().manual_seed(seed)
    return [torch.randn(1, width, h, w, generator=g) for h, w in TINY_LEVELS], torch.randn(points, width, generator=g)

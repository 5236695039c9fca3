"""Frozen backbones and the feature cache (``train.freeze``, ``train.feature_cache``): stored features equal the
backbones' (fp16), frozen weights do not move, a changed input or weight is never served from an old entry, and a
run on a warm cache trains exactly as the run that filled it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from fsi2p.config import apply_overrides, load_config
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine import feature_cache as fc
from fsi2p.engine.logging import read_metrics
from fsi2p.cli.train import main
from fsi2p.engine.seeding import seed_everything
from fsi2p.engine.sources import default_collate, default_dataset
from fsi2p.engine.trainer import train
from fsi2p.models.model import BACKBONE_FEATURE_KEYS, build_model

TOY = ["model.backbone.image_base_channels=16", "model.backbone.image_out_channels=32",
       "model.backbone.point_init_channels=16", "model.backbone.point_out_channels=32",
       "model.backbone.init_radius=0.125", "model.backbone.init_sigma=0.1", "model.transformer.d_model=32",
       "model.transformer.heads=2", "model.patches.coarse_size=[12,16]", "model.patches.point_limit=64",
       "data.voxel_size=0.05", "data.neighbor_limits=[24,24,24,24]", "data.num_workers=0",
       "data.pixel_reference_width=null", "data.train_max_points=1500", "data.test_max_points=1500",
       "train.log_every=1", "train.lr=1e-3"]
FROZEN = "train.freeze=[image_backbone,point_backbone]"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from fsi2p.data import synth
    from fsi2p.data.prepare import prepare

    root = tmp_path_factory.mktemp("cache")
    synth.generate(root / "raw", fmt="7scenes", scenes=1, frames=24, seed=3, height=96, width=128, progress=False,
                   sequences=2, sequence_splits={"train": [1], "val": [2]})
    prepare("7scenes", root / "raw", root / "data", frames_per_fragment=4, min_overlap=0.2, verbose=False)
    return root / "data"


def config(data: Path, cache: Path | None, *extra: str):
    overrides = [*TOY, f"data.root={data}", *extra]
    if cache is not None:
        overrides += [FROZEN, f"train.feature_cache={cache}"]
    return apply_overrides(load_config("base"), overrides)


def cached_split(cfg, model, split: str = "train", draws: int = 1) -> fc.CachedPairs:
    collate = default_collate(cfg, split)
    cache = fc.FeatureCache(cfg.train.feature_cache, model, fc.collate_settings(collate))
    return fc.CachedPairs(default_dataset(cfg, split), collate, cache, draws)


def test_stored_features_equal_the_backbones_to_fp16(data, tmp_path):
    cfg = config(data, tmp_path / "cache")
    model = build_model(cfg.model).eval()
    model.freeze(cfg.train.freeze)
    pairs = cached_split(cfg, model)
    first = pairs[0]
    assert first.features is None and "cache_path" in first.meta  # a miss: the full batch, to encode
    with torch.no_grad():
        exact = model.encode(first)
    filled = fc.fill_features(model, first)
    hit = pairs[0]
    assert hit.features is not None and hit.neighbors == []  # the slim batch
    for key in BACKBONE_FEATURE_KEYS:
        a, b = getattr(exact, key), getattr(hit.features, key)
        if a is None:
            assert b is None
            continue
        assert b.dtype == torch.float32 and b.shape == a.shape
        torch.testing.assert_close(b, a, rtol=2e-3, atol=2e-3 * float(a.abs().max()))
        assert torch.equal(getattr(filled.features, key), b)  # first use = every later read
    for key in ("image", "K", "depth", "transform", "corr_pixels", "corr_indices"):
        assert torch.equal(getattr(hit, key), getattr(first, key))
    assert torch.equal(hit.points[0], first.points[0]) and torch.equal(hit.points[-1], first.points[-1])
    with torch.no_grad():  # the network after the backbones gives the same scores from either batch
        a, b = model(first), model(hit)
    torch.testing.assert_close(a["similarity"], b["similarity"], atol=2e-2, rtol=0)


def test_a_changed_input_file_or_weight_is_never_read_from_an_old_entry(data, tmp_path):
    cfg = config(data, tmp_path / "cache")
    model = build_model(cfg.model)
    model.freeze(cfg.train.freeze)
    pairs = cached_split(cfg, model)
    fc.fill_features(model, pairs[0])
    old = pairs.path(0)
    assert pairs[0].features is not None
    image = data / "data" / pairs.pairs.entries[pairs.indices[0]]["image_file"]
    stat = image.stat()
    os.utime(image, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # the user replaced the image
    try:
        assert pairs.path(0) != old and pairs[0].features is None
    finally:
        os.utime(image, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert pairs[0].features is not None
    with torch.no_grad():
        model.image_backbone.encoder1.conv.weight.add_(1e-3)  # other weights: another cache folder
    other = cached_split(cfg, model)
    assert other.cache.dir != pairs.cache.dir and other[0].features is None
    settings = cached_split(apply_overrides(cfg, ["data.train_max_points=1000"]), model)
    assert settings.path(0) != other.path(0)  # another point subset: another entry


def test_draws_are_fixed_per_pair_and_independent_of_the_training_seed(data, tmp_path):
    cfg = config(data, tmp_path / "cache")
    model = build_model(cfg.model)
    model.freeze(cfg.train.freeze)
    a = cached_split(cfg, model, draws=2)
    b = cached_split(apply_overrides(cfg, ["train.seed=99"]), model, draws=2)
    assert a.path(0) == b.path(0)
    clouds = []
    for epoch in (0, 1, 2):
        a.set_epoch(epoch)
        clouds.append(a[0].points[0])
    assert torch.equal(clouds[0], clouds[2]) and not torch.equal(clouds[0], clouds[1])


def test_frozen_backbones_stay_bit_identical_and_a_warm_cache_trains_as_the_cold_one(data, tmp_path):
    cache = tmp_path / "cache"
    cfg = config(data, cache, "train.max_iterations=6", "train.epochs=1")
    cold = train(cfg, tmp_path / "cold")
    warm = train(config(data, cache, "train.max_iterations=6", "train.epochs=1"), tmp_path / "warm")
    files = sorted(p.name for p in (next(cache.iterdir()) / "train").iterdir())
    assert len(files) >= 1
    losses = [[r["loss"] for r in read_metrics(run / "metrics.csv") if r["split"] == "train"]
              for run in (tmp_path / "cold", tmp_path / "warm")]
    assert len(losses[0]) == 6 and losses[0] == losses[1]
    seed_everything(cfg.train.seed)  # as the trainer does before building the model: its initial weights
    init = build_model(cfg.model).state_dict()
    final = ckpt.load_weights(cold.run_dir / "checkpoints" / "last")[0]
    frozen = [k for k in init if k.startswith(("image_backbone.", "point_backbone."))]
    assert frozen and all(torch.equal(init[k], final[k]) for k in frozen)
    moved = [k for k in init if k.startswith("fusion.") and not torch.equal(init[k], final[k])]
    assert moved  # the part after the backbones trained
    assert warm.step == cold.step == 6


def test_freeze_without_cache_trains_only_the_rest(data, tmp_path):
    cfg = config(data, None, FROZEN, "train.max_iterations=2", "train.epochs=1")
    result = train(cfg, tmp_path / "run")
    assert not result.model.image_backbone.training and result.model.fusion.training
    assert not any(p.requires_grad for p in result.model.point_backbone.parameters())


def test_bad_freeze_and_cache_keys_are_one_line_errors(data, tmp_path, capsys):
    base = ["--data", str(data), "--max-iterations", "1", *TOY]
    assert main(["--out", str(tmp_path / "a"), *base, "train.freeze=[image_backbon]"]) == 2
    err = capsys.readouterr().err
    assert "train.freeze: no module 'image_backbon'" in err and "image_backbone" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["--out", str(tmp_path / "b"), *base, f"train.feature_cache={tmp_path / 'c'}"]) == 2
    err = capsys.readouterr().err
    assert "train.freeze must hold image_backbone and point_backbone" in err
    assert main(["--out", str(tmp_path / "c"), *base, "train.cache_draws=0"]) == 2
    assert "train.cache_draws must be > 0" in capsys.readouterr().err
    assert not np.any([(tmp_path / n / "checkpoints").exists() for n in "abc"])


def test_the_matcher_benchmark_trains_fresh_heads_on_frozen_backbones_and_writes_one_table(data, tmp_path):
    from bench_scripts import load_benchmark

    matchers = load_benchmark("matchers")
    cfg = config(data, None)
    seed_everything(5)
    trained = build_model(cfg.model)
    init = tmp_path / "init.safetensors"
    ckpt.save_weights(init, trained, cfg)
    out = tmp_path / "table"
    argv = ["--init", str(init), "--data", str(data), "--variants", "m1,m7", "--seeds", "0,1", "--steps", "3",
            "--runs", str(tmp_path / "runs"), "--cache", str(tmp_path / "cache"), "--out", str(out), "--split", "val",
            "--set", "model.interaction.window_sizes=[4,2,1]", "--set", "model.interaction.d_state=4"]
    assert matchers.main(argv) == 0
    loaded = ckpt.load_weights(tmp_path / "runs" / "init-backbones.safetensors")[0]
    assert loaded and all(k.startswith(("image_backbone.", "point_backbone.")) for k in loaded)  # nothing after them
    for arm in ("m1-s0", "m1-s1", "m7-s0", "m7-s1"):
        run = tmp_path / "runs" / arm
        final = ckpt.load_weights(run / "checkpoints" / "last")[0]
        given = trained.state_dict()
        assert all(torch.equal(final[k], given[k]) for k in given if k.startswith("point_backbone."))
        fresh = [k for k in given if k.startswith("fusion.") and given[k].numel() > 1]
        assert not any(torch.equal(final[k], given[k]) for k in fresh)  # the heads did not come from --init
        assert json.loads((run / "runner.json").read_text())["train"][0]["max_rss_mib"] > 0
    text = out.with_suffix(".md").read_text()
    assert "## Headline: the baseline (M1) against FS-I2P (M7)" in text and "| M7 |" in text
    assert "(2)" in text  # two seeds per variant, paired
    assert matchers.main(argv) == 0  # a second call finds every arm done and only rewrites the table

"""Cross-field checks of a config; each raises FsI2PError naming the key."""

from __future__ import annotations

from typing import Any

from fsi2p.config.schema import Config, ModelConfig
from fsi2p.errors import FsI2PError

def validate_config(cfg: Config) -> None:
    """Cross-field checks; raise FsI2PError naming the key."""
    d, m, t = cfg.data, cfg.model, cfg.train

    def positive(key: str, value: Any, allow_none: bool = False) -> None:
        if value is None and allow_none:
            return
        if value is None or value <= 0:
            raise FsI2PError(f"{key} must be > 0, got {value!r}")

    positive("data.voxel_size", d.voxel_size)
    positive("data.radius_factor", d.radius_factor)
    positive("data.num_stages", d.num_stages)
    positive("data.depth_scale", d.depth_scale)
    positive("data.train_max_points", d.train_max_points, allow_none=True)
    positive("data.test_max_points", d.test_max_points, allow_none=True)
    if d.num_workers < 0:
        raise FsI2PError(f"data.num_workers must be >= 0, got {d.num_workers}")
    if not 0.0 <= d.zoom_augment < 1.0:
        raise FsI2PError(f"data.zoom_augment must be in [0, 1), got {d.zoom_augment}")
    if not 0.0 <= d.aspect_augment < 1.0:
        raise FsI2PError(f"data.aspect_augment must be in [0, 1), got {d.aspect_augment}")
    if not 0.0 <= d.color_augment <= 1.0:
        raise FsI2PError(f"data.color_augment must be in [0, 1], got {d.color_augment}")
    if not 0 <= d.worker_nice <= 19:
        raise FsI2PError(f"data.worker_nice must be in 0..19, got {d.worker_nice}")
    if d.image_size is not None and min(d.image_size) <= 0:
        raise FsI2PError(f"data.image_size must be positive (H, W), got {list(d.image_size)}")
    if d.neighbor_limits is not None:
        if len(d.neighbor_limits) != d.num_stages:
            raise FsI2PError(f"data.neighbor_limits needs {d.num_stages} values (data.num_stages), "
                             f"got {d.neighbor_limits}")
        if min(d.neighbor_limits) < 1:
            raise FsI2PError(f"data.neighbor_limits must be >= 1, got {d.neighbor_limits}")
    want = 1 if d.grayscale else 3
    if m.backbone.image_encoder == "resnet" and m.backbone.image_in_channels != want:
        raise FsI2PError(f"model.backbone.image_in_channels={m.backbone.image_in_channels} does not match "
                         f"data.grayscale={d.grayscale} (needs {want})")
    if m.transformer.d_model % m.transformer.heads:
        raise FsI2PError(f"model.transformer.d_model={m.transformer.d_model} is not divisible by "
                         f"model.transformer.heads={m.transformer.heads}")
    bad_blocks = [b for b in m.transformer.blocks if b not in ("self", "cross")]
    if bad_blocks:
        raise FsI2PError(f"model.transformer.blocks: expected 'self' or 'cross', got {bad_blocks}")
    if m.matching.fine_window < 0:
        raise FsI2PError(f"model.matching.fine_window must be >= 0, got {m.matching.fine_window}")
    positive("model.patches.stride", m.patches.stride)
    if len(m.interaction.window_sizes) != m.patches.num_levels:
        raise FsI2PError(f"model.interaction.window_sizes needs {m.patches.num_levels} values "
                         f"(model.patches.num_levels), got {list(m.interaction.window_sizes)}")
    _validate_interaction(m)
    positive("train.epochs", t.epochs)
    positive("train.max_iterations", t.max_iterations, allow_none=True)
    positive("train.lr", t.lr)
    positive("train.lr_step", t.lr_step)
    positive("train.lr_gamma", t.lr_gamma)
    if t.lr_schedule not in ("epoch", "iteration"):
        raise FsI2PError(f"train.lr_schedule must be 'epoch' or 'iteration', got {t.lr_schedule!r}")
    if t.warmup_iterations < 0:
        raise FsI2PError(f"train.warmup_iterations must be >= 0, got {t.warmup_iterations}")
    if t.max_minutes is not None and not t.max_minutes > 0:
        raise FsI2PError(f"train.max_minutes must be > 0, got {t.max_minutes}")
    if t.anneal_iterations < 0:
        raise FsI2PError(f"train.anneal_iterations must be >= 0, got {t.anneal_iterations}")
    if t.anneal_iterations and t.max_iterations is None:
        raise FsI2PError("train.anneal_iterations needs train.max_iterations (it anneals towards that step)")
    positive("data.pixel_reference_width", d.pixel_reference_width, allow_none=True)
    positive("train.grad_accumulation", t.grad_accumulation)
    positive("train.grad_clip_norm", t.grad_clip_norm, allow_none=True)
    if t.ema_decay is not None and not 0.0 < float(t.ema_decay) < 1.0:
        raise FsI2PError(f"train.ema_decay must be in (0, 1) or null, got {t.ema_decay!r}")
    positive("train.log_every", t.log_every)
    positive("train.val_every", t.val_every)
    positive("train.max_val_pairs", t.max_val_pairs, allow_none=True)
    positive("train.checkpoint_every", t.checkpoint_every, allow_none=True)
    positive("train.cache_draws", t.cache_draws)
    if t.feature_cache:
        lacking = [n for n in ("image_backbone", "point_backbone") if n not in t.freeze]
        if lacking:
            raise FsI2PError(f"train.feature_cache stores the backbones' outputs, so train.freeze must hold "
                             f"{' and '.join(lacking)} (got {list(t.freeze)})")
    if t.weight_decay < 0:
        raise FsI2PError(f"train.weight_decay must be >= 0, got {t.weight_decay}")
    for prefix, factor in t.lr_multipliers:
        if not prefix or not factor > 0:
            raise FsI2PError(f"train.lr_multipliers: each entry is [name prefix, factor > 0], got {[prefix, factor]}")
    fl = m.loss.fine
    positive("model.loss.fine.max_samples", fl.max_samples)
    if not 1 <= fl.cluster_size <= fl.max_samples:
        raise FsI2PError(f"model.loss.fine.cluster_size must be in 1..model.loss.fine.max_samples "
                         f"({fl.max_samples}), got {fl.cluster_size}")
    positive("eval.pnp_iterations", cfg.eval.pnp_iterations)
    positive("eval.reprojection_error", cfg.eval.reprojection_error)
    positive("eval.repeats", cfg.eval.repeats)
    if not 0.0 < cfg.eval.confidence < 1.0:
        raise FsI2PError(f"eval.confidence must be in (0, 1), got {cfg.eval.confidence}")


def _validate_interaction(m: ModelConfig) -> None:
    """FS-I2P interaction / DLAS fields (window divisibility is checked where the level sizes are known)."""
    ic, pc = m.interaction, m.policy
    if ic.depth < 0:
        raise FsI2PError(f"model.interaction.depth must be >= 0, got {ic.depth}")
    if min(ic.window_sizes) < 1:
        raise FsI2PError(f"model.interaction.window_sizes must be >= 1, got {list(ic.window_sizes)}")
    for key in ("d_state", "d_conv", "focus_d_conv", "heads"):
        if getattr(ic, key) < 1:
            raise FsI2PError(f"model.interaction.{key} must be >= 1, got {getattr(ic, key)}")
    if ic.expand <= 0:
        raise FsI2PError(f"model.interaction.expand must be > 0, got {ic.expand}")
    if ic.mlp_ratio < 0:
        raise FsI2PError(f"model.interaction.mlp_ratio must be >= 0, got {ic.mlp_ratio}")
    if ic.dt_rank != "auto" and ic.dt_rank < 1:
        raise FsI2PError(f"model.interaction.dt_rank must be 'auto' or >= 1, got {ic.dt_rank}")
    if ic.focus_d_conv % 2 == 0:
        raise FsI2PError(f"model.interaction.focus_d_conv must be odd (a 'same' 2-D conv), got {ic.focus_d_conv}")
    if ic.layer_type != "mamba":
        if m.transformer.d_model % ic.heads:
            raise FsI2PError(f"model.interaction.heads={ic.heads} does not divide "
                             f"model.transformer.d_model={m.transformer.d_model}")
        if ic.token_order != "paper":
            raise FsI2PError(f"model.interaction.token_order={ic.token_order!r} needs layer_type=mamba "
                             f"(attention ignores the stream order); got layer_type={ic.layer_type!r}")
    if pc.l_max < 1:
        raise FsI2PError(f"model.policy.l_max must be >= 1, got {pc.l_max}")
    if pc.hidden < 1:
        raise FsI2PError(f"model.policy.hidden must be >= 1, got {pc.hidden}")
    if pc.reward_delta <= 0:
        raise FsI2PError(f"model.policy.reward_delta must be > 0, got {pc.reward_delta}")
    if not 0.0 <= pc.baseline_momentum < 1.0:
        raise FsI2PError(f"model.policy.baseline_momentum must be in [0, 1), got {pc.baseline_momentum}")
    if pc.entropy_weight < 0:
        raise FsI2PError(f"model.policy.entropy_weight must be >= 0, got {pc.entropy_weight}")

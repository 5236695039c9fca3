"""Cross-field checks of a config; each raises FsI2PError naming the key."""

from __future__ import annotations

from typing import Any

from fsi2p.config.schema import Config, DataConfig, EvalConfig, ModelConfig, TrainConfig
from fsi2p.errors import FsI2PError

def validate_config(cfg: Config) -> None:
    """Cross-field checks; raise FsI2PError naming the key."""
    _validate_data(cfg.data)
    _validate_model(cfg.model)
    _validate_train(cfg.train)
    _validate_eval(cfg.eval)


def _positive(key: str, value: Any, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or value <= 0:
        raise FsI2PError(f"{key} must be > 0, got {value!r}")


def _in_range(key: str, value: float, lo: float, hi: float) -> None:
    if not lo <= value <= hi:
        raise FsI2PError(f"{key} must be in [{lo:g}, {hi:g}], got {value!r}")


def _validate_data(d: DataConfig) -> None:
    for key in ("voxel_size", "radius_factor", "num_stages", "depth_scale"):
        _positive(f"data.{key}", getattr(d, key))
    for key in ("train_max_points", "test_max_points", "pixel_reference_width"):
        _positive(f"data.{key}", getattr(d, key), allow_none=True)
    if d.num_workers < 0:
        raise FsI2PError(f"data.num_workers must be >= 0, got {d.num_workers}")
    _in_range("data.color_augment", d.color_augment, 0.0, 1.0)
    if d.image_size is not None and min(d.image_size) <= 0:
        raise FsI2PError(f"data.image_size must be positive (H, W), got {list(d.image_size)}")
    if d.neighbor_limits is not None:
        if len(d.neighbor_limits) != d.num_stages:
            raise FsI2PError(f"data.neighbor_limits needs {d.num_stages} values (data.num_stages), "
                             f"got {d.neighbor_limits}")
        if min(d.neighbor_limits) < 1:
            raise FsI2PError(f"data.neighbor_limits must be >= 1, got {d.neighbor_limits}")


def _validate_model(m: ModelConfig) -> None:
    if m.transformer.d_model % m.transformer.heads:
        raise FsI2PError(f"model.transformer.d_model={m.transformer.d_model} is not divisible by "
                         f"model.transformer.heads={m.transformer.heads}")
    bad_blocks = [b for b in m.transformer.blocks if b not in ("self", "cross")]
    if bad_blocks:
        raise FsI2PError(f"model.transformer.blocks: expected 'self' or 'cross', got {bad_blocks}")
    _positive("model.patches.stride", m.patches.stride)
    if len(m.interaction.window_sizes) != m.patches.num_levels:
        raise FsI2PError(f"model.interaction.window_sizes needs {m.patches.num_levels} values "
                         f"(model.patches.num_levels), got {list(m.interaction.window_sizes)}")
    _positive("model.loss.fine.max_samples", m.loss.fine.max_samples)
    _validate_interaction(m)


def _validate_train(t: TrainConfig) -> None:
    for key in ("epochs", "lr", "lr_step", "lr_gamma", "grad_accumulation", "log_every", "val_every",
                "cache_draws"):
        _positive(f"train.{key}", getattr(t, key))
    for key in ("max_iterations", "max_minutes", "grad_clip_norm", "max_val_pairs", "checkpoint_every",
                "checkpoint_minutes"):
        _positive(f"train.{key}", getattr(t, key), allow_none=True)
    if t.lr_schedule not in ("epoch", "iteration"):
        raise FsI2PError(f"train.lr_schedule must be 'epoch' or 'iteration', got {t.lr_schedule!r}")
    if t.warmup_iterations < 0:
        raise FsI2PError(f"train.warmup_iterations must be >= 0, got {t.warmup_iterations}")
    if t.ema_decay is not None and not 0.0 < float(t.ema_decay) < 1.0:
        raise FsI2PError(f"train.ema_decay must be in (0, 1) or null, got {t.ema_decay!r}")
    if t.weight_decay < 0:
        raise FsI2PError(f"train.weight_decay must be >= 0, got {t.weight_decay}")
    if t.feature_cache:
        lacking = [n for n in ("image_backbone", "point_backbone") if n not in t.freeze]
        if lacking:
            raise FsI2PError(f"train.feature_cache stores the backbones' outputs, so train.freeze must hold "
                             f"{' and '.join(lacking)} (got {list(t.freeze)})")


def _validate_eval(e: EvalConfig) -> None:
    for key in ("pnp_iterations", "reprojection_error", "repeats"):
        _positive(f"eval.{key}", getattr(e, key))
    if not 0.0 < e.confidence < 1.0:
        raise FsI2PError(f"eval.confidence must be in (0, 1), got {e.confidence}")
    for key in ("min_inliers", "min_inliers_without_depth"):
        if getattr(e, key) < 0:
            raise FsI2PError(f"eval.{key} must be >= 0, got {getattr(e, key)}")
    _in_range("eval.min_inlier_ratio", e.min_inlier_ratio, 0.0, 1.0)
    _in_range("eval.min_match_score", e.min_match_score, -1.0, 1.0)
    _in_range("eval.min_depth_agreement", e.min_depth_agreement, 0.0, 1.0)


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

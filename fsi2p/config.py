"""Typed configuration: nested dataclasses, loaded from YAML, overridden with ``key.sub=value``, saved with every run.

The dataclass defaults are the 2D3D-MATR reference numbers (docs of the baseline, sections 2-6); the shipped
``fsi2p/configs/base.yaml`` spells them out, and named configs ``inherit: base`` and change a few keys.

    cfg = load_config("base")                       # a bare name -> fsi2p/configs/base.yaml
    cfg = load_config("runs/x/config.yaml")         # or a path
    cfg = apply_overrides(cfg, ["train.lr=3e-4", "data.image_size=[120,160]"])
    save_config(cfg, "runs/x/config.yaml")

Every unknown key, wrong type or bad value raises :class:`FsI2PError` naming the key (with close matches for typos).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import importlib.resources
import json
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

import yaml

from fsi2p.errors import FsI2PError

# --------------------------------------------------------------------------------------------------------------------
# Sections


@dataclass
class DataConfig:
    """Dataset, augmentation and the point pyramid built by the collate (reference sections 1-2)."""

    format: str = "auto"  # dataset layout, e.g. "7scenes", "rgbdv2", "synth"; the CLI's --format sets it
    root: str | None = None  # prepared dataset folder; the CLI's --data sets it
    train_split: str = "train"
    val_split: str | None = "val"  # None = no validation
    test_split: str = "test"
    image_size: tuple[int, int] | None = None  # (H, W) to resize to; None = native resolution
    grayscale: bool = True  # the baseline's input; False = RGB (backbone.image_in_channels must be 3)
    train_max_points: int | None = 30000  # random subset of the cloud during training
    test_max_points: int | None = None  # 7-Scenes: all points; RGB-D V2: 30000
    overlap_threshold: float | None = None  # keep pairs with overlap >= this (7-Scenes 0.5)
    augment: bool = True  # train split: small rigid transform about the centroid (<= 10.4 deg, ~5.8 cm) + 2.5 mm jitter
    zoom_augment: float = 0.0  # train split, with augment: random zoom-in by a crop of side fraction U[1 - z, 1] (0 = off)
    color_augment: float = 0.0  # train split, with augment: strength in [0, 1] of a random hue/saturation/exposure change
    aspect_augment: float = 0.0  # train split, with augment: crop height or width a further 1 - |r|, r ~ U[-a, a] (fy/fx varies)
    depth_scale: float = 1000.0  # raw depth units per metre
    depth_limit: float = 6.0  # metres; farther depth is treated as invalid
    voxel_size: float = 0.025  # metres, stage-1 grid size (stage 0 is the raw cloud)
    num_stages: int = 4
    radius_factor: float = 2.5  # stage-0 neighbour radius = voxel_size * radius_factor
    neighbor_limits: list[int] | None = None  # per stage; None = calibrate on the train set, then stored here
    gt_radius_2d: float = 8.0  # pixels at pixel_reference_width, ground-truth correspondence radius
    # Every pixel radius (data.gt_radius_2d, model.loss.*_radius_2d, eval.reprojection_error) is given at this image
    # width and scaled by W / pixel_reference_width at the width the model runs at; null = used as given at any size.
    pixel_reference_width: float | None = 640.0
    gt_radius_3d: float = 0.0375  # metres
    num_workers: int = 8
    # niceness added to the loader workers: on a machine with as many cores as compute threads they then run in
    # the compute threads' idle gaps instead of preempting them (0 = as the main process)
    worker_nice: int = 0


@dataclass
class BackboneConfig:
    """Image ResNet-FPN and KPConv-FPN point backbones (reference 3.2-3.3)."""

    image_encoder: Literal["resnet", "dinov2"] = "resnet"
    dinov2_checkpoint: str | None = None  # local weights file for image_encoder=dinov2 (never downloaded)
    image_in_channels: int = 1
    image_base_channels: int = 128
    image_out_channels: int = 128
    point_in_channels: int = 1
    point_init_channels: int = 64
    point_out_channels: int = 128
    kernel_size: int = 15  # KPConv kernel points
    init_radius: float = 0.0625  # metres, stage-0 KPConv radius
    init_sigma: float = 0.05  # metres, stage-0 KPConv influence


@dataclass
class TransformerConfig:
    """Coarse cross-modal transformer (reference 3.4)."""

    d_model: int = 256
    heads: int = 4
    blocks: list[str] = field(default_factory=lambda: ["self", "cross"] * 3)
    fourier_frequencies: int = 10  # L: frequencies 2^0 .. 2^(L-1), no pi


@dataclass
class PatchConfig:
    """Image / point patches (reference 3.5)."""

    coarse_size: tuple[int, int] = (24, 32)  # (H, W) of the finest coarse token grid
    num_levels: int = 3  # image patch levels: (24,32), (12,16), (6,8)
    stride: int = 2  # pixel stride inside an image patch
    point_limit: int = 128  # points kept per point patch
    min_node_size: int = 5  # point patches with <= this many points are masked


@dataclass
class MatchingConfig:
    """Coarse and fine matching at inference (reference 3.7-3.8; 7-Scenes numbers)."""

    coarse_topk: int = 3
    coarse_threshold: float = 0.75  # feature *distance*
    num_correspondences: int = 96
    fine_topk: int = 1
    fine_threshold: float = 0.75  # rescaled similarity 0.5 (cos + 1)
    # fine matching searches each matched image patch grown by this fraction of its side on every side (0 = the
    # reference: the patch itself), so a point whose true pixel lies just over the patch border can still reach it
    fine_window: float = 0.0


@dataclass
class CircleLossConfig:
    """One weighted circle loss (reference 4): margins, optima and the log-scale lambda."""

    positive_margin: float = 0.1
    negative_margin: float = 1.4
    positive_optimal: float = 0.1
    negative_optimal: float = 1.4
    scale: float = 40.0  # lambda
    weight: float = 1.0  # in the total: coarse.weight * coarse + fine.weight * fine


@dataclass
class CoarseLossConfig(CircleLossConfig):
    """The patch-level loss: bilateral-overlap thresholds and the coarse ground truth's radii (reference 3.6, 4)."""

    positive_overlap: float = 0.3
    negative_overlap: float = 0.2
    radius_3d: float = 0.0375  # metres
    radius_2d: float = 8.0  # pixels at data.pixel_reference_width


@dataclass
class FineLossConfig(CircleLossConfig):
    """The pixel-point loss on sampled ground-truth correspondences (reference 4)."""

    scale: float = 24.0
    positive_radius_3d: float = 0.0375
    positive_radius_2d: float = 8.0  # pixels at data.pixel_reference_width
    negative_radius_3d: float = 0.1
    negative_radius_2d: float = 12.0  # pixels at data.pixel_reference_width
    max_samples: int = 256  # GT correspondences sampled per pair
    # > 1 (ours): draw max_samples // cluster_size seeds, each with its cluster_size nearest GT correspondences (in
    # pixels), so the loss sees near misses; 1 = the reference's uniform draw
    cluster_size: int = 1


@dataclass
class LossConfig:
    """Coarse and fine circle losses (reference 4)."""

    coarse: CoarseLossConfig = field(default_factory=CoarseLossConfig)
    fine: FineLossConfig = field(default_factory=FineLossConfig)
    reference_overlap_bug: bool = False  # True = negatives from min_overlap, as the reference code does


# Settings that change inference only (no weight depends on them): a trained model's file may carry new values
# (``fsi2p export``), and an evaluation may override them. The reference sets its matching numbers per dataset.
INFERENCE_PREFIXES = ("eval.", "model.matching.")
# The image patches' pixel stride only picks which pixels fine matching (and the training ground truth) may use.
INFERENCE_KEYS = ("model.patches.stride",)


def is_inference_key(key: str) -> bool:
    """True for a dotted key that changes inference only (:data:`INFERENCE_PREFIXES`, :data:`INFERENCE_KEYS`)."""
    return key in INFERENCE_KEYS or (key.startswith(INFERENCE_PREFIXES) and key not in INFERENCE_PREFIXES)

# Flat loss keys of configs written before the loss sections were nested: read as their new names.
LEGACY_KEYS = {f"model.loss.{level}_{f.name}": f"model.loss.{level}.{f.name}"
               for level, section in (("coarse", CoarseLossConfig), ("fine", FineLossConfig))
               for f in dataclasses.fields(section)}


@dataclass
class InteractionConfig:
    """FS-I2P hierarchical Focus-Sweep interaction (paper sec. 3; off = the 2D3D-MATR baseline)."""

    enabled: bool = False
    focus: bool = True
    sweep: bool = True
    hts: bool = True  # hierarchical top-k selection
    depth: int = 2  # MLayer iterations per level when the policy is off
    window_sizes: tuple[int, ...] = (8, 4, 2)  # sweep window per level
    token_order: Literal["paper", "raster", "reverse", "column", "bidirectional"] = "paper"  # Sweep stream order
    layer_type: Literal["mamba", "transformer", "swin"] = "mamba"  # rebuttal: Mamba vs Transformer vs Swin layers
    # SSM sizes (Mamba / VMamba-v0 defaults; the paper gives none): E = expand * d_model
    d_state: int = 16
    expand: float = 2.0
    d_conv: int = 4  # Sweep: causal depthwise conv1d over the hybrid stream
    focus_d_conv: int = 3  # Focus: depthwise 'same' conv2d of SS2D (odd)
    dt_rank: int | Literal["auto"] = "auto"  # auto = ceil(d_model / 16)
    mlp_ratio: float = 0.0  # Sweep block's MLP branch (0 = none, VMamba v0)
    heads: int = 4  # attention heads of the transformer / swin layer types
    scan_backend: Literal["auto", "ref", "torch", "fused", "chunked", "mamba_ssm"] = "auto"  # fsi2p.models.ssm
    # every MLayer starts as the identity (Sweep's residual branches end in zero projections; Focus always does):
    # an FS-I2P model started from a trained baseline (train.init_strict=false) then computes exactly the baseline
    identity_init: bool = False


@dataclass
class PolicyConfig:
    """Dynamic layer allocation strategy (DLAS): an RL policy picks the depth per level from {0..l_max}."""

    enabled: bool = False
    l_max: int = 3
    reward_weights: tuple[float, float] = (1.0, 1.0)  # loss weights xi_1 (matching L_i), xi_2 (REINFORCE L_r)
    hidden: int = 128  # policy MLP width: LN(4C) -> Linear(4C, hidden) -> ReLU -> Linear(hidden, l_max + 1)
    reward_delta: float = 1e-6  # R = 1 / (L_i + delta)
    baseline_momentum: float = 0.9  # EMA baseline B <- m B + (1 - m) R (paper: epsilon = 1 - m)
    # Remedies for a policy that stays uniform or collapses (not in the paper; both off = the paper's loss):
    entropy_weight: float = 0.0  # beta: L_r -= beta * sum_k H(pi_k), an exploration bonus
    advantage_norm: bool = False  # divide R - B by the EMA of (R - B)^2's square root (reward scaling)


@dataclass
class ModelConfig:
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    transformer: TransformerConfig = field(default_factory=TransformerConfig)
    patches: PatchConfig = field(default_factory=PatchConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    interaction: InteractionConfig = field(default_factory=InteractionConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)


@dataclass
class TrainConfig:
    """Optimisation (reference 6): Adam + StepLR per epoch, batch 1, no clipping."""

    epochs: int = 20
    max_iterations: int | None = None  # optimizer steps; when set it replaces ``epochs`` as the stopping rule
    # wall-clock budget of this invocation (a lent machine, a cluster slot): stop at the first optimizer step after
    # it, validate and save checkpoints/last as at max_iterations; --resume continues exactly (None: no budget)
    max_minutes: float | None = None
    lr: float = 1e-4  # per process; DDP averages gradients, the LR is NOT scaled by the world size
    weight_decay: float = 1e-6
    # ((name prefix, factor), ...): parameters whose name starts with the prefix train at lr x factor (first match
    # wins), e.g. [[interaction, 10]] for modules added to a trained network; () = one group (the reference)
    lr_multipliers: tuple[tuple[str, float], ...] = ()
    lr_step: int = 1  # decay step size, in epochs (lr_schedule=epoch) or optimizer steps (lr_schedule=iteration)
    lr_gamma: float = 0.95
    lr_schedule: Literal["epoch", "iteration"] = "epoch"  # epoch = the reference's StepLR; iteration = per step
    warmup_iterations: int = 0  # linear warm-up from lr / warmup_iterations over the first optimizer steps
    # linear decay to zero over the last anneal_iterations steps before max_iterations (0: off); a fork of a
    # run at step S with max_iterations=S+N, anneal_iterations=N anneals from where that run stands
    anneal_iterations: int = 0
    init_checkpoint: str | None = None  # fine-tuning: a fresh run starts from these weights (ignored on --resume)
    # false: the model may have tensors init_checkpoint lacks (they keep their initialisation), e.g. FS-I2P started
    # from a trained baseline; every tensor of the file must still fit the model
    init_strict: bool = True
    # with init_checkpoint and data.neighbor_limits unset: take the file's neighbour limits (the KPConv
    # neighbourhoods its weights were trained with) instead of calibrating on this data; false: calibrate
    init_neighbor_limits: bool = True
    grad_accumulation: int = 1  # micro-batches per optimizer step (per process)
    grad_clip_norm: float | None = None
    # exponential moving average of the weights (decay per optimizer step, e.g. 0.998 ~ the last 500 steps),
    # saved beside each checkpoint as ema.safetensors and validated as ema_* (None: off)
    ema_decay: float | None = None
    seed: int = 7351
    deterministic: bool = True  # cudnn.deterministic, no cudnn.benchmark
    log_every: int = 10  # optimizer steps per metrics.csv row (mean over the window)
    val_every: int = 1  # epochs
    max_val_pairs: int | None = None  # validate on the first N pairs only
    checkpoint_every: int | None = None  # optimizer steps between checkpoints/last (epoch ends always save)
    keep_epoch_checkpoints: bool = True  # also keep checkpoints/epoch-N/
    keep_step_checkpoints: bool = False  # also keep each periodic and the final save as checkpoints/step-N/
    device: str = "auto"  # "auto" = cuda (LOCAL_RANK under torchrun) when available, else cpu
    find_unused_parameters: bool = False  # DDP; needed when some branches get no gradient
    # top-level modules kept fixed (no gradient, eval mode, weights bit-identical after training), e.g.
    # [image_backbone, point_backbone]; the names are the model's (an unknown one is an error listing them)
    freeze: tuple[str, ...] = ()
    # a folder (outside the repository) where the frozen backbones' outputs are stored once per pair (fp16) and
    # read instead of running them; needs image_backbone and point_backbone in train.freeze. Entries are keyed by
    # the frozen weights, the pair's files (size and mtime) and every data setting that shapes the backbone inputs
    feature_cache: str | None = None
    # augmentation draws stored per training pair with a feature cache: epoch e reads draw e mod cache_draws (the
    # random subset, rigid jitter and colour of a draw are fixed; validation and test pairs have one draw)
    cache_draws: int = 1
    # the model's parameter-free per-batch work (patches, point partition, coarse ground truth) runs in the
    # data-loader workers after collate instead of on the compute threads; the same numbers either way
    precompute_geometry: bool = True
    # speed switches that keep the computation (docs/performance.md has the measurements behind the defaults):
    compile: bool = False  # torch.compile the fusion transformer (no faster on CPU: off)
    channels_last: bool = False  # image backbone in channels-last memory layout
    amp: Literal["off", "bf16"] = "off"  # bf16 autocast of the forward (CUDA or CPU); losses stay fp32


@dataclass
class EvalConfig:
    """Evaluation protocol (reference 5)."""

    pnp_backend: Literal["opencv", "poselib", "usac"] = "opencv"
    pnp_iterations: int = 50000
    reprojection_error: float = 8.0  # pixels
    confidence: float = 0.99
    repeats: int = 1  # PnP repeats per pair (RANSAC is random)
    seed: int = 0
    num_correspondences: int | None = None  # keep the top-N correspondences by score (None = all)
    inlier_radius: float = 0.05  # metres, IR threshold
    rmse_threshold: float = 0.1  # metres, RR threshold


@dataclass
class Config:
    name: str = "base"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# --------------------------------------------------------------------------------------------------------------------
# dict <-> dataclass

_PLAIN = (str, int, float, bool, type(None))


def config_to_dict(obj: Any) -> Any:
    """Dataclass (or nested value) -> plain dicts/lists/scalars that YAML and JSON write as is (tuples -> lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: config_to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [config_to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): config_to_dict(v) for k, v in obj.items()}
    if isinstance(obj, _PLAIN):
        return obj
    raise TypeError(f"cannot serialise {type(obj).__name__} in a config")


def config_from_dict(data: dict[str, Any], cls: type = Config, prefix: str = "") -> Any:
    """Plain dict -> dataclass ``cls``; missing keys keep their defaults, unknown keys raise FsI2PError."""
    if not isinstance(data, dict):
        raise FsI2PError(f"{prefix or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    data = _nest_legacy_keys(data, prefix)
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in hints or key not in names:
            raise FsI2PError(_unknown_key_message(full, _all_keys(cls, prefix)))
        kwargs[key] = _coerce(value, hints[key], full)
    return cls(**kwargs)


def _nest_legacy_keys(data: dict[str, Any], prefix: str) -> dict[str, Any]:
    """Move keys of :data:`LEGACY_KEYS` found at this level into their nested sections (old run configs)."""
    moved = {k: v for k, v in data.items() if f"{prefix}{k}" in LEGACY_KEYS}
    if not moved:
        return data
    out = {k: v for k, v in data.items() if k not in moved}
    for k, v in moved.items():
        section, leaf = LEGACY_KEYS[f"{prefix}{k}"][len(prefix):].split(".")
        out[section] = {**(out.get(section) or {}), leaf: v}
    return out


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _all_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key below ``cls`` (sections included)."""
    out: list[str] = []
    for name, tp in _hints(cls).items():
        out.append(prefix + name)
        sub = _dataclass_in(tp)
        if sub is not None:
            out.extend(_all_keys(sub, f"{prefix}{name}."))
    return out


def _dataclass_in(tp: Any) -> type | None:
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return tp
    return None


def _unknown_key_message(key: str, known: list[str]) -> str:
    depth = key.count(".")
    same_depth = [k for k in known if k.count(".") == depth] or known
    close = difflib.get_close_matches(key, same_depth, n=3, cutoff=0.6)
    if not close:  # typo in the last part only: compare leaf names within the same section
        head, _, leaf = key.rpartition(".")
        siblings = [k for k in known if k.rpartition(".")[0] == head]
        leaves = difflib.get_close_matches(leaf, [k.rpartition(".")[2] for k in siblings], n=3, cutoff=0.5)
        close = [f"{head}.{x}" if head else x for x in leaves]
    hint = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
    return f"unknown config key {key!r}{hint}"


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


# YAML 1.1 reads these words as booleans; a Literal field that has the word as a choice gets the word back
_YAML_BOOL_WORDS = {False: ("off", "no", "false"), True: ("on", "yes", "true")}


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check/convert ``value`` (parsed from YAML) to the annotated type ``tp``; raise FsI2PError naming ``key``."""
    bad = FsI2PError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if _is_union(tp):
        args = typing.get_args(tp)
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null") and type(None) in args):
            if type(None) in args:
                return None
            raise bad
        real = [a for a in args if a is not type(None)]
        if len(real) == 1:  # Optional[X]: X's own error is the informative one
            return _coerce(value, real[0], key)
        for arg in real:
            try:
                return _coerce(value, arg, key)
            except FsI2PError:
                continue
        raise bad
    if origin is Literal:
        choices = typing.get_args(tp)
        if isinstance(value, bool):  # `train.amp=off` arrives as False
            words = [w for w in _YAML_BOOL_WORDS[value] if w in choices]
            if words:
                return words[0]
        if value in choices:
            return value
        raise FsI2PError(f"{key}: expected one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    sub = _dataclass_in(tp)
    if sub is not None:
        if dataclasses.is_dataclass(value) and isinstance(value, sub):
            return value
        return config_from_dict(value, sub, prefix=f"{key}.")
    if origin in (list, tuple):
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise bad
        args = typing.get_args(tp)
        if origin is list:
            item = args[0] if args else Any
            return [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
        if args and len(args) != len(value):
            raise FsI2PError(f"{key}: expected {len(args)} values, got {len(value)} ({value!r})")
        return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args or [Any] * len(value))))
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
            return value.lower() in ("true", "yes", "on", "1")
        raise bad
    if tp is int:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                raise bad from None
        raise bad
    if tp is float:
        if isinstance(value, bool):
            raise bad
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):  # PyYAML reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                raise bad from None
        raise bad
    if tp is str:
        if isinstance(value, str):
            return value
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return str(value)
        raise bad
    raise FsI2PError(f"{key}: unsupported config type {_type_name(tp)}")


# --------------------------------------------------------------------------------------------------------------------
# YAML files

CONFIG_DIR_PACKAGE = "fsi2p"


def config_dir() -> Path:
    """The folder of shipped named configs (package data ``fsi2p/configs``)."""
    return Path(str(importlib.resources.files(CONFIG_DIR_PACKAGE).joinpath("configs")))


def available_configs() -> list[str]:
    """Names accepted by :func:`load_config` without a path."""
    d = config_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def _resolve(path_or_name: str | os.PathLike, relative_to: Path | None = None) -> Path:
    """A file path, a path relative to the including file, or a bare name of a shipped config."""
    text = str(path_or_name)
    candidates = [Path(text)]
    if relative_to is not None and not Path(text).is_absolute():
        candidates.insert(0, relative_to / text)
    is_name = os.sep not in text and "/" not in text and not text.endswith((".yaml", ".yml"))
    if is_name:
        if relative_to is not None:
            candidates.insert(0, relative_to / f"{text}.yaml")
        candidates.append(config_dir() / f"{text}.yaml")
    for c in candidates:
        if c.is_file():
            return c
    if is_name:
        names = available_configs()
        close = difflib.get_close_matches(text, names, n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise FsI2PError(f"config {text!r} not found: not a file and not a shipped config{hint}; "
                         f"shipped: {', '.join(names) or 'none'}")
    raise FsI2PError(f"{text}: config file not found")


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise FsI2PError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FsI2PError(f"{path}: cannot read ({exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise FsI2PError(f"{path}: a config must be a YAML mapping")
    return data


def _deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``; mappings merge recursively, everything else (lists too) is replaced."""
    out = copy.deepcopy(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _load_raw(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The file's mapping with its ``inherit:`` parents merged underneath (in order; later parents win)."""
    path = path.resolve()
    if path in chain:
        cycle = " -> ".join(str(p) for p in (*chain, path))
        raise FsI2PError(f"config inheritance cycle: {cycle}")
    data = _read_yaml(path)
    parents = data.pop("inherit", None)
    if parents is None:
        return data
    if isinstance(parents, str):
        parents = [parents]
    if not isinstance(parents, list) or not all(isinstance(p, str) for p in parents):
        raise FsI2PError(f"{path}: 'inherit' must be a config name/path or a list of them")
    merged: dict[str, Any] = {}
    for parent in parents:
        merged = _deep_merge(merged, _load_raw(_resolve(parent, path.parent), (*chain, path)))
    merged.pop("name", None)  # a child is its own config, not its parent
    return _deep_merge(merged, data)


def load_config(path_or_name: str | os.PathLike) -> Config:
    """Load a YAML config: a path, or a bare name of a shipped config (``fsi2p/configs/<name>.yaml``).

    ``inherit: other`` (or a list) merges the parent(s) underneath; keys missing everywhere keep the dataclass
    defaults. ``name`` defaults to the file's stem.
    """
    path = _resolve(path_or_name)
    raw = _load_raw(path)
    try:
        cfg = config_from_dict(raw)
    except FsI2PError as exc:
        raise FsI2PError(f"{path}: {exc}") from None
    if "name" not in raw:
        cfg.name = path.stem
    validate_config(cfg)
    return cfg


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    """Write ``cfg`` as YAML (atomic), readable back with :func:`load_config`."""
    from fsi2p.atomic import write_text

    write_text(path, config_to_yaml(cfg))


class _Dumper(yaml.SafeDumper):
    """Block-style mappings, one-line lists (``image_size: [480, 640]``)."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


def config_to_yaml(cfg: Config) -> str:
    return yaml.dump(config_to_dict(cfg), Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=120)


def config_to_json(cfg: Config) -> str:
    """Compact JSON (stored in checkpoint metadata)."""
    return json.dumps(config_to_dict(cfg), separators=(",", ":"))


def config_from_json(text: str) -> Config:
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise FsI2PError(f"config JSON is not valid ({exc})") from None
    cfg = config_from_dict(data)
    validate_config(cfg)
    return cfg


# --------------------------------------------------------------------------------------------------------------------
# Overrides


def _parse_override(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise FsI2PError(f"override {item!r} must look like key.sub=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key:
        raise FsI2PError(f"override {item!r} has no key")
    return key, raw.strip()


def apply_overrides(cfg: Config, overrides: list[str] | tuple[str, ...]) -> Config:
    """Return a copy of ``cfg`` with ``key.sub=value`` overrides applied in order.

    Values are parsed as YAML (``[120,160]``, ``null``, ``true``, ``3e-4``) and coerced to the field's type;
    string fields take the text as written. Unknown keys raise FsI2PError with close matches.
    """
    cfg = copy.deepcopy(cfg)
    known = _all_keys(Config)
    for item in overrides:
        key, raw = _parse_override(item)
        key = LEGACY_KEYS.get(key, key)  # an old flat loss key names its new place
        parts = key.split(".")
        obj: Any = cfg
        for i, part in enumerate(parts):
            if not (dataclasses.is_dataclass(obj) and part in _hints(type(obj))):
                raise FsI2PError(_unknown_key_message(key, known))
            if i < len(parts) - 1:
                obj = getattr(obj, part)
        leaf = parts[-1]
        tp = _hints(type(obj))[leaf]
        try:
            value = yaml.safe_load(raw) if raw else None
        except yaml.YAMLError:
            value = raw
        if _accepts_str(tp) and isinstance(value, (int, float, bool)) and not isinstance(value, str):
            value = raw  # e.g. name=2024 stays the text "2024"
        if _dataclass_in(tp) is not None and isinstance(value, dict):
            value = config_from_dict(_deep_merge(config_to_dict(getattr(obj, leaf)), value), tp, prefix=f"{key}.")
        setattr(obj, leaf, _coerce(value, tp, key))
    validate_config(cfg)
    return cfg


def _accepts_str(tp: Any) -> bool:
    if tp is str:
        return True
    return _is_union(tp) and str in typing.get_args(tp) and not any(
        a in (int, float, bool) for a in typing.get_args(tp))


def get_value(cfg: Config, key: str) -> Any:
    """``get_value(cfg, "train.lr")``; unknown keys raise FsI2PError."""
    obj: Any = cfg
    for part in key.split("."):
        if not (dataclasses.is_dataclass(obj) and part in _hints(type(obj))):
            raise FsI2PError(_unknown_key_message(key, _all_keys(Config)))
        obj = getattr(obj, part)
    return obj


# --------------------------------------------------------------------------------------------------------------------
# Validation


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

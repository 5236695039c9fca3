"""The configuration schema: one dataclass per section, defaults = the 2D3D-MATR reference numbers (docs of the
baseline, sections 2-6); ``fsi2p/configs/base.yaml`` spells every key out (a test holds it equal to this schema)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from fsi2p.reference import (DEPTH_LIMIT, MATCH_RADIUS_2D, MATCH_RADIUS_3D, PNP_CONFIDENCE, PNP_ITERATIONS,
                             REFERENCE_WIDTH)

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
    grayscale: bool = True  # the baseline's input; False = RGB (model.backbone.image_in_channels follows it)
    train_max_points: int | None = 30000  # random subset of the cloud during training
    test_max_points: int | None = None  # 7-Scenes: all points; RGB-D V2: 30000
    overlap_threshold: float | None = None  # keep pairs with overlap >= this (7-Scenes 0.5)
    augment: bool = True  # train split: small rigid transform about the centroid (<= 10.4 deg, ~5.8 cm) + 2.5 mm jitter
    color_augment: float = 0.0  # train split, with augment: strength in [0, 1] of a random hue/saturation/exposure change
    depth_scale: float = 1000.0  # raw depth units per metre
    depth_limit: float = DEPTH_LIMIT  # metres; farther depth is treated as invalid
    voxel_size: float = 0.025  # metres, stage-1 grid size (stage 0 is the raw cloud)
    num_stages: int = 4
    radius_factor: float = 2.5  # stage-0 neighbour radius = voxel_size * radius_factor
    neighbor_limits: list[int] | None = None  # per stage; None = calibrate on the train set, then stored here
    gt_radius_2d: float = MATCH_RADIUS_2D  # pixels at pixel_reference_width, ground-truth correspondence radius
    # Every pixel radius (data.gt_radius_2d, model.loss.*_radius_2d, eval.reprojection_error) is given at this image
    # width and scaled by W / pixel_reference_width at the width the model runs at; null = used as given at any size.
    pixel_reference_width: float | None = float(REFERENCE_WIDTH)
    gt_radius_3d: float = MATCH_RADIUS_3D  # metres
    num_workers: int = 8


@dataclass
class BackboneConfig:
    """Image ResNet-FPN and KPConv-FPN point backbones (reference 3.2-3.3)."""

    image_encoder: Literal["resnet", "dinov2"] = "resnet"
    dinov2_checkpoint: str | None = None  # local weights file for image_encoder=dinov2 (never downloaded)
    # derived, never set: 1 for data.grayscale, 3 for RGB (filled in when a whole config is read or overridden)
    image_in_channels: int = field(default=1, metadata={"derived": True})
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
    radius_3d: float = MATCH_RADIUS_3D  # metres
    radius_2d: float = MATCH_RADIUS_2D  # pixels at data.pixel_reference_width


@dataclass
class FineLossConfig(CircleLossConfig):
    """The pixel-point loss on sampled ground-truth correspondences (reference 4)."""

    scale: float = 24.0
    positive_radius_3d: float = MATCH_RADIUS_3D
    positive_radius_2d: float = MATCH_RADIUS_2D  # pixels at data.pixel_reference_width
    negative_radius_3d: float = 0.1
    negative_radius_2d: float = 12.0  # pixels at data.pixel_reference_width
    max_samples: int = 256  # GT correspondences sampled per pair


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
# Keys of earlier versions, dropped when an old config or checkpoint is read (what they did is recorded in
# docs/lab/record.md). The value is the one that changed nothing; a file that set another one still loads where the
# key only shaped training, and is refused where the stored weights would now compute something else.
REMOVED_KEYS: dict[str, object] = {
    "data.zoom_augment": 0.0, "data.aspect_augment": 0.0, "data.worker_nice": 0, "model.loss.fine.cluster_size": 1,
    "model.policy.entropy_weight": 0.0, "train.anneal_iterations": 0, "train.lr_multipliers": [],
    "train.compile": False, "train.channels_last": False,
    "model.matching.fine_window": 0.0, "model.policy.advantage_norm": False}
REMOVED_INFERENCE_KEYS = ("model.matching.fine_window", "model.policy.advantage_norm")
DERIVED_KEYS = {"model.backbone.image_in_channels": "data.grayscale"}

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
    lr_step: int = 1  # decay step size, in epochs (lr_schedule=epoch) or optimizer steps (lr_schedule=iteration)
    lr_gamma: float = 0.95
    lr_schedule: Literal["epoch", "iteration"] = "epoch"  # epoch = the reference's StepLR; iteration = per step
    warmup_iterations: int = 0  # linear warm-up from lr / warmup_iterations over the first optimizer steps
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
    # checkpoints/last is saved every checkpoint_every optimizer steps or checkpoint_minutes minutes, whichever comes
    # first (and at every epoch end), so a killed run loses at most that much; None turns either off
    checkpoint_every: int | None = 500
    checkpoint_minutes: float | None = 10.0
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
    # a speed switch that keeps the computation (docs/performance.md has the measurements behind the default):
    amp: Literal["off", "bf16"] = "off"  # bf16 autocast of the forward (CUDA or CPU); losses stay fp32


@dataclass
class EvalConfig:
    """Evaluation protocol (reference 5)."""

    pnp_backend: Literal["opencv", "poselib", "usac"] = "opencv"
    pnp_iterations: int = PNP_ITERATIONS
    reprojection_error: float = MATCH_RADIUS_2D  # pixels at data.pixel_reference_width
    confidence: float = PNP_CONFIDENCE
    repeats: int = 1  # PnP repeats per pair (RANSAC is random)
    seed: int = 0
    num_correspondences: int | None = None  # keep the top-N correspondences by score (None = all)
    inlier_radius: float = 0.05  # metres, IR threshold
    rmse_threshold: float = 0.1  # metres, RR threshold
    # the registration decision (fsi2p.engine.inference.decide), chosen on validation splits for a precision of
    # >= 95 % (benchmarks/results/decision/, docs/results.md "When is a pose right?"): always these PnP inliers,
    # inlier ratio and mean inlier match score; with the image's depth, this share of the cloud on the measured depth
    # (within inlier_radius: fsi2p.geometry.metrics.depth_agreement); without depth, this many inliers instead.
    # Chosen on the register path's poses: PoseLib, then refined on the depth (depth_refinement)
    min_inliers: int = 100
    min_inlier_ratio: float = 0.8
    min_match_score: float = 0.62
    min_depth_agreement: float = 0.55
    min_inliers_without_depth: int = 2500
    # with the image's depth: refine the PnP pose by point-to-plane ICP of the cloud on the depth
    # (fsi2p.geometry.refine), kept when it puts no less of the cloud on the measured depth. Not the reference
    # protocol (which scores the PnP pose), so off for `fsi2p eval`; the register path (API, register, localize,
    # demo) turns it on unless told not to (refine=False, --no-refine)
    depth_refinement: bool = False


@dataclass
class Config:
    name: str = "base"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# --------------------------------------------------------------------------------------------------------------------
# dict <-> dataclass

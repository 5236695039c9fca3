# 2D3D-MATR reference numbers (the reading of its code in shared/docs/2d3dmatr-reference.md; section numbers below).
# Named configs start with `inherit: base` and change only what differs. Any key can be overridden on the CLI:
#   fsi2p train --config base --data DIR --out RUN train.lr=3e-4 data.image_size=[240,320]
name: base
data:
  format: auto              # dataset layout; the CLI's --format sets it
  root: null                # the CLI's --data sets it
  train_split: train
  val_split: val           # null = no validation
  test_split: test
  image_size: null          # [H, W] to resize to; null = native (480x640)
  grayscale: true           # sec. 1.3: Y = .2125R + .7154G + .0721B, zero-mean
  train_max_points: 30000   # sec. 1.3: random subset during training
  test_max_points: null     # 7-Scenes: all points; RGB-D V2: 30000
  overlap_threshold: null   # 7-Scenes: 0.5; RGB-D V2: null
  augment: true             # sec. 1.3: small rigid transform + jitter (train split only)
  color_augment: 0.0        # ours: strength in [0, 1] of a random hue / saturation / exposure change (train split)
  depth_scale: 1000.0       # raw depth units per metre (PNG in mm)
  depth_limit: 6.0          # metres
  voxel_size: 0.025         # sec. 2: stage 0 = raw cloud, stages 1-3 at 0.05, 0.1, 0.2 m
  num_stages: 4
  radius_factor: 2.5        # stage-0 radius 0.0625 m, doubled per stage
  neighbor_limits: null     # null = calibrated on the train set at the start of training, then stored
  gt_radius_2d: 8.0         # pixels at pixel_reference_width
  pixel_reference_width: 640  # every pixel radius (GT, losses, RANSAC) is given at this width, scaled by W / 640
  gt_radius_3d: 0.0375      # metres
  num_workers: 8
model:
  backbone:                 # sec. 3.2-3.3
    image_encoder: resnet
    dinov2_checkpoint: null
    image_base_channels: 128
    image_out_channels: 128
    point_in_channels: 1
    point_init_channels: 64
    point_out_channels: 128
    kernel_size: 15
    init_radius: 0.0625
    init_sigma: 0.05
  transformer:              # sec. 3.4
    d_model: 256
    heads: 4
    blocks: [self, cross, self, cross, self, cross]
    fourier_frequencies: 10
  patches:                  # sec. 3.5
    coarse_size: [24, 32]
    num_levels: 3
    stride: 2
    point_limit: 128
    min_node_size: 5
  matching:                 # sec. 3.7-3.8 (7-Scenes; RGB-D V2 uses topk 5, threshold 0.85, fine_topk 2)
    coarse_topk: 3
    coarse_threshold: 0.75
    num_correspondences: 96
    fine_topk: 1
    fine_threshold: 0.75
  loss:                     # sec. 4: total = coarse.weight * coarse + fine.weight * fine
    coarse:                 # patch circle loss on the (M, N) score map
      positive_margin: 0.1
      negative_margin: 1.4
      positive_optimal: 0.1
      negative_optimal: 1.4
      scale: 40.0
      weight: 1.0
      positive_overlap: 0.3
      negative_overlap: 0.2
      radius_3d: 0.0375     # coarse GT bilateral overlap (sec. 3.6)
      radius_2d: 8.0        # pixels at data.pixel_reference_width
    fine:                   # pixel-point circle loss on sampled GT correspondences
      positive_margin: 0.1
      negative_margin: 1.4
      positive_optimal: 0.1
      negative_optimal: 1.4
      scale: 24.0
      weight: 1.0
      positive_radius_3d: 0.0375
      positive_radius_2d: 8.0   # pixels at data.pixel_reference_width
      negative_radius_3d: 0.1
      negative_radius_2d: 12.0  # pixels at data.pixel_reference_width
      max_samples: 256
    reference_overlap_bug: false   # true = negatives read min_overlap, as the reference code does
  interaction:              # FS-I2P Focus-Sweep interaction; off = the 2D3D-MATR baseline
    enabled: false
    focus: true
    sweep: true
    hts: true
    depth: 2
    window_sizes: [8, 4, 2]
    token_order: paper      # Sweep stream order: paper (window-wise) | raster | reverse | column | bidirectional
    layer_type: mamba       # mamba | transformer | swin (the rebuttal's comparison)
    d_state: 16             # SSM sizes: Mamba / VMamba-v0 defaults (the paper gives none)
    expand: 2.0
    d_conv: 4               # Sweep's causal conv1d
    focus_d_conv: 3         # Focus's SS2D 3x3 depthwise conv
    dt_rank: auto           # ceil(d_model / 16)
    mlp_ratio: 0.0
    heads: 4                # transformer / swin layer types only
    scan_backend: auto      # selective-scan backend (fsi2p.models.ssm)
    identity_init: false    # ours: zero the last projection of every Sweep branch (start FS-I2P from a baseline)
  policy:                   # FS-I2P dynamic layer allocation (DLAS), actions {0..l_max}
    enabled: false
    l_max: 3
    reward_weights: [1.0, 1.0]   # xi_1, xi_2: L_total = xi_1 L_i + xi_2 L_r
    hidden: 128
    reward_delta: 1.0e-6      # R = 1 / (L_i + delta)
    baseline_momentum: 0.9    # B <- 0.9 B + 0.1 R
train:                      # sec. 6
  epochs: 20
  max_iterations: null      # optimizer steps; replaces epochs as the stopping rule when set
  max_minutes: null         # wall-clock budget of one invocation; --resume continues exactly
  lr: 1.0e-4                # per process; not scaled with the DDP world size
  weight_decay: 1.0e-6
  lr_step: 1                # StepLR, epochs
  lr_gamma: 0.95
  lr_schedule: epoch        # epoch = StepLR per epoch (reference) | iteration = lr_step counts optimizer steps
  warmup_iterations: 0
  init_checkpoint: null     # fine-tuning: start a fresh run from these weights (a run, checkpoint or .safetensors)
  init_neighbor_limits: true  # ... and its neighbour limits, when data.neighbor_limits is unset (false: calibrate)
  init_strict: true         # false: the model may have tensors init_checkpoint lacks (they keep their init)
  grad_accumulation: 1
  grad_clip_norm: null
  ema_decay: null           # weight EMA per optimizer step (e.g. 0.998); checkpoints get ema.safetensors
  seed: 7351
  deterministic: true
  log_every: 10
  val_every: 1
  max_val_pairs: null
  checkpoint_every: 500     # optimizer steps between saves of checkpoints/last (or checkpoint_minutes, whichever
  checkpoint_minutes: 10.0  # comes first; epoch ends always save); null turns either off
  keep_epoch_checkpoints: true
  keep_step_checkpoints: false  # also keep each checkpoint_every save (and the last one) as checkpoints/step-N
  device: auto
  find_unused_parameters: false
  freeze: []                # fixed modules, e.g. [image_backbone, point_backbone] (no gradient, eval mode)
  feature_cache: null       # folder of the frozen backbones' outputs per pair (needs both backbones in freeze)
  cache_draws: 1            # augmentation draws stored per training pair; epoch e reads draw e mod cache_draws
  precompute_geometry: true # the parameter-free per-batch work runs in the loader workers
  amp: "off"                # or bf16 (autocast of the forward; CUDA or CPUs with native bf16)
eval:                       # sec. 5
  pnp_backend: opencv
  pnp_iterations: 50000
  reprojection_error: 8.0
  confidence: 0.99
  repeats: 1
  seed: 0
  num_correspondences: null
  inlier_radius: 0.05
  rmse_threshold: 0.1
  # the registration decision, chosen on validation (docs/results.md): always PnP inliers, inlier ratio and inlier
  # match score; with the image's depth, the share of the cloud on the measured depth; without, many more inliers
  min_inliers: 100
  min_inlier_ratio: 0.8
  min_match_score: 0.62
  min_depth_agreement: 0.55
  min_inliers_without_depth: 2500
  # with the image's depth, refine the PnP pose by ICP on it (not the reference protocol; the register path turns
  # it on: docs/results.md)
  depth_refinement: false

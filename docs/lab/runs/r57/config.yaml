name: baseline-cpu-small
data:
  format: auto
  root: data/bench
  train_split: train
  val_split: val
  test_split: test
  image_size: [192, 256]
  grayscale: false
  train_max_points: 30000
  test_max_points: 30000
  overlap_threshold: 0.3
  augment: true
  zoom_augment: 0.0
  color_augment: 1.0
  depth_scale: 1000.0
  depth_limit: 6.0
  voxel_size: 0.025
  num_stages: 4
  radius_factor: 2.5
  neighbor_limits: [34, 45, 41, 37]
  gt_radius_2d: 8.0
  pixel_reference_width: 640.0
  gt_radius_3d: 0.0375
  num_workers: 1
  worker_nice: 0
model:
  backbone:
    image_encoder: resnet
    dinov2_checkpoint: null
    image_in_channels: 3
    image_base_channels: 32
    image_out_channels: 64
    point_in_channels: 1
    point_init_channels: 32
    point_out_channels: 64
    kernel_size: 15
    init_radius: 0.0625
    init_sigma: 0.05
  transformer:
    d_model: 128
    heads: 4
    blocks: [self, cross, self, cross, self, cross]
    fourier_frequencies: 10
  patches:
    coarse_size: [24, 32]
    num_levels: 3
    stride: 2
    point_limit: 64
    min_node_size: 5
  matching:
    coarse_topk: 3
    coarse_threshold: 0.75
    num_correspondences: 96
    fine_topk: 1
    fine_threshold: 0.75
  loss:
    coarse:
      positive_margin: 0.1
      negative_margin: 1.4
      positive_optimal: 0.1
      negative_optimal: 1.4
      scale: 40.0
      weight: 1.0
      positive_overlap: 0.3
      negative_overlap: 0.2
      radius_3d: 0.0375
      radius_2d: 8.0
    fine:
      positive_margin: 0.1
      negative_margin: 1.4
      positive_optimal: 0.1
      negative_optimal: 1.4
      scale: 24.0
      weight: 1.0
      positive_radius_3d: 0.0375
      positive_radius_2d: 8.0
      negative_radius_3d: 0.1
      negative_radius_2d: 12.0
      max_samples: 1024
      cluster_size: 1
    reference_overlap_bug: false
  interaction:
    enabled: false
    focus: true
    sweep: true
    hts: true
    depth: 2
    window_sizes: [8, 4, 2]
    token_order: paper
    layer_type: mamba
    d_state: 16
    expand: 2.0
    d_conv: 4
    focus_d_conv: 3
    dt_rank: auto
    mlp_ratio: 0.0
    heads: 4
    scan_backend: auto
    identity_init: false
  policy:
    enabled: false
    l_max: 3
    reward_weights: [1.0, 1.0]
    hidden: 128
    reward_delta: 1.0e-06
    baseline_momentum: 0.9
    entropy_weight: 0.0
    advantage_norm: false
train:
  epochs: 1
  max_iterations: 6000
  max_minutes: null
  lr: 3.6e-05
  weight_decay: 1.0e-06
  lr_multipliers: []
  lr_step: 1000
  lr_gamma: 0.95
  lr_schedule: iteration
  warmup_iterations: 50
  anneal_iterations: 0
  init_checkpoint: docs/runs/cj-u/step-20000.safetensors
  init_strict: true
  init_neighbor_limits: true
  grad_accumulation: 1
  grad_clip_norm: null
  ema_decay: 0.998
  seed: 5
  deterministic: true
  log_every: 20
  val_every: 1
  max_val_pairs: 24
  checkpoint_every: 250
  keep_epoch_checkpoints: false
  keep_step_checkpoints: true
  device: auto
  find_unused_parameters: false
  precompute_geometry: true
  compile: false
  channels_last: false
  amp: 'off'
eval:
  pnp_backend: opencv
  pnp_iterations: 50000
  reprojection_error: 8.0
  confidence: 0.99
  repeats: 1
  seed: 0
  num_correspondences: null
  inlier_radius: 0.05
  rmse_threshold: 0.1

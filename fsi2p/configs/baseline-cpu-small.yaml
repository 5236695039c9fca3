# The baseline at a size that trains on a 2-core CPU: 192x256 images (1/8 map = the 24x32 coarse grid),
# 5 cm voxels, quarter widths. Same code path and losses as the paper-size configs.
inherit: baseline-7scenes
name: baseline-cpu-small
data:
  image_size: [192, 256]
  train_max_points: 8000
  test_max_points: 8000
  overlap_threshold: 0.3
  voxel_size: 0.05            # stages at 0.05 (raw), 0.1, 0.2, 0.4 m
  num_workers: 1
model:
  backbone:
    image_base_channels: 32   # 1/8 map: 128 channels
    image_out_channels: 64
    point_init_channels: 32   # coarse: 512 channels
    point_out_channels: 64
    init_radius: 0.125        # 2.5 x voxel
    init_sigma: 0.1           # 2.0 x voxel
  transformer:
    d_model: 128
    heads: 4
  patches:
    coarse_size: [24, 32]     # 8x8-pixel patches at 192x256; levels 24x32, 12x16, 6x8
    point_limit: 64
train:
  epochs: 10
  log_every: 10

# The baseline at a size that trains on a 2-core CPU: 192x256 images (1/8 map = the 24x32 coarse grid, so image
# patches cover the same view angles as at 480x640), the paper's 2.5 cm voxel pyramid on an 8000-point random
# subset, quarter widths. Same code path and losses as the paper.
inherit: baseline-7scenes
name: baseline-cpu-small
data:
  image_size: [192, 256]
  grayscale: false           # RGB (the reference is grey): ahead on every measure, 2 seeds (docs/results.md, the recipe screen)
  train_max_points: 8000     # 30000 is ahead at equal steps but 2.7x per step: behind at equal CPU time (the screen)
  test_max_points: 8000
  overlap_threshold: 0.3
  voxel_size: 0.025           # stages: raw subset, 0.05, 0.1, 0.2 m (as the paper)
  num_workers: 1
model:
  backbone:
    image_base_channels: 32   # 1/8 map: 128 channels
    image_out_channels: 64
    point_init_channels: 32   # coarse: 512 channels
    point_out_channels: 64
  transformer:
    d_model: 128
    heads: 4
  patches:
    coarse_size: [24, 32]     # 8x8-pixel patches at 192x256; levels 24x32, 12x16, 6x8
    point_limit: 64
train:
  epochs: 12
  lr: 1.0e-4                # the reference's; 1e-3 learned more slowly per step (docs/results.md)
  log_every: 10
  max_val_pairs: 24

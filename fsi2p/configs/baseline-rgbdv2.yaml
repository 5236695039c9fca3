# 2D3D-MATR on RGB-D Scenes V2, the reference's numbers (its experiment folder named "7scenes").
inherit: base
name: baseline-rgbdv2
data:
  overlap_threshold: null     # the prepared metadata is already filtered at 30 %
  test_max_points: 30000      # random subset at test time, as the reference
model:
  matching:
    coarse_topk: 5
    coarse_threshold: 0.85
    fine_topk: 2

# 2D3D-MATR on 7-Scenes, the reference's numbers (its experiment folder named "rgbdv2" — the two are swapped there).
inherit: base
name: baseline-7scenes
data:
  overlap_threshold: 0.5
  test_max_points: null       # all points at test time
model:
  matching:
    coarse_topk: 3
    coarse_threshold: 0.75
    fine_topk: 1

# FS-I2P on RGB-D Scenes V2 (paper sec. 4.1): the 2D3D-MATR baseline + Focus/Sweep MLayers on 3 levels (24x32, 12x16, 6x8),
# windows o = 8/4/2, hierarchical top-k selection, DLAS over depths {0,1,2,3}, xi_1 = xi_2 = 1.
# Fixed-depth variant: model.interaction.depth=K model.policy.enabled=false (K in 0..3).
# Table 2 ablations at this size: the fsi2p/configs/ablation-m*.yaml switches as overrides on this config.
inherit: baseline-rgbdv2
name: fsi2p-rgbdv2
model:
  interaction:
    enabled: true
    focus: true
    sweep: true
    hts: true
    window_sizes: [8, 4, 2]
    token_order: paper
    layer_type: mamba
  policy:
    enabled: true
    l_max: 3
    reward_weights: [1.0, 1.0]
train:
  find_unused_parameters: true   # DLAS: the MLayers a step skips get no gradient

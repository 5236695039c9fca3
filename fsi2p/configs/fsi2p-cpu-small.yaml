# FS-I2P at the size of baseline-cpu-small (trains on a 2-core CPU): the same modules as fsi2p-7scenes with small
# SSMs (d_state 8, expand 1: E = d_model = 128) and a narrower policy. Levels 24x32, 12x16, 6x8, windows 8/4/2.
# Fixed-depth variant: model.interaction.depth=K model.policy.enabled=false. Table 2 ablations: ablation-m1..m7.
inherit: baseline-cpu-small
name: fsi2p-cpu-small
model:
  interaction:
    enabled: true
    focus: true
    sweep: true
    hts: true
    depth: 2                     # used when the policy is off
    window_sizes: [8, 4, 2]
    token_order: paper
    layer_type: mamba
    d_state: 8
    expand: 1.0
    d_conv: 4
    focus_d_conv: 3
    dt_rank: auto                # ceil(128 / 16) = 8
  policy:
    enabled: true
    l_max: 3
    hidden: 64
    reward_weights: [1.0, 1.0]
train:
  find_unused_parameters: true   # DLAS: the MLayers a step skips get no gradient

# Table 2, M7: Focus + Sweep + HTS + DLAS = full FS-I2P.
# Focus true, Sweep true, HTS true, DLAS true. Built on fsi2p-cpu-small (what trains here); the paper-size
# run is fsi2p-rgbdv2 (Table 2 is on RGB-D V2) with the same model.interaction / model.policy keys as overrides.
inherit: fsi2p-cpu-small
name: ablation-m7
model:
  interaction:
    enabled: true
    focus: true
    sweep: true
    hts: true
    depth: 2
  policy:
    enabled: true
train:
  find_unused_parameters: true

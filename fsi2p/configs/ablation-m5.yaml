# Table 2, M5: Focus + HTS, fixed depth 2.
# Focus true, Sweep false, HTS true, DLAS false. Built on fsi2p-cpu-small (what trains here); the paper-size
# run is fsi2p-rgbdv2 (Table 2 is on RGB-D V2) with the same model.interaction / model.policy keys as overrides.
inherit: fsi2p-cpu-small
name: ablation-m5
model:
  interaction:
    enabled: true
    focus: true
    sweep: false
    hts: true
    depth: 2
  policy:
    enabled: false
train:
  find_unused_parameters: false

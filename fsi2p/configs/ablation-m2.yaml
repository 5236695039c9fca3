# Table 2, M2: nothing: no interaction, no HTS (only the finest level is matched).
# Focus false, Sweep false, HTS false, DLAS false. Built on fsi2p-cpu-small (what trains here); the paper-size
# run is fsi2p-rgbdv2 (Table 2 is on RGB-D V2) with the same model.interaction / model.policy keys as overrides.
inherit: fsi2p-cpu-small
name: ablation-m2
model:
  interaction:
    enabled: false
    focus: false
    sweep: false
    hts: false
    depth: 2
  policy:
    enabled: false
train:
  find_unused_parameters: false

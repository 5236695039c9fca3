# Table 2, M1: HTS only = the 2D3D-MATR baseline (interaction off).
# Focus false, Sweep false, HTS true, DLAS false. Built on fsi2p-cpu-small (what trains here); the paper-size
# run is fsi2p-rgbdv2 (Table 2 is on RGB-D V2) with the same model.interaction / model.policy keys as overrides.
inherit: fsi2p-cpu-small
name: ablation-m1
model:
  interaction:
    enabled: false
    focus: false
    sweep: false
    hts: true
    depth: 2
  policy:
    enabled: false
train:
  find_unused_parameters: false

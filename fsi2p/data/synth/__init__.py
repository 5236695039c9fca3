"""Synthetic indoor RGB-D sequences, our offline benchmark (``fsi2p synth``): :mod:`~fsi2p.data.synth.benchmark` (the
presets and the disk layouts), :mod:`~fsi2p.data.synth.scene` (rooms), :mod:`~fsi2p.data.synth.render` (ray casting,
shading, the sensor model), :mod:`~fsi2p.data.synth.trajectory` (hand-held camera paths),
:mod:`~fsi2p.data.synth.textures` (procedural albedo)."""

from fsi2p.data.synth.benchmark import (BENCHMARK, FORMATS, HARD_ROOM, K_7SCENES, K_RGBDV2, PRESETS, SEEN_ROOMS,
                                       SYNTH_VERSION, TRAJECTORIES, generate, generate_benchmark, preset_spec, room_scene,
                                       scene_intrinsics)
from fsi2p.data.synth.render import (Frame, Hits, camera_rays, cast_image, cast_ray_reference, cast_rays, depth_sigma,
                                     disparity_steps, render_frame, sensor_depth, surface_attributes)
from fsi2p.data.synth.scene import (HARD, ROOM_STYLES, STANDARD, Box, Material, RoomStyle, Scene, make_scene,
                                    room_style)
from fsi2p.data.synth.trajectory import Focus, free_space, look_at, make_focus, make_trajectory

__all__ = ["BENCHMARK", "FORMATS", "HARD", "HARD_ROOM", "K_7SCENES", "K_RGBDV2", "PRESETS", "ROOM_STYLES", "SEEN_ROOMS",
           "STANDARD", "SYNTH_VERSION", "TRAJECTORIES", "Box", "Focus", "Frame", "Hits", "Material", "RoomStyle",
           "Scene", "camera_rays", "cast_image", "cast_ray_reference", "cast_rays", "depth_sigma", "disparity_steps",
           "free_space", "generate", "generate_benchmark", "look_at", "make_focus", "make_scene", "make_trajectory",
           "preset_spec", "render_frame", "room_scene", "room_style", "scene_intrinsics", "sensor_depth",
           "surface_attributes"]

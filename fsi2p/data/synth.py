"""Synthetic indoor RGB-D sequences: our offline benchmark (`fsi2p synth`).

Procedural rooms of 3–6 m with furniture (cabinets, tables with legs, boxes at several sizes, posters, a door) are
rendered by a vectorised numpy ray caster (ray/axis-aligned-box slab tests over all pixels at once; boxes rotated
about the vertical axis are handled by moving the rays into the box frame). Surfaces carry distinctive, repetitive
(the same pattern at two or three physical scales) or nearly textureless albedo (:mod:`fsi2p.data.synth_textures`)
under Lambertian shading with point lights and an ambient term. A Kinect-like sensor model adds depth noise
σ_z = 1.2 mm + 1.9 mm·(z − 0.4 m)², holes at grazing angles, on dark surfaces, at depth edges and in random blobs, a
maximum range, and mild colour noise with a per-frame exposure change. Cameras follow smooth hand-held trajectories
(Catmull-Rom splines through random free-space waypoints, looking at surfaces 0.8–3.2 m away).

World frame: z up, the room spans [0, Lx] × [0, Ly] × [0, Lz]. Camera frame: OpenCV (x right, y down, z forward).
Poses on disk are camera-to-world (as in 7-Scenes and RGB-D V2).

Output layouts (what ``fsi2p prepare`` reads)::

    7scenes:  OUT/synth_XX/seq-YY/frame-NNNNNN.{color.png,depth.png,pose.txt}
              OUT/synth_XX/{TrainSplit.txt,TestSplit.txt,ValSplit.txt,camera-intrinsics.txt}
    rgbdv2:   OUT/imgs/scene_XX/NNNNN-{color,depth}.png, OUT/pc/XX.pose (qw qx qy qz tx ty tz per frame),
              OUT/camera-intrinsics.txt
    both:     OUT/synth.json (arguments, K, scenes, splits); the benchmark preset also writes OUT/benchmark.json.

Depth PNGs are uint16 millimetres, 0 = invalid; depth is registered to colour (same K). ``camera-intrinsics.txt``
(3x3) is always written and is exact for the rendered size (7-Scenes fx=fy=585, cx=320, cy=240 or RGB-D V2
fx=fy=570.3, cx=320, cy=240 at 640x480, scaled pixel-centre exact), so a reader should prefer it to built-in
defaults. 7scenes splits: by default a scene's last sequence is in TestSplit.txt and the others in TrainSplit.txt
(ValSplit.txt empty); frame numbers start at 0 in every sequence.

Benchmark preset (``fsi2p synth --preset benchmark``, :data:`BENCHMARK`, version :data:`SYNTH_VERSION`): seed
20250101, 7scenes layout, 60 rooms synth_00 … synth_59, each with two sequences seq-01, seq-02 of 150 frames at
320x240 (fx=fy=292.5, cx=159.75, cy=119.75), with the sensor model on. The splits are whole rooms, so no test
room is ever seen in training:

    train  synth_00 … synth_04,  TrainSplit.txt = sequence1, sequence2; ValSplit.txt, TestSplit.txt empty
           synth_08 … synth_59
    val    synth_05              ValSplit.txt   = sequence1, sequence2; TrainSplit.txt, TestSplit.txt empty
    test   synth_06, synth_07    TestSplit.txt  = sequence1, sequence2; TrainSplit.txt, ValSplit.txt empty

``benchmark.json`` (= ``synth.json``) lists the same under "splits". Output is byte-identical for the same arguments
with the same numpy/OpenCV versions, whatever ``--workers``. Version 1 had only rooms 0-7 (five training rooms);
its validation loss rose after three epochs while the training loss fell, so version 2 added twelve training rooms
(20 rooms). On version 2 the training fine recall kept rising (0.08 at 4.4 k steps, 0.25 at 10.7 k) while the
validation one stalled at 0.065, so version 3 adds forty more (57 training rooms); validation and test are unchanged.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from fsi2p.data import synth_textures as tx
from fsi2p.data.io import write_depth, write_image
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import intrinsics, scale_intrinsics

SYNTH_VERSION = 3  # 3: 60 rooms (40 more training rooms); 2: 20 rooms; rooms 0-19 and the val/test split as in 2

FORMATS = ("7scenes", "rgbdv2")
BASE_SIZE = (480, 640)  # (height, width) the default intrinsics belong to
K_7SCENES = intrinsics(585.0, 585.0, 320.0, 240.0)
K_RGBDV2 = intrinsics(570.3, 570.3, 320.0, 240.0)

# The benchmark every later result uses. Change nothing here without bumping SYNTH_VERSION.
BENCHMARK = {
    "name": "benchmark",
    "synth_version": SYNTH_VERSION,
    "format": "7scenes",
    "seed": 20250101,
    "scenes": 60,
    "sequences": 2,
    "frames_per_sequence": 150,
    "height": 240,
    "width": 320,
    "noise": True,
    # disjoint rooms: train scenes 0-4 and 8-59, validation scene 5, test scenes 6-7 (all sequences of each).
    # Rooms are seeded by index, so the rooms of versions 1 and 2 (0-7, 0-19) are rendered byte-identically.
    "train_scenes": [0, 1, 2, 3, 4] + list(range(8, 60)),
    "val_scenes": [5],
    "test_scenes": [6, 7],
}

# The seen-rooms benchmark (the 7-Scenes protocol, as the paper evaluates on 7-Scenes): every room has training,
# validation and test sequences, so test views are new views of rooms seen in training. Rooms 0-3 are the unseen-rooms
# benchmark's training rooms synth_00-03 (same seed); their sequences 1-2 are that benchmark's, 3-5 are new.
SEEN_ROOMS = {
    "name": "seen-rooms",
    "synth_version": SYNTH_VERSION,
    "format": "7scenes",
    "seed": 20250101,
    "scenes": 4,
    "sequences": 5,
    "frames_per_sequence": 150,
    "height": 240,
    "width": 320,
    "noise": True,
    # sequence numbers (1-based), the same in every room
    "train_sequences": [1, 2, 3],
    "val_sequences": [4],
    "test_sequences": [5],
}
PRESETS = ("benchmark", "seen-rooms")


def preset_spec(name: str) -> dict[str, Any]:
    """The fixed description of preset ``name`` (looked up at call time)."""
    if name not in PRESETS:
        raise FsI2PError(f"unknown --preset {name!r}; choose one of {', '.join(PRESETS)}")
    return BENCHMARK if name == "benchmark" else SEEN_ROOMS

# trajectory constants: per waypoint (every 20 frames) a step of STEP_M metres and a turn of the view direction
STEP_M = (0.2, 0.5)
TURN_SD, MAX_TURN = 0.25, 0.45  # yaw change, radians
PITCH_SD, PITCH_RANGE = 0.12, (-0.6, 0.15)

# sensor model constants
MIN_RANGE = 0.35  # metres; nearer surfaces give no depth (Kinect-like)
GRAZING_COS = (0.08, 0.2)  # |n·ray| below the first always drops, above the second never
DARK_LUMA = (0.03, 0.07)  # albedo luminance below the first drops with p=0.9, above the second never
COLOR_NOISE = 2.0 / 255.0
BLUR_SIGMA = 0.5  # pixels; a little optics, and it hides texture aliasing
AUTO_EXPOSURE_TARGET = 0.45  # mean image value the camera's auto exposure aims for, before the per-frame change


# ----------------------------------------------------------------------------------------------------------------
# scene description


@dataclass
class Material:
    """A texture placed on a surface: ``texel_m`` metres per texel along (s, t), ``offset`` in texels."""

    texture: int
    texel_m: tuple[float, float]
    offset: tuple[float, float] = (0.0, 0.0)


@dataclass
class Box:
    """A box rotated by ``yaw`` about the vertical axis: world = center + Rz(yaw) · local, |local| <= half.

    ``materials[f]`` is the material of face f = 2·axis + side, where side 0 is the +half face and side 1 the -half
    face (for boxes, a ray enters the +face when its local direction along that axis is negative).
    """

    center: np.ndarray  # (3,)
    half: np.ndarray  # (3,)
    yaw: float
    materials: tuple[int, int, int, int, int, int]
    kind: str = "box"

    def corners(self) -> np.ndarray:
        """(8, 3) world corners."""
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64) * self.half
        c, sn = math.cos(self.yaw), math.sin(self.yaw)
        R = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
        return self.center + s @ R.T

    def footprint(self, margin: float = 0.0) -> tuple[float, float, float, float]:
        """World xy AABB (x0, y0, x1, y1) of the box, grown by ``margin``."""
        cr = self.corners()
        return (cr[:, 0].min() - margin, cr[:, 1].min() - margin, cr[:, 0].max() + margin, cr[:, 1].max() + margin)


@dataclass
class Scene:
    """A room (object 0) and its boxes (objects 1..B), textures, materials and lights.

    The room's face f = 2·axis + side has side 0 at coordinate 0 and side 1 at L: faces 0..3 are walls, 4 the floor,
    5 the ceiling. Surface id of a pixel = 6·object + face.
    """

    name: str
    size: np.ndarray  # (3,) Lx, Ly, Lz
    boxes: list[Box]
    textures: list[tx.Texture]
    materials: list[Material]
    room_materials: tuple[int, int, int, int, int, int]
    light_pos: np.ndarray  # (L, 3)
    light_rgb: np.ndarray  # (L, 3)
    ambient: float
    max_range: float
    light_r0: float = 2.5
    _arrays: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def arrays(self) -> dict[str, np.ndarray]:
        """Per-object parameters as arrays (object 0 = room) for vectorised lookups."""
        if not self._arrays:
            centers = [self.size / 2.0] + [b.center for b in self.boxes]
            halves = [self.size / 2.0] + [b.half for b in self.boxes]
            yaws = [0.0] + [b.yaw for b in self.boxes]
            # the room's faces are numbered by the side a ray exits through; boxes by the side it enters
            mats = [self.room_materials] + [b.materials for b in self.boxes]
            self._arrays = {
                "center": np.asarray(centers, np.float32),
                "half": np.asarray(halves, np.float32),
                "cos": np.cos(np.asarray(yaws)).astype(np.float32),
                "sin": np.sin(np.asarray(yaws)).astype(np.float32),
                "surface_material": np.asarray(mats, np.int32).reshape(-1),
            }
        return self._arrays

    def surface_family(self, surface: np.ndarray) -> np.ndarray:
        """Texture family ("distinctive" / "repetitive" / "plain") of each surface id."""
        mats = self.arrays()["surface_material"][surface]
        fam = np.array([self.textures[m.texture].family for m in self.materials])
        return fam[mats]


# ----------------------------------------------------------------------------------------------------------------
# scene generation


class _Builder:
    """Collects textures and materials while a scene is assembled."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.textures: list[tx.Texture] = []
        self.materials: list[Material] = []
        # Repetitive bank: 3 patterns, each at 2–3 physical periods (factor 2 or 3 apart), used in this order so
        # that the first repetitive surfaces already share a pattern at different scales.
        kinds = rng.choice(np.array(tx.REPETITIVE_KINDS), 3, replace=False)
        self.rep_slots: list[tuple[int, float]] = []
        per_pattern = []
        for kind in kinds:
            t = self._add_texture(tx.texture_repetitive(rng, str(kind), 64))
            base = float(rng.uniform(0.06, 0.14))
            factor = float(rng.choice([2.0, 3.0]))
            n = int(rng.integers(2, 4))
            per_pattern.append([(t, base * factor ** k) for k in range(n)])
        for k in range(3):
            self.rep_slots += [per_pattern[k][0], per_pattern[k][-1]]
        for k in range(3):
            self.rep_slots += per_pattern[k][1:-1]
        self.rep_next = 0

    def _add_texture(self, tex: tx.Texture) -> int:
        self.textures.append(tex)
        return len(self.textures) - 1

    def _material(self, texture: int, texel_m: tuple[float, float]) -> int:
        h, w = self.textures[texture].shape
        off = (float(self.rng.uniform(0, w)), float(self.rng.uniform(0, h)))
        self.materials.append(Material(texture, (float(texel_m[0]), float(texel_m[1])), off))
        return len(self.materials) - 1

    def repetitive(self) -> int:
        tex, period = self.rep_slots[self.rep_next % len(self.rep_slots)]
        self.rep_next += 1
        return self._material(tex, (period / 64.0, period / 64.0))

    def distinctive(self, kind: str | None = None) -> int:
        rng = self.rng
        kind = kind or str(rng.choice(["noise", "blobs", "wood"]))
        if kind == "noise":
            t = self._add_texture(tx.texture_noise(rng, 256))
            texel = float(rng.uniform(0.006, 0.015))
        elif kind == "wood":
            t = self._add_texture(tx.texture_wood(rng, 256))
            texel = float(rng.uniform(0.003, 0.006))
        else:
            t = self._add_texture(tx.texture_blobs(rng, 512))
            texel = float(rng.uniform(0.004, 0.008))
        return self._material(t, (texel, texel))

    def plain(self, dark: bool = False, light: bool = False) -> int:
        rng = self.rng
        if dark:
            color = tx.random_color(rng, 0.015, 0.05, 0.3)
        elif light:
            color = tx.random_color(rng, 0.75, 0.95, 0.1)
        else:
            color = None
        t = self._add_texture(tx.texture_plain(rng, color, 128, float(rng.uniform(0.01, 0.03))))
        return self._material(t, (0.02, 0.02))

    def poster(self, width_m: float, height_m: float) -> int:
        tw, th = 256, int(round(256 * height_m / width_m))
        t = self._add_texture(tx.texture_poster(self.rng, tw, max(th, 16)))
        m = Material(t, (width_m / tw, height_m / max(th, 16)), (-0.5, -0.5))
        self.materials.append(m)
        return len(self.materials) - 1

    def surface(self, p_rep: float, p_dist: float, p_dark: float = 0.0) -> int:
        """A random material: repetitive with p_rep, distinctive with p_dist, else plain (dark with p_dark)."""
        r = self.rng.uniform()
        if r < p_rep:
            return self.repetitive()
        if r < p_rep + p_dist:
            return self.distinctive()
        return self.plain(dark=bool(self.rng.uniform() < p_dark))


def _overlaps(fp: tuple[float, float, float, float], others: list[tuple[float, float, float, float]]) -> bool:
    return any(fp[0] < o[2] and o[0] < fp[2] and fp[1] < o[3] and o[1] < fp[3] for o in others)


def _inside_room(fp: tuple[float, float, float, float], size: np.ndarray, margin: float = -1e-6) -> bool:
    return fp[0] >= margin and fp[1] >= margin and fp[2] <= size[0] - margin and fp[3] <= size[1] - margin


def _wall_length(wall: int, size: np.ndarray) -> float:
    """Length of wall 0..3 (x=0, x=Lx: along y; y=0, y=Ly: along x)."""
    return float(size[1] if wall < 2 else size[0])


def _against_wall(wall: int, size: np.ndarray, along: float, width: float, depth: float, height: float,
                  z0: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Centre and half-size of an axis-aligned box of (width along the wall, depth into the room, height)."""
    axis = 0 if wall < 2 else 1  # the wall's normal axis
    inward = 1.0 if wall in (0, 2) else -1.0
    wall_coord = 0.0 if wall in (0, 2) else size[axis]
    center = np.zeros(3)
    half = np.zeros(3)
    center[axis] = wall_coord + inward * depth / 2.0
    half[axis] = depth / 2.0
    center[1 - axis] = along
    half[1 - axis] = width / 2.0
    center[2] = z0 + height / 2.0
    half[2] = height / 2.0
    return center, half


def _front_face(wall: int) -> int:
    """Face (2·axis + side) of a box on wall 0..3 that looks into the room.

    Wall 0 (x=0) items face +x: their +half face along x, face 0; wall 1 faces -x: face 1; walls 2, 3 likewise
    along y: faces 2, 3. So the face index equals the wall index.
    """
    return wall


def _rot_point(cx: float, cy: float, yaw: float, lx: float, ly: float, z: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([cx + c * lx - s * ly, cy + s * lx + c * ly, z])


def make_scene(seed: int | Sequence[int], name: str = "synth") -> Scene:
    """A random room with furniture, textures and lights, fully determined by ``seed``.

    Furniture: 2–4 cabinets/shelves against the walls, 1–2 tables (top, four legs, 0–3 objects of 8–35 cm on top),
    1–3 free-standing crates (20–90 cm, any yaw), a door and 2–5 posters on the walls. Materials are drawn only for
    placed items, so every texture in the scene is used.
    """
    rng = np.random.default_rng(seed)
    size = np.array([rng.uniform(3.0, 6.0), rng.uniform(3.0, 6.0), rng.uniform(2.5, 3.2)])
    b = _Builder(rng)

    # room: walls 0..3 (x=0, x=Lx, y=0, y=Ly), floor 4, ceiling 5
    floor = b.repetitive() if rng.uniform() < 0.6 else b.distinctive("wood")
    ceiling = b.plain(light=True)
    wall_kinds = ["rep", "plain", "plain", "dist"]
    rng.shuffle(wall_kinds)
    if rng.uniform() < 0.5:
        wall_kinds[wall_kinds.index("plain")] = "rep"
    walls = [b.repetitive() if k == "rep" else b.distinctive("noise") if k == "dist" else b.plain()
             for k in wall_kinds]
    room_materials = (walls[0], walls[1], walls[2], walls[3], floor, ceiling)

    boxes: list[Box] = []
    footprints: list[tuple[float, float, float, float]] = []

    def free_footprint(box: Box, margin: float = 0.05) -> bool:
        return _inside_room(box.footprint(), size) and not _overlaps(box.footprint(margin), footprints)

    def place(box: Box, mats: Sequence[int], footprint: bool = True) -> None:
        box.materials = tuple(int(m) for m in mats)  # type: ignore[assignment]
        boxes.append(box)
        if footprint:
            footprints.append(box.footprint(0.05))

    # cabinets / shelves against the walls
    for _ in range(int(rng.integers(2, 5))):
        for _try in range(20):
            wall = int(rng.integers(0, 4))
            length = _wall_length(wall, size)
            width, depth, height = rng.uniform(0.5, 1.6), rng.uniform(0.3, 0.6), rng.uniform(0.5, 2.0)
            if width + 0.1 > length:
                continue
            along = rng.uniform(width / 2 + 0.05, length - width / 2 - 0.05)
            box = Box(*_against_wall(wall, size, along, width, depth, height), 0.0, (0,) * 6, "cabinet")
            if free_footprint(box):
                mats = [b.surface(0.4, 0.3, 0.4)] * 6
                if rng.uniform() < 0.5:  # a different top
                    mats[4] = b.surface(0.3, 0.3)
                place(box, mats)
                break

    # tables: a top on four legs, rotated about z; small objects on top
    for _ in range(int(rng.integers(1, 3))):
        for _try in range(20):
            w, d, hgt = rng.uniform(0.8, 1.6), rng.uniform(0.6, 0.9), rng.uniform(0.7, 0.78)
            yaw = float(rng.uniform(0, np.pi))
            cx, cy = rng.uniform(0.5, size[0] - 0.5), rng.uniform(0.5, size[1] - 0.5)
            thick = 0.04
            top = Box(np.array([cx, cy, hgt - thick / 2]), np.array([w / 2, d / 2, thick / 2]), yaw, (0,) * 6,
                      "table-top")
            if not free_footprint(top):
                continue
            top_mat = b.distinctive("wood") if rng.uniform() < 0.5 else b.surface(0.5, 0.2)
            leg_mat = b.plain(dark=bool(rng.uniform() < 0.5))
            place(top, [top_mat] * 5 + [leg_mat])  # underside like the legs
            for sx in (-1, 1):
                for sy in (-1, 1):
                    leg = Box(_rot_point(cx, cy, yaw, sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), (hgt - thick) / 2),
                              np.array([0.025, 0.025, (hgt - thick) / 2]), yaw, (0,) * 6, "table-leg")
                    place(leg, [leg_mat] * 6, footprint=False)
            for _k in range(int(rng.integers(0, 4))):  # objects on the table, several sizes
                ow, od, oh = rng.uniform(0.08, 0.35), rng.uniform(0.08, 0.35), rng.uniform(0.05, 0.4)
                if ow > w * 0.8 or od > d * 0.8:
                    continue
                px, py = rng.uniform(-w / 2 + ow / 2, w / 2 - ow / 2), rng.uniform(-d / 2 + od / 2, d / 2 - od / 2)
                obj = Box(_rot_point(cx, cy, yaw, px, py, hgt + oh / 2), np.array([ow / 2, od / 2, oh / 2]),
                          yaw + float(rng.uniform(-0.5, 0.5)), (0,) * 6, "object")
                place(obj, [b.surface(0.45, 0.45, 0.3)] * 6, footprint=False)
            break

    # free-standing crates at several sizes, any yaw
    for _ in range(int(rng.integers(1, 4))):
        for _try in range(20):
            sz = rng.uniform(0.2, 0.9, 3) * np.array([1.0, 1.0, 1.1])
            c = np.array([rng.uniform(0.4, size[0] - 0.4), rng.uniform(0.4, size[1] - 0.4), sz[2] / 2])
            box = Box(c, sz / 2, float(rng.uniform(0, np.pi)), (0,) * 6, "crate")
            if free_footprint(box):
                place(box, [b.surface(0.45, 0.35, 0.3)] * 6)
                break

    # a door and posters: thin boxes on the walls, clear of cabinets and of each other
    def wall_slot(wall: int, width: float, height: float, z0: float, thick: float, kind: str) -> Box | None:
        length = _wall_length(wall, size)
        if width + 0.1 > length:
            return None
        along = rng.uniform(width / 2 + 0.05, length - width / 2 - 0.05)
        box = Box(*_against_wall(wall, size, along, width, thick, height, z0), 0.0, (0,) * 6, kind)
        lo, hi = box.center - box.half, box.center + box.half
        for o in boxes:
            if o.kind in ("cabinet", "door", "poster"):
                olo, ohi = o.center - o.half - 0.02, o.center + o.half + 0.02
                if np.all(lo < ohi) and np.all(olo < hi):
                    return None
        return box

    for _try in range(20):
        wall = int(rng.integers(0, 4))
        door = wall_slot(wall, 0.9, 2.05, 0.0, 0.04, "door")
        if door is not None:
            place(door, [b.distinctive("wood") if rng.uniform() < 0.5 else b.plain()] * 6, footprint=False)
            break
    for _ in range(int(rng.integers(2, 6))):
        for _try in range(20):
            wall = int(rng.integers(0, 4))
            pw, ph = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
            poster = wall_slot(wall, pw, ph, rng.uniform(0.8, size[2] - ph - 0.2), 0.015, "poster")
            if poster is not None:
                mats = [b.plain(dark=bool(rng.uniform() < 0.3))] * 6  # the frame
                mats[_front_face(wall)] = b.poster(pw, ph)
                place(poster, mats, footprint=False)
                break

    n_lights = int(rng.integers(1, 3))
    light_pos = np.stack([np.array([rng.uniform(0.3, size[0] - 0.3), rng.uniform(0.3, size[1] - 0.3),
                                    size[2] - 0.15]) for _ in range(n_lights)])
    tint = np.stack([np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.8, 1.0)]) for _ in range(n_lights)])
    light_rgb = tint * rng.uniform(0.9, 1.3) / n_lights ** 0.5
    return Scene(name=name, size=size, boxes=boxes, textures=b.textures, materials=b.materials,
                 room_materials=room_materials, light_pos=light_pos, light_rgb=light_rgb.astype(np.float32),
                 ambient=float(rng.uniform(0.3, 0.45)), max_range=float(rng.uniform(6.0, 8.0)))


# ----------------------------------------------------------------------------------------------------------------
# ray casting


@dataclass
class Hits:
    """Ray-cast result for N rays (or an (H, W) image, flattened to N = H·W row-major).

    ``t``: ray parameter (for primary rays with direction K⁻¹[u, v, 1] rotated to the world, t is the camera z);
    ``obj`` (N,) int32 (0 = room); ``axis`` (N,) int8 axis of the hit face in the object frame; the derived
    ``face`` (N,) int8, ``surface`` (N,) int32 = 6·obj + face, ``point`` (N, 3) world, ``normal`` (N, 3) world unit
    normal facing the ray, ``uv`` (N, 2) surface coordinates in metres, ``cos`` (N,) |n·ray| / |ray|.
    """

    t: np.ndarray
    obj: np.ndarray
    axis: np.ndarray
    face: np.ndarray | None = None
    surface: np.ndarray | None = None
    point: np.ndarray | None = None
    normal: np.ndarray | None = None
    uv: np.ndarray | None = None
    cos: np.ndarray | None = None


def _rotate_to_local(x: np.ndarray | float, y: np.ndarray | float, c: float, s: float):
    """World xy -> box-local xy for a box with yaw (cos c, sin s): local = Rz(-yaw) · world."""
    return c * x + s * y, -s * x + c * y


def _slab_exit(o: Sequence, d: Sequence, half: np.ndarray):
    """Exit parameter and axis of rays (origin o, direction d, per-axis arrays/scalars) from the box |x| <= half."""
    t_out = None
    ax_out = None
    for a in range(3):
        inv = 1.0 / d[a]
        t1 = (-half[a] - o[a]) * inv
        t2 = (half[a] - o[a]) * inv
        hi = np.maximum(t1, t2)
        if t_out is None:
            t_out = hi
            ax_out = np.zeros(np.shape(hi), np.int8)
        else:
            m = hi < t_out
            t_out = np.where(m, hi, t_out)
            ax_out = np.where(m, np.int8(a), ax_out)
    return t_out, ax_out


def _slab_enter(o: Sequence, d: Sequence, half: np.ndarray):
    """Entry parameter, exit parameter and entry axis of rays against the box |x| <= half (slab test)."""
    t_in = t_out = ax_in = None
    for a in range(3):
        inv = 1.0 / d[a]
        t1 = (-half[a] - o[a]) * inv
        t2 = (half[a] - o[a]) * inv
        lo = np.minimum(t1, t2)
        hi = np.maximum(t1, t2)
        if t_in is None:
            t_in, t_out = lo, hi
            ax_in = np.zeros(np.shape(lo), np.int8)
        else:
            m = lo > t_in
            t_in = np.where(m, lo, t_in)
            ax_in = np.where(m, np.int8(a), ax_in)
            t_out = np.minimum(t_out, hi)
    return t_in, t_out, ax_in


def cast_rays(scene: Scene, origins: np.ndarray, dirs: np.ndarray) -> Hits:
    """Nearest hit of each ray inside the room. origins (N, 3) or (3,), dirs (N, 3) (any length, non-zero).

    Origins must lie inside the room and outside every box. Plain vectorised version (no culling).
    """
    dirs = np.asarray(dirs, np.float32)
    origins = np.broadcast_to(np.asarray(origins, np.float32), dirs.shape)
    arr = scene.arrays()
    with np.errstate(divide="ignore", invalid="ignore"):
        o = [origins[:, k] - arr["center"][0, k] for k in range(3)]
        d = [dirs[:, k] for k in range(3)]
        t, axis = _slab_exit(o, d, arr["half"][0])
        t = np.asarray(t, np.float32).copy()
        obj = np.zeros(t.shape, np.int32)
        axis = np.asarray(axis, np.int8).copy()
        for i in range(1, len(arr["center"])):
            c, s = float(arr["cos"][i]), float(arr["sin"][i])
            q = [origins[:, k] - arr["center"][i, k] for k in range(3)]
            ox, oy = _rotate_to_local(q[0], q[1], c, s)
            dx, dy = _rotate_to_local(d[0], d[1], c, s)
            t_in, t_out, ax = _slab_enter([ox, oy, q[2]], [dx, dy, d[2]], arr["half"][i])
            hit = (t_in <= t_out) & (t_in > 1e-6) & (t_in < t)
            t[hit] = t_in[hit]
            obj[hit] = i
            axis[hit] = ax[hit]
    return Hits(t=t, obj=obj, axis=axis)


def _box_pixel_rect(corners_world: np.ndarray, pose: np.ndarray, K: np.ndarray, height: int,
                    width: int) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (v0, v1, u0, u1) that contains the box's image; None if it cannot be seen.

    Conservative: a box partly behind the camera gets the whole image. A convex box in front of the camera projects
    inside the convex hull of its projected corners, so their bounding rectangle (plus a pixel) is safe.
    """
    R, o = pose[:3, :3], pose[:3, 3]
    pc = (corners_world - o) @ R  # (8, 3) camera frame
    z = pc[:, 2]
    if np.all(z <= 1e-3):
        return None
    if np.any(z <= 1e-3):
        return 0, height, 0, width
    u = K[0, 0] * pc[:, 0] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, width)
    v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


_RAY_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _pixel_rays(K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(W,) x/z and (H,) y/z of the pixel centres' rays, cached per (K, size)."""
    key = (tuple(np.round(K.reshape(-1), 9)), height, width)
    if key not in _RAY_CACHE:
        xs = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
        ys = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = (xs, ys)
    return _RAY_CACHE[key]


def camera_rays(pose: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """World directions R·K⁻¹[u, v, 1] of all pixels, (H, W, 3) float32 (z-component in the camera is 1)."""
    xs, ys = _pixel_rays(K, height, width)
    R = pose[:3, :3].astype(np.float32)
    return (xs[None, :, None] * R[:, 0] + ys[:, None, None] * R[:, 1] + R[:, 2]).astype(np.float32)


def cast_image(scene: Scene, pose: np.ndarray, K: np.ndarray, height: int, width: int,
               dirs: np.ndarray | None = None) -> Hits:
    """Primary rays of all pixels (fast path: each box is tested only over its projected pixel rectangle).

    ``pose`` is camera-to-world (4, 4). Returns flattened (H·W,) hits; ``t`` is the camera-frame depth z.
    Same result as :func:`cast_rays` on :func:`camera_rays` (tests check it); ``dirs`` may pass those rays in.
    """
    pose = np.asarray(pose, np.float64)
    K = np.asarray(K, np.float64)
    dw = camera_rays(pose, K, height, width) if dirs is None else dirs.reshape(height, width, 3)
    d = [np.ascontiguousarray(dw[..., k]) for k in range(3)]
    origin = pose[:3, 3]
    arr = scene.arrays()
    with np.errstate(divide="ignore", invalid="ignore"):
        o = [np.float32(origin[k] - arr["center"][0, k]) for k in range(3)]
        t, axis = _slab_exit(o, d, arr["half"][0])
        t = np.asarray(t, np.float32).copy()
        axis = np.asarray(axis, np.int8).copy()
        obj = np.zeros((height, width), np.int32)
        for i, box in enumerate(scene.boxes, start=1):
            rect = _box_pixel_rect(box.corners(), pose, K, height, width)
            if rect is None:
                continue
            sl = (slice(rect[0], rect[1]), slice(rect[2], rect[3]))
            c, s = float(arr["cos"][i]), float(arr["sin"][i])
            q = origin - box.center
            ox, oy = _rotate_to_local(q[0], q[1], c, s)
            dx, dy = _rotate_to_local(d[0][sl], d[1][sl], c, s)
            t_in, t_out, ax = _slab_enter([np.float32(ox), np.float32(oy), np.float32(q[2])],
                                          [dx, dy, d[2][sl]], arr["half"][i])
            tv = t[sl]
            hit = (t_in <= t_out) & (t_in > 1e-6) & (t_in < tv)
            tv[hit] = t_in[hit]
            obj[sl][hit] = i
            axis[sl][hit] = ax[hit]
    return Hits(t=t.reshape(-1), obj=obj.reshape(-1), axis=axis.reshape(-1))


def cast_ray_reference(scene: Scene, origin: np.ndarray, direction: np.ndarray) -> tuple[float, int, int]:
    """Oracle for one ray, by a different method: intersect every face rectangle's plane, keep the nearest.

    Returns (t, object, face). Plain Python, float64; for tests.
    """
    best = (math.inf, -1, -1)
    objects = [(scene.size / 2.0, scene.size / 2.0, 0.0, True)] + [(b.center, b.half, b.yaw, False)
                                                                    for b in scene.boxes]
    for i, (center, half, yaw, is_room) in enumerate(objects):
        c, s = math.cos(yaw), math.sin(yaw)
        q = np.asarray(origin, np.float64) - center
        o = np.array([c * q[0] + s * q[1], -s * q[0] + c * q[1], q[2]])
        dd = np.asarray(direction, np.float64)
        d = np.array([c * dd[0] + s * dd[1], -s * dd[0] + c * dd[1], dd[2]])
        for a in range(3):
            if d[a] == 0.0:
                continue
            for sign in (1.0, -1.0):
                t = (sign * half[a] - o[a]) / d[a]
                if t <= 1e-6 or t >= best[0]:
                    continue
                p = o + t * d
                others = [k for k in range(3) if k != a]
                if all(abs(p[k]) <= half[k] + 1e-9 for k in others):
                    if is_room:  # inside the room: the face the ray leaves through; side 1 is at +L
                        face = 2 * a + (1 if sign > 0 else 0)
                    else:  # entering a box from outside: +face is side 0
                        face = 2 * a + (0 if sign > 0 else 1)
                    best = (t, i, face)
    return best


def surface_attributes(scene: Scene, hits: Hits, origins: np.ndarray, dirs: np.ndarray) -> Hits:
    """Fill ``face``, ``surface``, ``point``, ``normal``, ``uv`` and ``cos`` of ``hits`` (N rays).

    Surface coordinates (metres, from the face's corner): x-faces (y, z↓), y-faces (x, z↓), z-faces (x, y), so
    textures stand upright on vertical faces.
    """
    arr = scene.arrays()
    dirs = np.asarray(dirs, np.float32).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(origins, np.float32), dirs.shape)
    obj, axis = hits.obj, hits.axis.astype(np.int64)
    p = origins + hits.t[:, None] * dirs
    cen, half = arr["center"][obj], arr["half"][obj]
    c, s = arr["cos"][obj], arr["sin"][obj]
    q = p - cen
    pl = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)
    dl = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], 1)
    rows = np.arange(len(obj))
    dax = dl[rows, axis]
    # room: side 1 = the +L face (a ray leaves through it when dax > 0); box: side 1 = -half face (entered when dax>0)
    face = (2 * axis + (dax > 0)).astype(np.int8)
    nl = np.zeros_like(pl)
    nl[rows, axis] = -np.sign(dax)
    normal = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], 1)
    su = np.where(axis == 0, pl[:, 1] + half[:, 1], pl[:, 0] + half[:, 0])
    sv = np.where(axis == 2, pl[:, 1] + half[:, 1], half[:, 2] - pl[:, 2])
    dn = np.linalg.norm(dirs, axis=1)
    hits.face = face
    hits.surface = (obj * 6 + face).astype(np.int32)
    hits.point = p.astype(np.float32)
    hits.normal = normal.astype(np.float32)
    hits.uv = np.stack([su, sv], 1).astype(np.float32)
    hits.cos = (np.abs(dax) / np.maximum(dn, 1e-12)).astype(np.float32)
    return hits


# ----------------------------------------------------------------------------------------------------------------
# rendering and the sensor model


@dataclass
class Frame:
    """One rendered view. ``color`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres (sensor output, 0 = invalid);
    ``depth_true`` (H, W) exact camera z; ``surface`` (H, W) int32; ``normal`` (H, W, 3) world; ``albedo_luma``
    (H, W)."""

    color: np.ndarray
    depth: np.ndarray
    depth_true: np.ndarray
    surface: np.ndarray
    normal: np.ndarray
    albedo_luma: np.ndarray


def shade_albedo(scene: Scene, hits: Hits, focal: float) -> np.ndarray:
    """(N, 3) albedo by sampling each visible material's texture at a mip level from the pixel footprint."""
    arr = scene.arrays()
    mat = arr["surface_material"][hits.surface]
    # metres per pixel on the surface, stretched at grazing angles
    footprint = hits.t / focal / np.maximum(hits.cos, 0.25)
    albedo = np.empty((len(mat), 3), np.float32)
    order = np.argsort(mat, kind="stable")
    sm = mat[order]
    bounds = np.flatnonzero(np.diff(sm)) + 1
    for idx in np.split(order, bounds):
        if idx.size == 0:
            continue
        m = scene.materials[int(mat[idx[0]])]
        tex = scene.textures[m.texture]
        s = hits.uv[idx, 0] / m.texel_m[0] + m.offset[0]
        t = hits.uv[idx, 1] / m.texel_m[1] + m.offset[1]
        texels = footprint[idx] / min(m.texel_m)
        level = np.floor(np.log2(np.maximum(texels, 1.0)) + 0.5).astype(np.int64)
        albedo[idx] = tx.sample_texture(tex, s, t, level)
    return albedo


def lambert(scene: Scene, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 3) RGB irradiance: ambient + Σ_lights light·max(0, n·l)·r0²/(r0² + d²) (no shadows)."""
    out = np.full((len(points), 3), scene.ambient, np.float32)
    r0 = scene.light_r0 ** 2
    for lp, lc in zip(scene.light_pos.astype(np.float32), scene.light_rgb):
        v = lp - points
        d2 = np.einsum("ij,ij->i", v, v)
        ndl = np.maximum(np.einsum("ij,ij->i", normals, v), 0.0) / np.sqrt(d2)
        out += (ndl * (r0 / (r0 + d2)))[:, None] * lc[None, :]
    return out


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Kinect-like depth noise σ_z(z) = 1.2 mm + 1.9 mm·(z − 0.4 m)² (metres)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def sensor_depth(z: np.ndarray, cos: np.ndarray, luma: np.ndarray, max_range: float,
                 rng: np.random.Generator, surface: np.ndarray | None = None) -> np.ndarray:
    """(H, W) exact depth -> sensor depth: noise, grazing/dark/edge holes, dropout blobs, range limits.

    ``cos`` = |n·ray|, ``luma`` the albedo luminance, ``surface`` the surface ids (edge holes only appear where the
    surface changes with a depth jump: occlusion boundaries, not slanted planes).
    """
    h, w = z.shape
    out = z + rng.standard_normal(z.shape).astype(np.float32) * depth_sigma(z).astype(np.float32)
    u = rng.random((4, h, w), dtype=np.float32)
    drop = u[0] < np.clip((GRAZING_COS[1] - cos) / (GRAZING_COS[1] - GRAZING_COS[0]), 0.0, 1.0)
    drop |= u[1] < 0.9 * np.clip((DARK_LUMA[1] - luma) / (DARK_LUMA[1] - DARK_LUMA[0]), 0.0, 1.0)
    k = np.ones((3, 3), np.uint8)
    if surface is not None:  # depth-edge shadows of a structured-light sensor
        sf = surface.astype(np.float32)
        boundary = cv2.dilate(sf, k) != cv2.erode(sf, k)
        jump = cv2.dilate(z, k) - cv2.erode(z, k)
        drop |= boundary & (jump > 0.03 * z + 0.02) & (u[2] < 0.6)
    drop |= (z > max_range) | (z < MIN_RANGE)
    blobs = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.poisson(1.2))):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        ax = (max(1, int(rng.uniform(0.01, 0.06) * w)), max(1, int(rng.uniform(0.01, 0.06) * w)))
        cv2.ellipse(blobs, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    drop |= blobs.astype(bool) & (u[3] < 0.9)
    out[drop] = 0.0
    return np.maximum(out, 0.0).astype(np.float32)


def auto_exposure(radiance: np.ndarray, target: float = AUTO_EXPOSURE_TARGET) -> float:
    """Gain that brings the mean radiance of (H, W, 3) ``radiance`` to ``target`` (clipped to [0.5, 4])."""
    return float(np.clip(target / max(float(radiance.mean()), 1e-3), 0.5, 4.0))


def sensor_color(radiance: np.ndarray, exposure: float, rng: np.random.Generator | None) -> np.ndarray:
    """(H, W, 3) linear radiance -> uint8: auto exposure × ``exposure``, slight blur, colour noise (if rng),
    quantisation."""
    gain = auto_exposure(radiance) * exposure
    img = cv2.GaussianBlur(radiance * np.float32(gain), (0, 0), BLUR_SIGMA)
    if rng is not None:
        img = img + rng.standard_normal(img.shape).astype(np.float32) * np.float32(COLOR_NOISE)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def render_frame(scene: Scene, pose: np.ndarray, K: np.ndarray, height: int, width: int, noise: bool = True,
                 rng: np.random.Generator | None = None, exposure: float = 1.0) -> Frame:
    """Render one view of ``scene`` from camera-to-world ``pose`` (4, 4) with intrinsics ``K`` (3, 3).

    ``noise=False`` gives an ideal sensor: exact depth everywhere (no noise, holes or range limit) and no colour
    noise; ``exposure`` is still applied. With ``noise=True`` an ``rng`` drives the sensor model.
    """
    K = np.asarray(K, np.float64)
    pose = np.asarray(pose, np.float64)
    dirs = camera_rays(pose, K, height, width)
    hits = cast_image(scene, pose, K, height, width, dirs)
    dirs = dirs.reshape(-1, 3)
    surface_attributes(scene, hits, pose[:3, 3], dirs)
    focal = 0.5 * (K[0, 0] + K[1, 1])
    albedo = shade_albedo(scene, hits, focal)
    radiance = albedo * lambert(scene, hits.point, hits.normal)
    luma = (albedo @ np.array([0.2125, 0.7154, 0.0721], np.float32)).reshape(height, width)
    z = hits.t.reshape(height, width).astype(np.float32)
    if noise:
        rng = rng if rng is not None else np.random.default_rng(0)
        depth = sensor_depth(z, hits.cos.reshape(height, width), luma, scene.max_range, rng,
                             hits.surface.reshape(height, width))
        color = sensor_color(radiance.reshape(height, width, 3), exposure, rng)
    else:
        depth = z.copy()
        color = sensor_color(radiance.reshape(height, width, 3), exposure, None)
    return Frame(color=color, depth=depth, depth_true=z, surface=hits.surface.reshape(height, width),
                 normal=hits.normal.reshape(height, width, 3), albedo_luma=luma)


# ----------------------------------------------------------------------------------------------------------------
# trajectories


def free_space(scene: Scene, points: np.ndarray, margin: float) -> np.ndarray:
    """(P,) bool: each (P, 3) point is inside the room and at least ``margin`` from walls, floor, ceiling and boxes
    (per-axis, in each box's frame)."""
    points = np.atleast_2d(points)
    ok = np.all((points > margin) & (points < scene.size - margin), axis=1)
    for b in scene.boxes:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        q = points - b.center
        lx, ly = c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1]
        inside = (np.abs(lx) < b.half[0] + margin) & (np.abs(ly) < b.half[1] + margin) & \
                 (np.abs(q[:, 2]) < b.half[2] + margin)
        ok &= ~inside
    return ok


def _catmull_rom(points: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom through points[1..-2] (points[0], points[-1] are phantoms); u in [0, len-3]."""
    i = np.clip(np.floor(u).astype(np.int64), 0, len(points) - 4)
    f = (u - i)[:, None]
    p0, p1, p2, p3 = points[i], points[i + 1], points[i + 2], points[i + 3]
    return 0.5 * (2 * p1 + (-p0 + p2) * f + (2 * p0 - 5 * p1 + 4 * p2 - p3) * f ** 2
                  + (-p0 + 3 * p1 - 3 * p2 + p3) * f ** 3)


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera-to-world (4, 4) at ``position`` looking at ``target`` (world z up, OpenCV camera), rolled by ``roll``."""
    f = target - position
    f = f / np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= max(np.linalg.norm(x), 1e-9)
    y = np.cross(f, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, f, position
    return T


def _pick_target(scene: Scene, origin: np.ndarray, prev: tuple[float, float] | None,
                 rng: np.random.Generator) -> np.ndarray | None:
    """A surface point 0.8–3.2 m away seen from ``origin``, its direction near the previous (yaw, pitch)."""
    n = 48
    if prev is None:
        yaw = rng.uniform(-np.pi, np.pi, n)
        pitch = rng.uniform(PITCH_RANGE[0], PITCH_RANGE[1], n)
    else:
        yaw = prev[0] + np.clip(rng.normal(0.0, TURN_SD, n), -MAX_TURN, MAX_TURN)
        pitch = np.clip(prev[1] + rng.normal(0.0, PITCH_SD, n), PITCH_RANGE[0], PITCH_RANGE[1])
    dirs = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    hits = cast_rays(scene, origin, dirs)
    ok = (hits.t > 0.8) & (hits.t < 3.2)
    if not ok.any():
        ok = (hits.t > 0.5) & (hits.t < 5.0)
        if not ok.any():
            return None
    # prefer 1.3–3 m (the paper's median depths are 1.2–2.3 m) and furniture over bare room faces
    good = ok & (hits.t > 1.3) & (hits.t < 3.0)
    pool = np.flatnonzero(good) if good.any() else np.flatnonzero(ok)
    objs = pool[hits.obj[pool] > 0]
    k = int(objs[0]) if objs.size and rng.uniform() < 0.5 else int(pool[0])
    return origin + hits.t[k] * dirs[k]


def _waypoint_walk(scene: Scene, start: np.ndarray, n: int, margin: float,
                   rng: np.random.Generator) -> list[np.ndarray] | None:
    """n waypoints from ``start``: steps of STEP_M metres, heading changing by N(0, 0.8 rad), each step's segment
    ``0.8·margin`` clear of obstacles. When blocked, turn anywhere; when still blocked, step back (up to 4n times)."""
    positions = [start]
    heading = rng.uniform(-np.pi, np.pi)
    backtracks = 0
    while len(positions) < n:
        nxt = None
        for attempt in range(40):
            h = heading + rng.normal(0.0, 0.8) if attempt < 20 else rng.uniform(-np.pi, np.pi)
            step = rng.uniform(STEP_M[0], STEP_M[1])
            cand = positions[-1] + np.array([step * math.cos(h), step * math.sin(h), rng.normal(0.0, 0.08)])
            cand[2] = np.clip(cand[2], 0.9, 1.9)
            line = positions[-1] + np.linspace(0, 1, 6)[:, None] * (cand - positions[-1])
            if free_space(scene, line, margin * 0.8).all():
                nxt, heading = cand, h
                break
        if nxt is not None:
            positions.append(nxt)
        elif len(positions) > 1 and backtracks < 4 * n:
            positions.pop()
            backtracks += 1
        else:
            return None
    return positions


def make_trajectory(scene: Scene, n_frames: int, seed: int | Sequence[int],
                    frames_per_waypoint: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Smooth hand-held camera path: (n_frames, 4, 4) camera-to-world poses and (n_frames,) exposure factors.

    Waypoints STEP_M (0.2–0.5 m) apart in free space at 0.9–1.9 m height, each looking at a surface 0.8–3.2 m away
    (preferably 1.3–3 m) and turning by N(0, TURN_SD) in yaw (at most MAX_TURN) and N(0, PITCH_SD) in pitch from the
    previous one; positions, targets and roll are Catmull-Rom interpolated over ``frames_per_waypoint`` frames
    (≈1.5–2 cm and ≈0.5–0.9° per frame on average), plus a few-millimetre hand shake.
    """
    rng = np.random.default_rng(seed)
    n_seg = max(1, math.ceil((n_frames - 1) / frames_per_waypoint))
    n_way = n_seg + 3  # n_seg + 1 real waypoints and one phantom at each end
    for attempt in range(200):
        margin = 0.45 if attempt < 100 else 0.3
        pos = None
        for _ in range(200):
            cand = np.array([rng.uniform(0, scene.size[0]), rng.uniform(0, scene.size[1]), rng.uniform(0.9, 1.9)])
            if free_space(scene, cand, margin)[0]:
                pos = cand
                break
        if pos is None:
            continue
        positions = _waypoint_walk(scene, pos, n_way, margin, rng)
        if positions is None:
            continue
        targets, rolls = [], []
        prev = None
        for p in positions:
            tgt = _pick_target(scene, p, prev, rng)
            if tgt is None:
                break
            v = tgt - p
            prev = (math.atan2(v[1], v[0]), math.atan2(v[2], math.hypot(v[0], v[1])))
            targets.append(tgt)
            rolls.append(rng.normal(0.0, math.radians(3.0)))
        if len(targets) < n_way:
            continue
        u = np.arange(n_frames, dtype=np.float64) / frames_per_waypoint
        P = _catmull_rom(np.asarray(positions), u)
        Tg = _catmull_rom(np.asarray(targets), u)
        Rl = _catmull_rom(np.asarray(rolls)[:, None], u)[:, 0]
        # hand shake: a few incommensurate sinusoids, millimetres and a fraction of a degree
        j = np.arange(n_frames)[:, None]
        freqs = rng.uniform(0.05, 0.3, (1, 3))
        phase = rng.uniform(0, 2 * np.pi, (3, 3))
        shake = np.stack([np.sin(2 * np.pi * freqs * j + phase[k]).sum(1) for k in range(3)], 1)
        P = P + 0.002 * shake
        if not free_space(scene, P, 0.25).all():
            continue
        # look directions must stay away from vertical and targets far enough from the camera
        fwd = Tg - P
        dist = np.linalg.norm(fwd, axis=1)
        if np.any(dist < 0.4) or np.any(np.abs(fwd[:, 2]) / dist > 0.85):
            continue
        Rl = Rl + math.radians(0.15) * np.sin(2 * np.pi * freqs[0, 0] * 1.7 * np.arange(n_frames) + phase[0, 0])
        poses = np.stack([look_at(P[i], Tg[i], Rl[i]) for i in range(n_frames)])
        # exposure: mean-reverting random walk in log space, within about ±15 %
        e = np.zeros(n_frames)
        for i in range(1, n_frames):
            e[i] = 0.9 * e[i - 1] + rng.normal(0.0, 0.03)
        exposure = np.exp(np.clip(e, -0.15, 0.15))
        return poses, exposure
    raise FsI2PError(f"{scene.name}: could not place a camera trajectory in the generated room")


# ----------------------------------------------------------------------------------------------------------------
# poses and files


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (w, x, y, z) unit quaternion with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.zeros(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def format_matrix(M: np.ndarray) -> str:
    return "".join(" ".join(f"{x:.9f}" for x in row) + "\n" for row in np.asarray(M, np.float64))


def scene_intrinsics(fmt: str, height: int, width: int) -> np.ndarray:
    """The dataset's K scaled (pixel-centre exact) from 640x480 to (height, width)."""
    K = K_7SCENES if fmt == "7scenes" else K_RGBDV2
    return scale_intrinsics(K, width / BASE_SIZE[1], height / BASE_SIZE[0])


@dataclass
class _Job:
    scene: int
    seq: int
    frame: int
    pose: np.ndarray
    exposure: float
    color_path: str
    depth_path: str


_WORKER_STATE: dict[str, Any] = {}


def _render_job(job: _Job) -> None:
    st = _WORKER_STATE
    rng = np.random.default_rng([st["seed"], 3, job.scene, job.seq, job.frame])
    frame = render_frame(st["scenes"][job.scene], job.pose, st["K"], st["height"], st["width"], noise=st["noise"],
                         rng=rng, exposure=job.exposure if st["noise"] else 1.0)
    write_image(job.color_path, frame.color)
    write_depth(job.depth_path, frame.depth)


def _init_worker(state: dict[str, Any]) -> None:
    _WORKER_STATE.clear()
    _WORKER_STATE.update(state)
    cv2.setNumThreads(1)


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise FsI2PError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        raise FsI2PError(f"{out}: output folder exists and is not empty")


def _split_frames(frames: int, sequences: int) -> list[int]:
    k = max(1, min(sequences, frames))
    return [frames // k + (1 if i < frames % k else 0) for i in range(k)]


def generate(out: str | os.PathLike, fmt: str = "7scenes", scenes: int = 2, frames: int = 100, seed: int = 0,
             height: int = 480, width: int = 640, sequences: int = 2, noise: bool = True, progress: bool = True,
             workers: int = 1, splits: dict[str, list[int]] | None = None, preset: str | None = None,
             sequence_splits: dict[str, list[int]] | None = None, first_sequence: int = 1) -> dict:
    """Render ``scenes`` rooms into ``out`` in the ``fmt`` layout; returns the description written to synth.json.

    ``frames`` is per scene: in 7scenes it is split over ``sequences`` sequences (seq-01 …); in rgbdv2 each scene is
    one sequence. Without ``splits``, a 7scenes scene lists its last sequence in TestSplit.txt and the others in
    TrainSplit.txt (one sequence: train only). With ``splits`` = {"train": [...], "val": [...], "test": [...]}
    (scene indices), every sequence of a scene goes to that scene's split (val ones in ValSplit.txt). With
    ``sequence_splits`` = {"train": [1, 2], "val": [3], "test": [4]} (1-based sequence numbers, 7scenes only), every
    scene lists those sequences in its split files: held-out sequences of seen rooms (the 7-Scenes protocol).
    ``first_sequence`` numbers (and seeds) the rendered sequences from there on: ``sequences=1, first_sequence=5``
    renders just sequence 5 of each room, exactly as a 5-sequence run of the same seed and frame count does.
    Output appears atomically: everything is written to a hidden folder beside ``out`` and renamed at the end.
    """
    if fmt not in FORMATS:
        raise FsI2PError(f"unknown synth format {fmt!r}; choose one of {', '.join(FORMATS)}")
    for label, v in (("--scenes", scenes), ("--frames", frames), ("--height", height), ("--width", width),
                     ("--sequences", sequences), ("--workers", workers), ("first_sequence", first_sequence)):
        if not isinstance(v, (int, np.integer)) or v < 1:
            raise FsI2PError(f"{label} must be a positive integer, got {v!r}")
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise FsI2PError(f"--seed must be a non-negative integer, got {seed!r}")
    if sequence_splits is not None and (splits is not None or fmt != "7scenes"):
        raise FsI2PError("sequence_splits needs the 7scenes layout and no scene splits")
    if fmt == "rgbdv2" and scenes > 99:
        raise FsI2PError("--scenes must be at most 99 for the rgbdv2 layout")
    out = Path(out)
    _check_out(out)
    K = scene_intrinsics(fmt, height, width)
    seq_frames = _split_frames(frames, sequences) if fmt == "7scenes" else [frames]

    # scenes, trajectories and the job list (cheap; rendering is the expensive part)
    t0 = time.perf_counter()
    scene_objs, jobs, desc_scenes = [], [], []
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        split_of: dict[int, str] = {}
        if splits is not None:
            for name in ("train", "val", "test"):
                for i in splits.get(name, []):
                    split_of[int(i)] = name
        for si in range(scenes):
            name = f"synth_{si:02d}" if fmt == "7scenes" else f"scene_{si + 1:02d}"
            scene = make_scene([seed, 1, si], name)
            scene_objs.append(scene)
            seq_desc = []
            for qi, nf in enumerate(seq_frames, start=first_sequence - 1):
                poses, exposure = make_trajectory(scene, nf, [seed, 2, si, qi])
                if fmt == "7scenes":
                    d = tmp / name / f"seq-{qi + 1:02d}"
                    d.mkdir(parents=True)
                    for fi in range(nf):
                        base = d / f"frame-{fi:06d}"
                        (d / f"frame-{fi:06d}.pose.txt").write_text(format_matrix(poses[fi]))
                        jobs.append(_Job(si, qi, fi, poses[fi], float(exposure[fi]), f"{base}.color.png",
                                         f"{base}.depth.png"))
                else:
                    d = tmp / "imgs" / name
                    d.mkdir(parents=True)
                    (tmp / "pc").mkdir(exist_ok=True)
                    lines = []
                    for fi in range(nf):
                        q = matrix_to_quaternion(poses[fi][:3, :3])
                        lines.append(" ".join(f"{x:.9f}" for x in list(q) + list(poses[fi][:3, 3])) + "\n")
                        jobs.append(_Job(si, qi, fi, poses[fi], float(exposure[fi]), str(d / f"{fi:05d}-color.png"),
                                         str(d / f"{fi:05d}-depth.png")))
                    (tmp / "pc" / f"{si + 1:02d}.pose").write_text("".join(lines))
                seq_desc.append({"sequence": f"seq-{qi + 1:02d}" if fmt == "7scenes" else name, "frames": nf})
            if fmt == "7scenes":
                names = [f"sequence{qi + first_sequence}" for qi in range(len(seq_frames))]
                if sequence_splits is not None:
                    which = "seen"
                    lists = {k: [f"sequence{i}" for i in sequence_splits.get(k, []) if f"sequence{i}" in names]
                             for k in ("train", "val", "test")}
                elif splits is not None:
                    which = split_of.get(si, "train")
                    lists = {k: (names if k == which else []) for k in ("train", "val", "test")}
                else:
                    which = "train+test" if len(names) > 1 else "train"
                    lists = {"train": names[:-1] if len(names) > 1 else names,
                             "test": names[-1:] if len(names) > 1 else [], "val": []}
                (tmp / name / "TrainSplit.txt").write_text("".join(f"{n}\n" for n in lists["train"]))
                (tmp / name / "TestSplit.txt").write_text("".join(f"{n}\n" for n in lists["test"]))
                (tmp / name / "ValSplit.txt").write_text("".join(f"{n}\n" for n in lists["val"]))
                (tmp / name / "camera-intrinsics.txt").write_text(format_matrix(K))
                for k, v in lists.items():
                    for qi, sd in enumerate(seq_desc):
                        if names[qi] in v:
                            sd["split"] = k
            else:
                which = split_of.get(si, "all")
            desc_scenes.append({"name": name, "room_size_m": [round(float(x), 4) for x in scene.size],
                                "boxes": len(scene.boxes), "split": which, "sequences": seq_desc})
        if fmt == "rgbdv2":
            (tmp / "camera-intrinsics.txt").write_text(format_matrix(K))

        desc = {
            "synth_version": SYNTH_VERSION, "preset": preset, "format": fmt, "seed": int(seed),
            "scenes": scenes, "frames_per_scene": frames, "sequences_per_scene": len(seq_frames),
            "height": height, "width": width, "noise": bool(noise),
            "K": [[round(float(x), 9) for x in row] for row in K],
            "depth": {"png": "uint16", "units_per_metre": 1000, "invalid": 0},
            "pose": "camera-to-world",
            "scene_list": desc_scenes,
        }
        if splits is not None:
            desc["splits"] = {k: [s["name"] for i, s in enumerate(desc_scenes) if split_of.get(i) == k]
                              for k in ("train", "val", "test")}
        if fmt == "7scenes":  # the same, per sequence ("synth_00/seq-01"), for readers that want it spelled out
            desc["sequence_splits"] = {k: [f"{s['name']}/{q['sequence']}" for s in desc_scenes for q in s["sequences"]
                                           if q.get("split") == k] for k in ("train", "val", "test")}

        state = {"scenes": scene_objs, "K": K, "height": height, "width": width, "noise": noise, "seed": int(seed)}
        _render_all(jobs, state, workers, progress)
        text = json.dumps(desc, indent=2) + "\n"
        (tmp / "synth.json").write_text(text)
        if preset is not None:
            (tmp / f"{preset}.json").write_text(text)
        _check_out(out)  # nobody filled it meanwhile
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    desc["seconds"] = time.perf_counter() - t0
    return desc


def _render_all(jobs: list[_Job], state: dict[str, Any], workers: int, progress: bool) -> None:
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc="synth frames", unit="frame", disable=not progress or not sys.stderr.isatty())
    try:
        if workers <= 1:
            _init_worker(state)
            for job in jobs:
                _render_job(job)
                bar.update(1)
        else:
            import multiprocessing as mp

            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ctx.Pool(workers, initializer=_init_worker, initargs=(state,)) as pool:
                for _ in pool.imap_unordered(_render_job, jobs, chunksize=4):
                    bar.update(1)
    finally:
        bar.close()


def generate_benchmark(out: str | os.PathLike, progress: bool = True, workers: int = 1,
                       preset: str = "benchmark") -> dict:
    """A fixed, versioned benchmark of :data:`PRESETS`: ``benchmark`` (:data:`BENCHMARK`, disjoint train/val/test
    rooms, RGB-D V2-like) or ``seen-rooms`` (:data:`SEEN_ROOMS`, held-out sequences of the training rooms)."""
    p = preset_spec(preset)
    if "train_scenes" in p:
        split_args: dict[str, Any] = {"splits": {"train": p["train_scenes"], "val": p["val_scenes"],
                                                 "test": p["test_scenes"]}}
    else:
        split_args = {"sequence_splits": {"train": p["train_sequences"], "val": p["val_sequences"],
                                          "test": p["test_sequences"]}}
    return generate(out, fmt=p["format"], scenes=p["scenes"], frames=p["frames_per_sequence"] * p["sequences"],
                    seed=p["seed"], height=p["height"], width=p["width"], sequences=p["sequences"],
                    noise=p["noise"], progress=progress, workers=workers, preset=p["name"], **split_args)


# ----------------------------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (must not exist or be empty)")
    parser.add_argument("--format", default=None, help="raw layout: 7scenes (default) or rgbdv2")
    parser.add_argument("--scenes", type=int, default=None, help="number of rooms (default 2)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames per scene (7scenes: split over --sequences sequences; default 100)")
    parser.add_argument("--sequences", type=int, default=None, help="7scenes: sequences per scene (default 2)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    parser.add_argument("--height", type=int, default=None, help="image height (default 480)")
    parser.add_argument("--width", type=int, default=None, help="image width (default 640)")
    parser.add_argument("--no-noise", action="store_true", help="ideal sensor: exact depth, no colour noise")
    parser.add_argument("--workers", type=int, default=1, help="render processes (default 1)")
    parser.add_argument("--preset", default=None,
                        help="a fixed synthetic benchmark (fixes all else): 'benchmark' (unseen test rooms) or "
                             "'seen-rooms' (held-out sequences of the training rooms, the 7-Scenes protocol)")


def run(args: argparse.Namespace) -> int:
    fixed = ("format", "scenes", "frames", "sequences", "seed", "height", "width")
    if args.preset is not None:
        preset_spec(args.preset)
        given = [f"--{k}" for k in fixed if getattr(args, k) is not None] + (["--no-noise"] if args.no_noise else [])
        if given:
            raise FsI2PError(f"--preset {args.preset} fixes {', '.join(given)}; leave them out")
        desc = generate_benchmark(args.out, workers=args.workers, preset=args.preset)
    else:
        def val(name: str, default: Any) -> Any:
            v = getattr(args, name)
            return default if v is None else v

        desc = generate(args.out, fmt=val("format", "7scenes"), scenes=val("scenes", 2), frames=val("frames", 100),
                        seed=val("seed", 0), height=val("height", 480), width=val("width", 640),
                        sequences=val("sequences", 2), noise=not args.no_noise, workers=args.workers)
    n = desc["scenes"] * desc["frames_per_scene"]
    print(f"wrote {desc['scenes']} scenes, {n} frames at {desc['width']}x{desc['height']} ({desc['format']}) to "
          f"{args.out} in {desc['seconds']:.1f} s")
    return 0

"""Procedural rooms for the synthetic benchmark: records (:class:`Box`, :class:`Scene`) and :func:`make_scene`.

A room of 3-6 m with furniture (cabinets, tables with legs and objects, crates, a door, posters), textures from
:mod:`fsi2p.data.synth.textures` and point lights, fully determined by a seed. Rendering: :mod:`fsi2p.data.synth.render`;
camera paths: :mod:`fsi2p.data.synth.trajectory`; files and presets: :mod:`fsi2p.data.synth.benchmark`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from fsi2p.data.synth import textures as tx
from fsi2p.errors import FsI2PError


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
    style: "RoomStyle" = field(default_factory=lambda: STANDARD)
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


@dataclass(frozen=True)
class RoomStyle:
    """What a generated room is made of: size ranges (m), furniture counts (numpy ``integers`` bounds, high
    exclusive), material odds (repetitive, distinctive, dark-plain) of cabinets and crates, the sensor's range, the
    camera-to-surface distances a trajectory aims at, and whether depth is quantised in disparity."""

    size_x: tuple[float, float] = (3.0, 6.0)
    size_y: tuple[float, float] = (3.0, 6.0)
    size_z: tuple[float, float] = (2.5, 3.2)
    plain_walls: bool = False
    cabinets: tuple[int, int] = (2, 5)
    tables: tuple[int, int] = (1, 3)
    crates: tuple[int, int] = (1, 4)
    posters: tuple[int, int] = (2, 6)
    cabinet_surface: tuple[float, float, float] = (0.4, 0.3, 0.4)
    crate_surface: tuple[float, float, float] = (0.45, 0.35, 0.3)
    max_range: tuple[float, float] = (6.0, 8.0)
    view_m: tuple[float, float] = (0.8, 3.2)  # distances a camera may aim at
    prefer_m: tuple[float, float] = (1.3, 3.0)  # ... and prefers
    disparity_steps: bool = False  # Kinect v1: depth from disparity in 1/8-px steps, so Δz grows as z²


# The rooms of every preset before the hard room (their output is byte-identical to it).
STANDARD = RoomStyle()
# Large rooms seen from 3–4 m: plain walls over a tiled floor, cabinets half of them plain, few posters, a Kinect's
# range and its disparity steps (2–4 cm at 3–4 m).
HARD = RoomStyle(size_x=(5.5, 7.0), size_y=(4.5, 6.0), size_z=(2.6, 3.0), plain_walls=True, cabinets=(5, 9),
                 tables=(0, 2), crates=(0, 2), posters=(0, 2), cabinet_surface=(0.3, 0.2, 0.3),
                 crate_surface=(0.2, 0.1, 0.3), max_range=(5.0, 5.5), view_m=(3.0, 4.0), prefer_m=(3.0, 4.0),
                 disparity_steps=True)
ROOM_STYLES = {"standard": STANDARD, "hard": HARD}


def room_style(name: str) -> RoomStyle:
    """The :data:`ROOM_STYLES` entry ``name`` (an unknown name is a one-line error)."""
    if name not in ROOM_STYLES:
        raise FsI2PError(f"unknown room style {name!r}; choose one of {', '.join(ROOM_STYLES)}")
    return ROOM_STYLES[name]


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


def try_place(propose: Callable[[], bool], tries: int = 20) -> bool:
    """Call ``propose`` (which samples a candidate and places it, returning True, or rejects it) up to ``tries``
    times, until something is placed."""
    return any(propose() for _ in range(tries))


class _Room:
    """A room being furnished: its size, the builder's materials, the boxes placed and their footprints."""

    def __init__(self, rng: np.random.Generator, size: np.ndarray, builder: _Builder,
                 style: RoomStyle = STANDARD) -> None:
        self.rng, self.size, self.b, self.style = rng, size, builder, style
        self.boxes: list[Box] = []
        self.footprints: list[tuple[float, float, float, float]] = []

    def free_footprint(self, box: Box, margin: float = 0.05) -> bool:
        return _inside_room(box.footprint(), self.size) and not _overlaps(box.footprint(margin), self.footprints)

    def place(self, box: Box, mats: Sequence[int], footprint: bool = True) -> None:
        box.materials = tuple(int(m) for m in mats)  # type: ignore[assignment]
        self.boxes.append(box)
        if footprint:
            self.footprints.append(box.footprint(0.05))

    # ---- one proposal of each kind: sample, then place and return True, or return False
    def cabinet(self) -> bool:
        """A cabinet or shelf against a wall."""
        rng, size, b = self.rng, self.size, self.b
        wall = int(rng.integers(0, 4))
        length = _wall_length(wall, size)
        width, depth, height = rng.uniform(0.5, 1.6), rng.uniform(0.3, 0.6), rng.uniform(0.5, 2.0)
        if width + 0.1 > length:
            return False
        along = rng.uniform(width / 2 + 0.05, length - width / 2 - 0.05)
        box = Box(*_against_wall(wall, size, along, width, depth, height), 0.0, (0,) * 6, "cabinet")
        if not self.free_footprint(box):
            return False
        mats = [b.surface(*self.style.cabinet_surface)] * 6
        if rng.uniform() < 0.5:  # a different top
            mats[4] = b.surface(0.3, 0.3)
        self.place(box, mats)
        return True

    def table(self) -> bool:
        """A top on four legs, rotated about z, with 0-3 small objects on it."""
        rng, size, b = self.rng, self.size, self.b
        w, d, hgt = rng.uniform(0.8, 1.6), rng.uniform(0.6, 0.9), rng.uniform(0.7, 0.78)
        yaw = float(rng.uniform(0, np.pi))
        cx, cy = rng.uniform(0.5, size[0] - 0.5), rng.uniform(0.5, size[1] - 0.5)
        thick = 0.04
        top = Box(np.array([cx, cy, hgt - thick / 2]), np.array([w / 2, d / 2, thick / 2]), yaw, (0,) * 6,
                  "table-top")
        if not self.free_footprint(top):
            return False
        top_mat = b.distinctive("wood") if rng.uniform() < 0.5 else b.surface(0.5, 0.2)
        leg_mat = b.plain(dark=bool(rng.uniform() < 0.5))
        self.place(top, [top_mat] * 5 + [leg_mat])  # underside like the legs
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg = Box(_rot_point(cx, cy, yaw, sx * (w / 2 - 0.06), sy * (d / 2 - 0.06), (hgt - thick) / 2),
                          np.array([0.025, 0.025, (hgt - thick) / 2]), yaw, (0,) * 6, "table-leg")
                self.place(leg, [leg_mat] * 6, footprint=False)
        for _k in range(int(rng.integers(0, 4))):  # objects on the table, several sizes
            ow, od, oh = rng.uniform(0.08, 0.35), rng.uniform(0.08, 0.35), rng.uniform(0.05, 0.4)
            if ow > w * 0.8 or od > d * 0.8:
                continue
            px, py = rng.uniform(-w / 2 + ow / 2, w / 2 - ow / 2), rng.uniform(-d / 2 + od / 2, d / 2 - od / 2)
            obj = Box(_rot_point(cx, cy, yaw, px, py, hgt + oh / 2), np.array([ow / 2, od / 2, oh / 2]),
                      yaw + float(rng.uniform(-0.5, 0.5)), (0,) * 6, "object")
            self.place(obj, [b.surface(0.45, 0.45, 0.3)] * 6, footprint=False)
        return True

    def crate(self) -> bool:
        """A free-standing crate of 20-90 cm at any yaw."""
        rng, size = self.rng, self.size
        sz = rng.uniform(0.2, 0.9, 3) * np.array([1.0, 1.0, 1.1])
        c = np.array([rng.uniform(0.4, size[0] - 0.4), rng.uniform(0.4, size[1] - 0.4), sz[2] / 2])
        box = Box(c, sz / 2, float(rng.uniform(0, np.pi)), (0,) * 6, "crate")
        if not self.free_footprint(box):
            return False
        self.place(box, [self.b.surface(*self.style.crate_surface)] * 6)
        return True

    def wall_slot(self, wall: int, width: float, height: float, z0: float, thick: float, kind: str) -> Box | None:
        """A thin box on ``wall``, clear of cabinets, doors and posters (None when it does not fit)."""
        length = _wall_length(wall, self.size)
        if width + 0.1 > length:
            return None
        along = self.rng.uniform(width / 2 + 0.05, length - width / 2 - 0.05)
        box = Box(*_against_wall(wall, self.size, along, width, thick, height, z0), 0.0, (0,) * 6, kind)
        lo, hi = box.center - box.half, box.center + box.half
        for o in self.boxes:
            if o.kind in ("cabinet", "door", "poster"):
                olo, ohi = o.center - o.half - 0.02, o.center + o.half + 0.02
                if np.all(lo < ohi) and np.all(olo < hi):
                    return None
        return box

    def door(self) -> bool:
        rng = self.rng
        door = self.wall_slot(int(rng.integers(0, 4)), 0.9, 2.05, 0.0, 0.04, "door")
        if door is None:
            return False
        self.place(door, [self.b.distinctive("wood") if rng.uniform() < 0.5 else self.b.plain()] * 6, footprint=False)
        return True

    def poster(self) -> bool:
        rng = self.rng
        wall = int(rng.integers(0, 4))
        pw, ph = rng.uniform(0.3, 1.2), rng.uniform(0.3, 0.9)
        poster = self.wall_slot(wall, pw, ph, rng.uniform(0.8, self.size[2] - ph - 0.2), 0.015, "poster")
        if poster is None:
            return False
        mats = [self.b.plain(dark=bool(rng.uniform() < 0.3))] * 6  # the frame
        mats[_front_face(wall)] = self.b.poster(pw, ph)
        self.place(poster, mats, footprint=False)
        return True


def _room_materials(rng: np.random.Generator, b: _Builder, plain: bool = False) -> tuple[int, ...]:
    """Materials of walls 0..3 (x=0, x=Lx, y=0, y=Ly), floor 4 and ceiling 5; ``plain``: plain walls."""
    if plain:  # plain walls and ceiling over a tiled floor
        walls = tuple(b.plain() for _ in range(4))
        return (*walls, b.repetitive(), b.plain(light=True))
    floor = b.repetitive() if rng.uniform() < 0.6 else b.distinctive("wood")
    ceiling = b.plain(light=True)
    wall_kinds = ["rep", "plain", "plain", "dist"]
    rng.shuffle(wall_kinds)
    if rng.uniform() < 0.5:
        wall_kinds[wall_kinds.index("plain")] = "rep"
    walls = [b.repetitive() if k == "rep" else b.distinctive("noise") if k == "dist" else b.plain()
             for k in wall_kinds]
    return (walls[0], walls[1], walls[2], walls[3], floor, ceiling)


def make_scene(seed: int | Sequence[int], name: str = "synth", style: RoomStyle = STANDARD) -> Scene:
    """A random room with furniture, textures and lights, fully determined by ``seed`` and ``style``.

    Furniture: 2–4 cabinets/shelves against the walls, 1–2 tables (top, four legs, 0–3 objects of 8–35 cm on top),
    1–3 free-standing crates (20–90 cm, any yaw), a door and 2–5 posters on the walls. Materials are drawn only for
    placed items, so every texture in the scene is used. Each item gets up to 20 placement tries. Those are the
    :data:`STANDARD` style's numbers; :data:`HARD` rooms are larger and plainer (see :class:`RoomStyle`).
    """
    rng = np.random.default_rng(seed)
    size = np.array([rng.uniform(*style.size_x), rng.uniform(*style.size_y), rng.uniform(*style.size_z)])
    b = _Builder(rng)
    room_materials = _room_materials(rng, b, style.plain_walls)
    room = _Room(rng, size, b, style)
    for kind, count in ((room.cabinet, style.cabinets), (room.table, style.tables), (room.crate, style.crates)):
        for _ in range(int(rng.integers(*count))):
            try_place(kind)
    try_place(room.door)
    for _ in range(int(rng.integers(*style.posters))):
        try_place(room.poster)

    n_lights = int(rng.integers(1, 3))
    light_pos = np.stack([np.array([rng.uniform(0.3, size[0] - 0.3), rng.uniform(0.3, size[1] - 0.3),
                                    size[2] - 0.15]) for _ in range(n_lights)])
    tint = np.stack([np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.8, 1.0)]) for _ in range(n_lights)])
    light_rgb = tint * rng.uniform(0.9, 1.3) / n_lights ** 0.5
    return Scene(name=name, size=size, boxes=room.boxes, textures=b.textures, materials=b.materials,
                 room_materials=room_materials, light_pos=light_pos, light_rgb=light_rgb.astype(np.float32),
                 ambient=float(rng.uniform(0.3, 0.45)), max_range=float(rng.uniform(*style.max_range)),
                 style=style)

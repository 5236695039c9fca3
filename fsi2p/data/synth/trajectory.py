"""Hand-held camera trajectories through a synthetic room: Catmull-Rom splines through random free-space waypoints,
looking at surfaces 0.8-3.2 m away. Poses are camera-to-world (as in 7-Scenes and RGB-D V2).

Two kinds: a free walk through the whole room (``focus=None``; the unseen-rooms benchmark), or a walk that stays
inside one viewing region and looks at one part of the room (:class:`Focus`; the seen-rooms benchmark): every
sequence of a room then revisits the same surfaces from other positions, as the sequences of a 7-Scenes scene (or
of TUM fr1/xyz) do, so a held-out sequence shows surfaces its training sequences saw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np


from fsi2p.data.synth.render import cast_rays
from fsi2p.data.synth.scene import Scene
from fsi2p.errors import FsI2PError

# trajectory constants: per waypoint (every 20 frames) a step of STEP_M metres and a turn of the view direction
STEP_M = (0.2, 0.5)
TURN_SD, MAX_TURN = 0.25, 0.45  # yaw change, radians
PITCH_SD, PITCH_RANGE = 0.12, (-0.6, 0.15)

# viewing regions: the camera stays within FOCUS_RADIUS_M (horizontally) of the station and aims at the focus point
# jittered by FOCUS_SPREAD_M; the focus is a surface 1.5-3 m from the station
FOCUS_RADIUS_M, FOCUS_SPREAD_M, FOCUS_DISTANCE_M = 0.7, 0.45, (1.5, 3.0)

# ----------------------------------------------------------------------------------------------------------------
# trajectories


@dataclass(frozen=True)
class Focus:
    """A viewing region shared by the sequences of one room: cameras within ``radius`` metres (horizontally) of
    ``station`` (3,), looking at ``target`` (3,) jittered by ``spread`` metres."""

    station: np.ndarray
    target: np.ndarray
    radius: float = FOCUS_RADIUS_M
    spread: float = FOCUS_SPREAD_M

    def holds(self, point: np.ndarray) -> bool:
        return bool(np.hypot(*(point[:2] - self.station[:2])) <= self.radius)


def make_focus(scene: Scene, seed: int | Sequence[int]) -> Focus:
    """The room's viewing region: a free station (0.6 m from obstacles, 1.1-1.7 m high) and a surface 1.5-3 m
    away from it, furniture preferred."""
    rng = np.random.default_rng(seed)
    for _ in range(400):
        station = np.array([rng.uniform(0, scene.size[0]), rng.uniform(0, scene.size[1]), rng.uniform(1.1, 1.7)])
        if not free_space(scene, station, 0.6)[0]:
            continue
        yaw, pitch = rng.uniform(-np.pi, np.pi, 64), rng.uniform(-0.5, 0.0, 64)
        dirs = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
        hits = cast_rays(scene, station, dirs)
        ok = (hits.t > FOCUS_DISTANCE_M[0]) & (hits.t < FOCUS_DISTANCE_M[1])
        if not ok.any():
            continue
        pool = np.flatnonzero(ok)
        objs = pool[hits.obj[pool] > 0]
        k = int(objs[0]) if objs.size else int(pool[0])
        return Focus(station, station + hits.t[k] * dirs[k])
    raise FsI2PError(f"{scene.name}: could not place a viewing region in the generated room")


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


def _focus_target(scene: Scene, origin: np.ndarray, focus: Focus, rng: np.random.Generator) -> np.ndarray | None:
    """The surface hit 0.5–5 m away by a ray from ``origin`` towards the focus target jittered by its spread."""
    aims = focus.target + rng.normal(0.0, focus.spread, (16, 3))
    dirs = aims - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    hits = cast_rays(scene, origin, dirs)
    ok = np.flatnonzero((hits.t > 0.5) & (hits.t < 5.0))
    return None if ok.size == 0 else origin + hits.t[ok[0]] * dirs[ok[0]]


def _pick_target(scene: Scene, origin: np.ndarray, prev: tuple[float, float] | None,
                 rng: np.random.Generator) -> np.ndarray | None:
    """A surface point 0.8–3.2 m away seen from ``origin`` (the room style's ``view_m``), its direction near the
    previous (yaw, pitch)."""
    n = 48
    if prev is None:
        yaw = rng.uniform(-np.pi, np.pi, n)
        pitch = rng.uniform(PITCH_RANGE[0], PITCH_RANGE[1], n)
    else:
        yaw = prev[0] + np.clip(rng.normal(0.0, TURN_SD, n), -MAX_TURN, MAX_TURN)
        pitch = np.clip(prev[1] + rng.normal(0.0, PITCH_SD, n), PITCH_RANGE[0], PITCH_RANGE[1])
    dirs = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    hits = cast_rays(scene, origin, dirs)
    view, prefer = scene.style.view_m, scene.style.prefer_m
    ok = (hits.t > view[0]) & (hits.t < view[1])
    if not ok.any():
        ok = (hits.t > 0.5) & (hits.t < 5.0)
        if not ok.any():
            return None
    # prefer the style's prefer_m (standard 1.3–3 m: the paper's median depths are 1.2–2.3 m) and furniture over
    # bare room faces
    good = ok & (hits.t > prefer[0]) & (hits.t < prefer[1])
    pool = np.flatnonzero(good) if good.any() else np.flatnonzero(ok)
    objs = pool[hits.obj[pool] > 0]
    k = int(objs[0]) if objs.size and rng.uniform() < 0.5 else int(pool[0])
    return origin + hits.t[k] * dirs[k]


def _waypoint_walk(scene: Scene, start: np.ndarray, n: int, margin: float, rng: np.random.Generator,
                   focus: Focus | None = None) -> list[np.ndarray] | None:
    """n waypoints from ``start``: steps of STEP_M metres, heading changing by N(0, 0.8 rad), each step's segment
    ``0.8·margin`` clear of obstacles (and inside the focus region, if any). When blocked, turn anywhere; when still
    blocked, step back (up to 4n times)."""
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
            if free_space(scene, line, margin * 0.8).all() and (focus is None or focus.holds(cand)):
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


def make_trajectory(scene: Scene, n_frames: int, seed: int | Sequence[int], frames_per_waypoint: int = 20,
                    focus: Focus | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Smooth hand-held camera path: (n_frames, 4, 4) camera-to-world poses and (n_frames,) exposure factors.

    Waypoints STEP_M (0.2–0.5 m) apart in free space at 0.9–1.9 m height, each looking at a surface 0.8–3.2 m away
    (preferably 1.3–3 m; the room style's ``view_m`` / ``prefer_m``) and turning by N(0, TURN_SD) in yaw (at most
    MAX_TURN) and N(0, PITCH_SD) in pitch from the previous one; positions, targets and roll are Catmull-Rom interpolated over ``frames_per_waypoint`` frames
    (≈1.5–2 cm and ≈0.5–0.9° per frame on average), plus a few-millimetre hand shake. With ``focus`` the waypoints
    stay inside its region and each looks at a surface near its target (see :func:`make_focus`).
    """
    rng = np.random.default_rng(seed)
    n_seg = max(1, math.ceil((n_frames - 1) / frames_per_waypoint))
    n_way = n_seg + 3  # n_seg + 1 real waypoints and one phantom at each end
    for attempt in range(200):
        margin = 0.45 if attempt < 100 else 0.3
        pos = None
        for _ in range(200):
            cand = np.array([rng.uniform(0, scene.size[0]), rng.uniform(0, scene.size[1]), rng.uniform(0.9, 1.9)])
            if focus is not None:  # start inside the region
                r, a = focus.radius * math.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
                cand[:2] = focus.station[:2] + r * np.array([math.cos(a), math.sin(a)])
            if free_space(scene, cand, margin)[0]:
                pos = cand
                break
        if pos is None:
            continue
        positions = _waypoint_walk(scene, pos, n_way, margin, rng, focus)
        if positions is None:
            continue
        targets, rolls = [], []
        prev = None
        for p in positions:
            tgt = _pick_target(scene, p, prev, rng) if focus is None else _focus_target(scene, p, focus, rng)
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



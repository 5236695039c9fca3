"""Synthetic indoor RGB-D sequences: our offline benchmark (`fsi2p synth`).

Procedural rooms of 3–6 m with furniture (cabinets, tables with legs, boxes at several sizes, posters, a door) are
rendered by a vectorised numpy ray caster (ray/axis-aligned-box slab tests over all pixels at once; boxes rotated
about the vertical axis are handled by moving the rays into the box frame). Surfaces carry distinctive, repetitive
(the same pattern at two or three physical scales) or nearly textureless albedo (:mod:`fsi2p.data.synth.textures`)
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
with the same numpy/OpenCV versions, whatever ``--workers``. Versions 1 and 2 had 5 and 17 training rooms (the
validation and test rooms unchanged since; docs/data.md).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fsi2p.data.io import write_depth, write_image
from fsi2p.data.synth.render import render_frame
from fsi2p.data.synth.scene import Scene, make_scene, room_style
from fsi2p.data.synth.trajectory import make_focus, make_trajectory
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import intrinsics, scale_intrinsics
from fsi2p.geometry.se3 import matrix_to_quaternion

SYNTH_VERSION = 3  # 3: 60 rooms (40 more training rooms); 2: 20 rooms; rooms 0-19 and the val/test split as in 2

FORMATS = ("7scenes", "rgbdv2")
SPLIT_NAMES = ("train", "val", "test")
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
# benchmark's training rooms synth_00-03 (same seed). Version 2: all sequences of a room in one viewing region.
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
    # version 2: every sequence of a room stays in one viewing region and looks at one part of the room (see
    # fsi2p.data.synth.trajectory); version 1's free walks saw different walls in training and test sequences
    "preset_version": 2,
    "trajectories": "focus",
    # sequence numbers (1-based), the same in every room
    "train_sequences": [1, 2, 3],
    "val_sequences": [4],
    "test_sequences": [5],
}
# Hard single rooms, for adapting to one's own scene: each room is its own protocol, one hand-held walk cut in
# three consecutive parts: the first 55 % to adapt on, the next 15 % to validate on (a contiguous block of the
# adaptation frames), the last 30 % to test. Large plain rooms seen from 3-4 m with the Kinect's disparity steps
# (fsi2p.data.synth.scene.HARD).
HARD_ROOM = {
    "name": "hard-room",
    "synth_version": SYNTH_VERSION,
    "format": "7scenes",
    "seed": 20261225,
    "scenes": 3,
    "sequences": 3,
    "cut_frames": [330, 90, 180],
    "height": 240,
    "width": 320,
    "noise": True,
    "preset_version": 1,
    "style": "hard",
    "train_sequences": [1],
    "val_sequences": [2],
    "test_sequences": [3],
}
PRESETS = ("benchmark", "seen-rooms", "hard-room")
TRAJECTORIES = ("walk", "focus")


def preset_spec(name: str) -> dict[str, Any]:
    """The fixed description of preset ``name`` (looked up at call time)."""
    if name not in PRESETS:
        raise FsI2PError(f"unknown --preset {name!r}; choose one of {', '.join(PRESETS)}")
    return {"benchmark": BENCHMARK, "seen-rooms": SEEN_ROOMS, "hard-room": HARD_ROOM}[name]

# ----------------------------------------------------------------------------------------------------------------
# poses and files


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


class _SevenScenesWriter:
    """OUT/synth_XX/seq-YY/frame-NNNNNN.{color.png,depth.png,pose.txt} + split files and K per scene."""

    def __init__(self, tmp: Path, K: np.ndarray) -> None:
        self.tmp, self.K = tmp, K

    @staticmethod
    def scene_name(si: int) -> str:
        return f"synth_{si:02d}"

    def sequence(self, name: str, si: int, qi: int, poses: np.ndarray, exposure: np.ndarray) -> tuple[str, list[_Job]]:
        d = self.tmp / name / f"seq-{qi + 1:02d}"
        d.mkdir(parents=True)
        jobs = []
        for fi in range(len(poses)):
            base = d / f"frame-{fi:06d}"
            (d / f"frame-{fi:06d}.pose.txt").write_text(format_matrix(poses[fi]))
            jobs.append(_Job(si, qi, fi, poses[fi], float(exposure[fi]), f"{base}.color.png", f"{base}.depth.png"))
        return f"seq-{qi + 1:02d}", jobs

    def scene_splits(self, name: str, lists: dict[str, list[str]]) -> None:
        for key, file in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt"), ("val", "ValSplit.txt")):
            (self.tmp / name / file).write_text("".join(f"{n}\n" for n in lists[key]))
        (self.tmp / name / "camera-intrinsics.txt").write_text(format_matrix(self.K))

    def finish(self) -> None:
        pass


class _RgbdV2Writer:
    """OUT/imgs/scene_XX/NNNNN-{color,depth}.png, OUT/pc/XX.pose (qw qx qy qz tx ty tz per frame), one K."""

    def __init__(self, tmp: Path, K: np.ndarray) -> None:
        self.tmp, self.K = tmp, K

    @staticmethod
    def scene_name(si: int) -> str:
        return f"scene_{si + 1:02d}"

    def sequence(self, name: str, si: int, qi: int, poses: np.ndarray, exposure: np.ndarray) -> tuple[str, list[_Job]]:
        d = self.tmp / "imgs" / name
        d.mkdir(parents=True)
        (self.tmp / "pc").mkdir(exist_ok=True)
        lines, jobs = [], []
        for fi in range(len(poses)):
            q = matrix_to_quaternion(poses[fi][:3, :3])
            lines.append(" ".join(f"{x:.9f}" for x in list(q) + list(poses[fi][:3, 3])) + "\n")
            jobs.append(_Job(si, qi, fi, poses[fi], float(exposure[fi]), str(d / f"{fi:05d}-color.png"),
                             str(d / f"{fi:05d}-depth.png")))
        (self.tmp / "pc" / f"{si + 1:02d}.pose").write_text("".join(lines))
        return name, jobs

    def finish(self) -> None:
        (self.tmp / "camera-intrinsics.txt").write_text(format_matrix(self.K))


def _check_generate_arguments(fmt: str, scenes: int, frames: int, seed: int, height: int, width: int,
                              sequences: int, workers: int, first_sequence: int, splits: Any,
                              sequence_splits: Any) -> None:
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


def _sequence_lists(names: list[str], scene_split: str | None, sequence_splits: dict[str, list[int]] | None
                    ) -> tuple[str, dict[str, list[str]]]:
    """(the scene's split label, sequence names per split file) for a 7scenes scene (see :func:`generate`)."""
    if sequence_splits is not None:
        return "seen", {k: [f"sequence{i}" for i in sequence_splits.get(k, []) if f"sequence{i}" in names]
                        for k in SPLIT_NAMES}
    if scene_split is not None:
        return scene_split, {k: (names if k == scene_split else []) for k in SPLIT_NAMES}
    if len(names) > 1:
        return "train+test", {"train": names[:-1], "test": names[-1:], "val": []}
    return "train", {"train": names, "test": [], "val": []}


def _description(fmt: str, seed: int, scenes: int, frames: int, n_sequences: int, height: int, width: int,
                 noise: bool, K: np.ndarray, preset: str | None, desc_scenes: list[dict[str, Any]],
                 split_of: dict[int, str] | None) -> dict[str, Any]:
    """What synth.json says: arguments, K, conventions, rooms with their sequences, and the splits."""
    desc: dict[str, Any] = {
        "synth_version": SYNTH_VERSION, "preset": preset, "format": fmt, "seed": int(seed),
        "scenes": scenes, "frames_per_scene": frames, "sequences_per_scene": n_sequences,
        "height": height, "width": width, "noise": bool(noise),
        "K": [[round(float(x), 9) for x in row] for row in K],
        "depth": {"png": "uint16", "units_per_metre": 1000, "invalid": 0},
        "pose": "camera-to-world",
        "scene_list": desc_scenes,
    }
    if split_of is not None:
        desc["splits"] = {k: [s["name"] for i, s in enumerate(desc_scenes) if split_of.get(i) == k]
                          for k in SPLIT_NAMES}
    if fmt == "7scenes":  # the same, per sequence ("synth_00/seq-01"), for readers that want it spelled out
        desc["sequence_splits"] = {k: [f"{s['name']}/{q['sequence']}" for s in desc_scenes for q in s["sequences"]
                                       if q.get("split") == k] for k in SPLIT_NAMES}
    return desc


def room_scene(seed: int, index: int, name: str, style: str = "standard") -> Scene:
    """Room ``index`` of a dataset rendered with ``seed``, exactly as :func:`generate` builds it (rooms are seeded by
    index, so any room can be rebuilt alone)."""
    return make_scene([seed, 1, index], name, room_style(style))


def generate(out: str | os.PathLike, fmt: str = "7scenes", scenes: int = 2, frames: int = 100, seed: int = 0,
             height: int = 480, width: int = 640, sequences: int = 2, noise: bool = True, progress: bool = True,
             workers: int = 1, splits: dict[str, list[int]] | None = None, preset: str | None = None,
             sequence_splits: dict[str, list[int]] | None = None, first_sequence: int = 1,
             trajectories: str = "walk", extra_train_sequences: int = 0, extra_train_rooms: int = 0,
             style: str = "standard", cut_frames: list[int] | None = None) -> dict:
    """Render ``scenes`` rooms into ``out`` in the ``fmt`` layout; returns the description written to synth.json.

    ``frames`` is per scene: in 7scenes it is split over ``sequences`` sequences (seq-01 …); in rgbdv2 each scene is
    one sequence. Without ``splits``, a 7scenes scene lists its last sequence in TestSplit.txt and the others in
    TrainSplit.txt (one sequence: train only). With ``splits`` = {"train": [...], "val": [...], "test": [...]}
    (scene indices), every sequence of a scene goes to that scene's split (val ones in ValSplit.txt). With
    ``sequence_splits`` = {"train": [1, 2], "val": [3], "test": [4]} (1-based sequence numbers, 7scenes only), every
    scene lists those sequences in its split files: held-out sequences of seen rooms (the 7-Scenes protocol).
    ``first_sequence`` numbers (and seeds) the rendered sequences from there on: ``sequences=1, first_sequence=5``
    renders just sequence 5 of each room, exactly as a 5-sequence run of the same seed and frame count does.
    ``trajectories``: "walk" (free walks through the whole room) or "focus" (all sequences of a room in one viewing
    region, looking at one part of it; :func:`~fsi2p.data.synth.trajectory.make_focus`).
    ``extra_train_sequences`` and ``extra_train_rooms`` are only recorded in synth.json (see
    :func:`generate_benchmark`). ``style``: the rooms' :data:`~fsi2p.data.synth.scene.ROOM_STYLES` entry.
    ``cut_frames`` (7scenes only): one camera walk per room of ``sum(cut_frames)`` frames, cut into consecutive
    sequences of these lengths (held-out parts of one recording instead of separate recordings).
    Output appears atomically: everything is written to a hidden folder beside ``out`` and renamed at the end.
    """
    _check_generate_arguments(fmt, scenes, frames, seed, height, width, sequences, workers, first_sequence, splits,
                              sequence_splits)
    if trajectories not in TRAJECTORIES:
        raise FsI2PError(f"--trajectories must be one of {', '.join(TRAJECTORIES)}, got {trajectories!r}")
    if cut_frames is not None and (fmt != "7scenes" or len(cut_frames) != sequences or sum(cut_frames) != frames
                                   or min(cut_frames) < 1):
        raise FsI2PError(f"cut_frames {cut_frames}: needs the 7scenes layout, one positive count per sequence "
                         f"({sequences}) summing to the frames ({frames})")
    room_style(style)  # an unknown name fails here, before anything is written
    out = Path(out)
    _check_out(out)
    K = scene_intrinsics(fmt, height, width)
    seq_frames = list(cut_frames) if cut_frames else _split_frames(frames, sequences) if fmt == "7scenes" else [frames]
    split_of = None if splits is None else {int(i): k for k in SPLIT_NAMES for i in splits.get(k, [])}

    # scenes, trajectories and the job list (cheap; rendering is the expensive part)
    t0 = time.perf_counter()
    scene_objs, jobs, desc_scenes = [], [], []
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        writer = (_SevenScenesWriter if fmt == "7scenes" else _RgbdV2Writer)(tmp, K)
        for si in range(scenes):
            scene, scene_jobs, scene_desc = _plan_scene(writer, seed, si, seq_frames, first_sequence, trajectories,
                                                        split_of, sequence_splits, style, cut_frames is not None)
            scene_objs.append(scene)
            jobs.extend(scene_jobs)
            desc_scenes.append(scene_desc)
        writer.finish()
        desc = _description(fmt, seed, scenes, frames, len(seq_frames), height, width, noise, K, preset, desc_scenes,
                            split_of)
        # only what differs from the plain presets: their synth.json stays byte-identical to version 3's
        extras = {"trajectories": trajectories if trajectories != "walk" else None,
                  "preset_version": preset_spec(preset).get("preset_version") if preset is not None else None,
                  "extra_train_sequences": int(extra_train_sequences) or None,
                  "extra_train_rooms": int(extra_train_rooms) or None,
                  "style": style if style != "standard" else None, "cut_frames": cut_frames}
        desc.update({k: v for k, v in extras.items() if v is not None})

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


def _plan_scene(writer: Any, seed: int, si: int, seq_frames: list[int], first_sequence: int, trajectories: str,
                split_of: dict[int, str] | None, sequence_splits: dict[str, list[int]] | None,
                style: str = "standard", cut: bool = False) -> tuple[Scene, list[_Job], dict[str, Any]]:
    """Room ``si``: its scene, the render jobs of its sequences (camera paths drawn here) and its synth.json entry;
    its split files are written through ``writer``. ``cut``: one walk, cut into the sequences."""
    name = writer.scene_name(si)
    scene = room_scene(seed, si, name, style)
    focus = make_focus(scene, [seed, 4, si]) if trajectories == "focus" else None
    jobs, seq_desc = [], []
    walk = make_trajectory(scene, sum(seq_frames), [seed, 2, si, 0], focus=focus) if cut else None
    starts = np.cumsum([0] + list(seq_frames))
    for k, nf in enumerate(seq_frames):
        qi = k + first_sequence - 1
        if walk is not None:
            part = slice(int(starts[k]), int(starts[k + 1]))
            poses, exposure = walk[0][part], walk[1][part]
        else:
            poses, exposure = make_trajectory(scene, nf, [seed, 2, si, qi], focus=focus)
        label, seq_jobs = writer.sequence(name, si, qi, poses, exposure)
        jobs.extend(seq_jobs)
        seq_desc.append({"sequence": label, "frames": nf})
    if isinstance(writer, _SevenScenesWriter):
        names = [f"sequence{qi + first_sequence}" for qi in range(len(seq_frames))]
        which, lists = _sequence_lists(names, None if split_of is None else split_of.get(si, "train"),
                                       sequence_splits)
        writer.scene_splits(name, lists)
        for k, v in lists.items():
            for qi, sd in enumerate(seq_desc):
                if names[qi] in v:
                    sd["split"] = k
    else:
        which = "all" if split_of is None else split_of.get(si, "all")
    desc = {"name": name, "room_size_m": [round(float(x), 4) for x in scene.size], "boxes": len(scene.boxes),
            "split": which, "sequences": seq_desc}
    if focus is not None:
        desc["focus"] = {"station": [round(float(x), 4) for x in focus.station],
                         "target": [round(float(x), 4) for x in focus.target],
                         "radius_m": focus.radius, "spread_m": focus.spread}
    return scene, jobs, desc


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
                       preset: str = "benchmark", extra_train_sequences: int = 0, extra_train_rooms: int = 0) -> dict:
    """A fixed, versioned benchmark of :data:`PRESETS`: ``benchmark`` (:data:`BENCHMARK`, disjoint train/val/test
    rooms, RGB-D V2-like), ``seen-rooms`` (:data:`SEEN_ROOMS`, held-out sequences of the training rooms) or
    ``hard-room`` (:data:`HARD_ROOM`, single large plain rooms, the last part of one walk held out).

    ``extra_train_sequences`` (seen-rooms only): render that many more training sequences per room, numbered after
    the preset's own (6, 7, …) and listed in TrainSplit.txt. Sequences are seeded by number, so the preset's
    sequences (its validation and test ones included) stay byte-identical: a larger training set, the same test.
    ``extra_train_rooms`` (benchmark only): render that many more training rooms, numbered after the preset's
    (synth_60, …). Rooms are seeded by index, so the preset's rooms (the validation and test rooms included) stay
    byte-identical: more rooms to generalise from, the same unseen test rooms.
    """
    p = preset_spec(preset)
    n_seq, n_rooms = p["sequences"], p["scenes"]
    for flag, value in (("--extra-train-sequences", extra_train_sequences), ("--extra-train-rooms", extra_train_rooms)):
        if not isinstance(value, (int, np.integer)) or value < 0:
            raise FsI2PError(f"{flag} must be a non-negative integer, got {value!r}")
    if "train_scenes" in p:
        if extra_train_sequences:
            raise FsI2PError(f"--extra-train-sequences needs --preset seen-rooms (the {preset} preset splits rooms, "
                             "not sequences)")
        extra_rooms = list(range(n_rooms, n_rooms + extra_train_rooms))
        n_rooms += extra_train_rooms
        split_args: dict[str, Any] = {"splits": {"train": p["train_scenes"] + extra_rooms, "val": p["val_scenes"],
                                                 "test": p["test_scenes"]}}
    else:
        if extra_train_rooms:
            raise FsI2PError(f"--extra-train-rooms needs --preset benchmark (the {preset} preset's test sequences "
                             "are of its training rooms)")
        if extra_train_sequences and "cut_frames" in p:
            raise FsI2PError(f"--extra-train-sequences needs --preset seen-rooms (the {preset} preset cuts one "
                             "walk per room)")
        extra = list(range(n_seq + 1, n_seq + 1 + extra_train_sequences))
        split_args = {"sequence_splits": {"train": p["train_sequences"] + extra, "val": p["val_sequences"],
                                          "test": p["test_sequences"]}}
        n_seq += extra_train_sequences
    frames = sum(p["cut_frames"]) if "cut_frames" in p else p["frames_per_sequence"] * n_seq
    return generate(out, fmt=p["format"], scenes=n_rooms, frames=frames,
                    seed=p["seed"], height=p["height"], width=p["width"], sequences=n_seq,
                    noise=p["noise"], progress=progress, workers=workers, preset=p["name"],
                    trajectories=p.get("trajectories", "walk"), extra_train_sequences=extra_train_sequences,
                    extra_train_rooms=extra_train_rooms, style=p.get("style", "standard"),
                    cut_frames=p.get("cut_frames"), **split_args)

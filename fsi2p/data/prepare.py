"""``fsi2p prepare``: raw 7-Scenes / RGB-D Scenes V2 frames -> 2D3D-MATR image/fragment pairs.

Writes exactly the layout 2D3D-MATR's datasets read (docs/data.md)::

    OUT/data/<scene>/camera-intrinsics.txt              3x3 K
    OUT/data/<scene>/seq-XX/{color,depth,cloud}_NNN.*   7-Scenes (NNN = fragment index)
    OUT/data/rgbd-scenes-v2-scene_XX/{color,depth,cloud}_NNN.*
    OUT/metadata/{train,val,test}.pkl                   list of pair dicts, written last
    OUT/prepare.json                                    arguments, version, counts (written after the metadata)
    OUT/.fragments/...                                  one JSON per finished fragment (resume bookkeeping)

Fragment k of a sequence fuses frames [kF, (k+1)F) (a trailing group of fewer than F frames is dropped) into the
camera frame of its reference frame (the middle one, index F // 2, by default); that frame's colour and depth are the
fragment's image. Pairs are all (image i, fragment j) of one sequence (7-Scenes) / scene (RGB-D V2) whose overlap
(:func:`fsi2p.data.fusion.image_cloud_overlap`) is at least ``--min-overlap``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import intrinsics, validate_intrinsics

FORMATS = ("7scenes", "rgbdv2")
SPLITS = ("train", "val", "test")
DEFAULT_MIN_OVERLAP = {"7scenes": 0.5, "rgbdv2": 0.3}  # the paper's thresholds
DEFAULT_K = {"7scenes": (585.0, 585.0, 320.0, 240.0), "rgbdv2": (570.3, 570.3, 320.0, 240.0)}
DEFAULT_K_SIZE = (640, 480)  # (W, H) the default intrinsics are for
RGBD_STANDARD_SPLITS = {"train": range(1, 9), "val": range(9, 11), "test": range(11, 15)}  # the paper's
RGBD_SCENE_PREFIX = "rgbd-scenes-v2-"
FUSION_VERSION = 1  # bump when the fused clouds would change, so resumed runs rebuild them
STATE_DIR = ".fragments"
METADATA_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")


# ----------------------------------------------------------------------------------------------------------------
# Raw scans


@dataclass(frozen=True)
class RawFrame:
    """One raw RGB-D frame: frame number, files, (4, 4) float64 camera->world pose."""

    number: int
    depth: Path
    color: Path
    pose: np.ndarray = field(compare=False, repr=False)


@dataclass
class RawSequence:
    """Frames of one sequence, sorted by frame number.

    scene: output scene folder and ``scene_name``; folder: output folder relative to ``OUT/data`` (= scene for
    RGB-D V2, ``scene/seq-XX`` for 7-Scenes); K: (3, 3); split: train / val / test.
    """

    scene: str
    folder: str
    split: str
    K: np.ndarray
    frames: list[RawFrame]


def nearest_rigid(T: np.ndarray) -> np.ndarray:
    """(4, 4) with R replaced by its nearest rotation (SVD). Text poses are rigid only to ~1e-6; composing them
    should give transforms whose R^T is exactly their inverse."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    out = np.array(T, dtype=np.float64, copy=True)
    out[:3, :3] = R
    out[3] = [0.0, 0.0, 0.0, 1.0]
    return out


def _note(message: str) -> None:
    # stdout: stderr is kept for the one-line error and the progress bar
    print(f"note: {message}", flush=True)


def _parse_scene_filter(scenes: str | None) -> list[str] | None:
    if scenes is None:
        return None
    names = [s.strip() for s in scenes.split(",") if s.strip()]
    if not names:
        raise FsI2PError(f"--scenes {scenes!r}: no scene names")
    return names


def _raw_intrinsics(path: Path, fmt: str, image_size: tuple[int, int] | None) -> np.ndarray:
    """K from ``path`` if it exists, else the format's default (which is only valid at 640x480)."""
    from fsi2p.data.io import read_intrinsics

    if path.is_file():
        return read_intrinsics(path)
    if image_size is not None and image_size != DEFAULT_K_SIZE:
        raise FsI2PError(f"{path.parent}: images are {image_size[0]}x{image_size[1]} but the default {fmt} "
                         f"intrinsics are for 640x480; add {path.name}")
    return intrinsics(*DEFAULT_K[fmt])


def _png_size(path: Path) -> tuple[int, int] | None:
    """(W, H) from a PNG header without decoding it (None if not a PNG)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


# --- 7-Scenes --------------------------------------------------------------------------------------------------

_SEQ_RE = re.compile(r"^seq-(\d+)$")
_7S_DEPTH_RE = re.compile(r"^frame-(\d+)\.depth\.png$")


def _seq_dirs(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_dir() and _SEQ_RE.match(p.name))


def find_7scenes_scenes(raw: Path) -> list[Path]:
    """Scene folders: ``raw`` itself if it holds seq-XX/ folders, else its sub-folders that do (sorted)."""
    if _seq_dirs(raw):
        return [raw.resolve()]  # resolved: `--raw .` still has a scene name
    return sorted(p for p in raw.iterdir() if p.is_dir() and _seq_dirs(p))


def _read_split_file(path: Path) -> set[int]:
    """``sequenceN`` lines -> {N}."""
    out: set[int] = set()
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        m = re.fullmatch(r"sequence\s*(\d+)", line, flags=re.IGNORECASE)
        if m is None:
            raise FsI2PError(f"{path}: expected lines like 'sequence1', found {line!r}")
        out.add(int(m.group(1)))
    return out


def _7scenes_splits(scene_dir: Path, seq_numbers: list[int]) -> dict[int, str]:
    """Sequence number -> split. TestSplit.txt -> test; ValSplit.txt (ours, e.g. from ``fsi2p synth``) -> val;
    TrainSplit.txt -> train (all but test/val when it is absent). Without a ValSplit.txt, the last training
    sequence of a scene with >= 2 of them becomes validation (7-Scenes has no official validation split)."""
    files = {name: scene_dir / f"{name.capitalize()}Split.txt" for name in SPLITS}
    lists = {name: _read_split_file(p) if p.is_file() else None for name, p in files.items()}
    splits: dict[int, str] = {}
    for n in seq_numbers:
        for name in ("test", "val", "train"):
            listed = lists[name]
            if (listed is not None and n in listed) or (name == "train" and listed is None):
                splits[n] = name
                break
        else:
            _note(f"{scene_dir.name}/seq-{n:02d} is in none of the *Split.txt files; skipped")
    trains = sorted(n for n, s in splits.items() if s == "train")
    if lists["val"] is None and len(trains) >= 2:
        splits[trains[-1]] = "val"
    return splits


def _7scenes_frames(seq_dir: Path) -> list[RawFrame]:
    from fsi2p.data.io import read_pose

    frames = []
    for depth in sorted(seq_dir.iterdir()):
        m = _7S_DEPTH_RE.match(depth.name)
        if m is None:
            continue
        stem = depth.name[: -len(".depth.png")]
        color = next((seq_dir / f"{stem}.color{ext}" for ext in (".png", ".jpg", ".jpeg")
                      if (seq_dir / f"{stem}.color{ext}").is_file()), None)
        if color is None:
            raise FsI2PError(f"{seq_dir / (stem + '.color.png')}: file not found (nor .color.jpg)")
        pose = nearest_rigid(read_pose(seq_dir / f"{stem}.pose.txt"))
        frames.append(RawFrame(int(m.group(1)), depth, color, pose))
    return sorted(frames, key=lambda f: f.number)


def scan_7scenes(raw: Path, scenes: list[str] | None = None) -> list[RawSequence]:
    """Every sequence of every 7-Scenes-layout scene under ``raw`` (poses read and checked here)."""
    scene_dirs = find_7scenes_scenes(raw)
    if not scene_dirs:
        hint = " (unzip the seq-XX.zip archives first)" if any(raw.rglob("seq-*.zip")) else ""
        raise FsI2PError(f"{raw}: no 7-Scenes scene folders (folders holding seq-XX/) found{hint}")
    if scenes is not None:
        known = {d.name: d for d in scene_dirs}
        missing = [s for s in scenes if s not in known]
        if missing:
            raise FsI2PError(f"--scenes: {', '.join(missing)} not found under {raw} (found: {', '.join(known)})")
        scene_dirs = [known[s] for s in sorted(set(scenes))]
    out = []
    for scene_dir in scene_dirs:
        seqs = {int(_SEQ_RE.match(d.name).group(1)): d for d in _seq_dirs(scene_dir)}  # type: ignore[union-attr]
        splits = _7scenes_splits(scene_dir, sorted(seqs))
        K = None
        for n, seq_dir in sorted(seqs.items()):
            if n not in splits:
                continue
            frames = _7scenes_frames(seq_dir)
            if not frames:
                _note(f"{seq_dir}: no frame-XXXXXX.depth.png files; skipped")
                continue
            if K is None:
                K = _raw_intrinsics(scene_dir / "camera-intrinsics.txt", "7scenes", _png_size(frames[0].depth))
            out.append(RawSequence(scene_dir.name, f"{scene_dir.name}/{seq_dir.name}", splits[n], K, frames))
    if not out:
        raise FsI2PError(f"{raw}: no frames found in any seq-XX/ folder")
    return out


# --- RGB-D Scenes V2 -------------------------------------------------------------------------------------------

_RGBD_SCENE_RE = re.compile(r"^scene_(\d+)$")
_RGBD_DEPTH_RE = re.compile(r"^(\d+)-depth\.png$")


def parse_splits(spec: str) -> dict[int, str]:
    """``"train=1-8;val=9,10;test=11-14"`` -> {scene number: split}."""
    out: dict[int, str] = {}
    for part in [p.strip() for p in spec.split(";") if p.strip()]:
        name, sep, values = part.partition("=")
        name = name.strip()
        if not sep or name not in SPLITS:
            raise FsI2PError(f"--splits {spec!r}: expected 'train=1-8;val=9-10;test=11-14', got {part!r}")
        for item in [v.strip() for v in values.split(",") if v.strip()]:
            try:
                lo, _, hi = item.partition("-")
                numbers = range(int(lo), int(hi or lo) + 1)
            except ValueError:
                raise FsI2PError(f"--splits {spec!r}: {item!r} is not a number or range a-b") from None
            for n in numbers:
                if n in out and out[n] != name:
                    raise FsI2PError(f"--splits {spec!r}: scene {n} is in both {out[n]} and {name}")
                out[n] = name
    if not out:
        raise FsI2PError(f"--splits {spec!r}: no scenes")
    return out


def auto_rgbd_splits(numbers: Sequence[int]) -> tuple[dict[int, str], str]:
    """The paper's split (1-8 / 9-10 / 11-14) when all 14 scenes are present, else a proportional split of the
    sorted scenes in the paper's 8:2:4 ratio (test last, val before it; each non-empty when there are >= 3)."""
    numbers = sorted(numbers)
    if set(range(1, 15)) <= set(numbers):
        return ({n: s for s, r in RGBD_STANDARD_SPLITS.items() for n in r},
                "the paper's split: scenes 1-8 train, 9-10 val, 11-14 test")
    n = len(numbers)
    n_test = max(1, round(n * 4 / 14)) if n >= 2 else 0
    n_val = max(1, round(n * 2 / 14)) if n >= 3 else 0
    n_train = n - n_test - n_val
    split = {k: ("train" if i < n_train else "val" if i < n_train + n_val else "test")
             for i, k in enumerate(numbers)}
    return split, (f"not all 14 scenes present: sorted scenes split {n_train}/{n_val}/{n_test} "
                   f"(train/val/test); use --splits to choose")


def _synth_rgbd_splits(root: Path) -> dict[int, str] | None:
    """Scene splits that ``fsi2p synth --format rgbdv2`` recorded in ``synth.json`` (None if there are none)."""
    try:
        desc = json.loads((root / "synth.json").read_text())
        named = desc["splits"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    out = {}
    for split, names in named.items():
        for name in names if split in SPLITS else []:
            m = _RGBD_SCENE_RE.match(str(name))
            if m is not None:
                out[int(m.group(1))] = split
    return out or None


def _rgbd_root(raw: Path) -> Path:
    for cand in (raw, raw / "rgbd-scenes-v2"):
        if (cand / "imgs").is_dir():
            if not (cand / "pc").is_dir():
                raise FsI2PError(f"{cand}: has imgs/ but no pc/ (unzip rgbd-scenes-v2_pc.zip beside imgs/)")
            return cand
    raise FsI2PError(f"{raw}: no imgs/ folder (expected the RGB-D Scenes V2 layout imgs/scene_XX/, pc/XX.pose)")


def _read_rgbd_poses(path: Path) -> list[np.ndarray]:
    """``pc/XX.pose``: one line per frame, ``qw qx qy qz tx ty tz`` (camera->world) -> (4, 4) float64 each."""
    from fsi2p.geometry.se3 import make_transform, quaternion_to_matrix

    if not path.is_file():
        raise FsI2PError(f"{path}: file not found")
    poses = []
    for k, line in enumerate(path.read_text().splitlines()):
        if not line.strip():
            continue
        try:
            v = np.array([float(x) for x in line.replace(",", " ").split()], dtype=np.float64)
        except ValueError:
            raise FsI2PError(f"{path}: line {k + 1} is not numbers") from None
        if v.size != 7:
            raise FsI2PError(f"{path}: line {k + 1} has {v.size} numbers, expected 7 (qw qx qy qz tx ty tz)")
        if not np.all(np.isfinite(v)):
            raise FsI2PError(f"{path}: line {k + 1} contains NaN or inf")
        norm = float(np.linalg.norm(v[:4]))
        if abs(norm - 1.0) > 1e-2:  # a non-unit quaternion is a broken (non-rigid) pose, not a rounding error
            raise FsI2PError(f"{path}: line {k + 1}: quaternion norm {norm:.4g} is not 1 (not a rotation)")
        poses.append(make_transform(quaternion_to_matrix(v[:4]), v[4:]))
    return poses


def scan_rgbdv2(raw: Path, scenes: list[str] | None = None, splits: str | None = None) -> list[RawSequence]:
    """Every scene of an RGB-D Scenes V2 download (``imgs/scene_XX/NNNNN-{color,depth}.png``, ``pc/XX.pose``)."""
    root = _rgbd_root(raw)
    found = {int(m.group(1)): p for p in sorted((root / "imgs").iterdir())
             if p.is_dir() and (m := _RGBD_SCENE_RE.match(p.name))}
    if not found:
        raise FsI2PError(f"{root / 'imgs'}: no scene_XX folders found")
    if splits is None and (synth_splits := _synth_rgbd_splits(root)) is not None:
        split_of = synth_splits
        _note("RGB-D V2 splits: from synth.json")
    elif splits is None:
        split_of, rule = auto_rgbd_splits(list(found))
        _note(f"RGB-D V2 splits: {rule}")
    else:
        split_of = parse_splits(splits)
    chosen = sorted(found)
    if scenes is not None:
        chosen = []
        for s in scenes:
            m = re.fullmatch(r"(?:rgbd-scenes-v2-)?(?:scene_)?(\d+)", s)
            if m is None or int(m.group(1)) not in found:
                raise FsI2PError(f"--scenes: {s} not found under {root / 'imgs'} "
                                 f"(found: {', '.join(p.name for p in found.values())})")
            chosen.append(int(m.group(1)))
        chosen = sorted(set(chosen))
    K_path = root / "camera-intrinsics.txt"
    K = None
    out = []
    for n in chosen:
        if n not in split_of:
            _note(f"scene_{n:02d} is in no split; skipped")
            continue
        scene_dir = found[n]
        pose_file = root / "pc" / f"{n:02d}.pose"
        poses = _read_rgbd_poses(pose_file)
        frames = []
        for depth in sorted(scene_dir.iterdir()):
            m = _RGBD_DEPTH_RE.match(depth.name)
            if m is None:
                continue
            number = int(m.group(1))
            color = scene_dir / f"{m.group(1)}-color.png"
            if not color.is_file():
                raise FsI2PError(f"{color}: file not found")
            if number >= len(poses):  # line k of XX.pose is frame k
                raise FsI2PError(f"{pose_file}: has {len(poses)} poses but frame {depth.name} needs line {number + 1}")
            frames.append(RawFrame(number, depth, color, poses[number]))
        if not frames:
            _note(f"{scene_dir}: no NNNNN-depth.png files; skipped")
            continue
        if K is None:
            K = _raw_intrinsics(K_path, "rgbdv2", _png_size(frames[0].depth))
        name = f"{RGBD_SCENE_PREFIX}{scene_dir.name}"
        out.append(RawSequence(name, name, split_of[n], K, sorted(frames, key=lambda f: f.number)))
    if not out:
        raise FsI2PError(f"{root}: no scenes with frames in any split")
    return out


# ----------------------------------------------------------------------------------------------------------------
# Fragments


@dataclass
class FragmentJob:
    """Everything one worker needs to build fragment ``index`` of a sequence (picklable)."""

    out: Path
    folder: str
    index: int
    frames: list[RawFrame]
    reference: int  # position of the reference frame in ``frames``
    K: np.ndarray
    voxel_size: float
    max_depth: float
    depth_scale: float
    key: str = ""

    @property
    def stem(self) -> str:
        return f"{self.index:03d}"

    def rel(self, kind: str) -> str:
        """Path relative to OUT/data of the colour / depth / cloud file."""
        ext = ".npy" if kind == "cloud" else ".png"
        return f"{self.folder}/{kind}_{self.stem}{ext}"

    @property
    def state_path(self) -> Path:
        return self.out / STATE_DIR / self.folder / f"{self.stem}.json"

    @property
    def ref_frame(self) -> RawFrame:
        return self.frames[self.reference]


def reference_position(num_frames: int, reference: str) -> int:
    """Index in a fragment of its reference frame: ``middle`` = F // 2, ``first`` = 0."""
    return num_frames // 2 if reference == "middle" else 0


def make_fragment_jobs(seq: RawSequence, out: Path, frames_per_fragment: int, reference: str, voxel_size: float,
                       max_depth: float, depth_scale: float, raw_root: Path) -> list[FragmentJob]:
    """Fragment k = frames [kF, (k+1)F) of the sorted sequence; a trailing partial group is dropped."""
    jobs = []
    F = frames_per_fragment
    for k in range(len(seq.frames) // F):
        frames = seq.frames[k * F:(k + 1) * F]
        job = FragmentJob(out, seq.folder, k, frames, reference_position(F, reference), seq.K, voxel_size,
                          max_depth, depth_scale)
        job.key = _fragment_key(job, raw_root)
        jobs.append(job)
    return jobs


def _fragment_key(job: FragmentJob, raw_root: Path) -> str:
    """Hash of every input that changes the fragment's files: settings, frame files, poses."""

    def rel(p: Path) -> str:
        try:
            return str(p.relative_to(raw_root))
        except ValueError:
            return str(p)

    blob = {"version": FUSION_VERSION, "voxel_size": job.voxel_size, "max_depth": job.max_depth,
            "depth_scale": job.depth_scale, "K": np.round(job.K, 9).tolist(), "reference": job.reference,
            "frames": [[rel(f.depth), rel(f.color), np.round(f.pose, 9).tolist()] for f in job.frames]}
    return hashlib.sha1(json.dumps(blob, sort_keys=True).encode()).hexdigest()


def fragment_is_done(job: FragmentJob) -> dict[str, Any] | None:
    """The fragment's state record if its files exist and were built with the same key, else None."""
    try:
        state = json.loads(job.state_path.read_text())
    except (OSError, ValueError):
        return None
    if state.get("key") != job.key:
        return None
    data = job.out / "data"
    if not all((data / job.rel(kind)).is_file() for kind in ("color", "depth", "cloud")):
        return None
    return state


def build_fragment(job: FragmentJob) -> dict[str, Any]:
    """Fuse, then write cloud, depth, colour and (last) the state JSON. Skips a fragment that is already done.

    Returns the state record: ``key, frames, reference_frame, num_points, skipped``.
    """
    from fsi2p.data.io import atomic_path, read_depth, read_image, save_npy, write_depth, write_image
    from fsi2p.data.fusion import fuse_fragment

    done = fragment_is_done(job)
    if done is not None:
        return {**done, "skipped": True}
    ref = job.ref_frame
    color = read_image(ref.color)
    h, w = color.shape[:2]
    depths = []
    for f in job.frames:
        d = read_depth(f.depth, depth_scale=job.depth_scale)
        if d.shape != (h, w):
            raise FsI2PError(f"{f.depth}: depth is {d.shape[1]}x{d.shape[0]} but colour {ref.color.name} is {w}x{h}")
        depths.append(d)
    cloud = fuse_fragment(depths, [f.pose for f in job.frames], job.K, ref.pose, job.voxel_size, job.max_depth)
    data = job.out / "data"
    save_npy(data / job.rel("cloud"), cloud)
    write_depth(data / job.rel("depth"), depths[job.reference])  # always millimetres, 0 = invalid
    if ref.color.suffix.lower() == ".png":
        with atomic_path(data / job.rel("color")) as tmp:  # byte copy: already validated by read_image
            shutil.copyfile(ref.color, tmp)
    else:
        write_image(data / job.rel("color"), color)
    state = {"key": job.key, "frames": [f.number for f in job.frames], "reference_frame": ref.number,
             "num_points": int(len(cloud)), "image_size": [w, h]}
    with atomic_path(job.state_path) as tmp:
        Path(tmp).write_text(json.dumps(state))
    return {**state, "skipped": False}


# ----------------------------------------------------------------------------------------------------------------
# Pairs


@dataclass
class OverlapJob:
    """The fragments of one sequence, for pair finding (picklable)."""

    out: Path
    scene: str
    fragments: list[FragmentJob]
    min_overlap: float
    radius: float
    stride: int
    max_depth: float


def sequence_pairs(job: OverlapJob) -> list[dict[str, Any]]:
    """All (image i, fragment j) of one sequence with overlap >= min_overlap, sorted by (i, j)."""
    from scipy.spatial import cKDTree

    from fsi2p.data.fusion import image_cloud_overlap, sample_image_points
    from fsi2p.data.io import load_cloud_npy, read_depth
    from fsi2p.geometry.se3 import inverse

    data = job.out / "data"
    trees, samples, poses = [], [], []
    for frag in job.fragments:
        trees.append(cKDTree(load_cloud_npy(data / frag.rel("cloud")).astype(np.float64)))
        # the written depth (mm-rounded) is what users will load, so the overlap is measured on it
        samples.append(sample_image_points(read_depth(data / frag.rel("depth")), frag.K, job.stride, job.max_depth))
        poses.append(frag.ref_frame.pose)
    pairs = []
    for i, img in enumerate(job.fragments):
        world_to_cam = inverse(poses[i])
        for j, frag in enumerate(job.fragments):
            T = world_to_cam @ poses[j]  # cloud j -> camera i
            ov = image_cloud_overlap(samples[i], T, trees[j], job.radius, prune_below=job.min_overlap)
            if ov >= job.min_overlap:
                pairs.append({"scene_name": job.scene, "image_file": img.rel("color"), "depth_file": img.rel("depth"),
                              "cloud_file": frag.rel("cloud"), "overlap": float(ov),
                              "cloud_to_image": np.ascontiguousarray(T, dtype=np.float64)})
    return pairs


# ----------------------------------------------------------------------------------------------------------------
# Driver


def _map(fn: Callable[[Any], Any], jobs: Sequence[Any], workers: int, desc: str) -> Iterator[Any]:
    """Ordered map with a progress bar, in-process for workers <= 1."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit="", disable=not sys.stderr.isatty(), leave=False)
    try:
        if workers <= 1 or len(jobs) <= 1:
            for job in jobs:
                yield fn(job)
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for res in pool.map(fn, jobs):
                    yield res
                    bar.update()
    finally:
        bar.close()


def check_prepare_arguments(fmt: str, raw_p: Path, out_p: Path, frames_per_fragment: int, min_overlap: float | None,
                            voxel_size: float, depth_scale: float, max_depth: float, reference: str,
                            overlap_radius: float, overlap_stride: int, splits: str | None) -> float:
    """One-line errors for bad arguments, before anything is read or written; returns the overlap threshold."""
    if fmt not in FORMATS:
        raise FsI2PError(f"--format {fmt!r}: choose from {', '.join(FORMATS)}")
    if not raw_p.is_dir():
        raise FsI2PError(f"--raw {raw_p}: folder not found")
    if frames_per_fragment < 1:
        raise FsI2PError(f"--frames-per-fragment must be >= 1, got {frames_per_fragment}")
    if not voxel_size > 0 or not depth_scale > 0 or not max_depth > 0 or not overlap_radius > 0:
        raise FsI2PError("--voxel-size, --depth-scale, --max-depth and --overlap-radius must be > 0")
    if overlap_stride < 1:
        raise FsI2PError(f"--overlap-stride must be >= 1, got {overlap_stride}")
    if reference not in ("middle", "first"):
        raise FsI2PError(f"--reference {reference!r}: choose middle or first")
    if splits is not None and fmt != "rgbdv2":
        raise FsI2PError("--splits applies to --format rgbdv2 only (7-Scenes uses TrainSplit.txt/TestSplit.txt)")
    thr = DEFAULT_MIN_OVERLAP[fmt] if min_overlap is None else float(min_overlap)
    if not 0.0 <= thr <= 1.0:
        raise FsI2PError(f"--min-overlap must be in [0, 1], got {thr}")
    if out_p.resolve() == raw_p.resolve() or raw_p.resolve() in out_p.resolve().parents:
        raise FsI2PError(f"--out {out_p} must not be inside --raw {raw_p}")
    return thr


def _group_pairs(seqs: list[RawSequence], jobs_by_seq: list[list[FragmentJob]], pair_lists: list[list[dict]]
                 ) -> tuple[dict[str, list[dict[str, Any]]], dict[str, dict[str, int]], dict[str, str]]:
    """Pairs per split, fragment and pair counts per scene, and each sequence's split."""
    metadata: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
    per_scene: dict[str, dict[str, int]] = {}
    split_of_seq = {}
    seq_with_jobs = [s for s, jobs in zip(seqs, jobs_by_seq) if jobs]
    for s, pairs in zip(seq_with_jobs, pair_lists):
        metadata[s.split].extend(pairs)
        row = per_scene.setdefault(s.scene, {"fragments": 0, **{k: 0 for k in SPLITS}})
        row[s.split] += len(pairs)
        split_of_seq[s.folder] = s.split
    for s, jobs in zip(seqs, jobs_by_seq):
        per_scene.setdefault(s.scene, {"fragments": 0, **{k: 0 for k in SPLITS}})["fragments"] += len(jobs)
    return metadata, per_scene, split_of_seq


def prepare(fmt: str, raw: str | os.PathLike, out: str | os.PathLike, frames_per_fragment: int = 25,
            min_overlap: float | None = None, voxel_size: float = 0.025, depth_scale: float = 1000.0,
            max_depth: float = 6.0, reference: str = "middle", overlap_radius: float = 0.0375,
            overlap_stride: int = 4, scenes: Iterable[str] | None = None, splits: str | None = None,
            workers: int = 1, verbose: bool = True) -> dict[str, Any]:
    """Build the 2D3D-MATR layout under ``out`` from a raw dataset (see module docstring): check -> scan -> fuse
    fragments -> overlaps and pairs -> metadata + ``prepare.json``. Returns that summary. Raises FsI2PError on bad
    input before writing any metadata."""
    from fsi2p import __version__
    from fsi2p.atomic import write_text
    from fsi2p.data.io import atomic_path, save_pickle

    t0 = time.perf_counter()
    raw_p, out_p = Path(raw), Path(out)
    thr = check_prepare_arguments(fmt, raw_p, out_p, frames_per_fragment, min_overlap, voxel_size, depth_scale,
                                  max_depth, reference, overlap_radius, overlap_stride, splits)
    scene_list = list(scenes) if scenes is not None else None
    seqs = scan_7scenes(raw_p, scene_list) if fmt == "7scenes" else scan_rgbdv2(raw_p, scene_list, splits)
    jobs_by_seq = [make_fragment_jobs(s, out_p, frames_per_fragment, reference, voxel_size, max_depth, depth_scale,
                                      raw_p) for s in seqs]
    for s, jobs in zip(seqs, jobs_by_seq):
        if not jobs:
            _note(f"{s.folder}: {len(s.frames)} frames < --frames-per-fragment {frames_per_fragment}; no fragments")
    all_jobs = [j for jobs in jobs_by_seq for j in jobs]
    if not all_jobs:
        raise FsI2PError(f"{raw_p}: no sequence has --frames-per-fragment {frames_per_fragment} frames")

    for s in seqs:  # the dataset classes read K per scene folder
        with atomic_path(out_p / "data" / s.scene / "camera-intrinsics.txt") as tmp:
            np.savetxt(tmp, validate_intrinsics(s.K), fmt="%.10g")
    states = list(_map(build_fragment, all_jobs, workers, "fragments"))
    ov_jobs = [OverlapJob(out_p, s.scene, jobs, thr, overlap_radius, overlap_stride, max_depth)
               for s, jobs in zip(seqs, jobs_by_seq) if jobs]
    pair_lists = list(_map(sequence_pairs, ov_jobs, workers, "overlaps"))
    metadata, per_scene, split_of_seq = _group_pairs(seqs, jobs_by_seq, pair_lists)

    for split in SPLITS:
        save_pickle(out_p / "metadata" / f"{split}.pkl", metadata[split])
    npts = np.array([st["num_points"] for st in states])
    summary = {
        "version": __version__,
        "format": fmt,
        "arguments": {"raw": str(raw_p), "out": str(out_p), "frames_per_fragment": frames_per_fragment,
                      "min_overlap": thr, "voxel_size": voxel_size, "depth_scale": depth_scale,
                      "max_depth": max_depth, "reference": reference, "overlap_radius": overlap_radius,
                      "overlap_stride": overlap_stride, "scenes": scene_list, "splits": splits, "workers": workers},
        "counts": {k: len(v) for k, v in metadata.items()},
        "per_scene": per_scene,
        "sequence_splits": split_of_seq,
        "fragments": len(all_jobs),
        "fragments_reused": int(sum(st["skipped"] for st in states)),
        "points_per_fragment": {"min": int(npts.min()), "median": float(np.median(npts)), "max": int(npts.max())},
        "elapsed_s": round(time.perf_counter() - t0, 3),
    }
    write_text(out_p / "prepare.json", json.dumps(summary, indent=2))
    if verbose:
        print(format_counts(summary))
    return summary


def format_counts(summary: dict[str, Any]) -> str:
    """Small text table of fragments and pairs per scene and split."""
    rows = [(name, r["fragments"], r["train"], r["val"], r["test"]) for name, r in summary["per_scene"].items()]
    total = ("total", summary["fragments"], *(summary["counts"][s] for s in SPLITS))
    width = max(len(r[0]) for r in rows + [total])
    lines = [f"{'scene':<{width}}  {'fragments':>9}  {'train':>6}  {'val':>6}  {'test':>6}"]
    lines += [f"{r[0]:<{width}}  {r[1]:>9}  {r[2]:>6}  {r[3]:>6}  {r[4]:>6}" for r in rows + [total]]
    pts = summary["points_per_fragment"]
    lines.append(f"points per fragment: min {pts['min']}, median {pts['median']:.0f}, max {pts['max']}; "
                 f"{summary['fragments_reused']} fragments reused; {summary['elapsed_s']:.1f} s")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------------
# CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--format", required=True, choices=FORMATS, help="raw dataset layout")
    parser.add_argument("--raw", required=True, help="raw download (7-Scenes: a scene folder or a folder of scenes; "
                                                     "RGB-D V2: the folder holding imgs/ and pc/)")
    parser.add_argument("--out", required=True, help="output folder (gets data/, metadata/, prepare.json)")
    parser.add_argument("--frames-per-fragment", type=int, default=25, help="depth frames fused per fragment")
    parser.add_argument("--min-overlap", type=float, default=None,
                        help="keep pairs with at least this overlap (default 0.5 for 7scenes, 0.3 for rgbdv2)")
    parser.add_argument("--voxel-size", type=float, default=0.025, help="fragment voxel size in metres")
    parser.add_argument("--depth-scale", type=float, default=1000.0, help="raw depth units per metre")
    parser.add_argument("--max-depth", type=float, default=6.0, help="ignore depth beyond this (metres)")
    parser.add_argument("--reference", choices=("middle", "first"), default="middle",
                        help="which frame of a fragment gives its coordinate frame and its image")
    parser.add_argument("--overlap-radius", type=float, default=0.0375, help="overlap distance (metres)")
    parser.add_argument("--overlap-stride", type=int, default=4, help="pixel grid step for the overlap")
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    parser.add_argument("--splits", default=None,
                        help="rgbdv2 only: scene numbers per split, e.g. 'train=1-8;val=9,10;test=11-14'")
    parser.add_argument("--workers", type=int, default=1, help="processes for fusion and overlaps")


def run(args: argparse.Namespace) -> int:
    prepare(args.format, args.raw, args.out, frames_per_fragment=args.frames_per_fragment,
            min_overlap=args.min_overlap, voxel_size=args.voxel_size, depth_scale=args.depth_scale,
            max_depth=args.max_depth, reference=args.reference, overlap_radius=args.overlap_radius,
            overlap_stride=args.overlap_stride, scenes=_parse_scene_filter(args.scenes), splits=args.splits,
            workers=args.workers)
    return 0

"""The raw downloads' layouts, read: every sequence of a 7-Scenes-style or RGB-D Scenes V2 folder with its frames
(colour, depth, camera->world pose), its intrinsics and its split. Poses are read and checked here; nothing is
written."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import intrinsics


SPLITS = ("train", "val", "test")


DEFAULT_K = {"7scenes": (585.0, 585.0, 320.0, 240.0), "rgbdv2": (570.3, 570.3, 320.0, 240.0)}


DEFAULT_K_SIZE = (640, 480)  # (W, H) the default intrinsics are for


RGBD_STANDARD_SPLITS = {"train": range(1, 9), "val": range(9, 11), "test": range(11, 15)}  # the paper's


RGBD_SCENE_PREFIX = "rgbd-scenes-v2-"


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


def note(message: str) -> None:
    # stdout: stderr is kept for the one-line error and the progress bar
    print(f"note: {message}", flush=True)


def parse_scene_filter(scenes: str | None) -> list[str] | None:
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


def png_size(path: Path) -> tuple[int, int] | None:
    """(W, H) from a PNG header without decoding it (None if not a PNG)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


_SEQ_RE = re.compile(r"^seq-(\d+)$")


_7S_DEPTH_RE = re.compile(r"^frame-(\d+)\.depth\.png$")
_7S_COLOR_RE = re.compile(r"^(frame-\d+)\.color\.(?:png|jpg|jpeg)$")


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


def _7scenes_splits(scene_dir: Path, seq_numbers: list[int], hold_out_val: bool = False) -> dict[int, str]:
    """Sequence number -> split. TestSplit.txt -> test; ValSplit.txt (ours, e.g. from ``fsi2p synth``) -> val;
    TrainSplit.txt -> train (all but test/val when it is absent). Without a ValSplit.txt (or, with
    ``hold_out_val``, without a validation sequence), the last training sequence of a scene with >= 2 of them
    becomes validation (7-Scenes has no official validation split)."""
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
            note(f"{scene_dir.name}/seq-{n:02d} is in none of the *Split.txt files; skipped")
    trains = sorted(n for n, s in splits.items() if s == "train")
    no_val = lists["val"] is None or (hold_out_val and "val" not in splits.values())
    if no_val and len(trains) >= 2:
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
    _report_missing_depth(seq_dir, {f.color.name.split(".")[0] for f in frames}, _7S_COLOR_RE)
    return sorted(frames, key=lambda f: f.number)


def _report_missing_depth(folder: Path, stems_with_depth: set[str], color_re: re.Pattern) -> None:
    """A note naming the colour frames of ``folder`` that have no depth file (they take no part in any fragment)."""
    lost = sorted(p.name for p in folder.iterdir()
                  if (m := color_re.match(p.name)) and m.group(1) not in stems_with_depth)
    if lost:
        shown = ", ".join(lost[:3]) + (", ..." if len(lost) > 3 else "")
        note(f"{folder}: {len(lost)} colour frame(s) without a depth file, left out ({shown})")


def scan_7scenes(raw: Path, scenes: list[str] | None = None, hold_out_val: bool = False) -> list[RawSequence]:
    """Every sequence of every 7-Scenes-layout scene under ``raw`` (poses read and checked here; ``hold_out_val``:
    see :func:`_7scenes_splits`)."""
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
        splits = _7scenes_splits(scene_dir, sorted(seqs), hold_out_val)
        K = None
        for n, seq_dir in sorted(seqs.items()):
            if n not in splits:
                continue
            frames = _7scenes_frames(seq_dir)
            if not frames:
                note(f"{seq_dir}: no frame-XXXXXX.depth.png files; skipped")
                continue
            if K is None:
                K = _raw_intrinsics(scene_dir / "camera-intrinsics.txt", "7scenes", png_size(frames[0].depth))
            out.append(RawSequence(scene_dir.name, f"{scene_dir.name}/{seq_dir.name}", splits[n], K, frames))
    if not out:
        raise FsI2PError(f"{raw}: no frames found in any seq-XX/ folder")
    return out


_RGBD_SCENE_RE = re.compile(r"^scene_(\d+)$")


_RGBD_DEPTH_RE = re.compile(r"^(\d+)-depth\.png$")
_RGBD_COLOR_RE = re.compile(r"^(\d+)-color\.png$")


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
        note("RGB-D V2 splits: from synth.json")
    elif splits is None:
        split_of, rule = auto_rgbd_splits(list(found))
        note(f"RGB-D V2 splits: {rule}")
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
            note(f"scene_{n:02d} is in no split; skipped")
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
        _report_missing_depth(scene_dir, {f.color.name.split("-")[0] for f in frames}, _RGBD_COLOR_RE)
        if not frames:
            note(f"{scene_dir}: no NNNNN-depth.png files; skipped")
            continue
        if K is None:
            K = _raw_intrinsics(K_path, "rgbdv2", png_size(frames[0].depth))
        name = f"{RGBD_SCENE_PREFIX}{scene_dir.name}"
        out.append(RawSequence(name, name, split_of[n], K, sorted(frames, key=lambda f: f.number)))
    if not out:
        raise FsI2PError(f"{root}: no scenes with frames in any split")
    return out

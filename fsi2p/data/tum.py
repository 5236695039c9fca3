"""A TUM RGB-D recording read as it is downloaded: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` and the ``rgb/``,
``depth/`` images (Sturm et al., IROS 2012; https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats).

    recording/rgb.txt            "timestamp rgb/<timestamp>.png" per line ("#" comments)
    recording/depth.txt          "timestamp depth/<timestamp>.png" (16-bit, 5000 units per metre)
    recording/groundtruth.txt    "timestamp tx ty tz qx qy qz qw": camera -> world (motion capture, ~100 Hz)
    recording/camera-intrinsics.txt  optional 3x3 K; else TUM's default for its registered 640x480 frames
                                     (525, 525, 319.5, 239.5), scaled to the image size

Each depth frame takes the colour frame nearest in time (within :data:`MAX_DIFFERENCE`, as TUM's ``associate.py``)
and the pose interpolated at its timestamp between the two ground-truth samples around it (linear in translation,
spherical in rotation; both within :data:`MAX_POSE_GAP`); frames without either are left out and counted.

A recording has no split: ``holdout`` cuts it in time into contiguous blocks, train first, then validation, then
test (the views held out are new views, as 7-Scenes' held-out sequences are, not frames between training frames).
Each block becomes one sequence (``seq-01`` train, ``seq-02`` val, ``seq-03`` test) and pairs never cross blocks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fsi2p.data.raw import RawFrame, RawSequence, png_size, nearest_rigid, note
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import intrinsics, scale_intrinsics

MAX_DIFFERENCE = 0.02  # s: colour and depth frames further apart are not a pair (TUM's associate.py default)
MAX_POSE_GAP = 0.1  # s: interpolate a pose only between ground-truth samples this close to the frame
TUM_K = (525.0, 525.0, 319.5, 239.5)  # TUM's recommended K of its registered 640x480 frames
TUM_DEPTH_SCALE = 5000.0  # depth PNG units per metre
LISTS = ("rgb.txt", "depth.txt", "groundtruth.txt")
SPLIT_BLOCKS = (("train", "seq-01"), ("val", "seq-02"), ("test", "seq-03"))


def read_list(path: Path, columns: int) -> list[list[str]]:
    """The rows of a TUM list file (whitespace separated, ``#`` comments), each with at least ``columns`` fields."""
    if not path.is_file():
        raise FsI2PError(f"{path}: file not found (a TUM RGB-D recording holds {', '.join(LISTS)})")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        words = line.split()
        if not words or words[0].startswith("#"):
            continue
        if len(words) < columns:
            raise FsI2PError(f"{path}:{n}: expected {columns} fields, got {len(words)}")
        rows.append(words)
    return rows


def quaternion_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """TUM's (qx, qy, qz, qw) unit quaternion (scalar last) -> (3, 3) rotation."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``groundtruth.txt`` -> (times (T,), translations (T, 3), unit quaternions (T, 4) x y z w), sorted by time."""
    rows = read_list(path, 8)
    try:
        data = np.array([[float(v) for v in r[:8]] for r in rows], dtype=np.float64)
    except ValueError:
        raise FsI2PError(f"{path}: a line holds something that is not a number") from None
    if not len(data) or not np.isfinite(data).all():
        raise FsI2PError(f"{path}: no poses, or poses with NaN / inf")
    data = data[np.argsort(data[:, 0], kind="stable")]
    q = data[:, 4:8] / np.linalg.norm(data[:, 4:8], axis=1, keepdims=True)
    return data[:, 0], data[:, 1:4], q


def pose_at(t: float, times: np.ndarray, trans: np.ndarray, quats: np.ndarray) -> np.ndarray | None:
    """(4, 4) camera -> world at time ``t`` between its two ground-truth samples, or None when none are close."""
    i = int(np.searchsorted(times, t))
    if i < len(times) and abs(times[i] - t) < 1e-9:
        i0 = i1 = i
    elif 0 < i < len(times) and times[i] - times[i - 1] <= MAX_POSE_GAP:
        i0, i1 = i - 1, i
    else:
        return None
    a = 0.0 if i0 == i1 else (t - times[i0]) / (times[i1] - times[i0])
    q0, q1 = quats[i0], quats[i1] * (1.0 if np.dot(quats[i0], quats[i1]) >= 0 else -1.0)  # the short way
    angle = np.arccos(np.clip(np.dot(q0, q1), -1.0, 1.0))
    q = q0 if angle < 1e-9 else (np.sin((1 - a) * angle) * q0 + np.sin(a * angle) * q1) / np.sin(angle)
    T = np.eye(4)
    T[:3, :3] = quaternion_xyzw_to_matrix(q)
    T[:3, 3] = (1 - a) * trans[i0] + a * trans[i1]
    return nearest_rigid(T)


def associate(rec: Path) -> list[RawFrame]:
    """Depth frames of a recording with their colour frame and pose, numbered in time order (see module doc)."""
    rgb = read_list(rec / "rgb.txt", 2)
    depth = read_list(rec / "depth.txt", 2)
    times, trans, quats = read_trajectory(rec / "groundtruth.txt")
    rgb_t = np.array([float(r[0]) for r in rgb])
    frames, no_colour, no_pose = [], 0, 0
    for row in sorted(depth, key=lambda r: float(r[0])):
        t = float(row[0])
        j = int(np.argmin(np.abs(rgb_t - t))) if len(rgb_t) else -1
        if j < 0 or abs(rgb_t[j] - t) > MAX_DIFFERENCE:
            no_colour += 1
            continue
        pose = pose_at(t, times, trans, quats)
        if pose is None:
            no_pose += 1
            continue
        color, dpath = rec / rgb[j][1], rec / row[1]
        for p in (color, dpath):
            if not p.is_file():
                raise FsI2PError(f"{p}: file not found (listed in {rec.name}'s rgb.txt / depth.txt)")
        frames.append(RawFrame(len(frames), dpath, color, pose))
    if no_colour or no_pose:
        note(f"{rec}: {no_colour} depth frame(s) without a colour frame within {MAX_DIFFERENCE * 1000:.0f} ms and "
             f"{no_pose} without ground truth around them, left out")
    return frames


def holdout_blocks(n: int, val: float, test: float) -> list[tuple[str, range]]:
    """Contiguous (split, frame range) blocks of an n-frame recording: train, then val, then test (empty ones
    left out)."""
    if not (0.0 <= val < 1.0 and 0.0 <= test < 1.0 and val + test < 1.0):
        raise FsI2PError(f"--holdout: val and test must be fractions in [0, 1) summing below 1, got {val}, {test}")
    n_test, n_val = int(round(n * test)), int(round(n * val))
    edges = [0, n - n_val - n_test, n - n_test, n]
    return [(split, range(a, b)) for (split, _), a, b in zip(SPLIT_BLOCKS, edges, edges[1:]) if b > a]


def find_recordings(raw: Path) -> list[Path]:
    """``raw`` itself when it holds the three list files, else its sub-folders that do."""
    if all((raw / name).is_file() for name in LISTS):
        return [raw]
    found = sorted(d for d in raw.iterdir() if d.is_dir() and all((d / name).is_file() for name in LISTS))
    if not found:
        raise FsI2PError(f"{raw}: no TUM RGB-D recording (a folder holding {', '.join(LISTS)})")
    return found


def scan_tum(raw: Path, holdout: tuple[float, float] = (0.15, 0.15)) -> list[RawSequence]:
    """Every recording under ``raw`` as its contiguous train / val / test blocks (one sequence each)."""
    from fsi2p.data.io import read_intrinsics

    out = []
    for rec in find_recordings(raw):
        frames = associate(rec)
        if not frames:
            note(f"{rec}: no depth frame with a colour frame and a pose; skipped")
            continue
        K_file = rec / "camera-intrinsics.txt"
        if K_file.is_file():
            K = read_intrinsics(K_file)
        else:
            w, h = png_size(frames[0].depth) or (640, 480)
            K = scale_intrinsics(intrinsics(*TUM_K), w / 640, h / 480)
        for split, block in holdout_blocks(len(frames), *holdout):
            seq = dict(SPLIT_BLOCKS)[split]
            picked = [RawFrame(i - block.start, frames[i].depth, frames[i].color, frames[i].pose) for i in block]
            out.append(RawSequence(rec.name, f"{rec.name}/{seq}", split, K, picked))
    if not out:
        raise FsI2PError(f"{raw}: no usable frames in any TUM RGB-D recording")
    return out

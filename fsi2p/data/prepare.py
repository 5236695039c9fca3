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

import hashlib
import json
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from fsi2p.errors import FsI2PError
from fsi2p.data.raw import SPLITS, RawFrame, RawSequence, note, scan_7scenes, scan_rgbdv2
from fsi2p.geometry.camera import validate_intrinsics
from fsi2p.reference import DEPTH_LIMIT, MATCH_RADIUS_3D

FORMATS = ("7scenes", "rgbdv2", "tum")
DEFAULT_MIN_OVERLAP = {"7scenes": 0.5, "rgbdv2": 0.3, "tum": 0.5}  # the paper's thresholds (TUM: as 7-Scenes)
DEFAULT_DEPTH_SCALE = {"7scenes": 1000.0, "rgbdv2": 1000.0, "tum": 5000.0}  # raw depth units per metre
FUSION_VERSION = 1  # bump when the fused clouds would change, so resumed runs rebuild them
STATE_DIR = ".fragments"
METADATA_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "overlap", "cloud_to_image")


# --- 7-Scenes --------------------------------------------------------------------------------------------------


# --- RGB-D Scenes V2 -------------------------------------------------------------------------------------------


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
    """Hash of every input that changes the fragment's files: settings, frame files (names, sizes and modification
    times: a replaced image rebuilds its fragment), poses."""

    def rel(p: Path) -> str:
        try:
            return str(p.relative_to(raw_root))
        except ValueError:
            return str(p)

    blob = {"version": FUSION_VERSION, "voxel_size": job.voxel_size, "max_depth": job.max_depth,
            "depth_scale": job.depth_scale, "K": np.round(job.K, 9).tolist(), "reference": job.reference,
            "frames": [[rel(f.depth), rel(f.color), np.round(f.pose, 9).tolist(), file_stamp(f.depth),
                        file_stamp(f.color)] for f in job.frames]}
    return hashlib.sha1(json.dumps(blob, sort_keys=True).encode()).hexdigest()


def file_stamp(path: Path) -> list[int]:
    """[size in bytes, modification time in ns] of a file."""
    st = path.stat()
    return [int(st.st_size), int(st.st_mtime_ns)]


FRAGMENTS_FILE = "fragments.json"  # in metadata/: every fragment with its pose in the recording's frame
SOURCE_FILE = "source.json"  # in STATE_DIR, written first: the raw folder and format the output belongs to
LAYOUT = ("data", "metadata", STATE_DIR, "prepare.json")  # what prepare writes into --out


def claim_output(out: Path, raw: Path, fmt: str, overwrite: bool) -> bool:
    """Check that ``out`` may receive this preparation; returns whether it starts empty (then a failed run removes
    what it wrote). An earlier (or interrupted) preparation of the same ``--raw`` and format is continued: its
    fragments are reused where their inputs did not change. Anything else in ``out`` (another dataset, other
    files) is refused unless ``overwrite``, which removes the earlier layout (data/, metadata/, .fragments/,
    prepare.json) and keeps every other file."""
    if out.exists() and not out.is_dir():
        raise FsI2PError(f"--out {out}: exists and is not a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return True
    earlier = None
    for path, read in ((out / STATE_DIR / SOURCE_FILE, lambda d: d),  # prepare.json: preparations from before it
                       (out / "prepare.json", lambda d: {"raw": os.path.realpath(d["arguments"]["raw"]),
                                                         "format": d["format"]})):
        try:
            earlier = read(json.loads(path.read_text()))
            break
        except (OSError, ValueError, KeyError, TypeError):
            continue
    same = earlier is not None and earlier.get("format") == fmt and earlier.get("raw") == os.path.realpath(raw)
    if same:
        return False
    if not overwrite:
        what = (f"a dataset prepared from {earlier.get('raw')} ({earlier.get('format')})" if earlier
                else "files that are not a preparation of this --raw")
        raise FsI2PError(f"--out {out}: holds {what}; pass --overwrite to replace it or choose another --out")
    remove_layout(out)
    return True


def remove_layout(out: Path) -> None:
    """Delete what prepare writes into ``out`` (and ``out`` itself when nothing else is left)."""
    for name in LAYOUT:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()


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
    if splits is not None and fmt == "7scenes":
        raise FsI2PError("--splits applies to --format rgbdv2 and tum only (7-Scenes uses TrainSplit.txt / "
                         "TestSplit.txt)")
    thr = DEFAULT_MIN_OVERLAP[fmt] if min_overlap is None else float(min_overlap)
    if not 0.0 <= thr <= 1.0:
        raise FsI2PError(f"--min-overlap must be in [0, 1], got {thr}")
    if out_p.resolve() == raw_p.resolve() or raw_p.resolve() in out_p.resolve().parents:
        raise FsI2PError(f"--out {out_p} must not be inside --raw {raw_p}")
    return thr


def fragment_records(seqs: list[RawSequence], jobs_by_seq: list[list[FragmentJob]], states: list[dict[str, Any]]
                     ) -> list[dict[str, Any]]:
    """One record per fragment (``metadata/fragments.json``): its files, split and ``cloud_to_world``, the (4, 4)
    pose of its reference camera in the recording's frame (the cloud is in that camera's coordinates), so a pose
    found against a fragment can be given in the scene's frame."""
    records, states_iter = [], iter(states)
    for s, jobs in zip(seqs, jobs_by_seq):
        for job in jobs:
            state = next(states_iter)
            records.append({"scene_name": s.scene, "sequence": job.folder, "split": s.split,
                            "cloud_file": job.rel("cloud"), "image_file": job.rel("color"),
                            "depth_file": job.rel("depth"), "frames": state["frames"],
                            "cloud_to_world": np.asarray(job.ref_frame.pose, dtype=np.float64).tolist()})
    return records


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


def scan(fmt: str, raw: Path, scenes: list[str] | None, splits: str | None, hold_out_val: bool = False
         ) -> list[RawSequence]:
    """The raw layout's sequences with their splits: ``splits`` is RGB-D V2's scene numbers per split, or a TUM
    recording's held-out fractions ``"val=0.15;test=0.15"`` (contiguous blocks at its end)."""
    if fmt == "7scenes":
        return scan_7scenes(raw, scenes, hold_out_val)
    if fmt == "rgbdv2":
        return scan_rgbdv2(raw, scenes, splits)
    from fsi2p.data.tum import scan_tum

    return scan_tum(raw, parse_holdout(splits))


def parse_holdout(spec: str | None) -> tuple[float, float]:
    """``"val=0.15;test=0.15"`` (either may be left out: 0) -> (val, test); None -> (0.15, 0.15)."""
    if spec is None:
        return 0.15, 0.15
    parts = {}
    for item in spec.replace(",", ";").split(";"):
        key, _, value = item.partition("=")
        try:
            parts[key.strip()] = float(value)
        except ValueError:
            raise FsI2PError(f"--splits {spec!r}: give the held-out fractions as val=F;test=F") from None
    if set(parts) - {"val", "test"}:
        raise FsI2PError(f"--splits {spec!r}: a TUM recording takes only val= and test= fractions")
    return parts.get("val", 0.0), parts.get("test", 0.0)


def prepare(fmt: str, raw: str | os.PathLike, out: str | os.PathLike, frames_per_fragment: int = 25,
            min_overlap: float | None = None, voxel_size: float = 0.025, depth_scale: float | None = None,
            max_depth: float = DEPTH_LIMIT, reference: str = "middle", overlap_radius: float = MATCH_RADIUS_3D,
            overlap_stride: int = 4, scenes: Iterable[str] | None = None, splits: str | None = None,
            workers: int = 1, verbose: bool = True, overwrite: bool = False, hold_out_val: bool = False
            ) -> dict[str, Any]:
    """Build the 2D3D-MATR layout under ``out`` from a raw dataset (see module docstring): check -> scan -> fuse
    fragments -> overlaps and pairs -> metadata + ``prepare.json``. Returns that summary. Raises FsI2PError on bad
    input before writing any metadata; ``out`` is claimed by :func:`claim_output` (``overwrite``), and a run that
    started on an empty ``out`` and fails leaves nothing behind. ``hold_out_val``: a 7-Scenes-layout scene without
    a validation sequence gives its last training sequence to validation (``fsi2p adapt``)."""
    raw_p, out_p = Path(raw), Path(out)
    if depth_scale is None:
        depth_scale = DEFAULT_DEPTH_SCALE.get(fmt, 1000.0)
    thr = check_prepare_arguments(fmt, raw_p, out_p, frames_per_fragment, min_overlap, voxel_size, depth_scale,
                                  max_depth, reference, overlap_radius, overlap_stride, splits)
    fresh = claim_output(out_p, raw_p, fmt, overwrite)
    try:
        return _prepare(fmt, raw_p, out_p, thr, frames_per_fragment=frames_per_fragment, voxel_size=voxel_size,
                        depth_scale=depth_scale, max_depth=max_depth, reference=reference,
                        overlap_radius=overlap_radius, overlap_stride=overlap_stride, scenes=scenes, splits=splits,
                        workers=workers, verbose=verbose, hold_out_val=hold_out_val)
    except (Exception, KeyboardInterrupt):
        if fresh:
            remove_layout(out_p)
        raise


def _prepare(fmt: str, raw_p: Path, out_p: Path, thr: float, *, frames_per_fragment: int, voxel_size: float,
             depth_scale: float, max_depth: float, reference: str, overlap_radius: float, overlap_stride: int,
             scenes: Iterable[str] | None, splits: str | None, workers: int, verbose: bool,
             hold_out_val: bool = False) -> dict[str, Any]:
    from fsi2p import __version__
    from fsi2p.atomic import write_text
    from fsi2p.data.io import atomic_path, save_pickle

    t0 = time.perf_counter()
    scene_list = list(scenes) if scenes is not None else None
    seqs = scan(fmt, raw_p, scene_list, splits, hold_out_val)
    jobs_by_seq = [make_fragment_jobs(s, out_p, frames_per_fragment, reference, voxel_size, max_depth, depth_scale,
                                      raw_p) for s in seqs]
    for s, jobs in zip(seqs, jobs_by_seq):
        if not jobs:
            note(f"{s.folder}: {len(s.frames)} frames < --frames-per-fragment {frames_per_fragment}; no fragments")
    all_jobs = [j for jobs in jobs_by_seq for j in jobs]
    if not all_jobs:
        raise FsI2PError(f"{raw_p}: no sequence has --frames-per-fragment {frames_per_fragment} frames")

    write_text(out_p / STATE_DIR / SOURCE_FILE, json.dumps({"raw": os.path.realpath(raw_p), "format": fmt}) + "\n")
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
    write_text(out_p / "metadata" / FRAGMENTS_FILE, json.dumps(fragment_records(seqs, jobs_by_seq, states)) + "\n")
    npts = np.array([st["num_points"] for st in states])
    summary = {
        "version": __version__,
        "format": fmt,
        "arguments": {"raw": str(raw_p), "out": str(out_p), "frames_per_fragment": frames_per_fragment,
                      "min_overlap": thr, "voxel_size": voxel_size, "depth_scale": depth_scale,
                      "max_depth": max_depth, "reference": reference, "overlap_radius": overlap_radius,
                      "overlap_stride": overlap_stride, "scenes": scene_list, "splits": splits, "workers": workers,
                      "hold_out_val": hold_out_val},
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

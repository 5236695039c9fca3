"""``PairDataset``: image / point-cloud pairs from the prepared 2D3D-MATR layout (reference §1).

Layout::

    root/metadata/{split}.pkl  or  root/metadata/{split}-full.pkl   (7-Scenes' files carry the "-full" suffix)
    root/data/<scene>/camera-intrinsics.txt                         (3x3 K)
    root/data/<image_file | depth_file | cloud_file>                (paths in the metadata, relative to root/data)

Each metadata entry holds ``scene_name, image_file, depth_file, cloud_file, overlap, cloud_to_image``.
``__getitem__`` follows the baseline (§1.3): random subset to ``max_points``, then (train) a small rigid transform
about the cloud centroid compensated in the pose plus uncompensated ±2.5 mm jitter, then GT correspondences.
All randomness of item ``i`` comes from ``(seed, epoch, i)``, so DataLoader workers and resumed runs agree.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fsi2p.data.correspondences import gt_correspondences
from fsi2p.data.io import load_cloud_npy, load_metadata, read_depth, read_image, read_intrinsics
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import REFERENCE_WIDTH, pixel_scale, scale_intrinsics, scaled_radius
from fsi2p.geometry.se3 import apply, inverse, is_rigid, make_transform, random_small_transform
from fsi2p.records import Pair
from fsi2p.reference import DEPTH_LIMIT, MATCH_RADIUS_2D, MATCH_RADIUS_3D

DEFAULT_SEED = 7351  # the baseline's training seed
JITTER = 0.005  # full width of the uniform point jitter (±2.5 mm), as the baseline
ROTATION_SCALE = 0.1  # random_small_transform scale used by the baseline's augmentation


def parse_frame_id(path: str) -> str:
    """Frame id from a metadata path, as the baseline parses it, falling back to the file stem.

    ``scene/seq-XX/<name>_<NNN>.ext`` (7-Scenes) -> ``"XX-NNN"``; ``.../<prefix>_<id>.ext`` (RGB-D V2) -> ``"<id>"``
    (the part after the first ``_``); anything else -> the stem.
    """
    parts = Path(path.replace("\\", "/")).with_suffix("").parts
    stem = parts[-1] if parts else ""
    if len(parts) == 3 and parts[1].startswith("seq-") and "_" in stem:
        return f"{parts[1][4:]}-{stem.rsplit('_', 1)[1]}"
    if "_" in stem:
        return stem.split("_", 1)[1]
    return stem


def _listing(path: Path, suffix: str = "") -> str:
    if not path.is_dir():
        return "nothing"
    names = sorted(p.name for p in path.iterdir() if p.name.endswith(suffix))
    return ", ".join(names) if names else "nothing"


def find_metadata(root: Path, split: str) -> Path:
    """``root/metadata/{split}.pkl`` or ``{split}-full.pkl``; FsI2PError listing what exists otherwise."""
    if not root.is_dir():
        raise FsI2PError(f"{root}: dataset root not found")
    meta_dir = root / "metadata"
    if not meta_dir.is_dir():
        raise FsI2PError(f"{root}: no metadata/ folder (found: {_listing(root)})")
    for name in (f"{split}.pkl", f"{split}-full.pkl"):
        if (meta_dir / name).is_file():
            return meta_dir / name
    splits = sorted({p.name[:-4].removesuffix("-full") for p in meta_dir.glob("*.pkl")})
    raise FsI2PError(f"{meta_dir}: no {split}.pkl or {split}-full.pkl (splits found: {', '.join(splits) or 'none'})")


_REQUIRED_KEYS = ("scene_name", "image_file", "depth_file", "cloud_file", "cloud_to_image")


class PairDataset:
    """Map-style dataset of :class:`fsi2p.records.Pair` with GT correspondences filled in.

    root: dataset folder (holding ``data/`` and ``metadata/``). split: e.g. ``train``, ``val``, ``test``.
    image_size: (H, W) to resize to (K scaled pixel-centre exactly, depth resized nearest), or None (native).
    max_points: random subset size (None = all points). augment: the baseline's training augmentation.
    overlap_threshold: keep pairs with ``overlap >= threshold`` (None = all). depth_scale: depth PNG units per metre.
    r2d: ground-truth pixel radius given at ``pixel_reference_width`` (scaled to the image's width; None: as is).
    seed: base of the per-item random stream (seed, epoch, index); :meth:`set_epoch` changes the epoch.
    color: with ``augment``, the strength in [0, 1] of a random photometric change of the image (0 = off; see
    :func:`color_jitter`); the geometry and every other draw are those of a run without it.
    """

    def __init__(self, root: str | os.PathLike, split: str, *, image_size: tuple[int, int] | None = None,
                 max_points: int | None = None, augment: bool = False, overlap_threshold: float | None = None,
                 depth_scale: float = 1000.0, seed: int = DEFAULT_SEED, r2d: float = MATCH_RADIUS_2D,
                 r3d: float = MATCH_RADIUS_3D,
                 depth_limit: float = DEPTH_LIMIT, pixel_reference_width: float | None = REFERENCE_WIDTH,
                 color: float = 0.0) -> None:
        self.root = Path(root)
        self.data_dir = self.root / "data"
        self.split = split
        if image_size is not None:
            image_size = (int(image_size[0]), int(image_size[1]))
            if min(image_size) < 1:
                raise FsI2PError(f"image_size must be positive (H, W), got {image_size}")
        if max_points is not None and max_points < 1:
            raise FsI2PError(f"max_points must be >= 1 or None, got {max_points}")
        self.image_size = image_size
        self.max_points = max_points
        self.augment = augment
        if not 0.0 <= color <= 1.0:
            raise FsI2PError(f"color must be in [0, 1], got {color}")
        self.color = float(color)
        self.overlap_threshold = overlap_threshold
        self.depth_scale = float(depth_scale)
        self.seed = int(seed)
        self.epoch = 0
        self.r2d, self.r3d, self.depth_limit = r2d, r3d, depth_limit
        self.pixel_reference_width = pixel_reference_width  # r2d is given at this width (None: as is)
        self.metadata_file = find_metadata(self.root, split)
        if not self.data_dir.is_dir():
            raise FsI2PError(f"{self.root}: no data/ folder (found: {_listing(self.root)})")
        entries = load_metadata(self.metadata_file)
        for i, e in enumerate(entries):
            missing = [k for k in _REQUIRED_KEYS if not isinstance(e, dict) or k not in e]
            if missing:
                raise FsI2PError(f"{self.metadata_file}: entry {i} lacks {', '.join(missing)}")
        if overlap_threshold is not None:
            entries = [e for e in entries if float(e.get("overlap", math.nan)) >= overlap_threshold]
        self.entries: list[dict[str, Any]] = entries
        self._intrinsics: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.entries)

    def __repr__(self) -> str:
        return (f"PairDataset({str(self.root)!r}, {self.split!r}, {len(self)} pairs, image_size={self.image_size}, "
                f"max_points={self.max_points}, augment={self.augment})")

    def set_epoch(self, epoch: int) -> None:
        """Select the random stream of ``epoch`` (call before each epoch; workers see it when re-created)."""
        self.epoch = int(epoch)

    def rng(self, index: int) -> np.random.Generator:
        """The random generator of item ``index`` in the current epoch."""
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    def intrinsics(self, scene: str) -> np.ndarray:
        """(3, 3) K of ``scene`` at native resolution, cached."""
        if scene not in self._intrinsics:
            self._intrinsics[scene] = read_intrinsics(self.data_dir / scene / "camera-intrinsics.txt")
        return self._intrinsics[scene]

    def __getitem__(self, index: int) -> Pair:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} pairs")
        index = index % len(self)
        e = self.entries[index]
        rng = self.rng(index)
        scene = str(e["scene_name"])
        image = read_image(self.data_dir / e["image_file"])
        depth = read_depth(self.data_dir / e["depth_file"], depth_scale=self.depth_scale)
        if depth.shape != image.shape[:2]:
            raise FsI2PError(f"{self.data_dir / e['depth_file']}: depth {depth.shape} does not match image "
                             f"{image.shape[:2]}")
        K = self.intrinsics(scene)
        T = np.asarray(e["cloud_to_image"], dtype=np.float64)
        if not is_rigid(T, atol=1e-3):
            raise FsI2PError(f"{self.metadata_file}: entry {index} cloud_to_image is not a rigid 4x4 transform")
        cloud = load_cloud_npy(self.data_dir / e["cloud_file"])
        if self.max_points is not None and len(cloud) > self.max_points:
            cloud = cloud[rng.permutation(len(cloud))[: self.max_points]]
        if self.augment:
            cloud, T = augment_pair(cloud, T, rng)
        image, depth, K = self._resize(image, depth, K)
        if self.augment and self.color > 0:  # drawn after every other draw, on the resized (smaller) image
            image = color_jitter(image, self.color, rng)

        r2d = scaled_radius(self.r2d, pixel_scale(image.shape[1], self.pixel_reference_width))
        pixels, indices = gt_correspondences(depth, cloud, K, T, r2d=r2d, r3d=self.r3d,
                                             depth_limit=self.depth_limit)
        files = {k: str(e[k]) for k in ("image_file", "depth_file", "cloud_file")}
        return Pair(image=image, K=K, cloud=np.ascontiguousarray(cloud, dtype=np.float32), depth=depth, transform=T,
                    scene=scene, image_id=parse_frame_id(files["image_file"]),
                    cloud_id=parse_frame_id(files["cloud_file"]), overlap=float(e.get("overlap", math.nan)),
                    corr_pixels=pixels, corr_indices=indices,
                    meta={"files": files, "index": index, "split": self.split, "epoch": self.epoch})

    def _resize(self, image: np.ndarray, depth: np.ndarray, K: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        image, resized_depth, K = resize_view(image, depth, K, self.image_size)
        return image, resized_depth, K  # type: ignore[return-value]


def resize_view(image: np.ndarray, depth: np.ndarray | None, K: np.ndarray, size: tuple[int, int] | None
                ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Resize one view to ``size`` = (H, W) (None or equal: returned unchanged), K scaled pixel-centre exactly.

    image: (H0, W0, 3) uint8 (area filter when shrinking, bilinear when enlarging). depth: (H0, W0) metres or None
    (nearest). Returns (image (H, W, 3), depth (H, W) or None, K (3, 3)). The one resize of the dataset and the API.
    """
    if size is None or tuple(size) == image.shape[:2]:
        return image, depth, K
    h, w = image.shape[:2]
    new_h, new_w = int(size[0]), int(size[1])
    shrink = new_h * new_w < h * w
    image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    if depth is not None:
        # NEAREST_EXACT samples at pixel centres, matching scale_intrinsics' c' = s (c + 0.5) - 0.5; plain NEAREST is
        # off by half a pixel. Nearest keeps depth edges from blending foreground and background.
        depth = cv2.resize(depth, (new_w, new_h), interpolation=cv2.INTER_NEAREST_EXACT)
    return image, depth, scale_intrinsics(K, new_w / w, new_h / h)


def color_jitter(image: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """A random photometric change of an (H, W, 3) uint8 RGB image; the geometry is untouched.

    With s = ``strength`` in [0, 1]: hue rotated by U[-180 s, 180 s] degrees (s = 1: any hue), saturation scaled by
    U[1 - s/2, 1 + s/2], then brightness and contrast (about the mean) each scaled by U[1 - 0.4 s, 1 + 0.4 s].
    Why: the synthetic rooms draw a hue per surface, so an RGB model can key on hues that a new room does not share;
    this makes hue and exposure useless as cues and leaves shape, shading and pattern.
    """
    hue = 180.0 * strength * float(rng.uniform(-1.0, 1.0))
    sat, bright, contrast = (float(rng.uniform(1.0 - a * strength, 1.0 + a * strength)) for a in (0.5, 0.4, 0.4))
    hsv = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_RGB2HSV)  # H in [0, 360), S and V in [0, 1]
    hsv[..., 0] = (hsv[..., 0] + hue) % 360.0
    hsv[..., 1] = np.clip(hsv[..., 1] * sat, 0.0, 1.0)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB) * bright
    mean = rgb.mean()
    rgb = (rgb - mean) * contrast + mean
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def augment_pair(cloud: np.ndarray, T: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The baseline's training augmentation. cloud (N, 3), T (4, 4) cloud -> camera.

    A = random_small_transform(rng, 0.1) is applied about the centroid c (A' = Trans(c) A Trans(-c)); the pose
    becomes T A'^-1 so the camera still sees the same scene; then uniform jitter of ±2.5 mm per coordinate, which is
    not compensated (it is noise). Returns the new cloud (N, 3) float32 and T (4, 4) float64.
    """
    centroid = cloud.astype(np.float64).mean(axis=0)
    A = random_small_transform(rng, ROTATION_SCALE)
    A_c = make_transform(np.eye(3), centroid) @ A @ make_transform(np.eye(3), -centroid)
    moved = apply(A_c, cloud.astype(np.float64))
    moved += (rng.random(moved.shape) - 0.5) * JITTER
    return moved.astype(np.float32), T @ inverse(A_c)

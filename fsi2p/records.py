"""Shared records passed between the data, model, geometry and engine packages.

Shapes follow docs/conventions.md: pixels are (u, v) = (x, y); K is (3, 3); ``transform`` maps cloud -> camera;
depth is metres (0 = invalid).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np


@dataclass
class Pair:
    """One image / point-cloud pair, as read from disk or given by a user.

    image: (H, W, 3) uint8 RGB.
    K: (3, 3) float64 intrinsics of ``image``.
    cloud: (N, 3) float32, in the cloud's own frame.
    depth: (H, W) float32 metres aligned with ``image`` (0 = invalid), or None.
    transform: (4, 4) float64 cloud -> camera ground truth, or None.
    corr_pixels: (C, 2) int64 (u, v) ground-truth pixel of each correspondence, or None.
    corr_indices: (C,) int64 index into ``cloud`` of each correspondence, or None.
    """

    image: np.ndarray
    K: np.ndarray
    cloud: np.ndarray
    depth: np.ndarray | None = None
    transform: np.ndarray | None = None
    scene: str = ""
    image_id: str = ""
    cloud_id: str = ""
    overlap: float = float("nan")
    corr_pixels: np.ndarray | None = None
    corr_indices: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass
class Correspondences:
    """2D-3D matches. pixels: (M, 2) float (u, v); points: (M, 3) cloud frame; scores: (M,)."""

    pixels: np.ndarray
    points: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.pixels.shape[0])


@dataclass
class Registration:
    """A pose estimate. transform: (4, 4) cloud -> camera; inliers: (M,) bool over the input correspondences."""

    transform: np.ndarray
    inliers: np.ndarray
    score: float = 0.0
    success: bool = True
    timings: dict[str, float] = field(default_factory=dict)
    pnp_transform: np.ndarray | None = None  # (4, 4) the PnP pose when ``transform`` is a refinement of it

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def to_dict(record: Any) -> dict[str, Any]:
    """Shallow dict of a dataclass record (arrays are not copied)."""
    return {f.name: getattr(record, f.name) for f in fields(record)}


@dataclass
class Batch:
    """What the model consumes; built only by ``fsi2p.data.collate``. Batch size is 1 (as the baseline).

    image: (1, C, H, W) float32, C = 1 (grayscale, the baseline) or 3 (RGB); [0, 1] minus its mean (zero-mean).
    image_mean: (1,) float32, the mean removed from ``image`` (None = 0, i.e. ``image`` is absolute [0, 1]).
    K: (3, 3) float32 intrinsics at the image's (possibly resized) resolution.
    depth: (1, H, W) float32 metres (0 = invalid) or None (inference without depth).
    transform: (4, 4) float32 cloud -> camera, or None when unknown.
    points: 4 stages of (N_i, 3) float32 (stage 0 = input cloud, then grid-subsampled at 2x voxel each).
    neighbors: 4 stages of (N_i, k_i) int64, padded with N_i.
    subsampling: 3 of (N_{i+1}, k_i) int64 into stage i, padded with N_i.
    upsampling: 3 of (N_i, k_{i+1}) int64 into stage i+1, padded with N_{i+1}.
    feats: (N_0, 1) float32 ones (the baseline's input point feature).
    corr_pixels: (C, 2) int64 (u, v) / corr_indices: (C,) int64 into stage 0, ground-truth correspondences or None.
    pixel_scale: factor for pixel radii given at the reference width (W / data.pixel_reference_width).
    features: the backbones' outputs (``fsi2p.models.model.BackboneFeatures``) read from a feature cache, or None
        (the model runs its backbones); with them, neighbors / subsampling / upsampling / feats may be empty.
    geometry: the network's parameter-free per-batch quantities (``fsi2p.models.model.BatchGeometry``) when the
        trainer's loader precomputed them, else None (the model computes them in its forward).
    meta: scene / ids / file names, never tensors the model needs.
    """

    image: Any
    K: Any
    points: list
    neighbors: list
    subsampling: list
    upsampling: list
    feats: Any
    depth: Any = None
    transform: Any = None
    image_mean: Any = None
    corr_pixels: Any = None
    corr_indices: Any = None
    pixel_scale: float = 1.0
    features: Any = None
    geometry: Any = None
    meta: dict[str, Any] = field(default_factory=dict)

    def to(self, device: Any) -> "Batch":
        """Move every tensor (also inside lists) to ``device``; returns a new Batch."""

        def move(x: Any) -> Any:
            if hasattr(x, "to"):
                return x.to(device)
            if isinstance(x, list):
                return [move(v) for v in x]
            return x

        return Batch(**{f.name: (getattr(self, f.name) if f.name == "meta" else move(getattr(self, f.name)))
                        for f in fields(self)})

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the image tensor."""
        return int(self.image.shape[-2]), int(self.image.shape[-1])

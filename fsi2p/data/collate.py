"""Collate: one ``Pair`` -> one ``Batch`` (image tensor, KPConv point pyramid, GT correspondences).

The pyramid is 2D3D-MATR's ``build_grid_and_radius_graph_pyramid_pack_mode`` for one cloud (reference §2): stage 0 is
the raw input cloud (no voxelisation), stage i > 0 grid-subsamples stage i-1 at ``voxel_size * 2**i``; the search
radius starts at ``voxel_size * radius_factor`` and doubles per stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np
import torch

from fsi2p.data.neighbors import (build_grid, build_tree, grid_subsample, radius_count, radius_search,
                                  resolve_backend)
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import REFERENCE_WIDTH, pixel_scale
from fsi2p.records import Batch, Pair

# skimage.color.rgb2gray weights (what the baseline's ``imread(as_gray=True)`` uses).
GRAY_WEIGHTS = (0.2125, 0.7154, 0.0721)


def pyramid_points(points: np.ndarray, num_stages: int, voxel_size: float) -> list[np.ndarray]:
    """Stage clouds: [raw (N0, 3), grid(P0, 2 vs) (N1, 3), grid(P1, 4 vs), ...], all float32."""
    stages = [np.ascontiguousarray(points, dtype=np.float32)]
    vs = voxel_size
    for _ in range(1, num_stages):
        vs *= 2.0
        stages.append(grid_subsample(stages[-1], vs))
    return stages


def build_pyramid(points: np.ndarray, num_stages: int = 4, voxel_size: float = 0.025, radius_factor: float = 2.5,
                  neighbor_limits: Sequence[int] | None = None, *, trim: bool = True,
                  workers: int = -1, backend: str = "auto") -> dict[str, list]:
    """KPConv graph pyramid of one cloud (numpy).

    points: (N0, 3). neighbor_limits: ``num_stages`` ints k_i.
    Returns a dict with
      points:      num_stages arrays (N_i, 3) float32;
      lengths:     num_stages ints N_i;
      neighbors:   num_stages arrays (N_i, k_i) int64 into stage i (radius r_i), padded with N_i;
      subsampling: num_stages-1 arrays (N_{i+1}, k_i) int64 into stage i (radius r_i), padded with N_i;
      upsampling:  num_stages-1 arrays (N_i, k_{i+1}) int64 into stage i+1 (radius 2 r_i), padded with N_{i+1};
    with r_i = voxel_size * radius_factor * 2**i. trim=True (the reference) cuts each array's columns to its largest
    neighbour count when that is below k_i; trim=False keeps exactly k_i columns. workers: threads per search.
    backend: "auto" | "scipy" | "numba" (:func:`fsi2p.data.neighbors.resolve_backend`); the arrays are the same
    except for the order among exactly equidistant neighbours (numba: by index, as the brute-force oracle).
    The columns matter only to max-pooling over neighbours (the strided blocks' shortcut), where a shadow column adds
    a zero to the max; KPConv and the interpolation weight shadows by zero.
    """
    if neighbor_limits is None or len(neighbor_limits) != num_stages:
        raise FsI2PError(f"neighbor_limits must list {num_stages} ints (run calibrate_neighbor_limits), "
                         f"got {neighbor_limits}")
    limits = [int(k) for k in neighbor_limits]
    backend = resolve_backend(backend)
    stages = pyramid_points(points, num_stages, voxel_size)
    radii = [voxel_size * radius_factor * 2.0 ** i for i in range(num_stages)]  # doubling is exact: 2 r_i == r_{i+1}
    # One search index per stage serves all three searches into it: neighbors[i] and subsampling[i] (radius r_i) and
    # upsampling[i-1] (radius 2 r_{i-1} = r_i). scipy: a KD-tree; numba: a voxel grid with cells of edge r_i.
    if backend == "numba":
        index = [{"grid": build_grid(p, r)} for p, r in zip(stages, radii)]
    else:
        index = [{"tree": build_tree(p)} for p in stages]
    opts = dict(trim=trim, workers=workers, backend=backend)
    neighbors, subsampling, upsampling = [], [], []
    for i in range(num_stages):
        neighbors.append(radius_search(stages[i], stages[i], radii[i], limits[i], **index[i], **opts))
        if i < num_stages - 1:
            subsampling.append(radius_search(stages[i + 1], stages[i], radii[i], limits[i], **index[i], **opts))
            upsampling.append(radius_search(stages[i], stages[i + 1], 2.0 * radii[i], limits[i + 1], **index[i + 1],
                                            **opts))
    return {"points": stages, "lengths": [len(p) for p in stages], "neighbors": neighbors,
            "subsampling": subsampling, "upsampling": upsampling}


def neighbor_histogram_size(voxel_size: float, radius_factor: float) -> int:
    """Reference cap on a neighbourhood's size: ceil(4/3 pi (r/vs + 1)^3) (180 for radius_factor 2.5)."""
    return int(math.ceil(4.0 / 3.0 * math.pi * (radius_factor + 1.0) ** 3))


def calibrate_neighbor_limits(clouds: Iterable[np.ndarray], num_stages: int = 4, voxel_size: float = 0.025,
                              radius_factor: float = 2.5, quantile: float = 0.8, min_samples: int = 2000,
                              workers: int = -1, backend: str = "auto") -> list[int]:
    """Per-stage neighbour limits as the reference ``calibrate_neighbors_pack_mode``; deterministic given its input.

    clouds: iterable of (N, 3) clouds as the model will see them (the reference draws them from the augmented train
    set). For each cloud, builds the stage clouds and counts every point's neighbours within r_i, capped at
    hist_n = :func:`neighbor_histogram_size`; stops once every stage has more than ``min_samples`` points. The limit
    of stage i is the number of histogram bins whose cumulative count is < quantile * total. Like the reference, a
    count equal to the cap falls outside the histogram (``bincount(...)[:hist_n]``); with the cap at 180 it never
    happens on surface data. backend: as :func:`build_pyramid` (numba counts exactly as ``radius_count_ref``; scipy
    may differ for a point at exactly r, which real data never has).
    """
    hist_n = neighbor_histogram_size(voxel_size, radius_factor)
    hists = np.zeros((num_stages, hist_n), dtype=np.int64)
    seen = 0
    for cloud in clouds:
        seen += 1
        stages = pyramid_points(cloud, num_stages, voxel_size)
        radius = voxel_size * radius_factor
        for i, pts in enumerate(stages):
            # the reference counts the valid entries of neighbors[i] built with limit hist_n, i.e. min(count, hist_n)
            counts = np.minimum(radius_count(pts, pts, radius, workers=workers, backend=backend), hist_n)
            hists[i] += np.bincount(counts, minlength=hist_n)[:hist_n]
            radius *= 2.0
        if hists.sum(axis=1).min() > min_samples:
            break
    if seen == 0:
        raise FsI2PError("calibrate_neighbor_limits: no clouds given")
    cum = np.cumsum(hists, axis=1)
    limits = (cum < quantile * cum[:, -1:]).sum(axis=1)
    # An all-empty stage (e.g. a cloud too small to survive subsampling) would give 0; a limit must be >= 1.
    return [max(int(k), 1) for k in limits]


@dataclass
class CollateConfig:
    """How pairs become batches. neighbor_limits: ``num_stages`` ints (from :func:`calibrate_neighbor_limits`)."""

    grayscale: bool = True
    num_stages: int = 4
    voxel_size: float = 0.025
    radius_factor: float = 2.5
    neighbor_limits: list[int] | None = field(default=None)
    workers: int = -1  # threads per neighbour search; set 1 when many DataLoader workers collate at once
    neighbor_backend: str = "auto"  # "auto" (numba if it imports) | "scipy" | "numba" (~3x less CPU, same arrays)
    pixel_reference_width: float | None = REFERENCE_WIDTH  # pixel radii are given at this width (Batch.pixel_scale)


def image_tensor(image: np.ndarray, grayscale: bool = True) -> tuple[torch.Tensor, float]:
    """(H, W, 3) uint8 RGB -> ((1, C, H, W) float32 in [0, 1] minus its mean, that mean); C = 1
    (Y = .2125R+.7154G+.0721B) or 3. The mean travels in the Batch so encoders that need absolute intensities
    (the frozen DINOv2 ViT's ImageNet normalisation) can add it back."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise FsI2PError(f"image must be (H, W, 3) RGB, got shape {img.shape}")
    x = img.astype(np.float64) / 255.0
    if grayscale:
        x = (x @ np.asarray(GRAY_WEIGHTS))[:, :, None]
    mean = float(x.mean())
    x = x - mean  # one mean over all channels, as the baseline subtracts image.mean()
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1), dtype=np.float32)).unsqueeze(0), mean


def _long(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.int64))


def collate(pairs: list[Pair], cfg: CollateConfig) -> Batch:
    """[one Pair] -> Batch (shapes in :class:`fsi2p.records.Batch`). Batch size must be 1, like the baseline."""
    if len(pairs) != 1:
        raise FsI2PError(f"batch size must be 1 (the model packs one cloud per batch), got {len(pairs)} pairs")
    pair = pairs[0]
    cloud = np.asarray(pair.cloud)
    if cloud.ndim != 2 or cloud.shape[1] != 3 or len(cloud) == 0:
        raise FsI2PError(f"cloud must be a non-empty (N, 3) array, got shape {cloud.shape}")
    if not np.isfinite(cloud).all():
        raise FsI2PError(f"cloud has {int((~np.isfinite(cloud)).any(axis=1).sum())} points with NaN or inf")
    pyr = build_pyramid(cloud, cfg.num_stages, cfg.voxel_size, cfg.radius_factor, cfg.neighbor_limits,
                        workers=cfg.workers, backend=cfg.neighbor_backend)
    depth = None
    if pair.depth is not None:
        depth = torch.from_numpy(np.ascontiguousarray(pair.depth, dtype=np.float32)).unsqueeze(0)
    transform = None
    if pair.transform is not None:
        transform = torch.from_numpy(np.asarray(pair.transform, dtype=np.float32).copy())
    corr_pixels = corr_indices = None
    if pair.corr_pixels is not None and pair.corr_indices is not None:
        corr_pixels = _long(np.asarray(pair.corr_pixels).reshape(-1, 2))
        corr_indices = _long(np.asarray(pair.corr_indices).reshape(-1))
    meta = dict(pair.meta)
    meta.update(scene=pair.scene, image_id=pair.image_id, cloud_id=pair.cloud_id, overlap=float(pair.overlap))
    meta.setdefault("files", {})
    points = [torch.from_numpy(p) for p in pyr["points"]]
    image, image_mean = image_tensor(pair.image, cfg.grayscale)
    return Batch(
        image=image,
        image_mean=torch.tensor([image_mean], dtype=torch.float32),
        K=torch.from_numpy(np.asarray(pair.K, dtype=np.float32).copy()),
        points=points,
        neighbors=[_long(x) for x in pyr["neighbors"]],
        subsampling=[_long(x) for x in pyr["subsampling"]],
        upsampling=[_long(x) for x in pyr["upsampling"]],
        feats=torch.ones((len(points[0]), 1), dtype=torch.float32),
        depth=depth,
        transform=transform,
        corr_pixels=corr_pixels,
        corr_indices=corr_indices,
        pixel_scale=pixel_scale(image.shape[-1], cfg.pixel_reference_width),
        meta=meta,
    )


class Collator:
    """``collate`` bound to a config: a picklable ``collate_fn`` for ``torch.utils.data.DataLoader`` workers."""

    def __init__(self, cfg: CollateConfig) -> None:
        self.cfg = cfg

    def __call__(self, pairs: list[Pair]) -> Batch:
        return collate(pairs, self.cfg)

    def __repr__(self) -> str:
        return f"Collator({self.cfg})"

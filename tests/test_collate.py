"""Point pyramid, neighbour-limit calibration and Pair -> Batch collate."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from fsi2p.data.collate import (CollateConfig, Collator, build_pyramid, calibrate_neighbor_limits, collate,
                                image_tensor, neighbor_histogram_size)
from fsi2p.data.neighbors import grid_subsample, radius_search_ref
from fsi2p.errors import FsI2PError
from fsi2p.records import Batch, Pair

VOXEL = 0.025


def plane_grid(n_side: int, spacing: float = VOXEL, offset: float = 0.0) -> np.ndarray:
    """(n_side^2, 3) regular grid on z = 0."""
    g = (np.arange(n_side) * spacing + offset)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1).astype(np.float32)


def room(n: int, seed: int) -> np.ndarray:
    """n random points on three orthogonal 1 m planes with 2 mm noise: a small indoor-like corner."""
    rng = np.random.default_rng(seed)
    m = n // 3
    u = rng.random((n, 2))
    z = np.zeros(n)
    pts = np.concatenate([np.c_[u[:m, 0], u[:m, 1], z[:m]], np.c_[u[m:2 * m, 0], z[m:2 * m], u[m:2 * m, 1]],
                          np.c_[z[2 * m:], u[2 * m:, 0], u[2 * m:, 1]]])
    return (pts + rng.normal(0, 0.002, pts.shape)).astype(np.float32)


def _row_distances(q: np.ndarray, s: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(Nq, k) distances of the neighbours in ``idx`` (inf for shadow entries)."""
    valid = idx < len(s)
    d = np.linalg.norm(s[np.minimum(idx, len(s) - 1)].astype(np.float64) - q[:, None].astype(np.float64), axis=-1)
    return np.where(valid, d, np.inf)


def test_pyramid_structure_matches_reference_definition() -> None:
    pts = room(2400, seed=0)
    limits = [20, 30, 30, 30]
    pyr = build_pyramid(pts, 4, VOXEL, 2.5, limits)
    P, N = pyr["points"], pyr["lengths"]
    assert len(P) == 4 and len(pyr["neighbors"]) == 4 and len(pyr["subsampling"]) == 3 and len(pyr["upsampling"]) == 3
    np.testing.assert_array_equal(P[0], pts)  # stage 0 is the raw cloud, not voxelised
    vs = VOXEL
    for i in range(1, 4):
        vs *= 2
        np.testing.assert_array_equal(P[i], grid_subsample(P[i - 1], vs))  # 0.05, 0.1, 0.2: each from the last
    assert N == [len(p) for p in P] and N[0] > N[1] > N[2] > N[3] > 0
    assert all(p.dtype == np.float32 for p in P)

    r = VOXEL * 2.5
    for i in range(4):
        nbr = pyr["neighbors"][i]
        assert nbr.dtype == np.int64 and nbr.shape[0] == N[i] and nbr.shape[1] <= limits[i]
        assert nbr.min() >= 0 and nbr.max() <= N[i]  # N_i is the shadow index
        np.testing.assert_array_equal(nbr[:, 0], np.arange(N[i]))  # each point is its own nearest neighbour
        ref = radius_search_ref(P[i], P[i], r, limits[i], trim=True)
        # same rows as brute force (compared by distance: midpoints from the voxel means make exact ties possible)
        np.testing.assert_allclose(_row_distances(P[i], P[i], nbr), _row_distances(P[i], P[i], ref), atol=1e-9)
        if i < 3:
            sub, up = pyr["subsampling"][i], pyr["upsampling"][i]
            # subsampling: rows are the coarser stage's points, entries index the finer stage (padded with N_i)
            assert sub.shape[0] == N[i + 1] and sub.shape[1] <= limits[i] and sub.max() <= N[i]
            d = _row_distances(P[i + 1], P[i], sub)
            assert np.all(d[sub < N[i]] < r)
            ref = radius_search_ref(P[i + 1], P[i], r, limits[i], trim=True)
            np.testing.assert_allclose(d, _row_distances(P[i + 1], P[i], ref), atol=1e-9)
            # upsampling: rows are the finer stage's points, entries index the coarser stage, radius 2r, limit k_{i+1}
            assert up.shape[0] == N[i] and up.shape[1] <= limits[i + 1] and up.max() <= N[i + 1]
            d = _row_distances(P[i], P[i + 1], up)
            assert np.all(d[up < N[i + 1]] < 2 * r)
            assert np.all(up[:, 0] < N[i + 1])  # the parent voxel's mean is always within 2r
            ref = radius_search_ref(P[i], P[i + 1], 2 * r, limits[i + 1], trim=True)
            np.testing.assert_allclose(d, _row_distances(P[i], P[i + 1], ref), atol=1e-9)
        r *= 2

    full = build_pyramid(pts, 4, VOXEL, 2.5, limits, trim=False)
    assert [a.shape[1] for a in full["neighbors"]] == limits
    assert [a.shape[1] for a in full["subsampling"]] == limits[:3]
    assert [a.shape[1] for a in full["upsampling"]] == limits[1:]
    for a, b in zip(full["neighbors"], pyr["neighbors"]):
        np.testing.assert_array_equal(a[:, : b.shape[1]], b)
        assert np.all(a[:, b.shape[1]:] == len(a))  # the extra columns are pure padding
    with pytest.raises(FsI2PError):
        build_pyramid(pts, 4, VOXEL, 2.5, [20, 30, 30])


def test_calibrate_limits_on_a_regular_grid() -> None:
    assert neighbor_histogram_size(VOXEL, 2.5) == 180  # ceil(4/3 pi 3.5^3), as the reference
    # On a 2.5 cm grid, r = 6.25 cm holds the 21 grid points with i^2 + j^2 < 6.25; fewer than 20 % of the points sit
    # near the border, so the 80 % quantile of stage 0 is exactly 21.
    clouds = [plane_grid(60, offset=0.001 * k) for k in range(3)]
    limits = calibrate_neighbor_limits(clouds, 4, VOXEL, 2.5, min_samples=100)
    assert len(limits) == 4 and limits[0] == 21
    assert all(1 <= k <= 180 for k in limits)
    assert calibrate_neighbor_limits(clouds, 4, VOXEL, 2.5, min_samples=100) == limits  # deterministic


def test_calibrate_quantile_property_and_early_stop() -> None:
    clouds = [room(3000, seed=s) for s in range(4)]
    consumed = []

    def gen():
        for c in clouds:
            consumed.append(1)
            yield c

    limits = calibrate_neighbor_limits(gen(), 4, VOXEL, 2.5, quantile=0.8, min_samples=150)
    # it stops after the first cloud that brings every stage (the coarsest is the smallest) above 150 samples
    coarse = np.cumsum([build_pyramid(c, 4, VOXEL, 2.5, [1] * 4)["lengths"][3] for c in clouds])
    expected = int(np.argmax(coarse > 150)) + 1
    assert 1 < expected < 4 and len(consumed) == expected
    # limit L of stage i: fewer than 80 % of the points have <= L-1 neighbours, at least 80 % have <= L
    counts = [[] for _ in range(4)]
    for c in clouds[:expected]:
        pyr = build_pyramid(c, 4, VOXEL, 2.5, [180] * 4)
        for i, nbr in enumerate(pyr["neighbors"]):
            counts[i].append((nbr < len(nbr)).sum(1))
    for i, k in enumerate(limits):
        cnt = np.concatenate(counts[i])
        assert np.mean(cnt <= k - 1) < 0.8 <= np.mean(cnt <= k)
    with pytest.raises(FsI2PError):
        calibrate_neighbor_limits([], 4, VOXEL, 2.5)


def make_pair(seed: int = 0, with_gt: bool = True) -> Pair:
    rng = np.random.default_rng(seed)
    h, w = 48, 64
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    depth = rng.uniform(1.0, 2.0, (h, w)).astype(np.float32)
    return Pair(image=image, K=K, cloud=room(1500, seed), depth=depth if with_gt else None,
                transform=np.eye(4) if with_gt else None, scene="s", image_id="01-000", cloud_id="01-000",
                overlap=0.7, corr_pixels=np.array([[3, 4], [10, 20]]) if with_gt else None,
                corr_indices=np.array([5, 7]) if with_gt else None, meta={"files": {"image_file": "a.png"}})


def test_collate_produces_documented_batch() -> None:
    pair = make_pair()
    cfg = CollateConfig(neighbor_limits=[20, 30, 30, 30])
    batch = collate([pair], cfg)
    assert isinstance(batch, Batch)
    assert batch.image.shape == (1, 1, 48, 64) and batch.image.dtype == torch.float32
    gray = pair.image.astype(np.float64) / 255.0 @ np.array([0.2125, 0.7154, 0.0721])
    np.testing.assert_allclose(batch.image[0, 0].numpy(), gray - gray.mean(), atol=1e-6)
    assert abs(float(batch.image.mean())) < 1e-6
    assert batch.depth.shape == (1, 48, 64) and batch.depth.dtype == torch.float32
    assert batch.K.shape == (3, 3) and batch.K.dtype == torch.float32
    assert batch.transform.shape == (4, 4) and batch.transform.dtype == torch.float32
    assert len(batch.points) == 4 and len(batch.neighbors) == 4
    assert len(batch.subsampling) == 3 and len(batch.upsampling) == 3
    n = [len(p) for p in batch.points]
    assert n[0] == 1500 and all(p.dtype == torch.float32 and p.shape[1] == 3 for p in batch.points)
    for i in range(4):
        assert batch.neighbors[i].dtype == torch.int64 and batch.neighbors[i].shape[0] == n[i]
        assert int(batch.neighbors[i].max()) <= n[i]
    for i in range(3):
        assert batch.subsampling[i].shape[0] == n[i + 1] and int(batch.subsampling[i].max()) <= n[i]
        assert batch.upsampling[i].shape[0] == n[i] and int(batch.upsampling[i].max()) <= n[i + 1]
    assert batch.feats.shape == (1500, 1) and torch.all(batch.feats == 1)
    assert batch.corr_pixels.dtype == torch.int64 and batch.corr_pixels.shape == (2, 2)
    assert batch.corr_indices.tolist() == [5, 7]
    assert batch.meta["scene"] == "s" and batch.meta["image_id"] == "01-000" and batch.meta["overlap"] == 0.7
    assert batch.meta["files"] == {"image_file": "a.png"}
    assert batch.image_size == (48, 64)

    rgb = collate([pair], CollateConfig(grayscale=False, neighbor_limits=[20, 30, 30, 30]))
    assert rgb.image.shape == (1, 3, 48, 64)
    x = pair.image.astype(np.float64) / 255.0
    np.testing.assert_allclose(rgb.image[0].permute(1, 2, 0).numpy(), x - x.mean(), atol=1e-6)

    bare = collate([make_pair(1, with_gt=False)], cfg)
    assert bare.depth is None and bare.transform is None and bare.corr_pixels is None and bare.corr_indices is None


def test_collate_errors_and_collator() -> None:
    cfg = CollateConfig(neighbor_limits=[20, 30, 30, 30])
    with pytest.raises(FsI2PError, match="batch size must be 1"):
        collate([make_pair(0), make_pair(1)], cfg)
    with pytest.raises(FsI2PError, match="neighbor_limits"):
        collate([make_pair(0)], CollateConfig())
    with pytest.raises(FsI2PError):
        image_tensor(np.zeros((4, 4), np.uint8))
    bad = make_pair(0)
    bad.cloud[3] = np.nan
    with pytest.raises(FsI2PError, match="NaN"):
        collate([bad], cfg)
    collator = pickle.loads(pickle.dumps(Collator(cfg)))  # DataLoader workers pickle the collate_fn
    pairs = [make_pair(0), make_pair(1)]
    loader = torch.utils.data.DataLoader(pairs, batch_size=1, collate_fn=collator)
    batches = list(loader)
    assert len(batches) == 2 and all(isinstance(b, Batch) for b in batches)
    np.testing.assert_array_equal(batches[1].points[0].numpy(), pairs[1].cloud)

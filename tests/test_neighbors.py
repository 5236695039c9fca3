"""grid_subsample / radius_search against their brute-force references on random clouds."""

from __future__ import annotations

import numpy as np
import pytest

from fsi2p.data.neighbors import (grid_subsample, grid_subsample_ref, radius_count, radius_count_ref, radius_search,
                                  radius_search_ref)


@pytest.mark.parametrize("n, voxel, seed", [(1, 0.1, 0), (50, 0.2, 1), (700, 0.05, 2), (2000, 0.13, 3)])
def test_grid_subsample_matches_reference(n: int, voxel: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = (rng.random((n, 3)) * [1.0, 0.7, 0.4] - [0.3, 5.0, -2.0]).astype(np.float32)  # negative and offset coords
    fast = grid_subsample(pts, voxel)
    ref = grid_subsample_ref(pts, voxel)
    assert fast.dtype == np.float32 and fast.shape == ref.shape
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-6)
    # every output is a barycentre inside its own voxel, one per occupied voxel
    origin = np.floor(pts.min(0).astype(np.float64) / voxel) * voxel
    occupied = {tuple(c) for c in np.floor((pts - origin) / voxel).astype(int)}
    assert len(fast) == len(occupied)


def test_grid_subsample_means_and_order() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.26, 0.0, 0.0], [0.0, 0.26, 0.0]], dtype=np.float32)
    out = grid_subsample(pts, 0.25)
    # voxel (0,0,0) holds the first two; keys x-fastest: (1,0,0) before (0,1,0)
    np.testing.assert_allclose(out, [[0.02, 0.02, 0.02], [0.26, 0.0, 0.0], [0.0, 0.26, 0.0]], atol=1e-7)
    assert grid_subsample(np.zeros((0, 3), np.float32), 0.1).shape == (0, 3)
    # the same voxel keys give the same output order whatever the input order
    rng = np.random.default_rng(5)
    cloud = rng.random((500, 3)).astype(np.float32)
    np.testing.assert_allclose(grid_subsample(cloud[rng.permutation(500)], 0.1), grid_subsample(cloud, 0.1),
                               atol=1e-6)
    # a grid too large for one packed int64 key (1e7 voxels per axis) keeps the same order
    huge = np.concatenate([rng.random((40, 3)) * 1e5, rng.random((40, 3)) * 0.05]).astype(np.float64)
    np.testing.assert_allclose(grid_subsample(huge, 0.01), grid_subsample_ref(huge, 0.01), rtol=1e-6)


@pytest.mark.parametrize("nq, ns, radius, limit, seed", [
    (200, 300, 0.15, 8, 0),     # limit smaller than many counts: truncation keeps the nearest
    (100, 500, 0.3, 40, 1),
    (50, 400, 0.02, 5, 2),      # mostly empty neighbourhoods
    (300, 300, 0.1, 1, 3),      # limit 1 (must stay 2-D)
    (80, 20, 2.0, 30, 4),       # limit above Ns: every support, then padding
])
def test_radius_search_matches_reference(nq: int, ns: int, radius: float, limit: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = rng.random((nq, 3)).astype(np.float32)
    s = rng.random((ns, 3)).astype(np.float32)
    fast = radius_search(q, s, radius, limit)
    ref = radius_search_ref(q, s, radius, limit)
    assert fast.shape == (nq, limit) and fast.dtype == np.int64
    np.testing.assert_array_equal(fast, ref)
    # padding is Ns, only at the end of each row, and every kept neighbour is strictly inside the radius
    valid = fast < ns
    assert np.all(valid[:, :-1] | ~valid[:, 1:])
    d = np.linalg.norm(s[np.minimum(fast, ns - 1)] - q[:, None], axis=-1)
    assert np.all(d[valid] < radius)
    np.testing.assert_array_equal(radius_count(q, s, radius), radius_count_ref(q, s, radius))
    np.testing.assert_array_equal(np.minimum(radius_count(q, s, radius), limit), valid.sum(1))
    trimmed = radius_search(q, s, radius, limit, trim=True)
    np.testing.assert_array_equal(trimmed, radius_search_ref(q, s, radius, limit, trim=True))
    assert trimmed.shape[1] == min(limit, int(valid.sum(1).max()))


def test_radius_search_self_and_edge_cases() -> None:
    rng = np.random.default_rng(7)
    pts = rng.random((400, 3))
    nbr = radius_search(pts, pts, 0.2, 12)
    np.testing.assert_array_equal(nbr[:, 0], np.arange(400))  # a point is its own nearest neighbour
    np.testing.assert_array_equal(nbr, radius_search_ref(pts, pts, 0.2, 12))
    # strict d < r: a support exactly at distance r is excluded
    s = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.25, 0.0, 0.0]])
    np.testing.assert_array_equal(radius_search(np.zeros((1, 3)), s, 0.5, 3), [[0, 2, 3]])
    assert radius_count(np.zeros((1, 3)), s, 0.5).tolist() == [2]
    assert radius_count(pts[:3], np.zeros((0, 3)), 0.1).tolist() == [0, 0, 0]
    # empty supports / queries / far-away queries
    assert np.all(radius_search(pts[:3], np.zeros((0, 3)), 0.1, 4) == 0)
    assert radius_search(np.zeros((0, 3)), pts, 0.1, 4).shape == (0, 4)
    far = radius_search(pts[:5] + 10.0, pts, 0.1, 4)
    assert np.all(far == 400)
    assert radius_search(pts[:5] + 10.0, pts, 0.1, 4, trim=True).shape == (5, 0)
    with pytest.raises(ValueError):
        radius_search(pts, pts, 0.1, 0)

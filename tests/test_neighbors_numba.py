"""The numba voxel-grid radius search (backend="numba") against the brute-force oracles and the scipy backend."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from fsi2p.data import neighbors_numba
from fsi2p.data.collate import CollateConfig, build_pyramid, calibrate_neighbor_limits, collate
from fsi2p.data.neighbors import (build_grid, radius_count, radius_count_ref, radius_search, radius_search_ref,
                                  resolve_backend)
from fsi2p.errors import FsI2PError
from fsi2p.records import Pair
from test_collate import room

needs_numba = pytest.mark.skipif(not neighbors_numba.AVAILABLE, reason="numba is not installed")


def check_rows(q: np.ndarray, s: np.ndarray, radius: float, limit: int, **kw: object) -> np.ndarray:
    """numba == oracle exactly (plain and trimmed) and counts == count oracle; returns the numba rows."""
    got = radius_search(q, s, radius, limit, backend="numba", **kw)
    ref = radius_search_ref(q, s, radius, limit)
    assert got.dtype == np.int64 and got.shape == (len(q), limit)
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(radius_search(q, s, radius, limit, backend="numba", trim=True, **kw),
                                  radius_search_ref(q, s, radius, limit, trim=True))
    np.testing.assert_array_equal(radius_count(q, s, radius, backend="numba", **kw), radius_count_ref(q, s, radius))
    return got


@needs_numba
@pytest.mark.parametrize("nq, ns, radius, limit, seed", [
    (200, 300, 0.15, 8, 0),     # limit below most counts: truncation keeps the nearest
    (100, 500, 0.3, 40, 1),     # limit above most counts: padding
    (60, 400, 0.02, 5, 2),      # mostly empty neighbourhoods
    (300, 300, 0.1, 1, 3),      # limit 1 stays 2-D
    (80, 20, 2.0, 30, 4),       # radius beyond the cloud, limit > Ns: every support, then padding
    (1, 1, 0.5, 3, 5),          # one point each
    (150, 700, 0.07, 180, 6),   # the calibration's 180-wide cap
])
def test_numba_matches_oracle_on_random_clouds(nq: int, ns: int, radius: float, limit: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    # negative, offset and anisotropic coordinates; queries partly outside the supports' box
    q = (rng.random((nq, 3)) * [1.4, 0.8, 0.5] - [0.7, 5.2, -2.1]).astype(np.float32)
    s = (rng.random((ns, 3)) * [1.0, 0.6, 0.4] - [0.5, 5.0, -2.0]).astype(np.float32)
    got = check_rows(q, s, radius, limit)
    valid = got < ns
    assert np.all(valid[:, :-1] | ~valid[:, 1:])  # padding only at the end of a row
    d = np.linalg.norm(s[np.minimum(got, ns - 1)].astype(np.float64) - q[:, None], axis=-1)
    assert np.all(d[valid] < radius) and np.all(np.diff(np.where(valid, d, 1e9), axis=1) >= 0)
    if nq == 60:
        assert (~valid).all(axis=1).sum() > 10  # the empty-neighbourhood case really has empty rows
    if nq == 100:
        assert (radius_count_ref(q, s, radius) < limit).any()  # ... and limit > count really occurs
    # without exact distance ties (random floats) the scipy backend returns the very same arrays
    np.testing.assert_array_equal(radius_search(q, s, radius, limit, backend="scipy"), got)


@needs_numba
def test_ties_follow_the_oracle_order() -> None:
    # a lattice of exact binary coordinates, shuffled and with duplicates: many neighbours at equal distances
    g = np.arange(7) * 0.5
    lattice = np.stack(np.meshgrid(g, g, g), axis=-1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    s = np.concatenate([lattice, lattice[:40]])[rng.permutation(len(lattice) + 40)]
    q = np.concatenate([s[:60], s[:60] + 0.25 * rng.integers(0, 2, (60, 3))])
    for radius in (0.5, 0.5000001, 0.75, 1.0, 1.3):  # 0.5: neighbours at exactly r are excluded (strict d < r)
        for limit in (1, 7, 27, 64):
            check_rows(q, s, radius, limit)
    assert (radius_search(q[:1], s, 0.5, 4, backend="numba") == len(s)).sum() >= 2  # d == r left out


@needs_numba
def test_dense_neighbourhoods_take_the_buffer_path() -> None:
    # > _RANK_MAX neighbours per query: the sorted top-limit buffer instead of the ranking
    rng = np.random.default_rng(1)
    s = np.concatenate([rng.normal(0, 0.01, (400, 3)), np.zeros((30, 3)), rng.random((200, 3))]).astype(np.float32)
    q = np.concatenate([s[:40], np.zeros((3, 3), np.float32)])
    assert radius_count_ref(q, s, 0.05).min() > neighbors_numba._RANK_MAX
    for limit in (5, 120, 500):
        check_rows(q, s, 0.05, limit)


@needs_numba
def test_non_finite_points_and_degenerate_inputs() -> None:
    rng = np.random.default_rng(2)
    s = rng.random((120, 3))
    s[[3, 50]] = np.nan
    s[7, 1] = np.inf
    q = rng.random((40, 3))
    q[[0, 5]] = np.nan
    q[9, 2] = -np.inf
    got = check_rows(q, s, 0.3, 16)  # non-finite supports are never neighbours, non-finite queries have none
    assert not np.isin(got, [3, 7, 50]).any() and np.all(got[[0, 5, 9]] == 120)
    pts = rng.random((30, 3))
    assert radius_search(pts, np.zeros((0, 3)), 0.1, 4, backend="numba").shape == (30, 4)
    assert np.all(radius_search(pts, np.zeros((0, 3)), 0.1, 4, backend="numba") == 0)
    assert radius_search(np.zeros((0, 3)), pts, 0.1, 4, backend="numba").shape == (0, 4)
    assert radius_search(pts + 10.0, pts, 0.1, 4, backend="numba", trim=True).shape == (30, 0)
    assert np.all(radius_search(pts, pts, 0.0, 3, backend="numba") == 30)  # nothing is closer than 0
    check_rows(pts, np.full((5, 3), np.nan), 0.2, 3)  # no finite support at all
    with pytest.raises(ValueError):
        radius_search(pts, pts, 0.1, 0, backend="numba")
    with pytest.raises(ValueError):
        build_grid(pts, 0.0)


@needs_numba
def test_sparse_clouds_and_huge_extents_stay_exact() -> None:
    # far outliers stretch the bounding box: the dense cell table is capped, so cells grow (more candidates)
    rng = np.random.default_rng(3)
    s = np.concatenate([rng.random((300, 3)), [[1e6, -1e6, 3e5], [1e12, 0.0, 0.0]]])
    q = np.concatenate([rng.random((80, 3)), [[1e6, -1e6, 3e5 + 0.01], [1e12, 0.0, 0.0]]])
    grid = build_grid(s, 0.1)
    assert len(grid.starts) - 1 <= max(neighbors_numba._CELLS_PER_POINT * len(s), neighbors_numba._MIN_CELLS)
    assert grid.cell > 0.1 * 1000  # it had to grow
    got = check_rows(q, s, 0.1, 12, grid=grid)
    assert got[-2, 0] == 300 and got[-1, 0] == 301


@needs_numba
def test_grid_reuse_threads_and_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(4)
    s = rng.random((500, 3)).astype(np.float32)
    q = rng.random((400, 3)).astype(np.float32)
    grid = build_grid(s, 0.2)  # one grid serves every radius up to the one it was built for
    for radius, limit in ((0.2, 30), (0.11, 12), (0.05, 4)):
        check_rows(q, s, radius, limit, grid=grid)
    with pytest.raises(ValueError, match="radius"):
        radius_search(q, s, 0.25, 5, backend="numba", grid=grid)
    with pytest.raises(ValueError, match="supports"):
        radius_search(q, s[:100], 0.1, 5, backend="numba", grid=grid)
    # many small thread-pool jobs give the same rows as one thread
    monkeypatch.setattr(neighbors_numba, "_MIN_JOB", 16)
    one = radius_search(q, s, 0.15, 20, backend="numba", workers=1)
    np.testing.assert_array_equal(radius_search(q, s, 0.15, 20, backend="numba", workers=3), one)
    np.testing.assert_array_equal(radius_count(q, s, 0.15, backend="numba", workers=3), radius_count_ref(q, s, 0.15))
    np.testing.assert_array_equal(one, radius_search_ref(q, s, 0.15, 20))


def tie_canonical(idx: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rows re-sorted by (oracle distance, index): the scipy tree's order among exact ties removed."""
    s64 = s.astype(np.float64)
    diff = s64[np.minimum(idx, len(s) - 1)] - q.astype(np.float64)[:, None]
    d = np.where(idx < len(s), np.sqrt((diff ** 2).sum(axis=-1)), np.inf)
    return np.take_along_axis(idx, np.lexsort((idx, d), axis=-1), axis=1)


@needs_numba
def test_collate_batch_is_the_same_with_both_backends() -> None:
    rng = np.random.default_rng(5)
    pair = Pair(image=rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
                K=np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]), cloud=room(1500, 0),
                depth=rng.uniform(1, 2, (24, 32)).astype(np.float32), transform=np.eye(4))
    cfg = CollateConfig(neighbor_limits=[20, 30, 34, 34])
    a = collate([pair], dataclasses.replace(cfg, neighbor_backend="scipy"))
    b = collate([pair], dataclasses.replace(cfg, neighbor_backend="numba"))
    c = collate([pair], cfg)  # default "auto" = numba here
    assert cfg.neighbor_backend == "auto" and resolve_backend("auto") == "numba"
    for f in dataclasses.fields(a):
        x, y, z = getattr(a, f.name), getattr(b, f.name), getattr(c, f.name)
        if f.name in ("meta", "pixel_scale"):
            assert x == y == z
        elif isinstance(x, torch.Tensor):
            assert torch.equal(x, y) and torch.equal(y, z), f.name
        elif x is not None:
            assert len(x) == len(y) and all(torch.equal(u, v) for u, v in zip(y, z)), f.name
    P = [p.numpy() for p in b.points]
    ties = 0
    for key, qi, si in (("neighbors", [0, 1, 2, 3], [0, 1, 2, 3]), ("subsampling", [1, 2, 3], [0, 1, 2]),
                        ("upsampling", [0, 1, 2], [1, 2, 3])):
        for x, y, i, j in zip(getattr(a, key), getattr(b, key), qi, si):
            x, y = x.numpy(), y.numpy()
            assert x.shape == y.shape
            # scipy orders exactly equidistant neighbours by its tree, numba by index (the oracle): same sets
            np.testing.assert_array_equal(tie_canonical(x, P[i], P[j]), y)
            ties += int((x != y).any(axis=1).sum())
    assert ties < 0.02 * sum(len(p) for p in P)  # ties (a 2-point voxel's mean) are rare
    r = 0.025 * 2.5
    np.testing.assert_array_equal(b.subsampling[0].numpy(),
                                  radius_search_ref(P[1], P[0], r, 20, trim=True))
    np.testing.assert_array_equal(b.upsampling[1].numpy(), radius_search_ref(P[1], P[2], 4 * r, 34, trim=True))


@needs_numba
def test_pyramid_and_calibration_agree_across_backends() -> None:
    clouds = [room(900, s) for s in range(2)]
    limits = calibrate_neighbor_limits(clouds, 4, 0.025, 2.5, min_samples=50, backend="numba")
    assert limits == calibrate_neighbor_limits(clouds, 4, 0.025, 2.5, min_samples=50, backend="scipy")
    a = build_pyramid(clouds[0], 4, 0.025, 2.5, limits, trim=False, backend="scipy")
    b = build_pyramid(clouds[0], 4, 0.025, 2.5, limits, trim=False, backend="numba")
    assert a["lengths"] == b["lengths"]
    for i, (x, y, p) in enumerate(zip(a["neighbors"], b["neighbors"], b["points"])):
        assert y.shape == (len(p), limits[i])  # trim=False: exactly k_i columns
        np.testing.assert_array_equal(tie_canonical(x, p, p), y)
        np.testing.assert_array_equal(y, radius_search_ref(p, p, 0.0625 * 2 ** i, limits[i]))


def test_missing_numba_raises_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(6)
    s = rng.random((200, 3)).astype(np.float32)
    with pytest.raises(FsI2PError, match="neighbor backend"):
        resolve_backend("cuda")
    monkeypatch.setattr(neighbors_numba, "AVAILABLE", False)
    monkeypatch.setattr(neighbors_numba, "IMPORT_ERROR", "ModuleNotFoundError: No module named 'numba'")
    with pytest.raises(FsI2PError, match=r"needs numba.*No module named 'numba'.*fsi2p\[fast\]"):
        radius_search(s, s, 0.1, 8, backend="numba")
    with pytest.raises(FsI2PError, match="needs numba"):
        radius_count(s, s, 0.1, backend="numba")
    with pytest.raises(FsI2PError, match="needs numba"):
        build_pyramid(room(300, 1), 4, 0.025, 2.5, [10, 10, 10, 10], backend="numba")
    assert resolve_backend("auto") == "scipy"  # auto falls back
    np.testing.assert_array_equal(radius_search(s, s, 0.1, 8), radius_search_ref(s, s, 0.1, 8))


def test_auto_falls_back_when_numba_does_not_import() -> None:
    # a real failed import, in a fresh interpreter where ``import numba`` raises ImportError
    code = ("import sys; sys.modules['numba'] = None\n"
            "import numpy as np\n"
            "from fsi2p.data import neighbors_numba as nn\n"
            "from fsi2p.data.neighbors import radius_search, resolve_backend\n"
            "from fsi2p.errors import FsI2PError\n"
            "assert not nn.AVAILABLE and resolve_backend('auto') == 'scipy'\n"
            "p = np.random.default_rng(0).random((50, 3))\n"
            "assert radius_search(p, p, 0.3, 5).shape == (50, 5)\n"
            "try:\n    radius_search(p, p, 0.3, 5, backend='numba')\nexcept FsI2PError as e:\n    print(e)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "neighbor backend 'numba' needs numba" in res.stdout and "pip install 'fsi2p[fast]'" in res.stdout

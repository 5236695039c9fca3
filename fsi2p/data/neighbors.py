"""Grid subsampling and radius neighbours for the KPConv point pyramid (numpy/scipy; numba optional).

They replace vision3d's C++ ``grid_subsampling`` and nanoflann ``radius_neighbors`` (2D3D-MATR reference, §2, §7):

- ``grid_subsample``: voxel ``floor((p - floor(min / vs) * vs) / vs)``, the mean of each voxel's points. The C++ output
  order follows a hash map and is arbitrary; ours is sorted by the packed voxel key (x fastest, then y, then z), so
  it is deterministic.
- ``radius_search``: neighbours sorted nearest first, strictly ``d < r``, padded with ``len(supports)`` (the "shadow"
  index KPConv maps to a far-away point / zero feature) and truncated to ``limit``.

``radius_search`` / ``radius_count`` take ``backend="auto" | "scipy" | "numba"``: scipy's cKDTree, or the voxel-grid
kernel of :mod:`fsi2p.data.neighbors_numba` (optional extra ``fast``; ~3x less CPU for the pyramid). "auto" is numba
when it imports, else scipy. numba's rows equal ``radius_search_ref`` exactly, ties ordered by index; scipy's equal
them too except for the order among exactly equidistant neighbours (its tree's), e.g. the two points of a 2-point
voxel seen from that voxel's mean.

Each fast path has a brute-force ``*_ref`` beside it; tests compare them on random inputs.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from fsi2p.errors import FsI2PError

if TYPE_CHECKING:  # the numba module is imported on first use (importing numba costs ~0.3 s)
    from fsi2p.data.neighbors_numba import SupportGrid

BACKENDS = ("auto", "scipy", "numba")

# cKDTree settings: an unbalanced (sliding-midpoint) tree with 32-point leaves builds ~35% faster and makes the whole
# pyramid take 5-9% less CPU than scipy's defaults (16, balanced) on indoor-like clouds (benchmarks/pyramid.py);
# results are identical. Measured alternatives that were NOT faster: dual-tree pair enumeration
# (sparse_distance_matrix / query_pairs) followed by a packed-key sort per row, and Morton-ordered queries.
_LEAFSIZE = 32
_BALANCED = False


def _as_points(points: np.ndarray, name: str) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got shape {pts.shape}")
    return pts


def _voxel_coords(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) points -> (N, 3) int64 non-negative voxel coordinates on the KPConv grid (origin floor(min/vs)*vs)."""
    pts = points.astype(np.float64, copy=False)
    origin = np.floor(pts.min(axis=0) / voxel_size) * voxel_size
    return np.floor((pts - origin) / voxel_size).astype(np.int64)


def _pack_keys(coords: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel coordinates -> (N,) int64 key ix + nx * (iy + ny * iz) (the C++ ``mapIdx``).

    Grids too large for one int64 (over ~2e6 voxels per axis) get the rank of each (iz, iy, ix) instead: same order.
    """
    dims = coords.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0 ** 62:
        return coords[:, 0] + dims[0] * (coords[:, 1] + dims[1] * coords[:, 2])
    order = np.lexsort((coords[:, 0], coords[:, 1], coords[:, 2]))
    srt = coords[order]
    new_cell = np.r_[True, np.any(srt[1:] != srt[:-1], axis=1)]
    keys = np.empty(len(coords), dtype=np.int64)
    keys[order] = np.cumsum(new_cell) - 1
    return keys


def grid_subsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Barycentre of the points in each occupied voxel.

    points: (N, 3) float. Returns (M, 3) float32, M = number of occupied voxels, sorted by voxel key.
    The mean is accumulated in float64 (the C++ sums in float32; the difference is rounding only).
    """
    pts = _as_points(points, "points")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    if len(pts) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    keys = _pack_keys(_voxel_coords(pts, voxel_size))
    order = np.argsort(keys)  # numpy's SIMD sort: ~5x faster than kind="stable"; the order within a voxel is moot
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    sums = np.add.reduceat(pts[order].astype(np.float64), starts, axis=0)
    counts = np.diff(np.r_[starts, len(pts)])
    return (sums / counts[:, None]).astype(np.float32)


def grid_subsample_ref(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Plain-Python reference of :func:`grid_subsample` (dict of voxel -> point list). (N, 3) -> (M, 3) float32."""
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros((0, 3), dtype=np.float32)
    origin = np.floor(pts.min(axis=0) / voxel_size) * voxel_size
    cells: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in pts:
        c = tuple(int(np.floor((p[j] - origin[j]) / voxel_size)) for j in range(3))
        cells.setdefault(c, []).append(p)
    dims = [int(d) + 1 for d in np.max(np.array(list(cells.keys())), axis=0)]  # Python ints: no overflow
    ordered = sorted(cells.items(), key=lambda kv: kv[0][0] + dims[0] * (kv[0][1] + dims[1] * kv[0][2]))
    return np.array([np.mean(v, axis=0) for _, v in ordered], dtype=np.float32).reshape(-1, 3)


def resolve_backend(backend: str) -> str:
    """``"auto" | "scipy" | "numba"`` -> the backend that runs: "auto" is "numba" when numba imports, else "scipy".

    Raises FsI2PError for an unknown name, or for "numba" when numba is missing.
    """
    if backend not in BACKENDS:
        raise FsI2PError(f"neighbor backend must be one of {', '.join(BACKENDS)}; got {backend!r}")
    if backend == "scipy":
        return "scipy"
    from fsi2p.data import neighbors_numba

    if neighbors_numba.AVAILABLE:
        return "numba"
    if backend == "numba":
        neighbors_numba.require()  # raises, naming the import error
    return "scipy"


def build_grid(supports: np.ndarray, radius: float) -> SupportGrid:
    """Voxel grid over (Ns, 3) supports for ``backend="numba"`` searches up to ``radius``, to share between them."""
    from fsi2p.data import neighbors_numba

    return neighbors_numba.build_grid(supports, radius)


def _numba_search(q: np.ndarray, s: np.ndarray, radius: float, limit: int, grid: SupportGrid | None,
                  workers: int) -> tuple[np.ndarray, np.ndarray]:
    """(Nq, limit) neighbours and (Nq,) counts from the numba kernel (``grid`` built here when not given)."""
    from fsi2p.data import neighbors_numba

    if not radius > 0:  # nothing is strictly closer than 0 (or NaN)
        return np.full((len(q), limit), len(s), dtype=np.int64), np.zeros(len(q), dtype=np.int64)
    if grid is None:
        grid = neighbors_numba.build_grid(s, radius)
    elif grid.size != len(s):
        raise ValueError(f"grid holds {grid.size} supports, got {len(s)}")
    return neighbors_numba.search(q, grid, radius, limit, workers=workers)


def build_tree(supports: np.ndarray) -> cKDTree:
    """KD-tree over (Ns, 3) supports, to share between several :func:`radius_search` calls."""
    return cKDTree(np.asarray(supports, dtype=np.float64).reshape(-1, 3), leafsize=_LEAFSIZE,
                   balanced_tree=_BALANCED)


def radius_search(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int, *,
                  tree: cKDTree | None = None, trim: bool = False, workers: int = -1, backend: str = "auto",
                  grid: SupportGrid | None = None) -> np.ndarray:
    """Up to ``limit`` neighbours in ``supports`` strictly within ``radius`` of each query, nearest first.

    queries: (Nq, 3), supports: (Ns, 3). Returns (Nq, limit) int64, missing slots = Ns (shadow index).
    tree: a :func:`build_tree` of ``supports`` to reuse. trim: cut the columns to the largest neighbour count
    (at most ``limit``), which is the width the reference C++ returns (it pads to the max count, then truncates).
    workers: threads for the query (-1 = all cores; 1 inside many DataLoader worker processes).
    backend: "auto" | "scipy" | "numba" (see :func:`resolve_backend`). tree is used by scipy only, grid (a
    :func:`build_grid` of ``supports`` for a radius >= ``radius``) by numba only; each is built when not given.
    scipy: rows are exact; among neighbours at equal distance (up to the last bits) the order is the tree's.
    numba: identical to :func:`radius_search_ref`, equal distances ordered by index.
    """
    q = _as_points(queries, "queries")
    s = _as_points(supports, "supports")
    if limit < 1:
        raise ValueError(f"limit must be >= 1, got {limit}")
    use_numba = resolve_backend(backend) == "numba"
    ns = len(s)
    if len(q) == 0 or ns == 0:
        return np.full((len(q), 0 if trim else limit), ns, dtype=np.int64)
    if use_numba:
        idx, counts = _numba_search(q, s, radius, limit, grid, workers)
        width = min(limit, int(counts.max()))
        return np.ascontiguousarray(idx[:, :width]) if trim and width < limit else idx
    if tree is None:
        tree = build_tree(s)
    # scipy's bound is strict (d < r) and pads with index Ns: the KPConv shadow convention. k=[1] keeps k=1 2-D.
    _, idx = tree.query(q.astype(np.float64, copy=False), k=limit if limit > 1 else [1], distance_upper_bound=radius,
                        workers=workers)
    idx = idx.astype(np.int64, copy=False).reshape(len(q), limit)
    if trim and not (idx[:, -1] < ns).any():  # some row full -> the width is already `limit`
        width = int((idx < ns).sum(axis=1).max())
        idx = np.ascontiguousarray(idx[:, :width])
    return idx


def radius_count(queries: np.ndarray, supports: np.ndarray, radius: float, *, tree: cKDTree | None = None,
                 workers: int = -1, backend: str = "auto", grid: SupportGrid | None = None) -> np.ndarray:
    """(Nq,) int64 number of supports strictly within ``radius`` of each query (no limit, no index arrays).

    Used by the neighbour-limit calibration: ~1.7x faster than ``radius_search`` with the 180-wide cap and without
    its (Nq, 180) arrays. scipy's ball query is inclusive, so it is asked for the next float below ``radius``.
    backend, tree, grid: as :func:`radius_search` (numba counts exactly as :func:`radius_count_ref`).
    """
    q = _as_points(queries, "queries")
    s = _as_points(supports, "supports")
    use_numba = resolve_backend(backend) == "numba"
    if len(q) == 0 or len(s) == 0:
        return np.zeros(len(q), dtype=np.int64)
    if use_numba:
        return _numba_search(q, s, radius, 0, grid, workers)[1]
    if tree is None:
        tree = build_tree(s)
    counts = tree.query_ball_point(q.astype(np.float64, copy=False), np.nextafter(radius, 0.0), return_length=True,
                                   workers=workers)
    return np.asarray(counts, dtype=np.int64).reshape(len(q))


def radius_count_ref(queries: np.ndarray, supports: np.ndarray, radius: float) -> np.ndarray:
    """Brute-force reference of :func:`radius_count`."""
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(supports, dtype=np.float64).reshape(-1, 3)
    return np.array([int((np.sqrt(((s - p) ** 2).sum(axis=1)) < radius).sum()) for p in q], dtype=np.int64)


def radius_search_ref(queries: np.ndarray, supports: np.ndarray, radius: float, limit: int, *,
                      trim: bool = False) -> np.ndarray:
    """Brute-force reference of :func:`radius_search` (full distance matrix, stable sort). Same shapes."""
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(supports, dtype=np.float64).reshape(-1, 3)
    ns = len(s)
    out = np.full((len(q), limit), ns, dtype=np.int64)
    for i, p in enumerate(q):
        d = np.sqrt(((s - p) ** 2).sum(axis=1))
        inside = np.flatnonzero(d < radius)
        inside = inside[np.argsort(d[inside], kind="stable")][:limit]
        out[i, : len(inside)] = inside
    if trim:
        width = int((out < ns).sum(axis=1).max()) if len(q) else 0
        out = out[:, :width]
    return out

"""Radius neighbours on a uniform voxel grid, compiled with numba: ``backend="numba"`` of :mod:`fsi2p.data.neighbors`.

numba is optional (extra ``fast``): without it :data:`AVAILABLE` is False and :func:`require` raises FsI2PError;
``neighbors.radius_search(backend="auto")`` then uses scipy's cKDTree.

Method (the classic cell-list / spatial-hashing search of particle codes): the supports are sorted once by the
packed key of a dense grid whose cell edge is at least the radius, so each cell's supports are one contiguous run
and a cell-start table (``np.bincount`` + ``cumsum``) finds them. A query visits the 3x3x3 cells around its own; the
three cells along x are adjacent keys, i.e. ONE contiguous run per (y, z) row, so 9 runs per query. The grid of
stage i (cell edge r_i) serves neighbors[i], subsampling[i] and upsampling[i-1] of the pyramid alike.

Exactness: distances are ``sqrt((s-q)_x^2 + (s-q)_y^2 + (s-q)_z^2)`` in float64 summed left to right (what the
brute-force ``radius_search_ref`` computes with numpy), kept when ``d < r``, and ordered by (distance, index) --
the oracle's stable sort. Rows are therefore identical to ``radius_search_ref``, ties included. Non-finite points
are never neighbours and non-finite queries have none (as in the oracle, where ``nan < r`` is False).

Parallelism: the kernel is ``nogil`` and runs on query ranges from a small thread pool, one pool per process. Not
``parallel=True``/``prange``: that compiled 2.4x slower (2.5 vs 1.0 s, measured), and numba's only threading layer
here, OpenMP on GNU libgomp, terminates a forked child ("fork() called from a process already using GNU OpenMP")
once the parent ran a parallel region -- what DataLoader workers are after a calibration in the main process.
The one kernel is compiled with ``cache=True``: ~1.2 s cold on 2 busy vCPUs, then ~0.25 s from ``__pycache__``
(benchmarks/pyramid.py measures both; :func:`warmup`).
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from fsi2p.errors import FsI2PError

try:  # numba is an optional dependency (extra "fast")
    from numba import njit

    AVAILABLE = True
    IMPORT_ERROR: str | None = None
except Exception as exc:  # pragma: no cover - exercised only without numba
    AVAILABLE = False
    IMPORT_ERROR = f"{type(exc).__name__}: {exc}"

# Cell edge = radius * (1 + _MARGIN): the computed cell indices of two points closer than r then never differ by 2,
# whatever the rounding of (x - origin) / cell (error ~1e-16 * dims per axis, far below the margin).
_MARGIN = 1e-6
# The dense cell table may hold at most this many cells per support (plus a floor); sparser clouds (a far outlier
# stretching the bounding box) get larger cells: still exact, more candidates per query.
_CELLS_PER_POINT = 16
_MIN_CELLS = 1 << 16
# Fewest queries worth a thread-pool job (its dispatch costs ~20-50 us, 2000 queries ~1 ms).
_MIN_JOB = 2048
# Above this many neighbours of one query, the O(m^2) ranking gives way to an O(m limit) sorted buffer.
_RANK_MAX = 96


def require() -> None:
    """Raise FsI2PError unless numba imported."""
    if not AVAILABLE:
        raise FsI2PError(f"neighbor backend 'numba' needs numba, which failed to import ({IMPORT_ERROR}); install it "
                         "(pip install 'fsi2p[fast]') or use backend='scipy'")


@dataclass(frozen=True)
class SupportGrid:
    """Supports sorted into a dense voxel grid; valid for radius searches with ``radius <= self.radius``.

    points: (M, 3) float64 finite supports in cell order; index: (M,) int64 their rows in the original supports;
    starts: (C + 1,) int64, cell c holds sorted positions starts[c]:starts[c + 1] (c = ix + nx (iy + ny iz));
    origin: (3,) float64; dims: (3,) int64 (nx, ny, nz); cell: edge length; size: Ns (the shadow index).
    """

    points: np.ndarray
    index: np.ndarray
    starts: np.ndarray
    origin: np.ndarray
    dims: np.ndarray
    cell: float
    radius: float
    size: int


def build_grid(supports: np.ndarray, radius: float) -> SupportGrid:
    """Grid of (Ns, 3) supports for searches up to ``radius`` (> 0), to share between several searches."""
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    s = np.asarray(supports, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(s).all(axis=1)
    index = np.arange(len(s), dtype=np.int64) if finite.all() else np.flatnonzero(finite).astype(np.int64)
    pts = s[index] if len(index) < len(s) else s
    if len(pts) == 0:
        return SupportGrid(np.zeros((0, 3)), index, np.zeros(2, np.int64), np.zeros(3), np.ones(3, np.int64),
                           float(radius), float(radius), len(s))
    origin = pts.min(axis=0)
    extent = pts.max(axis=0) - origin
    cell = float(radius) * (1.0 + _MARGIN)
    max_cells = max(_CELLS_PER_POINT * len(pts), _MIN_CELLS)
    while True:
        dims_f = np.floor(extent / cell) + 1.0  # float first: a huge extent must not overflow int64
        ncells = float(np.prod(dims_f))
        if ncells <= max_cells:
            break
        cell *= max(1.01, (ncells / max_cells) ** (1.0 / 3.0))
    dims = dims_f.astype(np.int64)
    coords = np.minimum(np.floor((pts - origin) / cell).astype(np.int64), dims - 1)
    keys = coords[:, 0] + dims[0] * (coords[:, 1] + dims[1] * coords[:, 2])
    order = np.argsort(keys)
    starts = np.zeros(int(ncells) + 1, dtype=np.int64)
    np.cumsum(np.bincount(keys, minlength=int(ncells)), out=starts[1:])
    return SupportGrid(np.ascontiguousarray(pts[order]), np.ascontiguousarray(index[order]), starts, origin, dims,
                       cell, float(radius), len(s))


if AVAILABLE:

    @njit(nogil=True, cache=True)
    def _search_kernel(lo, hi, queries, pts, index, starts, origin, dims, cell, radius, out,
                       counts):  # pragma: no cover
        """Queries lo:hi: counts[i] = #supports with d < radius; out[i] = the nearest out.shape[1] (if > 0).

        Three passes per query, each branch-free in its hot loop (branches on "inside?" mispredict ~1 in 3 on surface
        data and cost more than the arithmetic): (1) scan the 9 runs of the 27 cells, appending every candidate and
        advancing the end only when d^2 < r^2 (1 + 1e-9), a superset of the exact test; (2) sqrt the few survivors and
        compact again on the exact test ``sqrt(d^2) < radius``; (3) place each neighbour at its rank among the others
        by (distance, index). The O(m^2) rank loop vectorises and beats an insertion sort for the m <= ~60 neighbours
        of KPConv radii (14 vs 18 ms for neighbors[0] of 30k points); denser neighbourhoods (m > _RANK_MAX) keep a
        sorted top-``limit`` buffer instead, O(m limit).
        """
        limit = out.shape[1]
        nx, ny, nz = dims[0], dims[1], dims[2]
        bound = radius * radius * (1.0 + 1e-9)
        cap = 256
        cand_d = np.empty(cap, dtype=np.float64)
        cand_j = np.empty(cap, dtype=np.int64)
        for i in range(lo, hi):
            counts[i] = 0
            fx = (queries[i, 0] - origin[0]) / cell
            fy = (queries[i, 1] - origin[1]) / cell
            fz = (queries[i, 2] - origin[2]) / cell
            if not (-2.0 < fx < nx + 1.0 and -2.0 < fy < ny + 1.0 and -2.0 < fz < nz + 1.0):  # far away, or NaN
                continue
            cx, cy, cz = int(math.floor(fx)), int(math.floor(fy)), int(math.floor(fz))
            x0, x1 = max(cx - 1, 0), min(cx + 1, nx - 1)
            y0, y1 = max(cy - 1, 0), min(cy + 1, ny - 1)
            z0, z1 = max(cz - 1, 0), min(cz + 1, nz - 1)
            if x0 > x1:
                continue
            total = 0
            for z in range(z0, z1 + 1):
                for y in range(y0, y1 + 1):
                    row = nx * (y + ny * z)
                    total += starts[row + x1 + 1] - starts[row + x0]
            if total + limit > cap:  # candidates, then (dense case) the top-limit buffer behind them
                cap = 2 * (total + limit)
                cand_d = np.empty(cap, dtype=np.float64)
                cand_j = np.empty(cap, dtype=np.int64)
            qx, qy, qz = queries[i, 0], queries[i, 1], queries[i, 2]
            n = 0
            for z in range(z0, z1 + 1):
                for y in range(y0, y1 + 1):
                    row = nx * (y + ny * z)
                    for j in range(starts[row + x0], starts[row + x1 + 1]):
                        dx = pts[j, 0] - qx
                        dy = pts[j, 1] - qy
                        dz = pts[j, 2] - qz
                        d2 = dx * dx + dy * dy + dz * dz  # left to right, as numpy's sum over 3 elements
                        cand_d[n] = d2
                        cand_j[n] = j
                        n += d2 < bound
            m = 0
            for a in range(n):
                d = math.sqrt(cand_d[a])
                cand_d[m] = d
                cand_j[m] = index[cand_j[a]]  # from here on: the supports' original indices
                m += d < radius
            counts[i] = m
            if limit == 0 or m == 0:
                continue
            if m <= _RANK_MAX:
                for a in range(m):
                    d = cand_d[a]
                    idx = cand_j[a]
                    rank = 0
                    for b in range(m):
                        rank += (cand_d[b] < d) | ((cand_d[b] == d) & (cand_j[b] < idx))
                    if rank < limit:
                        out[i, rank] = idx
                continue
            kept = 0  # sorted top-limit buffer in cand_d[n:], out[i, :]; (distance, index) order
            for a in range(m):
                d = cand_d[a]
                idx = cand_j[a]
                if kept == limit:
                    last = cand_d[n + kept - 1]
                    if d > last or (d == last and idx > out[i, kept - 1]):
                        continue
                    kept -= 1
                k = kept
                while k > 0 and (cand_d[n + k - 1] > d or (cand_d[n + k - 1] == d and out[i, k - 1] > idx)):
                    cand_d[n + k] = cand_d[n + k - 1]
                    out[i, k] = out[i, k - 1]
                    k -= 1
                cand_d[n + k] = d
                out[i, k] = idx
                kept += 1
        return 0


def num_threads(workers: int) -> int:
    """Threads for ``workers`` (-1 = every core this process may use)."""
    if workers is None or workers < 1:
        try:
            return max(1, len(os.sched_getaffinity(0)))
        except AttributeError:  # pragma: no cover - not Linux
            return max(1, os.cpu_count() or 1)
    return int(workers)


_POOL: tuple[int, int, ThreadPoolExecutor] | None = None  # (pid, threads, pool): a forked child makes its own


def _pool(threads: int) -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None or _POOL[0] != os.getpid() or _POOL[1] < threads:  # a forked child has no threads of its own
        if _POOL is not None and _POOL[0] == os.getpid():
            _POOL[2].shutdown(wait=False)
        _POOL = (os.getpid(), threads, ThreadPoolExecutor(max_workers=threads, thread_name_prefix="fsi2p-nbr"))
    return _POOL[2]


def search(queries: np.ndarray, grid: SupportGrid, radius: float, limit: int, workers: int = -1
           ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-first neighbours of (Nq, 3) queries among the grid's supports, strictly within ``radius``.

    Returns idx (Nq, limit) int64 padded with Ns (limit 0: an (Nq, 0) array, only counting) and counts (Nq,) int64,
    the number of supports within ``radius`` (not capped at limit).
    """
    require()
    if radius > grid.radius:
        raise ValueError(f"grid built for radius {grid.radius} cannot search radius {radius}")
    q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
    nq = len(q)
    out = np.full((nq, limit), grid.size, dtype=np.int64)
    counts = np.zeros(nq, dtype=np.int64)
    if nq == 0 or len(grid.points) == 0 or not radius > 0:
        return out, counts
    args = (q, grid.points, grid.index, grid.starts, grid.origin, grid.dims, grid.cell, float(radius), out, counts)
    threads = min(num_threads(workers), -(-nq // _MIN_JOB))
    if threads <= 1:
        _search_kernel(0, nq, *args)
        return out, counts
    # 2 jobs per thread: a thread that the busy machine descheduled leaves at most half its share to the others
    bounds = [nq * k // (2 * threads) for k in range(2 * threads + 1)]
    jobs = [_pool(threads).submit(_search_kernel, a, b, *args) for a, b in zip(bounds[:-1], bounds[1:])]
    for job in jobs:
        job.result()
    return out, counts


def warmup() -> float:
    """Compile (or load from numba's cache) the kernel; returns the seconds it took."""
    require()
    t0 = time.perf_counter()
    pts = np.zeros((2, 3))
    search(pts, build_grid(pts, 1.0), 1.0, 2, workers=1)
    return time.perf_counter() - t0

"""Point-cloud readers for users' own data: ``.ply``, ``.pcd``, ``.npy``, ``.xyz`` / ``.txt`` / ``.csv``.

    cloud = read_cloud("scan.ply")        # (N, 3) float32, the file's own frame and units (fsi2p expects metres)

Only x, y, z are read; colours, normals and any other property are ignored. Every problem raises
:class:`fsi2p.errors.FsI2PError` naming the file: missing file, unknown extension, malformed header, truncated data,
an empty cloud, or points with NaN / inf coordinates (the message gives their count; remove them first).

Formats (our own small readers, so no GPL ``plyfile`` and no Open3D are needed):

- PLY: ``ascii``, ``binary_little_endian`` and ``binary_big_endian``; x, y, z of any numeric type (float / double in
  practice); elements before ``vertex`` are skipped (in binary only when they have no list properties).
- PCD (PCL): ``DATA ascii`` and ``binary``, fields ``x y z`` of type F / I / U; ``binary_compressed`` (LZF) is
  refused with a message saying so.
- ``.npy``: an (N, >=3) array (extra columns dropped), never unpickled.
- ``.xyz`` / ``.txt`` / ``.csv``: one point per line, >= 3 numbers separated by spaces, tabs or commas (the first three
  are x, y, z); ``#`` / ``//`` comments, blank lines and one non-numeric header line are skipped.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import Callable

import numpy as np

from fsi2p.data.io import load_cloud_npy
from fsi2p.errors import FsI2PError

CLOUD_SUFFIXES = (".ply", ".pcd", ".npy", ".xyz", ".txt", ".csv")

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
    "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
    "double": "f8", "float64": "f8",
}
_PLY_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_MAX_HEADER = 1 << 16  # bytes; real headers are a few hundred


def read_cloud(path: str | os.PathLike) -> np.ndarray:
    """Cloud file -> (N, 3) float32 with N >= 1 and only finite coordinates (format by suffix, see module doc)."""
    p = Path(path)
    if not p.is_file():
        raise FsI2PError(f"{p}: file not found")
    readers: dict[str, Callable[[Path], np.ndarray]] = {
        ".ply": read_ply, ".pcd": read_pcd, ".npy": load_cloud_npy, ".xyz": read_xyz, ".txt": read_xyz,
        ".csv": read_xyz,
    }
    reader = readers.get(p.suffix.lower())
    if reader is None:
        raise FsI2PError(f"{p}: unknown cloud format {p.suffix or '(no extension)'!r} "
                         f"(supported: {', '.join(CLOUD_SUFFIXES)})")
    return check_cloud(reader(p), str(p))


def check_cloud(cloud: np.ndarray, name: str = "cloud") -> np.ndarray:
    """Validate an (N, >= 3) cloud -> (N, 3) contiguous float32 (x, y, z: the first three columns, extra ones such as
    intensity or colour dropped, as every file reader does); FsI2PError when empty, mis-shaped or with NaN / inf."""
    pts = np.asarray(cloud)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise FsI2PError(f"{name}: cloud must be an (N, 3) array (x, y, z; extra columns are dropped), got shape "
                         f"{pts.shape}")
    pts = pts[:, :3]
    if pts.dtype.kind not in "fiu":
        raise FsI2PError(f"{name}: cloud must hold numbers, got dtype {pts.dtype}")
    if len(pts) == 0:
        raise FsI2PError(f"{name}: the cloud has no points")
    with np.errstate(over="ignore"):  # float64 beyond float32's range becomes inf: caught below
        pts = np.ascontiguousarray(pts, dtype=np.float32)
    bad = int((~np.isfinite(pts)).any(axis=1).sum())
    if bad:
        raise FsI2PError(f"{name}: {bad} of {len(pts)} points have NaN or inf coordinates; remove them first")
    return pts


# --------------------------------------------------------------------------------------------------------------------
# PLY


def _split_header(data: bytes, end_marker: bytes, p: Path, kind: str) -> tuple[list[str], int]:
    """Header lines (decoded) and the offset of the first data byte after the ``end_marker`` line."""
    m = re.search(rb"^" + re.escape(end_marker) + rb"[ \t]*\r?\n", data[:_MAX_HEADER], flags=re.MULTILINE)
    if m is None:
        # a header that ends the file without a newline is still a header (e.g. "end_header" + no data)
        stripped = data[:_MAX_HEADER].rstrip()
        if stripped.endswith(end_marker):
            head, offset = stripped[: -len(end_marker)], len(data)
        else:
            raise FsI2PError(f"{p}: not a {kind} file (no '{end_marker.decode()}' line in the header)")
    else:
        head, offset = data[: m.start()], m.end()
    try:
        lines = head.decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise FsI2PError(f"{p}: {kind} header is not ASCII text") from None
    return [ln.strip() for ln in lines if ln.strip()], offset


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """PLY (ascii / binary little or big endian) -> (N, 3) float32 x, y, z of the ``vertex`` element."""
    p = Path(path)
    data = p.read_bytes()
    if not data.startswith(b"ply"):
        raise FsI2PError(f"{p}: not a PLY file (does not start with 'ply')")
    lines, offset = _split_header(data, b"end_header", p, "PLY")
    fmt: str | None = None
    elements: list[dict] = []  # {"name", "count", "props": [(name, type) | (name, ("list", count_t, item_t))]}
    for ln in lines[1:]:
        words = ln.split()
        key = words[0]
        if key == "format":
            if len(words) < 2 or words[1] not in _PLY_FORMATS:
                raise FsI2PError(f"{p}: unknown PLY format line {ln!r}")
            fmt = words[1]
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise FsI2PError(f"{p}: bad PLY element line {ln!r}")
            elements.append({"name": words[1], "count": int(words[2]), "props": []})
        elif key == "property":
            if not elements:
                raise FsI2PError(f"{p}: PLY property before any element: {ln!r}")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise FsI2PError(f"{p}: unknown PLY type in {ln!r}")
                elements[-1]["props"].append((words[4], ("list", words[2], words[3])))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1]["props"].append((words[2], words[1]))
            else:
                raise FsI2PError(f"{p}: bad PLY property line {ln!r}")
        elif key in ("comment", "obj_info"):
            continue
        else:
            raise FsI2PError(f"{p}: unexpected PLY header line {ln!r}")
    if fmt is None:
        raise FsI2PError(f"{p}: PLY header has no format line")
    index = next((i for i, e in enumerate(elements) if e["name"] == "vertex"), None)
    if index is None or elements[index]["count"] == 0:
        raise FsI2PError(f"{p}: PLY has no vertices")
    vertex = elements[index]
    names = [n for n, _ in vertex["props"]]
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise FsI2PError(f"{p}: PLY vertex element lacks {', '.join(missing)} (has: {', '.join(names)})")
    if fmt == "ascii":
        return _ply_ascii(data[offset:], elements, index, p)
    return _ply_binary(data, offset, elements, index, _PLY_FORMATS[fmt], p)


def _has_lists(element: dict) -> bool:
    return any(isinstance(t, tuple) for _, t in element["props"])


def _ply_ascii(body: bytes, elements: list[dict], index: int, p: Path) -> np.ndarray:
    vertex = elements[index]
    if _has_lists(vertex):
        raise FsI2PError(f"{p}: PLY vertex element with list properties is not supported")
    skip = sum(e["count"] for e in elements[:index])  # one line per element instance in ascii
    lines = body.decode("ascii", errors="replace").splitlines()
    lines = [ln for ln in lines if ln.strip()][skip: skip + vertex["count"]]
    if len(lines) < vertex["count"]:
        raise FsI2PError(f"{p}: PLY declares {vertex['count']} vertices but has {len(lines)} vertex lines")
    cols = [[n for n, _ in vertex["props"]].index(c) for c in "xyz"]
    try:
        table = np.loadtxt(io.StringIO("\n".join(lines)), dtype=np.float64, usecols=cols, ndmin=2)
    except ValueError as exc:
        raise FsI2PError(f"{p}: bad PLY vertex line ({exc})") from None
    return table.astype(np.float32)


def _ply_binary(data: bytes, offset: int, elements: list[dict], index: int, endian: str, p: Path) -> np.ndarray:
    for e in elements[:index]:
        if _has_lists(e):
            raise FsI2PError(f"{p}: binary PLY with a list element ({e['name']}) before the vertices is not supported")
        offset += e["count"] * np.dtype([(n, endian + _PLY_TYPES[t]) for n, t in e["props"]]).itemsize
    vertex = elements[index]
    if _has_lists(vertex):
        raise FsI2PError(f"{p}: PLY vertex element with list properties is not supported")
    dtype = np.dtype([(n, endian + _PLY_TYPES[t]) for n, t in vertex["props"]])
    need = offset + vertex["count"] * dtype.itemsize
    if len(data) < need:
        raise FsI2PError(f"{p}: PLY is truncated ({len(data)} bytes, the header promises {need})")
    table = np.frombuffer(data, dtype=dtype, count=vertex["count"], offset=offset)
    return np.stack([table[c].astype(np.float32) for c in "xyz"], axis=1)


# --------------------------------------------------------------------------------------------------------------------
# PCD


def read_pcd(path: str | os.PathLike) -> np.ndarray:
    """PCL ``.pcd`` (DATA ascii / binary) -> (N, 3) float32 x, y, z; binary_compressed raises FsI2PError."""
    p = Path(path)
    data = p.read_bytes()
    m = re.search(rb"^DATA[ \t]+(\S+)[ \t]*\r?\n?", data[:_MAX_HEADER], flags=re.MULTILINE)
    if m is None:
        raise FsI2PError(f"{p}: not a PCD file (no DATA line in the header)")
    try:
        head = data[: m.start()].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise FsI2PError(f"{p}: PCD header is not ASCII text") from None
    mode = m.group(1).decode("ascii", errors="replace").lower()
    fields: dict[str, list[str]] = {}
    for ln in head:
        words = ln.strip().split()
        if words and not words[0].startswith("#"):
            fields[words[0].upper()] = words[1:]
    names = fields.get("FIELDS")
    if not names:
        raise FsI2PError(f"{p}: PCD header has no FIELDS line")
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise FsI2PError(f"{p}: PCD has no field {', '.join(missing)} (fields: {' '.join(names)})")
    try:
        sizes = [int(s) for s in fields.get("SIZE", ["4"] * len(names))]
        types = [t.upper() for t in fields.get("TYPE", ["F"] * len(names))]
        counts = [int(c) for c in fields.get("COUNT", ["1"] * len(names))]
        if "POINTS" in fields:
            n = int(fields["POINTS"][0])
        else:
            n = int(fields["WIDTH"][0]) * int(fields.get("HEIGHT", ["1"])[0])
    except (ValueError, KeyError, IndexError):
        raise FsI2PError(f"{p}: bad PCD header (SIZE / TYPE / COUNT / POINTS)") from None
    if not len(sizes) == len(types) == len(counts) == len(names):
        raise FsI2PError(f"{p}: PCD header FIELDS, SIZE, TYPE and COUNT disagree in length")
    if mode == "binary_compressed":
        raise FsI2PError(f"{p}: PCD 'DATA binary_compressed' is not supported; re-save it as binary or ascii "
                         f"(e.g. pcl_convert_pcd_ascii_binary {p.name} out.pcd 1)")
    if n == 0:
        raise FsI2PError(f"{p}: the cloud has no points")
    if mode == "ascii":
        return _pcd_ascii(p, data[m.end():], names, counts, n)
    if mode != "binary":
        raise FsI2PError(f"{p}: unknown PCD DATA mode {mode!r} (ascii, binary)")
    return _pcd_binary(p, data, m.end(), names, sizes, types, counts, n)


def _pcd_ascii(p: Path, body: bytes, names: list[str], counts: list[int], n: int) -> np.ndarray:
    starts = np.cumsum([0] + counts[:-1])
    cols = [int(starts[names.index(c)]) for c in "xyz"]
    try:
        table = np.loadtxt(io.StringIO(body.decode("ascii", errors="replace")), dtype=np.float64, usecols=cols,
                           ndmin=2, max_rows=n)
    except ValueError as exc:
        raise FsI2PError(f"{p}: bad PCD ascii data ({exc})") from None
    if len(table) < n:
        raise FsI2PError(f"{p}: PCD declares {n} points but has {len(table)} data lines")
    return table.astype(np.float32)


def _pcd_binary(p: Path, data: bytes, offset: int, names: list[str], sizes: list[int], types: list[str],
                counts: list[int], n: int) -> np.ndarray:
    kinds = {"F": "f", "I": "i", "U": "u"}
    try:
        dtype = np.dtype([(f"{name}__{i}", f"<{kinds[t]}{s}", (c,) if c > 1 else ())
                          for i, (name, s, t, c) in enumerate(zip(names, sizes, types, counts))])
    except (KeyError, TypeError):
        raise FsI2PError(f"{p}: unsupported PCD field types {types} / sizes {sizes}") from None
    need = offset + n * dtype.itemsize
    if len(data) < need:
        raise FsI2PError(f"{p}: PCD is truncated ({len(data)} bytes, the header promises {need})")
    table = np.frombuffer(data, dtype=dtype, count=n, offset=offset)
    return np.stack([table[f"{c}__{names.index(c)}"].astype(np.float32) for c in "xyz"], axis=1)


# --------------------------------------------------------------------------------------------------------------------
# Text


def _is_numeric_row(line: str) -> bool:
    try:
        [float(x) for x in line.replace(",", " ").split()]
    except ValueError:
        return False
    return True


def read_xyz(path: str | os.PathLike) -> np.ndarray:
    """Text cloud (``.xyz`` / ``.txt`` / ``.csv``): >= 3 numbers per line -> (N, 3) float32 of the first three."""
    p = Path(path)
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise FsI2PError(f"{p}: not a text point cloud (not UTF-8 / ASCII)") from None
    lines = [ln for ln in text.replace(",", " ").splitlines()
             if ln.strip() and not ln.lstrip().startswith(("#", "//"))]
    if lines and not _is_numeric_row(lines[0]):
        lines = lines[1:]  # one header line such as "x y z r g b"
    if not lines:
        raise FsI2PError(f"{p}: the cloud has no points")
    try:
        table = np.loadtxt(io.StringIO("\n".join(lines)), dtype=np.float64, usecols=(0, 1, 2), ndmin=2)
    except (ValueError, IndexError):
        short = next((i for i, ln in enumerate(lines) if len(ln.split()) < 3 or not _is_numeric_row(ln)), None)
        where = f": {lines[short].strip()[:60]!r}" if short is not None else ""
        raise FsI2PError(f"{p}: each line needs at least 3 numbers (x y z){where}") from None
    return table.astype(np.float32)

"""File formats: colour/depth PNGs, intrinsics, poses, clouds, atomic writes.

Every reader raises :class:`FsI2PError` naming the file on bad input; depth comes back in metres.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from fsi2p.atomic import atomic_path  # noqa: F401 - the data layer's writers use it
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import validate_intrinsics

DEFAULT_DEPTH_SCALE = 1000.0  # raw units per metre (millimetres)
DEFAULT_INVALID_DEPTH = (0, 65535)


def _must_exist(path: str | os.PathLike) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FsI2PError(f"{p}: file not found")
    return p


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Colour image -> (H, W, 3) uint8 RGB. Grey images are expanded to 3 channels, alpha is dropped."""
    p = _must_exist(path)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise FsI2PError(f"{p}: not a readable image")
    if img.dtype == np.uint16:
        img = (img / 257.0).round().astype(np.uint8)
    if img.dtype != np.uint8:
        raise FsI2PError(f"{p}: unsupported image dtype {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise FsI2PError(f"{p}: image with {img.shape[2]} channels")
    return np.ascontiguousarray(img)


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    """(H, W, 3) uint8 RGB -> PNG/JPG (by suffix), atomically."""
    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    _atomic_cv2_write(path, bgr)


def read_depth(path: str | os.PathLike, depth_scale: float = DEFAULT_DEPTH_SCALE,
               invalid: Iterable[int] = DEFAULT_INVALID_DEPTH) -> np.ndarray:
    """16-bit depth PNG -> (H, W) float32 metres, 0 where the raw value is in ``invalid``."""
    p = _must_exist(path)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.size == 0:
        raise FsI2PError(f"{p}: not a readable depth image")
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8, np.float32):
        raise FsI2PError(f"{p}: depth must be a single-channel 16-bit image, got {raw.dtype} {raw.shape}")
    bad = np.isin(raw, list(invalid)) if raw.dtype != np.float32 else ~np.isfinite(raw)
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    depth[bad] = 0.0
    return depth


def write_depth(path: str | os.PathLike, depth: np.ndarray, depth_scale: float = DEFAULT_DEPTH_SCALE) -> None:
    """(H, W) metres -> 16-bit PNG in units of 1/depth_scale m; 0 stays 0 (invalid), clipped to 65534."""
    raw = np.clip(np.round(np.nan_to_num(depth, nan=0.0) * depth_scale), 0, 65534).astype(np.uint16)
    _atomic_cv2_write(path, raw)


def read_matrix(path: str | os.PathLike, shape: tuple[int, int]) -> np.ndarray:
    """Whitespace/tab/comma separated numbers -> float64 array of ``shape``; checks finiteness."""
    p = _must_exist(path)
    try:
        text = p.read_text().replace(",", " ")
        values = np.array([float(x) for x in text.split()], dtype=np.float64)
    except (ValueError, UnicodeDecodeError) as exc:
        raise FsI2PError(f"{p}: not a matrix of numbers ({exc})") from None
    if values.size != shape[0] * shape[1]:
        raise FsI2PError(f"{p}: expected {shape[0]}x{shape[1]} numbers, found {values.size}")
    if not np.all(np.isfinite(values)):
        raise FsI2PError(f"{p}: contains NaN or inf")
    return values.reshape(shape)


def read_intrinsics(path: str | os.PathLike) -> np.ndarray:
    """3x3 K from a text file (or JSON with fx, fy, cx, cy) -> validated (3, 3) float64."""
    p = _must_exist(path)
    if p.suffix.lower() == ".json":
        import json

        try:
            d = json.loads(p.read_text())
            if isinstance(d, dict) and "K" in d:
                K = np.asarray(d["K"], dtype=np.float64)
            elif isinstance(d, dict):
                K = np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], dtype=np.float64)
            else:
                K = np.asarray(d, dtype=np.float64)
        except (ValueError, KeyError, TypeError) as exc:
            raise FsI2PError(f"{p}: intrinsics JSON needs fx, fy, cx, cy or K ({exc})") from None
    else:
        K = read_matrix(p, (3, 3))
    return validate_intrinsics(K, name=str(p))


def read_pose(path: str | os.PathLike) -> np.ndarray:
    """4x4 rigid transform from a text file; raises on NaN or a non-rigid matrix."""
    from fsi2p.geometry.se3 import is_rigid

    T = read_matrix(path, (4, 4))
    if not is_rigid(T, atol=1e-3):
        raise FsI2PError(f"{path}: not a rigid 4x4 transform")
    return T


def load_cloud_npy(path: str | os.PathLike) -> np.ndarray:
    """(N, 3) float32 cloud from .npy (extra columns are dropped)."""
    p = _must_exist(path)
    try:
        pts = np.load(p, allow_pickle=False)
    except (ValueError, OSError) as exc:
        raise FsI2PError(f"{p}: not a readable .npy cloud ({exc})") from None
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise FsI2PError(f"{p}: cloud must be (N, 3), got {pts.shape}")
    return np.ascontiguousarray(pts[:, :3], dtype=np.float32)


def save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """np.save, atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, array, allow_pickle=False)


def save_pickle(path: str | os.PathLike, obj: Any) -> None:
    """pickle.dump, atomically (metadata files in the 2D3D-MATR layout are pickles)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            pickle.dump(obj, f, protocol=4)


def load_metadata(path: str | os.PathLike) -> list[dict[str, Any]]:
    """2D3D-MATR metadata pickle -> list of dicts (only lists/dicts/numpy arrays are accepted)."""
    p = _must_exist(path)
    try:
        with open(p, "rb") as f:
            data = _SafeUnpickler(f).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
        raise FsI2PError(f"{p}: not a metadata pickle ({exc})") from None
    if not isinstance(data, list):
        raise FsI2PError(f"{p}: metadata must be a list of dicts")
    return data


class _SafeUnpickler(pickle.Unpickler):
    """Unpickler that only rebuilds numpy arrays and builtins: a metadata file cannot run code."""

    _ALLOWED = {("numpy", "ndarray"), ("numpy", "dtype"), ("numpy.core.multiarray", "_reconstruct"),
                ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
                ("numpy._core.multiarray", "scalar"), ("builtins", "float"), ("builtins", "int")}

    def find_class(self, module: str, name: str):  # noqa: D401
        if (module, name) in self._ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")


def _atomic_cv2_write(path: str | os.PathLike, array: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        ext = Path(path).suffix or ".png"
        ok, buf = cv2.imencode(ext, array)
        if not ok:
            raise FsI2PError(f"{path}: could not encode image")
        Path(tmp).write_bytes(buf.tobytes())

"""Pinhole camera: projection, back-projection, intrinsics handling (docs/conventions.md)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from fsi2p.errors import FsI2PError
from fsi2p.reference import REFERENCE_WIDTH  # px: the reference defines every pixel radius at 640x480


def validate_intrinsics(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Return K as a (3, 3) float64 array or raise FsI2PError (not numbers, wrong shape, non-finite, singular, bad
    focal lengths, skew)."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise FsI2PError(f"{name} must be a 3x3 array of numbers, got {type(K).__name__} {str(K)[:40]!r}") from None
    if K.shape != (3, 3):
        raise FsI2PError(f"{name} must be 3x3, got shape {tuple(K.shape)}")
    if not np.all(np.isfinite(K)):
        raise FsI2PError(f"{name} contains NaN or inf")
    if abs(np.linalg.det(K)) < 1e-12 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise FsI2PError(f"{name} is singular or has non-positive focal lengths (fx={K[0, 0]:g}, fy={K[1, 1]:g})")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise FsI2PError(f"{name} last row must be [0, 0, 1], got {K[2].tolist()}")
    if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]) or abs(K[1, 0]) > 1e-9 * abs(K[1, 1]):
        raise FsI2PError(f"{name} has skew (K[0, 1] = {K[0, 1]:g}, K[1, 0] = {K[1, 0]:g}); fsi2p's pinhole model has "
                         f"none: rectify the image (or set the skew to 0 if it is negligible)")
    return K


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 K from its four parameters."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K for an image resized by (sx, sy), pixel-centre exact: c' = s (c + 0.5) - 0.5."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K2[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K2




def pixel_scale(width: int, reference_width: float | None = REFERENCE_WIDTH) -> float:
    """Factor that turns a pixel radius given at ``reference_width`` into one at ``width`` (1.0 when None).

    A radius of r px at 640 px covers the same view angle as r * width / 640 px at ``width`` (same field of view),
    so ground-truth, loss and RANSAC radii keep their meaning in metres when a model runs on smaller images.
    """
    if reference_width is None:
        return 1.0
    if reference_width <= 0 or width <= 0:
        raise FsI2PError(f"pixel radii need positive widths, got image width {width}, reference {reference_width}")
    return float(width) / float(reference_width)


MIN_RADIUS_PX = 1.5  # a pixel test is quantised to whole pixels: below ~sqrt(2) px exact matches start to fail


def scaled_radius(radius_px: float, scale: float) -> float:
    """``radius_px`` (given at the reference width) at an image ``scale`` x as wide, never below 1.5 px (or below
    the radius itself, when that is smaller): tiny images keep the exact pixel-centre matches."""
    return max(float(radius_px) * float(scale), min(float(radius_px), MIN_RADIUS_PX))


def project(points_cam: np.ndarray, K: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 2) float (u, v). z is clamped to eps (points behind give garbage)."""
    z = np.maximum(points_cam[:, 2:3], eps)
    uv1 = (points_cam / z) @ np.asarray(K, dtype=points_cam.dtype if points_cam.dtype.kind == "f" else float).T
    return uv1[:, :2]


def back_project(depth: Any, K: Any, depth_limit: float | None = None) -> tuple[Any, Any]:
    """(H, W) depth in metres -> camera points (H, W, 3) and validity mask (H, W), numpy or torch (as ``depth``).

    Invalid pixels (depth <= 0, non-finite, or > depth_limit) get (0, 0, 0) and mask False. Pixel (u, v) is the
    integer column/row (the reference's numpy version divides by the width with true division, off by < 1 px in v;
    we use exact rows in both).
    """
    if isinstance(depth, torch.Tensor):
        return _back_project_torch(depth, K, depth_limit)
    depth = np.asarray(depth, dtype=np.float32)
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    if depth_limit is not None:
        valid &= depth <= depth_limit
    z = np.where(valid, depth, 0.0).astype(np.float32)
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], axis=-1).astype(np.float32), valid


def pixel_grid(height: int, width: int, device: Any = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(H, W, 2) pixel coordinates ``(u, v)``: ``grid[v, u] = (u, v)``."""
    v, u = torch.meshgrid(torch.arange(height, device=device, dtype=dtype),
                          torch.arange(width, device=device, dtype=dtype), indexing="ij")
    return torch.stack([u, v], dim=-1)


def _back_project_torch(depth: torch.Tensor, K: Any, depth_limit: float | None) -> tuple[torch.Tensor, torch.Tensor]:
    if depth.dim() != 2:
        raise FsI2PError(f"depth must be (H, W), got shape {tuple(depth.shape)}")
    depth = depth if depth.is_floating_point() else depth.float()
    K = torch.as_tensor(K, dtype=depth.dtype, device=depth.device)
    valid = torch.isfinite(depth) & (depth > 0)
    if depth_limit is not None:
        valid &= depth <= depth_limit
    z = torch.where(valid, depth, torch.zeros_like(depth))
    grid = pixel_grid(depth.shape[0], depth.shape[1], device=depth.device, dtype=depth.dtype)
    x = (grid[..., 0] - K[0, 2]) * z / K[0, 0]
    y = (grid[..., 1] - K[1, 2]) * z / K[1, 1]
    return torch.stack([x, y, z], dim=-1), valid


def points_in_image(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,) bool: pixel (u, v) rounds to a pixel inside an image of size (height, width)."""
    u = np.round(uv[:, 0])
    v = np.round(uv[:, 1])
    return (u >= 0) & (u < width) & (v >= 0) & (v < height)

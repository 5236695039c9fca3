"""Headless PNG figures (OpenCV only, no window, no matplotlib): matches and the cloud projected with a pose.

    rgb = draw_matches(image, pixels, projected_gt, inliers)   # (H, W, 3) uint8 RGB, same size as ``image``
    rgb = draw_overlay(image, cloud, T, K)                     # the cloud seen through pose T, coloured by depth
    fsi2p.data.io.write_image("matches.png", rgb)

Both draw on a dimmed copy of the input image, so a figure always has the input's size. Colours: green = good,
red = bad; the depth colormap is OpenCV's TURBO (near = blue, far = red), scaled to the 2nd-98th percentile of the
visible depths.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from fsi2p.geometry.camera import project

GOOD = (40, 200, 40)  # RGB
BAD = (230, 40, 40)
REPROJECTION_THRESHOLD = 60.0  # px: a match is "good" when its point projects within this of its pixel (GT pose)
MAX_OVERLAY_POINTS = 300_000  # drawn points (a deterministic stride subsample above this)


def _canvas(image: np.ndarray, dim: float) -> np.ndarray:
    """(H, W, 3) uint8 RGB copy of ``image`` (grey (H, W) expanded), blended towards black by ``dim``."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = np.ascontiguousarray(img[:, :, :3], dtype=np.uint8)
    return np.ascontiguousarray((img.astype(np.float32) * (1.0 - dim)).round().astype(np.uint8))


def _label(canvas: np.ndarray, text: str) -> None:
    """Write ``text`` top-left on a dark box, scaled to the image width (in place)."""
    h, w = canvas.shape[:2]
    scale = max(0.3, min(1.0, w / 900.0))
    thick = 1 if scale < 0.6 else 2
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    cv2.rectangle(canvas, (0, 0), (min(w - 1, tw + 6), min(h - 1, th + base + 6)), (0, 0, 0), -1)
    cv2.putText(canvas, text, (3, th + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)


def match_quality(pixels: np.ndarray, projected_gt: np.ndarray | None, inlier_mask: np.ndarray | None,
                  threshold: float = REPROJECTION_THRESHOLD) -> np.ndarray:
    """(M,) bool "good" flag of each match: reprojection error < ``threshold`` px under the GT pose when
    ``projected_gt`` (M, 2) is given (non-finite projections are bad), otherwise the PnP ``inlier_mask``."""
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    if projected_gt is not None:
        proj = np.asarray(projected_gt, dtype=np.float64).reshape(-1, 2)
        err = np.linalg.norm(proj - pixels, axis=1)
        return np.isfinite(err) & (err < threshold)
    if inlier_mask is None:
        return np.ones(len(pixels), dtype=bool)
    return np.asarray(inlier_mask, dtype=bool).reshape(-1)


def draw_matches(image: np.ndarray, pixels: np.ndarray, projected_gt: np.ndarray | None,
                 inlier_mask: np.ndarray | None, *, threshold: float = REPROJECTION_THRESHOLD,
                 radius: int | None = None) -> np.ndarray:
    """Correspondences drawn on the image -> (H, W, 3) uint8 RGB.

    image: (H, W, 3) uint8 RGB (or (H, W) grey). pixels: (M, 2) (u, v) matched pixels in ``image``.
    projected_gt: (M, 2) (u, v) projections of the matched 3D points with the ground-truth pose, or None.
    With it, each match is a dot at its pixel and a line to where its point really projects, green when that
    reprojection error is < ``threshold`` px, red otherwise. Without it, dots are green for PnP inliers
    (``inlier_mask`` (M,) bool) and red for outliers.
    """
    canvas = _canvas(image, 0.45)
    h, w = canvas.shape[:2]
    pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    good = match_quality(pixels, projected_gt, inlier_mask, threshold)
    r = radius if radius is not None else max(1, round(min(h, w) / 160))
    order = np.argsort(good, kind="stable")  # bad first, so good matches are drawn on top
    proj = None if projected_gt is None else np.asarray(projected_gt, dtype=np.float64).reshape(-1, 2)
    for i in order:
        u, v = pixels[i]
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        colour = GOOD if good[i] else BAD
        centre = (int(round(u)), int(round(v)))
        if proj is not None and np.isfinite(proj[i]).all():
            end = np.clip(proj[i], -4 * max(h, w), 5 * max(h, w))  # cv2 needs bounded int coordinates
            cv2.line(canvas, centre, (int(round(end[0])), int(round(end[1]))), colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, centre, r, colour, -1, cv2.LINE_AA)
    n_good = int(good.sum())
    what = f"< {threshold:g} px (GT)" if projected_gt is not None else "inliers"
    _label(canvas, f"{n_good}/{len(pixels)} {what}")
    return canvas


def depth_colors(depth: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(N,) depths -> (N, 3) uint8 RGB TURBO colours over [lo, hi] (default: 2nd-98th percentile)."""
    d = np.asarray(depth, dtype=np.float64).reshape(-1)
    if d.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    lo = float(np.percentile(d, 2)) if lo is None else lo
    hi = float(np.percentile(d, 98)) if hi is None else hi
    t = np.clip((d - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_TURBO).reshape(256, 3)
    return lut[np.round(t * 255).astype(np.int64)][:, ::-1].copy()  # BGR -> RGB


def splat_depth(cloud: np.ndarray, T: np.ndarray, K: np.ndarray, height: int, width: int, radius: int = 1
                ) -> np.ndarray:
    """Z-buffer of the cloud seen through ``T`` (cloud -> camera) and ``K``: (H, W) float32 metres, inf = empty.

    Each point covers a (2 radius + 1)^2 square; the nearest point wins (a min filter of the 1-pixel z-buffer).
    """
    pts = np.asarray(cloud, dtype=np.float64).reshape(-1, 3)
    if len(pts) > MAX_OVERLAY_POINTS:
        pts = pts[:: int(np.ceil(len(pts) / MAX_OVERLAY_POINTS))]
    T = np.asarray(T, dtype=np.float64)
    cam = pts @ T[:3, :3].T + T[:3, 3]
    front = np.isfinite(cam).all(axis=1) & (cam[:, 2] > 1e-6)
    cam = cam[front]
    uv = np.floor(project(cam, np.asarray(K, dtype=np.float64)) + 0.5)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    flat = (uv[inside, 1] * width + uv[inside, 0]).astype(np.int64)
    zbuf = np.full(height * width, np.inf, dtype=np.float32)
    np.minimum.at(zbuf, flat, cam[inside, 2].astype(np.float32))
    zbuf = zbuf.reshape(height, width)
    if radius > 0:
        zbuf = cv2.erode(zbuf, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8), borderValue=np.inf)
    return zbuf


def splat_depth_ref(cloud: np.ndarray, T: np.ndarray, K: np.ndarray, height: int, width: int, radius: int = 1
                    ) -> np.ndarray:
    """Plain per-point loop version of :func:`splat_depth` (tests compare the two)."""
    out = np.full((height, width), np.inf, dtype=np.float32)
    T = np.asarray(T, dtype=np.float64)
    for p in np.asarray(cloud, dtype=np.float64).reshape(-1, 3):
        x, y, z = T[:3, :3] @ p + T[:3, 3]
        if not z > 1e-6:
            continue
        u = int(np.floor(K[0, 0] * x / z + K[0, 2] + 0.5))
        v = int(np.floor(K[1, 1] * y / z + K[1, 2] + 0.5))
        if not (0 <= u < width and 0 <= v < height):
            continue
        for dv in range(-radius, radius + 1):
            for du in range(-radius, radius + 1):
                if 0 <= v + dv < height and 0 <= u + du < width:
                    out[v + dv, u + du] = min(out[v + dv, u + du], np.float32(z))
    return out


def draw_overlay(image: np.ndarray, cloud: np.ndarray, T: np.ndarray, K: np.ndarray, *, radius: int | None = None,
                 label: str | None = None) -> np.ndarray:
    """The cloud projected into the image with pose ``T`` (4, 4) cloud -> camera and intrinsics ``K`` (3, 3) of
    ``image``, coloured by camera depth -> (H, W, 3) uint8 RGB. Nearer points hide farther ones; a well-registered
    cloud lines up with the image's edges (the projection self-check of docs/conventions.md)."""
    canvas = _canvas(image, 0.5)
    h, w = canvas.shape[:2]
    r = radius if radius is not None else max(0, round(min(h, w) / 320))
    zbuf = splat_depth(cloud, T, K, h, w, r)
    hit = np.isfinite(zbuf)
    if hit.any():
        canvas[hit] = depth_colors(zbuf[hit])
        lo, hi = np.percentile(zbuf[hit], [2, 98])
        text = f"{label + ' ' if label else ''}{lo:.1f}-{hi:.1f} m"
    else:
        text = f"{label + ': ' if label else ''}nothing in view"
    _label(canvas, text)
    return canvas


def panel(images: list[np.ndarray], gap: int = 4) -> np.ndarray:
    """Images of the same height side by side, ``gap`` white pixels apart -> (H, sum W + gaps, 3) uint8 RGB."""
    if not images:
        raise ValueError("panel needs at least one image")
    h = images[0].shape[0]
    if any(im.shape[0] != h for im in images):
        raise ValueError(f"panel images differ in height: {[im.shape[0] for im in images]}")
    parts: list[np.ndarray] = []
    for i, im in enumerate(images):
        if i:
            parts.append(np.full((h, gap, 3), 255, np.uint8))
        parts.append(_canvas(im, 0.0))
    return np.concatenate(parts, axis=1)


def projected_points(points: np.ndarray, T: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(M, 3) cloud points -> (M, 2) (u, v) through T (cloud -> camera) and K; NaN for points behind the camera."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cam = pts @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
    uv = project(cam, K)
    uv[cam[:, 2] <= 1e-6] = np.nan
    return uv


def figures(image: np.ndarray, cloud: np.ndarray, K: np.ndarray, result: Any,
            T_gt: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """{"matches.png": ..., "overlay.png": ...} (H, W, 3) uint8 RGB at the size of ``image`` (H, W, 3) uint8, for a
    registration ``result`` (:class:`fsi2p.api.RegistrationResult`: pixels, points, inliers, transform)."""
    img = np.asarray(image)
    proj = None if T_gt is None else projected_points(result.points, T_gt, K)
    return {"matches.png": draw_matches(img, result.pixels, proj, result.inliers),
            "overlay.png": draw_overlay(img, cloud, result.transform, K, label="est. pose")}

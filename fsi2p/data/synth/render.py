"""Rendering the synthetic rooms: a vectorised ray caster over axis-aligned (and yaw-rotated) boxes, Lambertian
shading and a Kinect-like sensor model (depth noise, holes, range limits, colour noise, exposure).

World frame: z up, the room spans [0, Lx] x [0, Ly] x [0, Lz]; camera frame: OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from fsi2p.data.synth import textures as tx

from fsi2p.data.synth.scene import Scene

# sensor model constants
MIN_RANGE = 0.35  # metres; nearer surfaces give no depth (Kinect-like)
GRAZING_COS = (0.08, 0.2)  # |n·ray| below the first always drops, above the second never
DARK_LUMA = (0.03, 0.07)  # albedo luminance below the first drops with p=0.9, above the second never
# Kinect v1 disparity: focal length (px, at 640x480) x projector baseline (m), and its sub-pixel step (px); depth
# z = FB / d comes in steps of z^2 * step / FB (3.5 cm at 3.5 m), whatever the rendered size
KINECT_FB_PX_M = 585.0 * 0.075
DISPARITY_STEP_PX = 1.0 / 8.0
COLOR_NOISE = 2.0 / 255.0
BLUR_SIGMA = 0.5  # pixels; a little optics, and it hides texture aliasing
AUTO_EXPOSURE_TARGET = 0.45  # mean image value the camera's auto exposure aims for, before the per-frame change

# ----------------------------------------------------------------------------------------------------------------
# ray casting


@dataclass
class Hits:
    """Ray-cast result for N rays (or an (H, W) image, flattened to N = H·W row-major).

    ``t``: ray parameter (for primary rays with direction K⁻¹[u, v, 1] rotated to the world, t is the camera z);
    ``obj`` (N,) int32 (0 = room); ``axis`` (N,) int8 axis of the hit face in the object frame; the derived
    ``face`` (N,) int8, ``surface`` (N,) int32 = 6·obj + face, ``point`` (N, 3) world, ``normal`` (N, 3) world unit
    normal facing the ray, ``uv`` (N, 2) surface coordinates in metres, ``cos`` (N,) |n·ray| / |ray|.
    """

    t: np.ndarray
    obj: np.ndarray
    axis: np.ndarray
    face: np.ndarray | None = None
    surface: np.ndarray | None = None
    point: np.ndarray | None = None
    normal: np.ndarray | None = None
    uv: np.ndarray | None = None
    cos: np.ndarray | None = None


def _rotate_to_local(x: np.ndarray | float, y: np.ndarray | float, c: float, s: float):
    """World xy -> box-local xy for a box with yaw (cos c, sin s): local = Rz(-yaw) · world."""
    return c * x + s * y, -s * x + c * y


def _slab_exit(o: Sequence, d: Sequence, half: np.ndarray):
    """Exit parameter and axis of rays (origin o, direction d, per-axis arrays/scalars) from the box |x| <= half."""
    t_out = None
    ax_out = None
    for a in range(3):
        inv = 1.0 / d[a]
        t1 = (-half[a] - o[a]) * inv
        t2 = (half[a] - o[a]) * inv
        hi = np.maximum(t1, t2)
        if t_out is None:
            t_out = hi
            ax_out = np.zeros(np.shape(hi), np.int8)
        else:
            m = hi < t_out
            t_out = np.where(m, hi, t_out)
            ax_out = np.where(m, np.int8(a), ax_out)
    return t_out, ax_out


def _slab_enter(o: Sequence, d: Sequence, half: np.ndarray):
    """Entry parameter, exit parameter and entry axis of rays against the box |x| <= half (slab test)."""
    t_in = t_out = ax_in = None
    for a in range(3):
        inv = 1.0 / d[a]
        t1 = (-half[a] - o[a]) * inv
        t2 = (half[a] - o[a]) * inv
        lo = np.minimum(t1, t2)
        hi = np.maximum(t1, t2)
        if t_in is None:
            t_in, t_out = lo, hi
            ax_in = np.zeros(np.shape(lo), np.int8)
        else:
            m = lo > t_in
            t_in = np.where(m, lo, t_in)
            ax_in = np.where(m, np.int8(a), ax_in)
            t_out = np.minimum(t_out, hi)
    return t_in, t_out, ax_in


def cast_rays(scene: Scene, origins: np.ndarray, dirs: np.ndarray) -> Hits:
    """Nearest hit of each ray inside the room. origins (N, 3) or (3,), dirs (N, 3) (any length, non-zero).

    Origins must lie inside the room and outside every box. Plain vectorised version (no culling).
    """
    dirs = np.asarray(dirs, np.float32)
    origins = np.broadcast_to(np.asarray(origins, np.float32), dirs.shape)
    arr = scene.arrays()
    with np.errstate(divide="ignore", invalid="ignore"):
        o = [origins[:, k] - arr["center"][0, k] for k in range(3)]
        d = [dirs[:, k] for k in range(3)]
        t, axis = _slab_exit(o, d, arr["half"][0])
        t = np.asarray(t, np.float32).copy()
        obj = np.zeros(t.shape, np.int32)
        axis = np.asarray(axis, np.int8).copy()
        for i in range(1, len(arr["center"])):
            c, s = float(arr["cos"][i]), float(arr["sin"][i])
            q = [origins[:, k] - arr["center"][i, k] for k in range(3)]
            ox, oy = _rotate_to_local(q[0], q[1], c, s)
            dx, dy = _rotate_to_local(d[0], d[1], c, s)
            t_in, t_out, ax = _slab_enter([ox, oy, q[2]], [dx, dy, d[2]], arr["half"][i])
            hit = (t_in <= t_out) & (t_in > 1e-6) & (t_in < t)
            t[hit] = t_in[hit]
            obj[hit] = i
            axis[hit] = ax[hit]
    return Hits(t=t, obj=obj, axis=axis)


def _box_pixel_rect(corners_world: np.ndarray, pose: np.ndarray, K: np.ndarray, height: int,
                    width: int) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (v0, v1, u0, u1) that contains the box's image; None if it cannot be seen.

    Conservative: a box partly behind the camera gets the whole image. A convex box in front of the camera projects
    inside the convex hull of its projected corners, so their bounding rectangle (plus a pixel) is safe.
    """
    R, o = pose[:3, :3], pose[:3, 3]
    pc = (corners_world - o) @ R  # (8, 3) camera frame
    z = pc[:, 2]
    if np.all(z <= 1e-3):
        return None
    if np.any(z <= 1e-3):
        return 0, height, 0, width
    u = K[0, 0] * pc[:, 0] / z + K[0, 2]
    v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, width)
    v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


_RAY_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _pixel_rays(K: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(W,) x/z and (H,) y/z of the pixel centres' rays, cached per (K, size)."""
    key = (tuple(np.round(K.reshape(-1), 9)), height, width)
    if key not in _RAY_CACHE:
        xs = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
        ys = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = (xs, ys)
    return _RAY_CACHE[key]


def camera_rays(pose: np.ndarray, K: np.ndarray, height: int, width: int) -> np.ndarray:
    """World directions R·K⁻¹[u, v, 1] of all pixels, (H, W, 3) float32 (z-component in the camera is 1)."""
    xs, ys = _pixel_rays(K, height, width)
    R = pose[:3, :3].astype(np.float32)
    return (xs[None, :, None] * R[:, 0] + ys[:, None, None] * R[:, 1] + R[:, 2]).astype(np.float32)


def cast_image(scene: Scene, pose: np.ndarray, K: np.ndarray, height: int, width: int,
               dirs: np.ndarray | None = None) -> Hits:
    """Primary rays of all pixels (fast path: each box is tested only over its projected pixel rectangle).

    ``pose`` is camera-to-world (4, 4). Returns flattened (H·W,) hits; ``t`` is the camera-frame depth z.
    Same result as :func:`cast_rays` on :func:`camera_rays` (tests check it); ``dirs`` may pass those rays in.
    """
    pose = np.asarray(pose, np.float64)
    K = np.asarray(K, np.float64)
    dw = camera_rays(pose, K, height, width) if dirs is None else dirs.reshape(height, width, 3)
    d = [np.ascontiguousarray(dw[..., k]) for k in range(3)]
    origin = pose[:3, 3]
    arr = scene.arrays()
    with np.errstate(divide="ignore", invalid="ignore"):
        o = [np.float32(origin[k] - arr["center"][0, k]) for k in range(3)]
        t, axis = _slab_exit(o, d, arr["half"][0])
        t = np.asarray(t, np.float32).copy()
        axis = np.asarray(axis, np.int8).copy()
        obj = np.zeros((height, width), np.int32)
        for i, box in enumerate(scene.boxes, start=1):
            rect = _box_pixel_rect(box.corners(), pose, K, height, width)
            if rect is None:
                continue
            sl = (slice(rect[0], rect[1]), slice(rect[2], rect[3]))
            c, s = float(arr["cos"][i]), float(arr["sin"][i])
            q = origin - box.center
            ox, oy = _rotate_to_local(q[0], q[1], c, s)
            dx, dy = _rotate_to_local(d[0][sl], d[1][sl], c, s)
            t_in, t_out, ax = _slab_enter([np.float32(ox), np.float32(oy), np.float32(q[2])],
                                          [dx, dy, d[2][sl]], arr["half"][i])
            tv = t[sl]
            hit = (t_in <= t_out) & (t_in > 1e-6) & (t_in < tv)
            tv[hit] = t_in[hit]
            obj[sl][hit] = i
            axis[sl][hit] = ax[hit]
    return Hits(t=t.reshape(-1), obj=obj.reshape(-1), axis=axis.reshape(-1))


def cast_ray_reference(scene: Scene, origin: np.ndarray, direction: np.ndarray) -> tuple[float, int, int]:
    """Oracle for one ray, by a different method: intersect every face rectangle's plane, keep the nearest.

    Returns (t, object, face). Plain Python, float64; for tests.
    """
    best = (math.inf, -1, -1)
    objects = [(scene.size / 2.0, scene.size / 2.0, 0.0, True)] + [(b.center, b.half, b.yaw, False)
                                                                    for b in scene.boxes]
    for i, (center, half, yaw, is_room) in enumerate(objects):
        c, s = math.cos(yaw), math.sin(yaw)
        q = np.asarray(origin, np.float64) - center
        o = np.array([c * q[0] + s * q[1], -s * q[0] + c * q[1], q[2]])
        dd = np.asarray(direction, np.float64)
        d = np.array([c * dd[0] + s * dd[1], -s * dd[0] + c * dd[1], dd[2]])
        for a in range(3):
            if d[a] == 0.0:
                continue
            for sign in (1.0, -1.0):
                t = (sign * half[a] - o[a]) / d[a]
                if t <= 1e-6 or t >= best[0]:
                    continue
                p = o + t * d
                others = [k for k in range(3) if k != a]
                if all(abs(p[k]) <= half[k] + 1e-9 for k in others):
                    if is_room:  # inside the room: the face the ray leaves through; side 1 is at +L
                        face = 2 * a + (1 if sign > 0 else 0)
                    else:  # entering a box from outside: +face is side 0
                        face = 2 * a + (0 if sign > 0 else 1)
                    best = (t, i, face)
    return best


def surface_attributes(scene: Scene, hits: Hits, origins: np.ndarray, dirs: np.ndarray) -> Hits:
    """Fill ``face``, ``surface``, ``point``, ``normal``, ``uv`` and ``cos`` of ``hits`` (N rays).

    Surface coordinates (metres, from the face's corner): x-faces (y, z↓), y-faces (x, z↓), z-faces (x, y), so
    textures stand upright on vertical faces.
    """
    arr = scene.arrays()
    dirs = np.asarray(dirs, np.float32).reshape(-1, 3)
    origins = np.broadcast_to(np.asarray(origins, np.float32), dirs.shape)
    obj, axis = hits.obj, hits.axis.astype(np.int64)
    p = origins + hits.t[:, None] * dirs
    cen, half = arr["center"][obj], arr["half"][obj]
    c, s = arr["cos"][obj], arr["sin"][obj]
    q = p - cen
    pl = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)
    dl = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], 1)
    rows = np.arange(len(obj))
    dax = dl[rows, axis]
    # room: side 1 = the +L face (a ray leaves through it when dax > 0); box: side 1 = -half face (entered when dax>0)
    face = (2 * axis + (dax > 0)).astype(np.int8)
    nl = np.zeros_like(pl)
    nl[rows, axis] = -np.sign(dax)
    normal = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1], nl[:, 2]], 1)
    su = np.where(axis == 0, pl[:, 1] + half[:, 1], pl[:, 0] + half[:, 0])
    sv = np.where(axis == 2, pl[:, 1] + half[:, 1], half[:, 2] - pl[:, 2])
    dn = np.linalg.norm(dirs, axis=1)
    hits.face = face
    hits.surface = (obj * 6 + face).astype(np.int32)
    hits.point = p.astype(np.float32)
    hits.normal = normal.astype(np.float32)
    hits.uv = np.stack([su, sv], 1).astype(np.float32)
    hits.cos = (np.abs(dax) / np.maximum(dn, 1e-12)).astype(np.float32)
    return hits


# ----------------------------------------------------------------------------------------------------------------
# rendering and the sensor model


@dataclass
class Frame:
    """One rendered view. ``color`` (H, W, 3) uint8; ``depth`` (H, W) float32 metres (sensor output, 0 = invalid);
    ``depth_true`` (H, W) exact camera z; ``surface`` (H, W) int32; ``normal`` (H, W, 3) world; ``albedo_luma``
    (H, W)."""

    color: np.ndarray
    depth: np.ndarray
    depth_true: np.ndarray
    surface: np.ndarray
    normal: np.ndarray
    albedo_luma: np.ndarray


def shade_albedo(scene: Scene, hits: Hits, focal: float) -> np.ndarray:
    """(N, 3) albedo by sampling each visible material's texture at a mip level from the pixel footprint."""
    arr = scene.arrays()
    mat = arr["surface_material"][hits.surface]
    # metres per pixel on the surface, stretched at grazing angles
    footprint = hits.t / focal / np.maximum(hits.cos, 0.25)
    albedo = np.empty((len(mat), 3), np.float32)
    order = np.argsort(mat, kind="stable")
    sm = mat[order]
    bounds = np.flatnonzero(np.diff(sm)) + 1
    for idx in np.split(order, bounds):
        if idx.size == 0:
            continue
        m = scene.materials[int(mat[idx[0]])]
        tex = scene.textures[m.texture]
        s = hits.uv[idx, 0] / m.texel_m[0] + m.offset[0]
        t = hits.uv[idx, 1] / m.texel_m[1] + m.offset[1]
        texels = footprint[idx] / min(m.texel_m)
        level = np.floor(np.log2(np.maximum(texels, 1.0)) + 0.5).astype(np.int64)
        albedo[idx] = tx.sample_texture(tex, s, t, level)
    return albedo


def lambert(scene: Scene, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N, 3) RGB irradiance: ambient + Σ_lights light·max(0, n·l)·r0²/(r0² + d²) (no shadows)."""
    out = np.full((len(points), 3), scene.ambient, np.float32)
    r0 = scene.light_r0 ** 2
    for lp, lc in zip(scene.light_pos.astype(np.float32), scene.light_rgb):
        v = lp - points
        d2 = np.einsum("ij,ij->i", v, v)
        ndl = np.maximum(np.einsum("ij,ij->i", normals, v), 0.0) / np.sqrt(d2)
        out += (ndl * (r0 / (r0 + d2)))[:, None] * lc[None, :]
    return out


def depth_sigma(z: np.ndarray) -> np.ndarray:
    """Kinect-like depth noise σ_z(z) = 1.2 mm + 1.9 mm·(z − 0.4 m)² (metres)."""
    return 0.0012 + 0.0019 * (z - 0.4) ** 2


def disparity_steps(z: np.ndarray) -> np.ndarray:
    """Depth (metres, 0 = none) rounded to the Kinect's disparity steps (:data:`DISPARITY_STEP_PX`)."""
    z = np.asarray(z, np.float32)
    d = np.divide(KINECT_FB_PX_M, z, out=np.zeros_like(z), where=z > 0)
    d = np.round(d / DISPARITY_STEP_PX) * DISPARITY_STEP_PX
    return np.divide(KINECT_FB_PX_M, d, out=np.zeros_like(z), where=d > 0).astype(np.float32)


def sensor_depth(z: np.ndarray, cos: np.ndarray, luma: np.ndarray, max_range: float,
                 rng: np.random.Generator, surface: np.ndarray | None = None,
                 quantize: bool = False) -> np.ndarray:
    """(H, W) exact depth -> sensor depth: noise, grazing/dark/edge holes, dropout blobs, range limits, and with
    ``quantize`` the disparity steps of :func:`disparity_steps` (after the noise, as a sensor measures).

    ``cos`` = |n·ray|, ``luma`` the albedo luminance, ``surface`` the surface ids (edge holes only appear where the
    surface changes with a depth jump: occlusion boundaries, not slanted planes).
    """
    h, w = z.shape
    out = z + rng.standard_normal(z.shape).astype(np.float32) * depth_sigma(z).astype(np.float32)
    if quantize:
        out = disparity_steps(out)
    u = rng.random((4, h, w), dtype=np.float32)
    drop = u[0] < np.clip((GRAZING_COS[1] - cos) / (GRAZING_COS[1] - GRAZING_COS[0]), 0.0, 1.0)
    drop |= u[1] < 0.9 * np.clip((DARK_LUMA[1] - luma) / (DARK_LUMA[1] - DARK_LUMA[0]), 0.0, 1.0)
    k = np.ones((3, 3), np.uint8)
    if surface is not None:  # depth-edge shadows of a structured-light sensor
        sf = surface.astype(np.float32)
        boundary = cv2.dilate(sf, k) != cv2.erode(sf, k)
        jump = cv2.dilate(z, k) - cv2.erode(z, k)
        drop |= boundary & (jump > 0.03 * z + 0.02) & (u[2] < 0.6)
    drop |= (z > max_range) | (z < MIN_RANGE)
    blobs = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.poisson(1.2))):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        ax = (max(1, int(rng.uniform(0.01, 0.06) * w)), max(1, int(rng.uniform(0.01, 0.06) * w)))
        cv2.ellipse(blobs, c, ax, float(rng.uniform(0, 180)), 0, 360, 1, -1)
    drop |= blobs.astype(bool) & (u[3] < 0.9)
    out[drop] = 0.0
    return np.maximum(out, 0.0).astype(np.float32)


def auto_exposure(radiance: np.ndarray, target: float = AUTO_EXPOSURE_TARGET) -> float:
    """Gain that brings the mean radiance of (H, W, 3) ``radiance`` to ``target`` (clipped to [0.5, 4])."""
    return float(np.clip(target / max(float(radiance.mean()), 1e-3), 0.5, 4.0))


def sensor_color(radiance: np.ndarray, exposure: float, rng: np.random.Generator | None) -> np.ndarray:
    """(H, W, 3) linear radiance -> uint8: auto exposure × ``exposure``, slight blur, colour noise (if rng),
    quantisation."""
    gain = auto_exposure(radiance) * exposure
    img = cv2.GaussianBlur(radiance * np.float32(gain), (0, 0), BLUR_SIGMA)
    if rng is not None:
        img = img + rng.standard_normal(img.shape).astype(np.float32) * np.float32(COLOR_NOISE)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def render_frame(scene: Scene, pose: np.ndarray, K: np.ndarray, height: int, width: int, noise: bool = True,
                 rng: np.random.Generator | None = None, exposure: float = 1.0) -> Frame:
    """Render one view of ``scene`` from camera-to-world ``pose`` (4, 4) with intrinsics ``K`` (3, 3).

    ``noise=False`` gives an ideal sensor: exact depth everywhere (no noise, holes or range limit) and no colour
    noise; ``exposure`` is still applied. With ``noise=True`` an ``rng`` drives the sensor model.
    """
    K = np.asarray(K, np.float64)
    pose = np.asarray(pose, np.float64)
    dirs = camera_rays(pose, K, height, width)
    hits = cast_image(scene, pose, K, height, width, dirs)
    dirs = dirs.reshape(-1, 3)
    surface_attributes(scene, hits, pose[:3, 3], dirs)
    focal = 0.5 * (K[0, 0] + K[1, 1])
    albedo = shade_albedo(scene, hits, focal)
    radiance = albedo * lambert(scene, hits.point, hits.normal)
    luma = (albedo @ np.array([0.2125, 0.7154, 0.0721], np.float32)).reshape(height, width)
    z = hits.t.reshape(height, width).astype(np.float32)
    if noise:
        rng = rng if rng is not None else np.random.default_rng(0)
        depth = sensor_depth(z, hits.cos.reshape(height, width), luma, scene.max_range, rng,
                             hits.surface.reshape(height, width), quantize=scene.style.disparity_steps)
        color = sensor_color(radiance.reshape(height, width, 3), exposure, rng)
    else:
        depth = z.copy()
        color = sensor_color(radiance.reshape(height, width, 3), exposure, None)
    return Frame(color=color, depth=depth, depth_true=z, surface=hits.surface.reshape(height, width),
                 normal=hits.normal.reshape(height, width, 3), albedo_luma=luma)



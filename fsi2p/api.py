"""Register your own image + intrinsics + point cloud: the Python API and ``fsi2p register``.

    from fsi2p.api import Registrator
    reg = Registrator.from_checkpoint("model.safetensors", device="auto")   # weights + config, never pickle
    out = reg(image, cloud, K)                  # image (H, W, 3) uint8 RGB, cloud (N, 3) metres, K (3, 3) of image
    out.registered, out.reason                  # whether the pose can be trusted, and why (give depth: it checks it)
    out.transform                               # (4, 4) cloud -> camera (p_cam = R p + t), docs/conventions.md
    out.pixels, out.points, out.inliers         # (M, 2) (u, v) in YOUR image's resolution, (M, 3), (M,) bool
    out.score, out.num_inliers, out.timings     # inlier ratio, count, {"preprocess", "model", "pnp", "total"} s
    results = reg.register_many(pairs)          # one model load for many pairs

``fsi2p register`` (:mod:`fsi2p.cli.register`) is this class on files: exit code 0 with ``pose.txt`` when the
pose is registered, :data:`NOT_REGISTERED` (3) with ``result.json`` saying why and no pose when it is not, 2 on bad
input.

What the model sees (the same code as training and ``fsi2p eval``):

- The image is resized to the checkpoint's ``data.image_size`` with K scaled pixel-centre exactly
  (:func:`fsi2p.data.dataset.resize_view`); when the config has no fixed size, to the input size rounded to the
  nearest multiple the patch grids need. Returned pixels are mapped back: ``u = (u' + 0.5) / s_x - 0.5``.
  PnP runs in the model's resolution (its reprojection threshold, ``eval.reprojection_error`` px, is the one the
  model was evaluated with); the pose does not depend on the resolution.
- The cloud is used as given (metres, its own frame). Above ``data.test_max_points`` points it is subsampled to that
  many, deterministically from ``seed``. The neighbour limits are the checkpoint's own, never recalibrated.
- Depth (metres, 0 = invalid) is optional; with it, image patches without depth are not matched (as the baseline).
- A grey image is expanded to RGB and an RGB image is converted to grey when the model is grayscale, so both work
  with either kind of model.

Checks before the model runs. Errors (:class:`FsI2PError`): a cloud with fewer than :data:`MIN_POINTS` points or
whose coarsest stage keeps fewer than :data:`MIN_COARSE_NODES` nodes, and every malformed array. Warnings (one
``warning:`` line each on stderr and in ``result.warnings``, never an error; cheap heuristics):

- intrinsics: K's principal point more than a quarter of the image from its centre (K for another resolution);
- scale: the model was trained on indoor RGB-D clouds in metres, with a pyramid whose first neighbourhood radius is
  r0 = voxel_size * radius_factor. We warn when the cloud's robust extent (the 1st-99th percentile box diagonal) is
  outside [4, 2000] voxels (0.1-50 m at the paper's 2.5 cm; a cloud in millimetres or kilometres lands outside), or
  when the median nearest-neighbour spacing of up to 2000 sampled points exceeds r0 (most points would then have no
  neighbour in the first KPConv layer).
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np
import torch
from torch import nn

from fsi2p.config import Config
from fsi2p.data.clouds import check_cloud
from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import validate_intrinsics
from fsi2p.geometry.pnp import PNP_BACKENDS
from fsi2p.records import Correspondences, Pair
from fsi2p.reference import DEPTH_LIMIT

ASSETS = Path(__file__).resolve().parent / "assets"
DEMO_CHECKPOINT = ASSETS / "demo.safetensors"  # synthetic seen rooms: what `fsi2p demo` registers
# real Kinect-class frames (a desk, TUM RGB-D): what a user's own image most resembles, so `fsi2p register`'s default
REGISTER_CHECKPOINT = ASSETS / "tum-desk.safetensors"
NOT_REGISTERED = 3  # exit code of `fsi2p register` when no trusted pose came out
MIN_POINTS = 16  # below this no pyramid is meaningful (and PnP needs >= 4 distinct points)
MIN_COARSE_NODES = 4  # coarse patches of the cloud; fewer usually means a cloud in the wrong units
OUTPUT_FILES = ("pose.txt", "result.json", "matches.png", "overlay.png")
SCALE_EXTENT_VOXELS = (4.0, 2000.0)  # plausible robust extent of a cloud, in voxels
SCALE_SAMPLES = 2000  # points sampled for the spacing estimate


# --------------------------------------------------------------------------------------------------------------------
# Result


@dataclass
class RegistrationResult:
    """One registration.

    transform: (4, 4) float64 cloud -> camera (``T_cam_from_cloud``; :meth:`camera_pose` is its inverse).
    correspondences: pixels (M, 2) float64 (u, v) in the INPUT image's resolution, points (M, 3) float64 in the
    cloud frame, scores (M,) the model's match scores. inliers: (M,) bool PnP inliers. point_indices: (M,) int64
    rows of the input cloud (-1 when the model does not say). score: inlier ratio num_inliers / M (0 when M = 0).
    success: PnP found a pose. registered: the pose can be trusted (:func:`fsi2p.engine.inference.decide`: enough
    inliers, inlier ratio and match score, and with depth enough of the cloud on the measured depth); reason: why or
    why not, in words. match_score: the mean model score of the inlier matches. timings: seconds of
    "preprocess", "model", "pnp", "total" (and "refine" when the pose was refined). pnp_transform: (4, 4) the PnP
    pose when the depth refinement replaced it (``transform`` is then the refined pose), else None.
    image_size / model_image_size: (H, W) of the input image and of what the model saw. num_points: cloud points
    the model saw (after subsampling). warnings: the scale warnings raised for this input.
    """

    transform: np.ndarray
    correspondences: Correspondences
    inliers: np.ndarray
    score: float
    num_inliers: int
    success: bool
    registered: bool
    reason: str
    match_score: float
    timings: dict[str, float]
    point_indices: np.ndarray
    image_size: tuple[int, int]
    model_image_size: tuple[int, int]
    num_points: int = 0
    warnings: list[str] = field(default_factory=list)
    pnp_transform: np.ndarray | None = None

    @property
    def refined(self) -> bool:
        """The pose is the PnP pose refined on the image's depth (:func:`fsi2p.engine.inference.refine`)."""
        return self.pnp_transform is not None

    @property
    def pixels(self) -> np.ndarray:
        """(M, 2) (u, v) matched pixels in the input image."""
        return self.correspondences.pixels

    @property
    def points(self) -> np.ndarray:
        """(M, 3) matched points in the cloud frame."""
        return self.correspondences.points

    @property
    def scores(self) -> np.ndarray:
        return self.correspondences.scores

    def camera_pose(self) -> np.ndarray:
        """(4, 4) camera -> cloud (the camera's pose in the cloud frame), the inverse of ``transform``."""
        from fsi2p.geometry.se3 import inverse

        return inverse(self.transform)

    def to_dict(self, correspondences: bool = True) -> dict[str, Any]:
        """JSON-ready summary (lists, floats); with the correspondences unless ``correspondences=False``."""
        out: dict[str, Any] = {
            "registered": bool(self.registered), "reason": self.reason,
            "transform": np.asarray(self.transform, dtype=float).tolist(), "success": bool(self.success),
            "num_correspondences": int(len(self.inliers)), "num_inliers": int(self.num_inliers),
            "score": float(self.score), "match_score": float(self.match_score),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "image_size": list(self.image_size), "model_image_size": list(self.model_image_size),
            "num_points": int(self.num_points), "warnings": list(self.warnings), "refined": self.refined,
            "pnp_transform": None if self.pnp_transform is None else np.asarray(self.pnp_transform, float).tolist(),
        }
        if correspondences:
            out["correspondences"] = {
                "pixels": np.round(self.pixels, 3).tolist(), "points": np.round(self.points, 6).tolist(),
                "scores": np.round(self.scores, 6).tolist(), "inliers": self.inliers.astype(bool).tolist(),
                "point_indices": self.point_indices.astype(int).tolist()}
        return out


# --------------------------------------------------------------------------------------------------------------------
# Input checks


def check_image(image: Any, name: str = "image") -> np.ndarray:
    """(H, W), (H, W, 1), (H, W, 3) or (H, W, 4) uint8 (or float in [0, 1]) -> (H, W, 3) uint8 RGB (alpha dropped,
    as :func:`fsi2p.data.io.read_image` does for files); FsI2PError otherwise."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)  # grey -> RGB, as fsi2p.data.io.read_image does
    if img.ndim != 3 or img.shape[2] != 3:
        raise FsI2PError(f"{name} must be (H, W) grey or (H, W, 3) RGB, got shape {img.shape}")
    if img.shape[0] < 1 or img.shape[1] < 1:
        raise FsI2PError(f"{name} is empty (size {img.shape[1]}x{img.shape[0]})")
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype.kind == "f":
        if not np.isfinite(img).all() or img.min() < 0.0 or img.max() > 1.0:
            raise FsI2PError(f"{name}: a float image must hold values in [0, 1]")
        return np.ascontiguousarray(np.round(img * 255.0).astype(np.uint8))
    raise FsI2PError(f"{name}: unsupported dtype {img.dtype} (give uint8 RGB)")


def check_seed(seed: Any) -> int:
    """A RANSAC / subsampling seed: an integer in [0, 2**32); FsI2PError otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**32:
        raise FsI2PError(f"seed must be an integer in [0, 2**32), got {seed!r}")
    return int(seed)


def check_depth(depth: Any, image_shape: tuple[int, int], name: str = "depth", *, depth_scale: float | None = None,
                depth_limit: float = DEPTH_LIMIT, scale_name: str = "depth_scale") -> np.ndarray:
    """(H, W) depth aligned with the image -> float32 metres with every non-finite / negative value set to 0.

    ``depth_scale``: raw units per metre (the array is divided by it); None = the array is in metres, and then an
    integer array (raw sensor units, presumably) is refused. A map with no pixel in (0, ``depth_limit``] is refused
    with the likely unit named: depth 1000 times too far is what a wrong scale looks like.
    """
    d = np.asarray(depth)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise FsI2PError(f"{name} must be a single-channel (H, W) map in metres, got shape {d.shape}")
    if d.dtype.kind not in "fiu":
        raise FsI2PError(f"{name}: unsupported dtype {d.dtype}")
    if d.shape != tuple(image_shape):
        raise FsI2PError(f"{name} is {d.shape[1]}x{d.shape[0]} (WxH) but the image is "
                         f"{image_shape[1]}x{image_shape[0]}; they must be aligned pixel for pixel")
    if depth_scale is None and d.dtype.kind in "iu":
        raise FsI2PError(f"{name} is an integer ({d.dtype}) array, presumably raw sensor units: give depth in metres "
                         f"as floats, or {scale_name} (raw units per metre: 1000 for millimetres, 5000 for TUM)")
    d = np.asarray(d, dtype=np.float32).copy()
    if depth_scale is not None:
        d /= np.float32(depth_scale)
    d[~np.isfinite(d) | (d < 0)] = 0.0
    if not (d > 0).any():
        raise FsI2PError(f"{name} has no valid pixel (all 0 / invalid); check the depth scale or leave depth out")
    if not ((d > 0) & (d <= depth_limit)).any():
        median = float(np.median(d[d > 0]))
        raise FsI2PError(f"{name} has no pixel within 0-{depth_limit:g} m (median of its valid pixels {median:.4g} m): "
                         f"is it in metres? ({scale_name} = raw units per metre, e.g. 1000 for millimetres)")
    return d


def cloud_scale_warning(cloud: np.ndarray, voxel_size: float, radius_factor: float, seed: int = 0) -> str | None:
    """The one-line warning of the scale heuristic (module docstring), or None when the cloud looks plausible.

    cloud: (N, 3) as the model will see it.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(cloud, dtype=np.float64)
    lo_x, hi_x = SCALE_EXTENT_VOXELS
    extent = float(np.linalg.norm(np.percentile(pts, 99, axis=0) - np.percentile(pts, 1, axis=0)))
    problems = []
    if not lo_x * voxel_size <= extent <= hi_x * voxel_size:
        problems.append(f"extent {extent:.3g} m (expected {lo_x * voxel_size:.3g}-{hi_x * voxel_size:.3g} m)")
    if len(pts) >= 2:
        rng = np.random.default_rng(seed)
        sample = pts if len(pts) <= SCALE_SAMPLES else pts[rng.choice(len(pts), SCALE_SAMPLES, replace=False)]
        dist, _ = cKDTree(pts).query(sample, k=2)
        spacing = float(np.median(dist[:, 1]))
        r0 = voxel_size * radius_factor
        if spacing > r0:
            problems.append(f"median point spacing {spacing:.3g} > the first neighbourhood radius {r0:.3g} m")
    if not problems:
        return None
    return (f"the cloud's scale looks far from the training data ({'; '.join(problems)}, voxel {voxel_size:g} m); "
            f"is it in metres and dense enough?")


def intrinsics_warning(K: np.ndarray, height: int, width: int) -> str | None:
    """A warning when K's principal point is more than a quarter of the image from its centre: the usual sign of
    intrinsics given for another resolution (e.g. K of 640x480 with a 320x240 image puts cx on the right edge)."""
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if abs(cx - (width - 1) / 2) <= width / 4 and abs(cy - (height - 1) / 2) <= height / 4:
        return None
    return (f"K's principal point ({cx:g}, {cy:g}) is far from the centre of the {width}x{height} image; "
            f"are the intrinsics for this resolution?")


def _grid_multiple(cfg: Config) -> tuple[int, int]:
    """(mh, mw): image sizes the patch grids of every level divide (and the backbone's stride 8)."""
    from fsi2p.models.transformer import FeaturePyramid

    sizes = FeaturePyramid.level_sizes(tuple(cfg.model.patches.coarse_size), cfg.model.patches.num_levels)
    mh = math.lcm(8, *[s[0] for s in sizes])
    mw = math.lcm(8, *[s[1] for s in sizes])
    return mh, mw


def model_image_size(cfg: Config, height: int, width: int) -> tuple[int, int]:
    """(H, W) the model sees for an input of (height, width): ``data.image_size``, or the nearest multiple of the
    patch grids when the config keeps native resolution."""
    if cfg.data.image_size is not None:
        return int(cfg.data.image_size[0]), int(cfg.data.image_size[1])
    mh, mw = _grid_multiple(cfg)
    return max(mh, int(round(height / mh)) * mh), max(mw, int(round(width / mw)) * mw)


def map_pixels_back(pixels: np.ndarray, model_size: tuple[int, int], input_size: tuple[int, int]) -> np.ndarray:
    """(M, 2) (u, v) pixels of the resized image -> the input image, pixel-centre exact: u = (u' + 0.5) / s - 0.5."""
    sx = model_size[1] / input_size[1]
    sy = model_size[0] / input_size[0]
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    return np.stack([(px[:, 0] + 0.5) / sx - 0.5, (px[:, 1] + 0.5) / sy - 0.5], axis=1)


def subsample_indices(n: int, max_points: int | None, seed: int) -> np.ndarray:
    """Sorted rows kept of an n-point cloud: all of them, or ``max_points`` drawn without replacement from ``seed``."""
    if max_points is None or n <= max_points:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).permutation(n)[:max_points]).astype(np.int64)


# --------------------------------------------------------------------------------------------------------------------
# Registrator


def _warn(message: str) -> None:
    sys.stderr.write(f"warning: {message}\n")


class Registrator:
    """A loaded model + the collate of its checkpoint: call it on (image, cloud, K[, depth]).

    model: the network (eval mode, on ``device``). cfg: the checkpoint's config; ``data.neighbor_limits`` must be
    set. max_points: subsample clouds above this (-1: ``data.test_max_points``; None: never).
    warn: print scale warnings on stderr (they are in ``result.warnings`` either way).
    """

    def __init__(self, model: nn.Module, cfg: Config, device: str | torch.device = "cpu", *,
                 max_points: int | None = -1, warn: bool = True, source: str = "") -> None:
        from fsi2p.engine.evaluate import resolve_device
        from fsi2p.engine.sources import default_data_source

        d = cfg.data
        if d.neighbor_limits is None:
            raise FsI2PError(f"{source or 'config'}: no data.neighbor_limits in the checkpoint's config (they are "
                             f"calibrated at training time and never recalibrated on your data)")
        self.cfg = cfg
        self.device = device if isinstance(device, torch.device) else resolve_device(str(device))
        self.model = model.to(self.device).eval()
        self.collate = default_data_source().collate(cfg, d.test_split)  # the evaluator's Collator
        self.max_points = d.test_max_points if max_points == -1 else max_points
        self.warn = warn
        self.source = source

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike | None = None, device: str = "auto", *,
                        model_builder: Callable[[Any], nn.Module] | None = None, **kwargs: Any) -> "Registrator":
        """Load a checkpoint (``model.safetensors``, a checkpoint folder or a run folder; None = the shipped real-desk
        model, as ``fsi2p register``). Weights are safetensors and the config JSON in its metadata: nothing is
        unpickled.
        device: "auto" (CUDA when available) | "cpu" | "cuda" | "cuda:N". kwargs go to :class:`Registrator`."""
        from fsi2p.engine import checkpoint as ckpt
        from fsi2p.engine.checkpoint import find_weights
        from fsi2p.engine.evaluate import resolve_device
        from fsi2p.engine.sources import default_model_builder

        weights = find_weights(default_checkpoint("register") if path is None else path)
        dev = resolve_device(device)
        state, cfg = ckpt.load_weights(weights, device="cpu")
        try:
            model = (model_builder or default_model_builder)(cfg.model)
        except (ValueError, TypeError, RuntimeError) as exc:
            raise FsI2PError(f"{weights}: its config does not build a model ({exc})") from None
        ckpt.load_model_state(model, state, str(weights))
        return cls(model, cfg, dev, source=str(weights), **kwargs)

    # ------------------------------------------------------------------------------------------------ one pair
    def prepare(self, image: Any, cloud: Any, K: Any, depth: Any = None, *, seed: int = 0,
                depth_scale: float | None = None) -> tuple[Any, dict[str, Any]]:
        """Checked inputs -> (Batch for the model, info: kept cloud rows, sizes, model K, warnings)."""
        from fsi2p.data.dataset import resize_view

        img = check_image(image)
        K = validate_intrinsics(K, name="K")
        pts = check_cloud(cloud, "cloud")
        h, w = img.shape[:2]
        gh, gw = self.cfg.model.patches.coarse_size
        if h < gh or w < gw:  # upsampled to the model's size it would still "register": refuse instead
            raise FsI2PError(f"image is {w}x{h} px, smaller than the model's {gw}x{gh} patch grid (one pixel per "
                             f"coarse patch at least)")
        dep = None if depth is None else check_depth(depth, (h, w), depth_scale=depth_scale,
                                                     depth_limit=self.cfg.data.depth_limit)
        size = model_image_size(self.cfg, h, w)
        img_m, dep_m, K_m = resize_view(img, dep, K, size)
        keep = subsample_indices(len(pts), self.max_points, seed)
        pts = pts[keep]
        d = self.cfg.data
        if len(pts) < MIN_POINTS:
            raise FsI2PError(f"cloud has {len(pts)} points; registration needs at least {MIN_POINTS}")
        batch = self.collate([Pair(image=img_m, K=K_m, cloud=pts, depth=dep_m)])
        coarse = len(batch.points[-1])
        if coarse < MIN_COARSE_NODES:
            raise FsI2PError(f"cloud: only {coarse} node(s) left at the coarsest of {d.num_stages} stages (voxel "
                             f"{d.voxel_size * 2 ** (d.num_stages - 1):g} m) of {len(pts)} points; need at least "
                             f"{MIN_COARSE_NODES}: is the cloud in metres, and large enough?")
        # after the hard checks, so a refused input gets one error line and no warning
        warnings = [m for m in (intrinsics_warning(K, h, w), cloud_scale_warning(pts, d.voxel_size, d.radius_factor,
                                                                                 seed)) if m is not None]
        if self.warn:
            for message in warnings:
                _warn(message)
        return batch, {"keep": keep, "input_size": (h, w), "model_size": size, "K_model": K_m, "warnings": warnings}

    def __call__(self, image: Any, cloud: Any, K: Any, depth: Any = None, *, pnp: str = "poselib",
                 seed: int = 0, depth_scale: float | None = None, refine: bool = True) -> RegistrationResult:
        """Register one pair.

        image: (H, W, 3) uint8 RGB (or (H, W) grey, or RGBA), any size. cloud: (N, 3) metres, own frame (extra
        columns dropped). K: (3, 3) of ``image``. depth: (H, W) aligned with ``image`` (0 = invalid) or None, in
        metres, or in raw units with ``depth_scale`` (units per metre, e.g. 1000 for a uint16 millimetre map).
        pnp: "poselib" | "opencv" | "usac".
        seed: PnP RANSAC seed and the cloud subsampling seed; same inputs + seed give the same result.
        refine: with ``depth``, refine the PnP pose by ICP of the cloud on the depth, kept when it puts no less of
        the cloud on the measured depth (``eval.depth_refinement``; the PnP pose stays in ``pnp_transform``).
        """
        import dataclasses

        from fsi2p.engine.inference import infer
        from fsi2p.engine.seeding import derive_seed, seeded

        if pnp not in PNP_BACKENDS:
            raise FsI2PError(f"unknown PnP backend {pnp!r}; choose one of {', '.join(PNP_BACKENDS)}")
        seed = check_seed(seed)
        start = time.perf_counter()
        batch, info = self.prepare(image, cloud, K, depth, seed=seed, depth_scale=depth_scale)
        t_pre = time.perf_counter() - start
        settings = dataclasses.replace(self.cfg.eval, pnp_backend=pnp, depth_refinement=bool(refine))
        with seeded(derive_seed(seed, 0xA91), self.device):  # a sampling model stays a function of the seed
            out = infer(self.model, batch, settings, seed=seed)
        corr, reg = out.corr, out.registration
        rows = np.where(out.rows >= 0, info["keep"][np.maximum(out.rows, 0)], -1)
        pixels = map_pixels_back(corr.pixels, info["model_size"], info["input_size"])
        timings = {"preprocess": t_pre, "model": reg.timings["model"], "pnp": float(reg.timings.get("pnp", math.nan)),
                   **({"refine": reg.timings["refine"]} if "refine" in reg.timings else {}),
                   "total": time.perf_counter() - start}
        return RegistrationResult(
            transform=np.asarray(reg.transform, dtype=np.float64), inliers=np.asarray(reg.inliers, dtype=bool),
            correspondences=Correspondences(pixels=pixels, points=corr.points, scores=corr.scores),
            score=out.decision.inlier_ratio, num_inliers=reg.num_inliers, success=bool(reg.success),
            registered=out.decision.registered, reason=out.decision.reason,
            match_score=out.decision.match_score, timings=timings, point_indices=rows,
            image_size=info["input_size"], model_image_size=tuple(info["model_size"]), num_points=len(info["keep"]),
            warnings=info["warnings"],
            pnp_transform=None if reg.pnp_transform is None else np.asarray(reg.pnp_transform, dtype=np.float64))

    register = __call__

    def register_many(self, pairs: Iterable[Any], *, pnp: str = "poselib", seed: int = 0,
                      progress: bool | None = None, refine: bool = True) -> list[RegistrationResult]:
        """Register each pair with the loaded model. A pair is a :class:`fsi2p.records.Pair`, a dict with keys
        image, cloud, K (and depth), or a tuple (image, cloud, K[, depth]). Every pair uses ``seed``, so the results
        equal separate calls. progress: tqdm bar (None = when stderr is a terminal)."""
        from tqdm import tqdm

        items = list(pairs)
        show = sys.stderr.isatty() if progress is None else progress
        return [self(*_unpack(p), pnp=pnp, seed=seed, refine=refine)
                for p in tqdm(items, desc="register", unit="pair", disable=not show, leave=False)]


def _unpack(pair: Any) -> tuple[Any, Any, Any, Any]:
    if isinstance(pair, Pair):
        return pair.image, pair.cloud, pair.K, pair.depth
    if isinstance(pair, dict):
        missing = [k for k in ("image", "cloud", "K") if k not in pair]
        if missing:
            raise FsI2PError(f"register_many: a pair dict lacks {', '.join(missing)}")
        return pair["image"], pair["cloud"], pair["K"], pair.get("depth")
    if isinstance(pair, (tuple, list)) and len(pair) in (3, 4):
        return (*pair, None)[:4]  # type: ignore[return-value]
    raise FsI2PError(f"register_many: a pair must be a Pair, a dict or (image, cloud, K[, depth]); "
                     f"got {type(pair).__name__}")


def default_checkpoint(purpose: str = "demo") -> Path:
    """The shipped checkpoint for ``purpose``: "register" (real frames: the desk model) or "demo" (the synthetic
    seen-rooms model); FsI2PError when this install has none."""
    path = REGISTER_CHECKPOINT if purpose == "register" else DEMO_CHECKPOINT
    if path.is_file():
        return path
    raise FsI2PError(f"no checkpoint given and no shipped checkpoint found ({path}); pass --checkpoint PATH")


# --------------------------------------------------------------------------------------------------------------------
# Figures and output folder


# --------------------------------------------------------------------------------------------------------------------
# CLI

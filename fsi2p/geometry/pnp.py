"""PnP-RANSAC pose estimation from 2D-3D correspondences (cloud -> camera).

Three backends behind one function:

- ``"opencv"``: exactly 2D3D-MATR's evaluation (``registration_with_pnp_ransac``): ``cv2.solvePnPRansac`` with the
  P3P kernel, zero distortion, 50000 iterations, 8 px threshold and OpenCV's default confidence 0.99; OpenCV then
  refits EPnP on the inliers. The paper's numbers come from this backend.
- ``"poselib"``: PoseLib's LO-RANSAC (P3P minimal solver + non-linear refinement), with the same threshold,
  iteration cap and success probability. Much faster at high outlier ratios (see ``benchmarks/pnp.py``).
- ``"usac"``: OpenCV's USAC (Ivashechkin, Barath and Matas's implementation of the USAC framework) through the same
  ``cv2.solvePnPRansac`` entry point: MSAC scoring (Torr and Zisserman: a hypothesis is scored by its truncated
  squared residuals rather than its inlier count), inner and iterated local optimisation (every new best pose is
  re-fitted on its inliers) and a covariance polisher. Not the paper's protocol; chosen on validation splits
  (docs/results.md, "Which PnP-RANSAC").

Pixels are (u, v) = (x, y) (docs/conventions.md), which is OpenCV's and PoseLib's order: nothing is swapped.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import poselib

from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import validate_intrinsics
from fsi2p.geometry.se3 import make_transform
from fsi2p.records import Registration
from fsi2p.reference import MATCH_RADIUS_2D, PNP_CONFIDENCE, PNP_ITERATIONS

PNP_BACKENDS = ("opencv", "poselib", "usac")
MIN_CORRESPONDENCES = 4  # OpenCV's P3P-RANSAC asserts at least 4 points; the reference skips PnP below 4.


def solve_pnp(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, backend: str = "opencv", *,
              max_iterations: int = PNP_ITERATIONS, reprojection_error: float = MATCH_RADIUS_2D,
              confidence: float = PNP_CONFIDENCE,
              seed: int | None = 0) -> Registration:
    """Estimate the cloud -> camera transform from matched pixels and cloud points with PnP-RANSAC.

    pixels: (M, 2) float (u, v) in the image that ``K`` describes.
    points: (M, 3) the matched points in the cloud's frame.
    K: (3, 3) intrinsics.
    backend: one of :data:`PNP_BACKENDS`.
    max_iterations / reprojection_error (px) / confidence: RANSAC settings (defaults = the paper's evaluation).
    seed: RNG seed for reproducible results (``cv2.setRNGSeed`` / PoseLib's ``seed``); None leaves it random.

    Returns a :class:`Registration`: transform (4, 4) float64 cloud -> camera, inliers (M,) bool, score = inlier
    fraction, success (False when the solver reports failure or finds no inliers; the transform is still the
    solver's, as the reference uses it regardless), timings["pnp"] in seconds.
    With fewer than 4 correspondences: identity, all-False inliers, success False.
    """
    if backend not in PNP_BACKENDS:
        raise FsI2PError(f"unknown PnP backend {backend!r}; valid backends: {', '.join(PNP_BACKENDS)}")
    pixels, points = _validate_inputs(pixels, points)
    K = validate_intrinsics(K)
    if max_iterations < 1:
        raise FsI2PError(f"max_iterations must be >= 1, got {max_iterations}")
    if not reprojection_error > 0:
        raise FsI2PError(f"reprojection_error must be > 0 px, got {reprojection_error}")
    if not 0.0 < confidence < 1.0:
        raise FsI2PError(f"confidence must be in (0, 1), got {confidence}")

    m = pixels.shape[0]
    start = time.perf_counter()
    if m < MIN_CORRESPONDENCES:
        reg = failed_registration(m)
    elif backend == "opencv":
        reg = _solve_opencv(pixels, points, K, max_iterations, reprojection_error, confidence, seed)
    elif backend == "usac":
        reg = _solve_usac(pixels, points, K, max_iterations, reprojection_error, confidence, seed)
    else:
        reg = _solve_poselib(pixels, points, K, max_iterations, reprojection_error, confidence, seed)
    reg.timings["pnp"] = time.perf_counter() - start
    return reg


def failed_registration(num_correspondences: int) -> Registration:
    """Identity transform, no inliers, success False (too few or degenerate correspondences)."""
    return Registration(transform=np.eye(4), inliers=np.zeros(num_correspondences, dtype=bool), score=0.0,
                        success=False)


def _solver_seed(seed: int | None) -> int:
    """The seed handed to a solver's own generator (USAC, PoseLib); None draws a fresh one."""
    return int(seed) if seed is not None else int(np.random.default_rng().integers(0, 2**31 - 1))


def _validate_inputs(pixels: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) and (M, 3) float64 C-contiguous copies, or FsI2PError on bad shape / non-finite values."""
    pixels = np.ascontiguousarray(pixels, dtype=np.float64)
    points = np.ascontiguousarray(points, dtype=np.float64)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise FsI2PError(f"PnP pixels must be (M, 2) (u, v), got shape {tuple(pixels.shape)}")
    if points.ndim != 2 or points.shape[1] != 3:
        raise FsI2PError(f"PnP points must be (M, 3), got shape {tuple(points.shape)}")
    if pixels.shape[0] != points.shape[0]:
        raise FsI2PError(f"PnP got {pixels.shape[0]} pixels but {points.shape[0]} points")
    if not (np.all(np.isfinite(pixels)) and np.all(np.isfinite(points))):
        raise FsI2PError("PnP correspondences contain NaN or inf")
    return pixels, points


def _solve_opencv(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, max_iterations: int,
                  reprojection_error: float, confidence: float, seed: int | None) -> Registration:
    """The reference call: P3P minimal sets, zero distortion, EPnP refit on the inliers (inside OpenCV)."""
    m = pixels.shape[0]
    if seed is not None:
        cv2.setRNGSeed(int(seed))
    try:
        ok, rvec, tvec, inlier_idx = cv2.solvePnPRansac(
            points, pixels, K, np.zeros((4, 1)), iterationsCount=int(max_iterations),
            reprojectionError=float(reprojection_error), confidence=float(confidence), flags=cv2.SOLVEPNP_P3P)
    except cv2.error:
        # Degenerate input (e.g. all points identical) makes OpenCV assert; that is a failed registration.
        return failed_registration(m)
    return _opencv_registration(m, ok, rvec, tvec, inlier_idx)


def _solve_usac(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, max_iterations: int,
                reprojection_error: float, confidence: float, seed: int | None) -> Registration:
    """OpenCV USAC: uniform sampling, MSAC score, inner + iterated LO, covariance polisher (``cv2.UsacParams``).

    The seed goes to USAC's own generator (``randomGeneratorState``), so unlike classic OpenCV RANSAC it needs no
    input permutation.
    """
    m = pixels.shape[0]
    params = cv2.UsacParams()
    params.sampler = cv2.SAMPLING_UNIFORM
    params.score = cv2.SCORE_METHOD_MSAC
    params.loMethod = cv2.LOCAL_OPTIM_INNER_AND_ITER_LO
    params.final_polisher = cv2.COV_POLISHER
    params.threshold = float(reprojection_error)
    params.confidence = float(confidence)
    params.maxIterations = int(max_iterations)
    params.randomGeneratorState = _solver_seed(seed)
    try:
        ok, _, rvec, tvec, inlier_idx = cv2.solvePnPRansac(points, pixels, K, np.zeros((4, 1)), params=params)
    except cv2.error:
        return failed_registration(m)
    return _opencv_registration(m, ok, rvec, tvec, inlier_idx)


def _opencv_registration(m: int, ok: bool, rvec: np.ndarray | None, tvec: np.ndarray | None,
                         inlier_idx: np.ndarray | None) -> Registration:
    """A :class:`Registration` from ``cv2.solvePnPRansac``'s outputs (both OpenCV backends return the same)."""
    inliers = np.zeros(m, dtype=bool)
    if inlier_idx is not None:
        inliers[np.asarray(inlier_idx, dtype=np.int64).reshape(-1)] = True
    if rvec is None or tvec is None or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
        return failed_registration(m)
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    transform = make_transform(R, np.asarray(tvec, dtype=np.float64).reshape(3))
    num_inliers = int(inliers.sum())
    return Registration(transform=transform, inliers=inliers, score=num_inliers / m,
                        success=bool(ok) and num_inliers > 0)


def poselib_camera(K: np.ndarray) -> dict:
    """PoseLib PINHOLE camera dict for ``K``. Width/height are not used by absolute-pose estimation; they are
    set to the image size implied by a centred principal point."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    return {"model": "PINHOLE", "width": max(1, int(round(2 * cx + 1))), "height": max(1, int(round(2 * cy + 1))),
            "params": [fx, fy, cx, cy]}


def _solve_poselib(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, max_iterations: int,
                   reprojection_error: float, confidence: float, seed: int | None) -> Registration:
    """PoseLib 2.x: ``estimate_absolute_pose(points2D, points3D, camera_dict, ransac_opt, bundle_opt)``.

    max_reproj_error is in pixels when a camera is given (PoseLib rescales by the focal length internally).
    min_iterations (PoseLib default 1000) is capped at max_iterations so a small cap is honoured.
    """
    m = pixels.shape[0]
    ransac_opt = {
        "max_reproj_error": float(reprojection_error),
        "max_iterations": int(max_iterations),
        "min_iterations": min(1000, int(max_iterations)),
        "success_prob": float(confidence),
        "seed": _solver_seed(seed),
    }
    try:
        pose, info = poselib.estimate_absolute_pose(pixels, points, poselib_camera(K), ransac_opt, {})
    except (RuntimeError, ValueError):
        return failed_registration(m)
    inliers = np.asarray(info.get("inliers", []), dtype=bool).reshape(-1)
    if inliers.shape[0] != m:
        inliers = np.zeros(m, dtype=bool)
    R = np.asarray(pose.R, dtype=np.float64)
    t = np.asarray(pose.t, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return failed_registration(m)
    num_inliers = int(inliers.sum())
    return Registration(transform=make_transform(R, t), inliers=inliers, score=num_inliers / m,
                        success=num_inliers > 0)

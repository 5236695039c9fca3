"""One pair through the model, PnP and the registration decision: the one inference path of ``fsi2p eval``,
``fsi2p register``, the API and the demo.

    result = infer(model, batch, cfg.eval, seed=0)       # batch: fsi2p.records.Batch (from fsi2p.data.collate)
    result.registration.transform                         # (4, 4) cloud -> camera
    result.decision.registered, result.decision.reason    # whether the pose can be trusted, and why
    result.registration.timings                           # {"model": s, "pnp": s, "total": s}

Model interface (``fsi2p.models.model``): in eval mode under ``no_grad``, ``model(batch)`` returns a dict with at
least ``corr_pixels`` (M, 2) (u, v) pixels of the batch image, ``corr_scores`` (M,) and either ``corr_points``
(M, 3) points in the CLOUD frame or ``corr_point_indices`` (M,) into ``batch.points[0]``; other keys
(``coarse_img_idx``, ``coarse_pcd_idx``, ``level_depths``, ...) are passed on.

The pieces are public so the evaluator can run the model once and PnP several times:
:func:`match` (:func:`run_model` -> :func:`select_matches`) -> :func:`solve` -> :func:`finish` (:func:`refine`
with the image's depth when ``eval.depth_refinement``, then :func:`decide`).

The decision (:func:`decide`): a pose is *registered* when PnP found one with enough inliers, inlier ratio and
inlier match score and, given the image's depth, it puts enough of the cloud on the measured surfaces; without depth
it needs many more inliers. The default thresholds were chosen on validation splits for a precision of 95 % or more
(docs/results.md, "When is a pose right?").
Everything follows the model's device; nothing is hard-coded to CUDA.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from fsi2p.errors import FsI2PError
from fsi2p.geometry.camera import scaled_radius
from fsi2p.geometry.metrics import depth_agreement
from fsi2p.geometry.pnp import PNP_BACKENDS, solve_pnp
from fsi2p.records import Batch, Correspondences, Registration
from fsi2p.reference import MATCH_RADIUS_2D, PNP_CONFIDENCE, PNP_ITERATIONS

REQUIRED_OUTPUTS = ("corr_pixels", "corr_scores")
POINT_OUTPUTS = ("corr_points", "corr_point_indices")  # either one
CORRESPONDENCE_OUTPUTS = (*REQUIRED_OUTPUTS, *POINT_OUTPUTS)


def model_device(model: nn.Module, default: torch.device | str = "cpu") -> torch.device:
    """The device of the model's first parameter (or buffer); ``default`` for a model without tensors."""
    for tensor in (*model.parameters(), *model.buffers()):
        return tensor.device
    return torch.device(default)


def _synchronize(device: torch.device) -> None:
    """Wait for queued kernels so wall-clock timings mean something on asynchronous devices."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _to_numpy(value: Any) -> Any:
    if torch.is_tensor(value):
        return value.detach().to("cpu").numpy()
    if isinstance(value, (list, tuple)):
        return type(value)(_to_numpy(v) for v in value)
    if isinstance(value, dict):
        return {k: _to_numpy(v) for k, v in value.items()}
    return value


def run_model(model: nn.Module, batch: Batch, keys: tuple[str, ...] | None = None,
              post: Callable[[Any, dict[str, Any]], dict[str, Any]] | None = None) -> tuple[dict[str, Any], float]:
    """``model(batch)`` in eval mode under ``no_grad`` on the model's device.

    Returns (outputs as CPU numpy arrays, forward time in seconds). keys: copy only these outputs (those present)
    off the device, so large intermediate maps stay where they are; None copies every output. post: called as
    ``post(batch_on_device, raw_outputs)`` under no_grad after the timed forward; the dict it returns is added to
    the outputs (kept whatever ``keys`` says). The batch is moved to the model's device; the model's train/eval mode
    is restored afterwards.
    """
    device = model_device(model, default=_batch_device(batch))
    batch = batch.to(device) if hasattr(batch, "to") else batch
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            _synchronize(device)
            start = time.perf_counter()
            outputs = model(batch)
            _synchronize(device)
            elapsed = time.perf_counter() - start
            if not isinstance(outputs, dict):
                raise FsI2PError(f"{type(model).__name__}(batch) returned {type(outputs).__name__}; expected a dict")
            extra = post(batch, outputs) if post is not None else {}
    finally:
        model.train(was_training)
    if keys is not None:
        outputs = {k: outputs[k] for k in keys if k in outputs}
    return _to_numpy({**outputs, **extra}), elapsed


def _batch_device(batch: Any) -> torch.device:
    image = getattr(batch, "image", None)
    return image.device if torch.is_tensor(image) else torch.device("cpu")


def select_matches(outputs: dict[str, Any], num_correspondences: int | None = None,
                   cloud: Any = None) -> tuple[Correspondences, np.ndarray]:
    """The model's fine correspondences (pixels (M, 2) f64 (u, v), points (M, 3) f64 cloud frame, scores (M,) f64)
    and their rows in ``cloud`` ((M,) int64; -1 where the model gives points, not indices).

    cloud: (N0, 3) stage-0 cloud the model saw, used when the outputs give ``corr_point_indices`` instead of
    ``corr_points``.
    num_correspondences: keep only the top-N by score, sorted by decreasing score (stable for ties), as the
    reference's ``--num_corr`` option on RGB-D V2; None keeps all of them in the model's order.
    """
    missing = [k for k in REQUIRED_OUTPUTS if k not in outputs]
    if "corr_points" not in outputs and ("corr_point_indices" not in outputs or cloud is None):
        missing.append("corr_points" if cloud is not None or "corr_point_indices" not in outputs
                       else "corr_points (or corr_point_indices with the cloud)")
    if missing:
        raise FsI2PError(f"model outputs lack {', '.join(missing)} (has: {', '.join(sorted(outputs))})")
    pixels = np.asarray(outputs["corr_pixels"], dtype=np.float64).reshape(-1, 2)
    rows = np.full(len(pixels), -1, dtype=np.int64)
    if "corr_point_indices" in outputs:
        rows = np.asarray(outputs["corr_point_indices"], dtype=np.int64).reshape(-1)
    if "corr_points" in outputs:
        points = np.asarray(outputs["corr_points"], dtype=np.float64).reshape(-1, 3)
    else:
        cloud_np = np.asarray(_to_numpy(cloud), dtype=np.float64).reshape(-1, 3)
        if rows.size and (rows.min() < 0 or rows.max() >= len(cloud_np)):
            raise FsI2PError(f"corr_point_indices out of range for a cloud of {len(cloud_np)} points")
        points = cloud_np[rows]
    scores = np.asarray(outputs["corr_scores"], dtype=np.float64).reshape(-1)
    if not pixels.shape[0] == points.shape[0] == scores.shape[0] == rows.shape[0]:
        raise FsI2PError(f"model outputs disagree: {pixels.shape[0]} corr_pixels, {points.shape[0]} corr_points, "
                         f"{scores.shape[0]} corr_scores")
    if num_correspondences is not None:
        if int(num_correspondences) < 1:
            raise FsI2PError(f"num_correspondences must be >= 1 or None, got {num_correspondences}")
        order = np.argsort(-scores, kind="stable")[: int(num_correspondences)]
        pixels, points, scores, rows = pixels[order], points[order], scores[order], rows[order]
    return Correspondences(pixels=pixels, points=points, scores=scores), rows


def select_correspondences(outputs: dict[str, Any], num_correspondences: int | None = None,
                           cloud: Any = None) -> Correspondences:
    """:func:`select_matches` without the rows."""
    return select_matches(outputs, num_correspondences, cloud)[0]


def solve_correspondences(corr: Correspondences, K: Any, *, pnp_backend: str = "opencv",
                          iterations: int = PNP_ITERATIONS, reprojection_error: float = MATCH_RADIUS_2D,
                          confidence: float = PNP_CONFIDENCE,
                          seed: int | None = 0) -> Registration:
    """PnP-RANSAC on ``corr`` (pixels used as given, (u, v)) with intrinsics ``K`` (3, 3) of the batch image.

    seed: with ``"opencv"`` the correspondences are fed in the order of a permutation drawn from ``seed``:
    OpenCV's classic RANSAC seeds its own RNG with a constant on every call (``cv2.setRNGSeed`` does not reach it),
    so the input order is the only way a seed can change its samples. ``seed=None`` keeps the given order (the
    reference's exact call). PoseLib takes the seed directly. Either way the result is a function of the seed.

    Non-finite correspondences (a model bug) are dropped before PnP; the returned inliers index the full ``corr``.
    """
    if pnp_backend not in PNP_BACKENDS:
        raise FsI2PError(f"unknown PnP backend {pnp_backend!r}; valid backends: {', '.join(PNP_BACKENDS)}")
    K = np.asarray(_to_numpy(K), dtype=np.float64)
    finite = np.isfinite(corr.pixels).all(axis=1) & np.isfinite(corr.points).all(axis=1)
    order = np.flatnonzero(finite)
    if pnp_backend == "opencv" and seed is not None:
        order = order[np.random.default_rng(int(seed)).permutation(order.size)]
    reg = solve_pnp(corr.pixels[order], corr.points[order], K, pnp_backend, max_iterations=iterations,
                    reprojection_error=reprojection_error, confidence=confidence, seed=seed)
    inliers = np.zeros(len(corr), dtype=bool)
    inliers[order] = reg.inliers
    reg.inliers = inliers
    return reg


def solve(corr: Correspondences, K: Any, settings: Any, pixel_scale: float = 1.0, seed: int | None = 0
          ) -> Registration:
    """PnP-RANSAC on ``corr`` with the ``eval.*`` settings (backend, iterations, confidence, and the reprojection
    threshold given at ``data.pixel_reference_width``, scaled here by the batch's ``pixel_scale``)."""
    return solve_correspondences(corr, K, pnp_backend=settings.pnp_backend, iterations=settings.pnp_iterations,
                                 reprojection_error=scaled_radius(settings.reprojection_error, pixel_scale),
                                 confidence=settings.confidence, seed=seed)


@dataclass(frozen=True)
class Decision:
    """Whether a registration is trusted (``registered``), with the reason in words, and what the rule read."""

    registered: bool
    reason: str
    num_inliers: int = 0
    inlier_ratio: float = 0.0
    match_score: float = 0.0  # mean model score of the inlier matches
    depth_agreement: float | None = None  # geometry.metrics.depth_agreement of the pose (None without depth)


def decide(reg: Registration, corr: Correspondences, settings: Any, *, cloud: Any = None, depth: Any = None,
           K: Any = None) -> Decision:
    """The registration decision (module docstring) for ``reg`` on ``corr`` under ``settings`` (``eval.*``).

    Always: ``eval.min_inliers`` PnP inliers, an inlier ratio of ``eval.min_inlier_ratio`` and a mean inlier match
    score of ``eval.min_match_score``. With the image's ``depth`` (H, W) metres, the ``cloud`` (N, 3) the model saw
    and ``K`` of that image, the pose must also put ``eval.min_depth_agreement`` of the cloud on the measured
    surfaces (:func:`fsi2p.geometry.metrics.depth_agreement`, within ``eval.inlier_radius``); without depth it
    needs ``eval.min_inliers_without_depth`` inliers instead (match statistics alone hardly tell a right pose from
    a near miss)."""
    n, m = int(reg.num_inliers), len(corr)
    ratio = n / m if m else 0.0
    inl = np.asarray(reg.inliers, dtype=bool)
    score = float(np.mean(corr.scores[inl])) if n else 0.0
    agree = None
    if reg.success and depth is not None and cloud is not None:
        agree = depth_agreement(reg.transform, _as_array(cloud), _as_array(depth).reshape(_as_array(depth).shape[-2:]),
                                _as_array(K), settings.inlier_radius)
    seen = {"num_inliers": n, "inlier_ratio": ratio, "match_score": score, "depth_agreement": agree}
    if not reg.success:
        return Decision(False, f"PnP-RANSAC found no pose ({m} correspondences)", **seen)
    checks = [(n >= settings.min_inliers, f"{n} inliers, fewer than {settings.min_inliers}"),
              (ratio >= settings.min_inlier_ratio, f"inlier ratio {ratio:.2f} below {settings.min_inlier_ratio:.2f}"),
              (score >= settings.min_match_score,
               f"mean inlier match score {score:.2f} below {settings.min_match_score:.2f}")]
    if agree is not None:  # the depth tells right poses from near misses better than any match statistic
        checks.append((agree >= settings.min_depth_agreement, f"only {agree:.0%} of the cloud on the measured depth "
                                                               f"(needs {settings.min_depth_agreement:.0%})"))
    else:
        checks.append((n >= settings.min_inliers_without_depth,
                       f"{n} inliers: without the image's depth to check the pose against, only "
                       f"{settings.min_inliers_without_depth} or more are trusted (give --depth)"))
    failed = [why for ok, why in checks if not ok]
    if failed:
        return Decision(False, "; ".join(failed), **seen)
    fit = "" if agree is None else f", {agree:.0%} of the cloud on the measured depth"
    return Decision(True, f"{n} inliers ({ratio:.0%} of {m}), mean inlier match score {score:.2f}{fit}", **seen)


def refine(reg: Registration, settings: Any, *, cloud: Any = None, depth: Any = None, K: Any = None
           ) -> Registration:
    """With ``eval.depth_refinement`` and the image's ``depth`` (H, W) metres: ``reg`` with its pose refined by ICP
    of ``cloud`` (N, 3) on the depth (:func:`fsi2p.geometry.refine.refine_with_depth`; the PnP pose kept in
    ``pnp_transform``) when the refined pose puts no less of the cloud on the measured depth; else ``reg``."""
    if not (getattr(settings, "depth_refinement", False) and reg.success and depth is not None and cloud is not None):
        return reg
    from fsi2p.geometry.refine import refine_with_depth

    start = time.perf_counter()
    pts, K = _as_array(cloud), _as_array(K)
    dep = _as_array(depth).reshape(_as_array(depth).shape[-2:])
    T, paired = refine_with_depth(reg.transform, pts, dep, K)
    tol = settings.inlier_radius
    if paired == 0 or depth_agreement(T, pts, dep, K, tol) < depth_agreement(reg.transform, pts, dep, K, tol):
        return reg
    timings = {**reg.timings, "refine": time.perf_counter() - start}
    return Registration(transform=T, inliers=reg.inliers, score=reg.score, success=True, timings=timings,
                        pnp_transform=np.asarray(reg.transform))


def finish(reg: Registration, corr: Correspondences, settings: Any, *, cloud: Any = None, depth: Any = None,
           K: Any = None) -> tuple[Registration, Decision]:
    """After PnP: the depth refinement (:func:`refine`), then the decision (:func:`decide`) on its pose."""
    reg = refine(reg, settings, cloud=cloud, depth=depth, K=K)
    return reg, decide(reg, corr, settings, cloud=cloud, depth=depth, K=K)


def _as_array(x: Any) -> np.ndarray:
    return np.asarray(_to_numpy(x), dtype=np.float64)


@dataclass
class Inference:
    """One pair through :func:`infer`. corr: the matches fed to PnP, pixels in the batch image's resolution;
    rows: (M,) rows of ``batch.points[0]`` (-1 unknown); outputs: the other requested model outputs."""

    corr: Correspondences
    rows: np.ndarray
    registration: Registration
    decision: Decision
    outputs: dict[str, Any] = field(default_factory=dict)


def match(model: nn.Module, batch: Batch, settings: Any, keys: tuple[str, ...] = (),
          post: Callable[[Any, dict[str, Any]], dict[str, Any]] | None = None
          ) -> tuple[Correspondences, np.ndarray, dict[str, Any], float]:
    """The model's matches of one pair, the top ``eval.num_correspondences`` by score: (corr, rows, outputs,
    forward seconds); ``keys`` / ``post`` as :func:`run_model`."""
    outputs, t_model = run_model(model, batch, (*CORRESPONDENCE_OUTPUTS, *keys), post=post)
    corr, rows = select_matches(outputs, settings.num_correspondences, cloud=batch.points[0])
    return corr, rows, outputs, t_model


def infer(model: nn.Module, batch: Batch, settings: Any, *, seed: int | None = 0, keys: tuple[str, ...] = (),
          post: Callable[[Any, dict[str, Any]], dict[str, Any]] | None = None) -> Inference:
    """Matches -> PnP-RANSAC (``seed``) -> decision for one batch, with the ``eval.*`` ``settings``.

    ``registration.timings`` holds "model" (forward), "pnp" and "total" seconds.
    """
    start = time.perf_counter()
    corr, rows, outputs, t_model = match(model, batch, settings, keys, post)
    reg = solve(corr, batch.K, settings, getattr(batch, "pixel_scale", 1.0), seed)
    reg, decision = finish(reg, corr, settings, cloud=batch.points[0], depth=batch.depth, K=batch.K)
    reg.timings["model"] = t_model
    reg.timings["total"] = time.perf_counter() - start
    return Inference(corr, rows, reg, decision, outputs)

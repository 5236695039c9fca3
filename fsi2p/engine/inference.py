"""One pair through the model and PnP: the shared inference path of ``fsi2p eval``, the API and the demo.

    corr, reg = register_batch(model, batch)             # batch: fsi2p.records.Batch (from fsi2p.data.collate)
    reg.transform                                         # (4, 4) cloud -> camera
    reg.timings                                           # {"model": s, "pnp": s, "total": s}

Model interface (``fsi2p.models.model``): in eval mode under ``no_grad``, ``model(batch)`` returns a dict with at
least ``corr_pixels`` (M, 2) (u, v) pixels of the batch image, ``corr_scores`` (M,) and either ``corr_points``
(M, 3) points in the CLOUD frame or ``corr_point_indices`` (M,) into ``batch.points[0]``; other keys
(``coarse_img_idx``, ``coarse_pcd_idx``, ``level_depths``, ...) are passed on.

The pieces are public so the evaluator can run the model once and PnP several times:
:func:`run_model` -> :func:`select_correspondences` -> :func:`solve_correspondences`.
Everything follows the model's device; nothing is hard-coded to CUDA.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from fsi2p.errors import FsI2PError
from fsi2p.geometry.pnp import PNP_BACKENDS, solve_pnp
from fsi2p.records import Batch, Correspondences, Registration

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


def select_correspondences(outputs: dict[str, Any], num_correspondences: int | None = None,
                           cloud: Any = None) -> Correspondences:
    """The model's fine correspondences as a :class:`Correspondences` (pixels (M, 2) f64 (u, v), points (M, 3) f64
    cloud frame, scores (M,) f64).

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
    if "corr_points" in outputs:
        points = np.asarray(outputs["corr_points"], dtype=np.float64).reshape(-1, 3)
    else:
        cloud_np = np.asarray(_to_numpy(cloud), dtype=np.float64).reshape(-1, 3)
        idx = np.asarray(outputs["corr_point_indices"], dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= len(cloud_np)):
            raise FsI2PError(f"corr_point_indices out of range for a cloud of {len(cloud_np)} points")
        points = cloud_np[idx]
    scores = np.asarray(outputs["corr_scores"], dtype=np.float64).reshape(-1)
    if not pixels.shape[0] == points.shape[0] == scores.shape[0]:
        raise FsI2PError(f"model outputs disagree: {pixels.shape[0]} corr_pixels, {points.shape[0]} corr_points, "
                         f"{scores.shape[0]} corr_scores")
    if num_correspondences is not None:
        if int(num_correspondences) < 1:
            raise FsI2PError(f"num_correspondences must be >= 1 or None, got {num_correspondences}")
        order = np.argsort(-scores, kind="stable")[: int(num_correspondences)]
        pixels, points, scores = pixels[order], points[order], scores[order]
    return Correspondences(pixels=pixels, points=points, scores=scores)


def solve_correspondences(corr: Correspondences, K: Any, *, pnp_backend: str = "opencv", iterations: int = 50000,
                          reprojection_error: float = 8.0, confidence: float = 0.99,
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


def register_batch(model: nn.Module, batch: Batch, *, pnp_backend: str = "opencv", iterations: int = 50000,
                   reprojection_error: float = 8.0, confidence: float = 0.99, seed: int | None = 0,
                   num_correspondences: int | None = None) -> tuple[Correspondences, Registration]:
    """Run ``model`` on ``batch`` (eval, no_grad, the model's device), keep the top-``num_correspondences`` matches
    by score (None = all), and estimate the cloud -> camera transform by PnP-RANSAC with ``batch.K``.

    Defaults are the paper's evaluation (OpenCV P3P-RANSAC, 50000 iterations, 8 px, confidence 0.99).
    Returns (correspondences fed to PnP, registration); ``registration.timings`` holds "model" (forward),
    "pnp" and "total" seconds.
    """
    start = time.perf_counter()
    outputs, t_model = run_model(model, batch, CORRESPONDENCE_OUTPUTS)
    corr = select_correspondences(outputs, num_correspondences, cloud=batch.points[0])
    reg = solve_correspondences(corr, batch.K, pnp_backend=pnp_backend, iterations=iterations,
                                reprojection_error=reprojection_error, confidence=confidence, seed=seed)
    reg.timings["model"] = t_model
    reg.timings["total"] = time.perf_counter() - start
    return corr, reg

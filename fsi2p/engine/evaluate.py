"""Evaluator: a checkpoint on a prepared split with the 2D3D-MATR protocol (reference section 5.2).

``fsi2p eval --checkpoint CKPT --data DIR [--split test] --out DIR [--pnp opencv|poselib] [--repeats N] [--seed S]
[--max-pairs N] [--device auto|cpu|cuda] [eval.*=value | data.*=value | model.matching.*=value |
model.patches.stride=N ...]``

- CKPT: a checkpoint folder, its ``model.safetensors``, or a run folder (-> ``checkpoints/last``). The config stored in
  the weights decides the model and the data pipeline; overrides may change only ``eval.*``, ``data.*`` and the
  inference-only ``model.matching.*`` keys (coarse/fine top-k, thresholds, patch correspondences, fine window)
  and ``model.patches.stride``, and never the point pyramid (``data.neighbor_limits``, ``num_stages``,
  ``voxel_size``, ``radius_factor``): the neighbour limits are the checkpoint's own, never recalibrated.
- Data: the split as the config says, without augmentation, with ``data.test_max_points`` and the overlap filter,
  built by the trainer's :class:`fsi2p.engine.sources.DataSource` (the same dataset/collate code as validation).
- Per pair: one forward pass, then PnP ``--repeats`` times with seeds S .. S+N-1 (RANSAC is random; the reference's
  README warns about it; with OpenCV a seed picks the order of the matches, see
  :func:`fsi2p.engine.inference.solve_correspondences`). The data and model RNGs depend on the config's seed only,
  so repeat r of seed S is repeat 0 of seed S + r.
- Metrics (:func:`fsi2p.geometry.metrics.evaluate_pair`): IR of the fine matches, where the camera point of a match
  is the back-projected depth at its (rounded) pixel and pixels without depth are outliers; FMR; RR = [RMSE <
  eval.rmse_threshold] over the stage-0 cloud fed to the model; RRE/RTE. Mdpt = median of the pair's valid depth.
  Coarse PIR when the model also returns the GT patch matches (``gt_coarse_img_idx``, ``gt_coarse_pcd_idx``: every
  pair with bilateral overlap > 0).
- FS-I2P reports (the rebuttal's depth table, the paper's appendix A): ``summary.depths`` = the distribution of the
  interaction depth chosen per level over the pairs (counts, percent, mean; null for a model without
  ``level_depths``, e.g. the baseline); ``summary.mmd`` = mean / median over pairs of the RBF MMD between the valid
  image and the valid point coarse patch features (``img_feats_c`` / ``pcd_feats_c`` under ``patches.node_masks`` /
  ``pcd_node_masks``; at most :data:`MMD_MAX_SAMPLES` of each, drawn with a per-pair seeded generator; fixed
  bandwidths :data:`MMD_BANDWIDTHS`), computed for every model that returns coarse features, the baseline included.
- Output, all appearing at the end (staged in a hidden folder beside OUT, then renamed in)::

      OUT/metrics.json  OUT/metrics.md     scene-balanced Table-1 summary of seed S (+ repeats, PIR, timings, pairs)
      OUT/pairs/<scene>/<image_id>_<cloud_id>.npz   corr_pixels, corr_points, corr_scores, camera_points, inliers,
                                                    T_est, T_gt, K, metrics (JSON), cloud_mean and
                                                    cloud_second_moment (the RMSE cloud's moments), ...

Same inputs and seed give the same metrics.json apart from ``summary.timings``.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Subset

from fsi2p.config import Config, apply_overrides, is_inference_key
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.diagnostics import (GT_COARSE_OUTPUTS, MMD_OUTPUT, after_forward, camera_points_at,
                                     coarse_precision, decision_statistics, depth_statistics, median_valid_depth,
                                     mmd_statistics, pir_statistics)
from fsi2p.engine.eval_report import (PairOutcome, commit_outputs, extra_markdown, pair_file, pair_record,
                                      write_pair_npz)
from fsi2p.engine.inference import finish, match, solve
from fsi2p.engine.seeding import derive_seed, seeded, worker_init_fn
from fsi2p.engine.sources import DataSource, SeededDataset, default_data_source, default_model_builder
from fsi2p.errors import FsI2PError
from fsi2p.geometry import metrics as M
from fsi2p.geometry.pnp import PNP_BACKENDS
from fsi2p.geometry.report import default_settings, write_report

OVERRIDABLE = "eval.*, data.*, model.matching.* and model.patches.stride"
# The point pyramid is part of the model (KPConv radii, neighbour counts it was trained with).
FROZEN_KEYS = ("data.neighbor_limits", "data.num_stages", "data.voxel_size", "data.radius_factor")
KEPT_OUTPUTS = ("coarse_img_idx", "coarse_pcd_idx", "level_depths")  # also stored in the per-pair npz


# --------------------------------------------------------------------------------------------------------------------
# Inputs


def check_overrides(overrides: list[str] | tuple[str, ...]) -> None:
    """Only ``data.*`` and inference keys (:func:`fsi2p.config.is_inference_key`), and none of :data:`FROZEN_KEYS`."""
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if not ((key.startswith("data.") and key != "data.") or is_inference_key(key)):
            raise FsI2PError(f"override {item!r}: fsi2p eval may change only {OVERRIDABLE} "
                             f"(the rest of the model comes from the checkpoint)")
        if key in FROZEN_KEYS:
            raise FsI2PError(f"override {item!r}: {key} is fixed by the checkpoint (the model was trained with it)")


def eval_config(cfg: Config, *, data_root: str | os.PathLike, split: str | None = None,
                pnp_backend: str | None = None, repeats: int | None = None, seed: int | None = None,
                overrides: list[str] | tuple[str, ...] = ()) -> tuple[Config, str]:
    """The checkpoint's config with ``overrides`` (:func:`check_overrides`), then the explicit arguments.

    Returns (config, split). Raises FsI2PError on a bad value or when the checkpoint has no neighbour limits.
    """
    check_overrides(overrides)
    if pnp_backend is not None and pnp_backend not in PNP_BACKENDS:
        raise FsI2PError(f"--pnp {pnp_backend!r}: choose one of {', '.join(PNP_BACKENDS)}")
    if repeats is not None and repeats < 1:
        raise FsI2PError(f"--repeats must be >= 1, got {repeats}")
    if seed is not None and seed < 0:
        raise FsI2PError(f"--seed must be >= 0, got {seed}")
    cfg = apply_overrides(cfg, list(overrides))
    cfg.data.root = str(data_root)
    if pnp_backend is not None:
        cfg.eval.pnp_backend = pnp_backend  # type: ignore[assignment]
    if repeats is not None:
        cfg.eval.repeats = int(repeats)
    if seed is not None:
        cfg.eval.seed = int(seed)
    if cfg.eval.num_correspondences is not None and cfg.eval.num_correspondences < 1:
        raise FsI2PError(f"eval.num_correspondences must be >= 1 or null, got {cfg.eval.num_correspondences}")
    if cfg.data.neighbor_limits is None:
        raise FsI2PError("the checkpoint's config has no data.neighbor_limits (calibrated at training time); "
                         "evaluation never recalibrates them")
    split = split if split is not None else cfg.data.test_split
    if not split:
        raise FsI2PError("no split given (--split) and the config has no data.test_split")
    return cfg, split


def resolve_device(device: str) -> torch.device:
    """``auto`` -> cuda when available, else cpu; anything else is checked."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        raise FsI2PError(f"--device {device!r}: not a torch device (auto, cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise FsI2PError(f"--device {device}: CUDA is not available on this machine")
    return dev


def _test_view(cfg: Config) -> Config:
    """The config the data source sees: test-time data whatever the split (no augmentation, test max points)."""
    view = copy.deepcopy(cfg)
    view.data.augment = False
    view.data.train_max_points = view.data.test_max_points
    return view


class _KeepGroundTruth:
    """collate_fn: (batch, float64 GT transform and K of the pair when the item is a ``Pair``). Picklable."""

    def __init__(self, collate: Callable[[list], Any]) -> None:
        self.collate = collate

    def __call__(self, items: list) -> tuple[Any, dict[str, Any]]:
        batch = self.collate(items)
        item = items[0]
        extras: dict[str, Any] = {}
        for name in ("transform", "K"):
            value = getattr(item, name, None)
            if value is not None:
                extras[name] = np.asarray(value, dtype=np.float64)
        return batch, extras


# --------------------------------------------------------------------------------------------------------------------
# Per-pair metrics


def evaluate_batch(model: nn.Module, batch: Any, extras: dict[str, Any], cfg: Config, *, index: int = 0
                   ) -> PairOutcome:
    """Forward once, PnP ``cfg.eval.repeats`` times (seeds eval.seed + r), metrics per repeat."""
    e = cfg.eval
    if batch.depth is None:
        raise FsI2PError(f"pair {index} ({batch.meta.get('scene', '?')}) has no depth: cannot compute IR")
    if batch.transform is None and "transform" not in extras:
        raise FsI2PError(f"pair {index} ({batch.meta.get('scene', '?')}) has no ground-truth transform")
    T_gt = extras.get("transform", None)
    T_gt = np.asarray(batch.transform.detach().cpu().numpy() if T_gt is None else T_gt, dtype=np.float64)
    K = extras.get("K", None)
    K = np.asarray(batch.K.detach().cpu().numpy() if K is None else K, dtype=np.float64)
    depth = batch.depth.detach().cpu().numpy().reshape(batch.depth.shape[-2:])
    eval_points = batch.points[0].detach().cpu().numpy()

    # the MMD subsample seed depends on the config's seed and the pair only (like the data and model RNGs)
    post = functools.partial(after_forward, model, derive_seed(cfg.train.seed, 8, index))
    corr, _, outputs, t_model = match(model, batch, e, (*KEPT_OUTPUTS, *GT_COARSE_OUTPUTS), post=post)
    cam = camera_points_at(corr.pixels, depth, K, cfg.data.depth_limit)
    mdpt = median_valid_depth(depth, cfg.data.depth_limit)
    scene = str(batch.meta.get("scene", ""))
    results, regs, decisions = [], [], []
    for r in range(e.repeats):
        reg, decision = finish(solve(corr, K, e, batch.pixel_scale, seed=e.seed + r), corr, e, cloud=eval_points,
                               depth=depth, K=K)
        regs.append(reg)
        decisions.append(decision)
        # A failed RANSAC returns no pose (the reference would score OpenCV's zero rvec/tvec, i.e. the identity,
        # which is exactly right for a pair whose cloud is expressed in that camera's frame).
        T_est = reg.transform if reg.success else None
        results.append(M.evaluate_pair(T_gt, T_est, corr.points, cam, eval_points, scene=scene,
                                       median_depth=mdpt, ir_threshold=e.inlier_radius,
                                       rr_threshold=e.rmse_threshold))
    kept = {k: np.asarray(outputs[k]) for k in KEPT_OUTPUTS if outputs.get(k) is not None}
    # the RMSE cloud's moments let a later tool score any other estimate of this pair exactly (match_quality --oracle)
    kept["cloud_mean"], kept["cloud_second_moment"] = M.cloud_moments(eval_points)
    depths = outputs.get("level_depths")
    mmd_value = outputs.get(MMD_OUTPUT)
    return PairOutcome(scene=scene, image_id=str(batch.meta.get("image_id", "")),
                       cloud_id=str(batch.meta.get("cloud_id", "")), index=index, metrics=results,
                       registrations=regs, decisions=decisions, corr=corr, camera_points=cam, T_gt=T_gt, K=K,
                       pir=coarse_precision(outputs), t_model=t_model, arrays=kept,
                       level_depths=None if depths is None else [int(d) for d in np.asarray(depths).reshape(-1)],
                       mmd=None if mmd_value is None else float(mmd_value))


# --------------------------------------------------------------------------------------------------------------------
# Summary


def _std(values: list[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.std()) if v.size else math.nan


def _finite_mean(values: list[float]) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def repeat_statistics(outcomes: list[PairOutcome], seeds: list[int]) -> dict[str, Any]:
    """RR (and RRE/RTE means) of each PnP repeat, scene-balanced, with their mean / std (population) over repeats."""
    per_repeat = [M.aggregate([o.metrics[r] for o in outcomes]) for r in range(len(seeds))]
    order = per_repeat[0]["scene_order"]

    def stats(pick: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
        rr = [float(pick(s)["rr"]) for s in per_repeat]
        rre = [float(pick(s)["rre_mean"]) for s in per_repeat]
        rte = [float(pick(s)["rte_mean"]) for s in per_repeat]
        return {"rr_values": rr, "rr_mean": float(np.mean(rr)), "rr_std": float(np.std(rr)),
                "rr_min": float(np.min(rr)), "rr_max": float(np.max(rr)),
                "rre_mean": _finite_mean(rre), "rre_std": _std(rre),
                "rte_mean": _finite_mean(rte), "rte_std": _std(rte)}

    return {"seeds": list(seeds), "scenes": {s: stats(lambda x, s=s: x["scenes"][s]) for s in order},
            "mean": stats(lambda x: x["mean"]), "pair_average": stats(lambda x: x["pair_average"])}


# --------------------------------------------------------------------------------------------------------------------
# Output files


# --------------------------------------------------------------------------------------------------------------------
# The loop


def _progress(total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="eval", unit="pair", disable=not sys.stderr.isatty(), leave=False,
                dynamic_ncols=True)


def _info(message: str) -> None:
    from tqdm import tqdm

    tqdm.write(f"[fsi2p eval] {message}", file=sys.stderr)


@dataclass
class EvalRun:
    """Everything one evaluation needs, loaded and checked before anything is written."""

    cfg: Config
    split: str
    model: nn.Module
    loader: DataLoader
    num_pairs: int
    device: torch.device
    seeds: list[int]
    checkpoint: str
    weights_file: Path
    meta: dict[str, str]
    data_root: str
    max_pairs: int | None


def load_evaluation(checkpoint: str | os.PathLike, data_root: str | os.PathLike, *, split: str | None = None,
                    pnp_backend: str | None = None, repeats: int | None = None, seed: int | None = None,
                    max_pairs: int | None = None, overrides: list[str] | tuple[str, ...] = (), device: str = "auto",
                    data: DataSource | None = None, model_builder: Callable[[Any], nn.Module] | None = None
                    ) -> EvalRun:
    """The checkpoint's model and config (with the evaluation's overrides) and a loader over ``split``."""
    weights_file = ckpt.find_weights(checkpoint)
    state, stored = ckpt.load_weights(weights_file, device="cpu")
    cfg, split = eval_config(stored, data_root=data_root, split=split, pnp_backend=pnp_backend, repeats=repeats,
                             seed=seed, overrides=overrides)
    dev = resolve_device(device)
    source = data or default_data_source()
    view = _test_view(cfg)
    dataset = source.dataset(view, split)
    if dataset is None or len(dataset) == 0:  # type: ignore[arg-type]
        raise FsI2PError(f"{data_root}: the {split!r} split has no pairs"
                         + (f" with overlap >= {cfg.data.overlap_threshold}" if cfg.data.overlap_threshold else ""))
    if max_pairs is not None:
        dataset = Subset(dataset, range(min(max_pairs, len(dataset))))  # type: ignore[arg-type]
    model = (model_builder or default_model_builder)(cfg.model)
    ckpt.load_model_state(model, state, str(weights_file))
    model.to(dev).eval()
    if dev.type == "cuda":
        torch.backends.cudnn.deterministic = True
        torch.backends.cudnn.benchmark = False
    workers = cfg.data.num_workers
    g = torch.Generator()
    g.manual_seed(derive_seed(cfg.train.seed, 6))
    # Data and model RNGs come from the config's seed, not from --seed: --seed S only picks the PnP seeds, so
    # repeat r of seed S is exactly repeat 0 of seed S + r.
    loader = DataLoader(SeededDataset(dataset, derive_seed(cfg.train.seed, 5)), batch_size=1, shuffle=False,
                        collate_fn=_KeepGroundTruth(source.collate(view, split)), num_workers=workers,
                        worker_init_fn=worker_init_fn, generator=g, prefetch_factor=2 if workers > 0 else None)
    return EvalRun(cfg=cfg, split=split, model=model, loader=loader, num_pairs=len(dataset),  # type: ignore[arg-type]
                   device=dev, seeds=[cfg.eval.seed + r for r in range(cfg.eval.repeats)], checkpoint=str(checkpoint),
                   weights_file=weights_file, meta=ckpt.read_metadata(weights_file), data_root=str(data_root),
                   max_pairs=max_pairs)


def iterate_outcomes(run: EvalRun, staging: Path) -> tuple[list[PairOutcome], list[dict[str, Any]]]:
    """Evaluate every pair (each under its own seed); per-pair arrays go to ``staging/pairs``."""
    outcomes: list[PairOutcome] = []
    records: list[dict[str, Any]] = []
    taken: set[str] = set()
    bar = _progress(run.num_pairs)
    try:
        for i, (batch, extras) in enumerate(run.loader):
            with seeded(derive_seed(run.cfg.train.seed, 7, i), run.device):
                o = evaluate_batch(run.model, batch, extras, run.cfg, index=i)
            rel = pair_file(o, taken)
            rec = pair_record(o, rel)
            write_pair_npz(staging / rel, o, {"seeds": run.seeds, "metrics": rec})
            outcomes.append(o)
            records.append(rec)
            bar.update(1)
            bar.set_postfix(RR=f"{np.mean([x.metrics[0]['rr'] for x in outcomes]) * 100:.1f}%")
    finally:
        bar.close()
    return outcomes, records


def summarise(run: EvalRun, outcomes: list[PairOutcome], records: list[dict[str, Any]], elapsed: float
              ) -> dict[str, Any]:
    """The reference's aggregation plus RANSAC repeats, coarse PIR, DLAS depths, MMD, timings and per-pair rows."""
    summary = M.aggregate([o.metrics[0] for o in outcomes])
    summary["repeats"] = repeat_statistics(outcomes, run.seeds)
    summary["coarse_pir"] = pir_statistics(outcomes, summary["scene_order"])
    summary["depths"] = depth_statistics(outcomes, run.cfg.model.policy.l_max)
    summary["mmd"] = mmd_statistics(outcomes)
    summary["decision"] = decision_statistics(outcomes, run.cfg.eval)
    pnp_times = [r.timings.get("pnp", math.nan) for o in outcomes for r in o.registrations]
    summary["timings"] = {"device": str(run.device), "model_s_mean": _finite_mean([o.t_model for o in outcomes]),
                          "pnp_s_mean": _finite_mean(pnp_times), "elapsed_s": elapsed}
    summary["pairs"] = records
    return summary


def report_settings(run: EvalRun) -> dict[str, Any]:
    e, d = run.cfg.eval, run.cfg.data
    return default_settings(
        pnp_backend=e.pnp_backend, max_iterations=e.pnp_iterations, reprojection_error=e.reprojection_error,
        confidence=e.confidence, seed=e.seed, ir_threshold=e.inlier_radius, rr_threshold=e.rmse_threshold,
        checkpoint=run.checkpoint, weights=str(run.weights_file), config=run.cfg.name,
        checkpoint_step=run.meta.get("fsi2p.step"), checkpoint_epoch=run.meta.get("fsi2p.epoch"),
        split=run.split, repeats=e.repeats, seeds=run.seeds, num_correspondences=e.num_correspondences,
        max_pairs=run.max_pairs, device=str(run.device),
        matching={**asdict(run.cfg.model.matching), "patch_stride": run.cfg.model.patches.stride},
        data={"root": run.data_root, "format": d.format, "image_size": d.image_size,
              "test_max_points": d.test_max_points, "overlap_threshold": d.overlap_threshold,
              "neighbor_limits": d.neighbor_limits, "grayscale": d.grayscale, "depth_limit": d.depth_limit,
              "dataset_seed": run.cfg.train.seed,
              # pixel radii (the RANSAC threshold too) are given at this width, scaled to the image's
              "pixel_reference_width": d.pixel_reference_width})


def evaluate(checkpoint: str | os.PathLike, data_root: str | os.PathLike, out: str | os.PathLike, *,
             verbose: bool = True, **options: Any) -> dict[str, Any]:
    """Evaluate ``checkpoint`` on a split of the prepared dataset ``data_root``; write the report into ``out``.

    load (:func:`load_evaluation`, whose keyword ``options`` these are) -> iterate (:func:`iterate_outcomes`) ->
    summarise (:func:`summarise`) -> write (staged beside ``out``, moved in at the end: on any error nothing
    appears in ``out``). Returns the payload of metrics.json ({"title", "settings", "summary"}).
    """
    t_start = time.perf_counter()
    out = Path(os.path.abspath(out))  # "." has no name to stage beside
    run = load_evaluation(checkpoint, data_root, **options)
    e = run.cfg.eval
    if verbose:
        _info(f"{run.num_pairs} pair(s) of {run.split!r} from {data_root}; {run.weights_file} ({run.cfg.name}) on "
              f"{run.device}; PnP {e.pnp_backend} x{e.repeats} (seeds {run.seeds[0]}..{run.seeds[-1]})")
    staging = out.parent / f".{out.name}.eval-tmp-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        staging.mkdir(parents=True)
        outcomes, records = iterate_outcomes(run, staging)
        summary = summarise(run, outcomes, records, time.perf_counter() - t_start)
        title = f"fsi2p eval: {run.cfg.name} on {run.split} ({Path(data_root).name})"
        json_path, md_path = write_report(summary, staging, title=title, settings=report_settings(run))
        md_path.write_text(md_path.read_text() + extra_markdown(summary))
        payload = json.loads(json_path.read_text())
        commit_outputs(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if verbose:
        m, rep = summary["mean"], summary["repeats"]["mean"]
        _info(f"RR {m['rr'] * 100:.1f}% (repeats {rep['rr_mean'] * 100:.1f} ± {rep['rr_std'] * 100:.1f}%), "
              f"IR {m['ir'] * 100:.1f}%, FMR {m['fmr'] * 100:.1f}% over {len(summary['scene_order'])} scene(s), "
              f"{run.num_pairs} pair(s) -> {out / 'metrics.md'}")
    return payload


# --------------------------------------------------------------------------------------------------------------------
# CLI

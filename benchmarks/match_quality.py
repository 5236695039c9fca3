"""Why registrations fail: how many of a model's correspondences are right, and what RANSAC made of them.

Reads the per-pair files of one or more ``fsi2p eval --out DIR`` folders (``DIR/pairs/<scene>/*.npz``) and counts
per pair the correspondences whose cloud point, moved by the ground-truth transform and projected with K, lands
within ``--px`` pixels of the matched pixel ("roughly right"), the RANSAC inliers, and how many of those inliers
are roughly right. Evaluations are compared side by side in one table (e.g. the checkpoints of one run):

    python benchmarks/match_quality.py --evals runs/s3/base-2t/eval-3315 runs/s3/base-2t/eval-4420-opencv \
        --out benchmarks/results/match-quality

A pair with many roughly-right matches that still fails (RMSE ≥ the RR threshold) points at imprecise or
clustered matches, i.e. the fine level, rather than at coarse matching; when the failed estimate is supported by
more matches than the ground-truth pose, the errors are systematic and no RANSAC search would find the GT pose.
Also per evaluation: the matches' reprojection residuals (median, share under 3 / 5 / 8 px, mean and median
offset (u, v) over all matches: a convention error shows as an offset), per scene the median affine distortion of
the near matches (a squeeze or shear common to a room's pairs, which RANSAC absorbs into a wrong pose), whether the
match score ranks good matches first (the 5-cm inlier ratio of the top 10 / 25 / 50 % by score), and with ``--raw``
(the synthetic raw folder an evaluation's data was prepared from) the inlier ratio per texture family of the surface
under the matched pixel (re-rendered without noise from the scene seeds) and whether near misses are pulled towards
geometric structure (edges between surfaces), against the same errors in random directions. With ``--oracle``, what
an outlier-free matcher would register:
PnP-RANSAC with the evaluation's own settings and seeds, once on all matches (reproduces the report) and once on the
matches that pass the protocol's 5-cm IR test only, scored by the RMSE cloud's moments that ``fsi2p eval`` keeps per
pair (``cloud_mean``, ``cloud_second_moment``). If the oracle RR is low too, the matches are imprecise, not wrong:
the fine level's localisation, not the outliers, bounds RR.
Writes JSON + Markdown (``--out`` stem; ``--per-pair`` adds every pair's counts to the JSON).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pnp_rescore import eval_protocol, pair_successes

from fsi2p.geometry import se3
from fsi2p.geometry.camera import project, scaled_radius
from fsi2p.geometry.metrics import inlier_mask

RESIDUAL_PX = (3.0, 5.0, 8.0)
TOP_FRACTIONS = (0.1, 0.25, 0.5)
# The per-pair affine fit uses the matches within this many pixels (at the evaluation's width) of their true pixel,
# in pairs with at least AFFINE_MIN of them: near misses, whose common distortion RANSAC can absorb into a wrong pose.
AFFINE_PX = 8.0
AFFINE_MIN = 20
# With --raw, per scene: matches wrong by px to this many pixels ("near misses") are tested for a pull towards
# geometric structure, and the right share is given per bin of the GT pixel's distance to structure (pixels).
STRUCTURE_WRONG_PX = 30.0
STRUCTURE_BINS_PX = (0.0, 2.0, 5.0, 10.0, 20.0)


def in_front(cam: np.ndarray) -> np.ndarray:
    """(M, 3) camera-frame points -> (M,) bool: the point has a projection (``project`` clamps the others' depth)."""
    return cam[:, 2] > 1e-9


def roughly_right(points: np.ndarray, pixels: np.ndarray, T_gt: np.ndarray, K: np.ndarray, px: float) -> np.ndarray:
    """points (M, 3) cloud frame, pixels (M, 2) (u, v) -> (M,) bool: the GT projection of the point is within px."""
    cam = se3.apply(T_gt, points)
    return in_front(cam) & (np.linalg.norm(project(cam, K) - pixels, axis=1) < px)


def pair_row(path: Path, px: float) -> dict[str, Any]:
    """One pair's counts from its npz (as written by ``fsi2p eval``)."""
    d = np.load(path)
    ok = roughly_right(d["corr_points"], d["corr_pixels"], d["T_gt"], d["K"], px)
    by_est = roughly_right(d["corr_points"], d["corr_pixels"], d["T_est"], d["K"], px)  # the estimate's support
    inl = d["inliers"].astype(bool) if d["inliers"].size else np.zeros(len(ok), bool)
    m = json.loads(str(d["metrics"]))
    rmse = m.get("rmse")
    return {"pair": f"{path.parent.name}/{path.stem}", "matches": int(len(ok)), "right": int(ok.sum()),
            "inliers": int(inl.sum()), "inliers_right": int((inl & ok).sum()), "support_estimate": int(by_est.sum()),
            "ir": float(m.get("ir", 0.0)),
            "rmse": float("nan") if rmse is None else float(rmse), "success": bool(m.get("rr", False))}


def residuals(d: Any) -> np.ndarray:
    """(M, 2) matched pixel minus the GT projection of the matched point, in pixels; NaN where the GT pose puts the
    point behind the camera (no projection: such a match is wrong, and its clamped projection would swamp a mean)."""
    cam = se3.apply(d["T_gt"], d["corr_points"])
    r = d["corr_pixels"] - project(cam, d["K"])
    r[~in_front(cam)] = np.nan
    return r


def protocol_inliers(d: Any) -> np.ndarray:
    """(M,) bool: the protocol's 5-cm IR test of each match of a pair file."""
    return inlier_mask(d["corr_points"], d["camera_points"], d["T_gt"])


def residual_summary(files: list[Path]) -> dict[str, Any]:
    """Pooled reprojection residuals and the score ranking of all matches of an evaluation."""
    res, top = [], {f: [] for f in (*TOP_FRACTIONS, 1.0)}
    for f in files:
        d = np.load(f)
        if not len(d["corr_points"]):
            continue
        res.append(residuals(d))
        ok, order = protocol_inliers(d), np.argsort(-d["corr_scores"], kind="stable")
        for frac in top:
            top[frac].append(float(ok[order[:max(1, int(len(order) * frac))]].mean()))
    if not res:
        return {"matches": 0}
    r = np.concatenate(res)
    behind = np.isnan(r[:, 0])
    n = np.where(behind, np.inf, np.linalg.norm(r, axis=1))  # behind the camera: never "under px"
    front = r[~behind] if (~behind).any() else np.full((1, 2), np.nan)
    return {"matches": int(len(r)), "behind_camera": int(behind.sum()), "median_px": float(np.median(n)),
            "share_under_px": {f"{t:g}": float((n < t).mean()) for t in RESIDUAL_PX},
            "mean_offset_uv": [float(x) for x in front.mean(0)],
            "median_offset_uv": [float(x) for x in np.median(front, 0)],
            "ir_of_top_by_score": {f"{k:g}": float(np.mean(v)) for k, v in top.items()}}


def affine_fit(d: Any) -> dict[str, Any] | None:
    """Least-squares 2D affine map from the GT projections to the matched pixels of one pair's near matches.

    ``pixel - c = (gt - c) J^T + shift`` with c the principal point, over the matches within :data:`AFFINE_PX`;
    J = d(u, v) / d(u_gt, v_gt) is the identity for unbiased matches, and ``J[1][1] = 0.9`` means the matches are
    squeezed 10 % towards the principal row. None with fewer than :data:`AFFINE_MIN` near matches.
    """
    r = residuals(d)
    near = np.linalg.norm(np.nan_to_num(r, nan=np.inf), axis=1) < AFFINE_PX
    if near.sum() < AFFINE_MIN:
        return None
    c = np.asarray(d["K"], dtype=np.float64)[:2, 2]
    pix = np.asarray(d["corr_pixels"], dtype=np.float64)[near]
    gt = pix - r[near]
    X = np.c_[gt - c, np.ones(len(gt))]  # (n, 3)
    A = np.linalg.lstsq(X, pix - c, rcond=None)[0]  # (3, 2): rows d/du_gt, d/dv_gt, shift
    fitted = X @ A + c
    return {"J": A[:2].T.tolist(), "shift": A[2].tolist(), "near": int(near.sum()),
            "median_px": float(np.median(np.linalg.norm(r[near], axis=1))),
            "median_px_after": float(np.median(np.linalg.norm(pix - fitted, axis=1)))}


def distortion_summary(files: list[Path]) -> dict[str, Any]:
    """Per scene: the median of the pairs' :func:`affine_fit` (Jacobian entries, shift, residual before / after)."""
    fits: dict[str, list[dict[str, Any]]] = {}
    for f in files:
        fit = affine_fit(np.load(f))
        if fit is not None:
            fits.setdefault(f.parent.name, []).append(fit)
    out = {}
    for scene, v in sorted(fits.items()):
        out[scene] = {"pairs": len(v), "J": np.median([x["J"] for x in v], axis=0).tolist(),
                      "shift": np.median([x["shift"] for x in v], axis=0).tolist(),
                      "median_px": float(np.median([x["median_px"] for x in v])),
                      "median_px_after": float(np.median([x["median_px_after"] for x in v]))}
    return out


class ReferenceFrames:
    """Noise-free re-renders of the reference frames of a prepared synthetic dataset (its images' frames).

    raw: the synthetic raw folder (synth.json: seed, K, render size); prepared: the ``fsi2p prepare`` output
    (prepare.json: frames per fragment, reference frame)."""

    def __init__(self, raw: Path, prepared: Path) -> None:
        from fsi2p.data.prepare import reference_position

        self.raw = raw
        self.desc = json.loads((raw / "synth.json").read_text())
        prep = json.loads((prepared / "prepare.json").read_text())["arguments"]
        self.F = int(prep["frames_per_fragment"])
        self.ref = reference_position(self.F, prep["reference"])
        self.K = np.asarray(self.desc["K"], float)
        self.size = int(self.desc["height"]), int(self.desc["width"])
        self.scenes: dict[str, Any] = {}
        self.surfaces: dict[tuple[str, str], np.ndarray] = {}

    def scene(self, name: str) -> Any:
        from fsi2p.data.synth import room_scene

        if name not in self.scenes:
            self.scenes[name] = room_scene(self.desc["seed"], int(name.rsplit("_", 1)[1]), name)
        return self.scenes[name]

    def render(self, name: str, image_id: str) -> Any:
        """The Frame (render size) of image ``image_id`` = "<sequence>-<fragment>" of scene ``name``."""
        from fsi2p.data.synth.render import render_frame

        seq, frag = image_id.split("-")
        poses = sorted((self.raw / name / f"seq-{seq}").glob("frame-*.pose.txt"))
        pose = np.loadtxt(poses[int(frag) * self.F + self.ref])
        return render_frame(self.scene(name), pose, self.K, *self.size, noise=False)

    def surface(self, name: str, image_id: str) -> np.ndarray:
        """(H, W) int surface ids (render size) of :meth:`render`, kept so each frame renders once per run."""
        key = (name, image_id)
        if key not in self.surfaces:
            self.surfaces[key] = self.render(name, image_id).surface
        return self.surfaces[key]


def family_summary(files: list[Path], frames: ReferenceFrames, model_width: int) -> dict[str, Any]:
    """Share of matches, share of image area and 5-cm inlier ratio per texture family of the matched surface
    (model_width: the image width the model ran at; matched pixels are mapped to the render size)."""
    h, w = frames.size
    scale = w / model_width
    stats: dict[str, list[float]] = {}
    for f in files:
        d = np.load(f)
        name = str(d["scene"])
        fam = frames.scene(name).surface_family(frames.surface(name, str(d["image_id"])))
        uv = np.clip(np.rint((d["corr_pixels"] + 0.5) * scale - 0.5).astype(int), 0, [w - 1, h - 1])
        matched, ok = fam[uv[:, 1], uv[:, 0]], protocol_inliers(d)
        for k in set(fam.reshape(-1)):
            s = stats.setdefault(str(k), [0.0, 0.0, 0.0])
            s[0] += float((matched == k).sum())
            s[1] += float(ok[matched == k].sum())
            s[2] += float((fam == k).sum())
    n_match, n_px = sum(s[0] for s in stats.values()), sum(s[2] for s in stats.values())
    return {k: {"share_of_matches": s[0] / max(n_match, 1), "share_of_image": s[2] / max(n_px, 1),
                "ir": s[1] / s[0] if s[0] else float("nan")} for k, s in sorted(stats.items())}


def structure_distance(surface: np.ndarray, height: int, width: int) -> np.ndarray:
    """(height, width) float32 distance in pixels from each pixel to the nearest edge between two surfaces (objects
    or room faces: geometric structure, where a cloud has shape) of a (H, W) surface-id map, sampled at the model's
    image size (pixel centres, nearest)."""
    import cv2

    rows = np.minimum(((np.arange(height) + 0.5) * surface.shape[0] / height).astype(int), surface.shape[0] - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * surface.shape[1] / width).astype(int), surface.shape[1] - 1)
    s = surface[rows][:, cols]
    edge = np.zeros(s.shape, bool)
    edge[:, 1:] |= s[:, 1:] != s[:, :-1]
    edge[1:, :] |= s[1:, :] != s[:-1, :]
    if not edge.any():
        return np.full(s.shape, np.inf, np.float32)
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 5)


def structure_pull(dist: np.ndarray, pixels: np.ndarray, r: np.ndarray, rng: np.random.Generator
                   ) -> dict[str, np.ndarray]:
    """Distances to structure (``dist`` (H, W), :func:`structure_distance`) of each match's GT pixel, its matched
    pixel and its GT pixel moved by its own residual turned at random (the null: an error of that size in no
    particular direction). ``pixels`` (M, 2) matched, ``r`` (M, 2) residuals (:func:`residuals`). Matches whose GT
    pixel is off the image or behind the camera are left out; returns the kept residual norms too."""
    h, w = dist.shape
    gt = pixels - np.nan_to_num(r)
    keep = np.isfinite(r[:, 0]) & (gt[:, 0] >= 0) & (gt[:, 0] < w) & (gt[:, 1] >= 0) & (gt[:, 1] < h)
    n = np.linalg.norm(np.nan_to_num(r), axis=1)
    angle = rng.uniform(0.0, 2.0 * np.pi, len(r))
    turned = gt + np.c_[np.cos(angle), np.sin(angle)] * n[:, None]

    def at(p: np.ndarray) -> np.ndarray:
        q = np.clip(np.rint(p).astype(int), 0, [w - 1, h - 1])
        return dist[q[:, 1], q[:, 0]]

    return {"residual": n[keep], "d_gt": at(gt)[keep], "d_match": at(pixels)[keep], "d_null": at(turned)[keep]}


def structure_summary(files: list[Path], frames: ReferenceFrames, image_size: tuple[int, int], px: float,
                      seed: int = 0) -> dict[str, Any]:
    """Per scene: are wrong matches pulled towards geometric structure?  Of the matches wrong by px to
    :data:`STRUCTURE_WRONG_PX` (near misses), the share whose matched pixel is nearer structure than their GT pixel,
    beside the same residuals turned at random; and the share right (< px) by the GT pixel's distance to structure
    (:data:`STRUCTURE_BINS_PX`). Distances in pixels at the model's ``image_size`` (H, W)."""
    rng = np.random.default_rng(seed)
    acc: dict[str, list[dict[str, np.ndarray]]] = {}
    for f in files:
        d = np.load(f)
        if not len(d["corr_points"]):
            continue
        name = str(d["scene"])
        dist = structure_distance(frames.surface(name, str(d["image_id"])), *image_size)
        acc.setdefault(name, []).append(structure_pull(dist, d["corr_pixels"], residuals(d), rng))

    def share(x: np.ndarray) -> float:
        return float(x.mean()) if x.size else float("nan")

    def median(x: np.ndarray) -> float:
        return float(np.median(x)) if x.size else float("nan")

    out = {}
    for name, parts in sorted(acc.items()):
        v = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        near = (v["residual"] >= px) & (v["residual"] < STRUCTURE_WRONG_PX)
        bins = []
        for lo, hi in zip(STRUCTURE_BINS_PX, (*STRUCTURE_BINS_PX[1:], np.inf)):
            m = (v["d_gt"] >= lo) & (v["d_gt"] < hi)
            bins.append({"from_px": lo, "to_px": hi, "share": float(m.mean()),
                         "right": share(v["residual"][m] < px)})
        out[name] = {"matches": int(len(near)), "near_misses": int(near.sum()),
                     "nearer_structure": share(v["d_match"][near] < v["d_gt"][near]),
                     "nearer_structure_null": share(v["d_null"][near] < v["d_gt"][near]),
                     "median_distance_gt_px": median(v["d_gt"][near]),
                     "median_distance_match_px": median(v["d_match"][near]),
                     "bins": bins}
    return out


def oracle_summary(files: list[Path], settings: dict[str, Any]) -> dict[str, Any]:
    """RR (mean over pairs and the eval's seeds) of PnP on all matches vs on the 5-cm inliers only."""
    protocol = eval_protocol(settings)
    # the evaluator's own scaling (with its floor), at the width the evaluation ran at
    threshold = scaled_radius(protocol["reprojection_error_px"], protocol["scale"])
    rr: dict[str, list[float]] = {"all": [], "inliers_only": []}
    for f in files:
        d = np.load(f)
        if "cloud_mean" not in d.files:
            raise SystemExit(f"error: {f}: no cloud moments (evaluate again with this fsi2p version for --oracle)")
        keep = {"all": np.ones(len(d["corr_points"]), bool), "inliers_only": protocol_inliers(d)}
        for name, mask in keep.items():
            ok, _ = pair_successes(d, mask, protocol["backend"], threshold, protocol)
            rr[name].append(float(np.mean(ok)))
    return {"backend": protocol["backend"], "threshold_px": threshold, "seeds": protocol["seeds"],
            "rr_all": float(np.mean(rr["all"])), "rr_inliers_only": float(np.mean(rr["inliers_only"]))}


def summarise(rows: list[dict[str, Any]], min_right: int) -> dict[str, Any]:
    many = [r for r in rows if r["right"] >= min_right]
    frac = [r["inliers_right"] / r["inliers"] for r in many if r["inliers"]]
    return {
        "pairs": len(rows),
        "median_matches": statistics.median(r["matches"] for r in rows) if rows else 0,
        "median_right": statistics.median(r["right"] for r in rows) if rows else 0,
        "mean_right_fraction": float(np.mean([r["right"] / max(r["matches"], 1) for r in rows])) if rows else 0.0,
        "pairs_with_many_right": len(many),
        "registered": sum(r["success"] for r in rows),
        "registered_among_many_right": sum(r["success"] for r in many),
        "inliers_right_fraction_among_many_right": float(np.mean(frac)) if frac else float("nan"),
        # failed pairs whose (wrong) estimate explains more matches within px than the GT pose: the matches' errors
        # are systematic, so a better RANSAC search would not help
        "failed_many_right_estimate_explains_more": sum(not r["success"] and r["support_estimate"] > r["right"]
                                                        for r in many),
        "max_right": max((r["right"] for r in rows), default=0),
    }


def analyse(eval_dir: Path, px: float, min_right: int, raw: Path | None = None, oracle: bool = False
            ) -> dict[str, Any]:
    files = sorted((eval_dir / "pairs").glob("*/*.npz"))
    if not files:
        raise SystemExit(f"error: {eval_dir}: no pairs/<scene>/*.npz (run fsi2p eval --out {eval_dir} first)")
    rows = [pair_row(f, px) for f in files]
    out = {"eval": str(eval_dir), "summary": summarise(rows, min_right), "residuals": residual_summary(files),
           "distortion": distortion_summary(files), "pairs": rows}
    settings = json.loads((eval_dir / "metrics.json").read_text())["settings"] if raw or oracle else {}
    if oracle:
        out["oracle"] = oracle_summary(files, settings)
    if raw is not None:
        frames = ReferenceFrames(raw, Path(settings["data"]["root"]))
        height, width = (int(x) for x in settings["data"]["image_size"])
        out["families"] = family_summary(files, frames, width)
        out["structure"] = structure_summary(files, frames, (height, width), px)
    return out


def markdown(results: list[dict[str, Any]], px: float, min_right: int, command: str) -> str:
    lines = ["# Match quality", "", f"`{command}`", "",
             f"'right' = the GT projection of the matched point is within {px:g} px of the matched pixel; "
             f"'many right' = at least {min_right} right matches in a pair.", "",
             "| eval | pairs | median matches | median right | mean right fraction | pairs with many right | "
             "registered (of them) | right share of RANSAC inliers (many-right pairs) | failed many-right pairs "
             "whose estimate explains more matches than the GT pose | max right |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        s = r["summary"]
        lines.append(f"| {r['eval']} | {s['pairs']} | {s['median_matches']:g} | {s['median_right']:g} | "
                     f"{s['mean_right_fraction']:.3f} | {s['pairs_with_many_right']} | {s['registered']} "
                     f"({s['registered_among_many_right']}) | {s['inliers_right_fraction_among_many_right']:.2f} | "
                     f"{s['failed_many_right_estimate_explains_more']} | {s['max_right']} |")
    lines += ["", "Reprojection residuals of all matches (matched pixel minus the GT projection of the matched point) "
              "and the 5-cm inlier ratio of the best-scored matches; a match the GT pose puts behind the camera counts "
              "as over every radius and is left out of the offsets:", "",
              "| eval | matches | behind camera | median px | " + " | ".join(f"< {t:g} px" for t in RESIDUAL_PX)
              + " | mean offset (u, v) px | median offset (u, v) px | "
              + " | ".join(f"IR top {f:.0%}" for f in TOP_FRACTIONS) + " | IR all |",
              "|---" * (7 + len(RESIDUAL_PX) + len(TOP_FRACTIONS)) + "|"]
    for r in results:
        q = r["residuals"]
        if not q["matches"]:
            continue
        offsets = "({:+.2f}, {:+.2f}) | ({:+.2f}, {:+.2f})".format(*q["mean_offset_uv"], *q["median_offset_uv"])
        lines.append(f"| {r['eval']} | {q['matches']} | {q['behind_camera']} | {q['median_px']:.2f} | "
                     + " | ".join(f"{q['share_under_px'][f'{t:g}']:.3f}" for t in RESIDUAL_PX) + f" | {offsets} | "
                     + " | ".join(f"{q['ir_of_top_by_score'][f'{f:g}']:.3f}" for f in (*TOP_FRACTIONS, 1.0)) + " |")
    lines += ["", f"Per scene, the median over pairs (with >= {AFFINE_MIN} matches within {AFFINE_PX:g} px) of the "
              "least-squares affine map from the GT projections to the matched pixels, about the principal point "
              "(J = d(u, v) / d(u_gt, v_gt); the identity for unbiased matches, dv/dv_gt < 1: squeezed towards the "
              "principal row):", "",
              "| eval | scene | pairs | du/du_gt | du/dv_gt | dv/du_gt | dv/dv_gt | shift (u, v) px | "
              "median residual px | after the affine |", "|---" * 10 + "|"]
    for r in results:
        for scene, q in r.get("distortion", {}).items():
            (a, b), (c, e) = q["J"]
            lines.append(f"| {r['eval']} | {scene} | {q['pairs']} | {a:.3f} | {b:+.3f} | {c:+.3f} | {e:.3f} | "
                         "({:+.2f}, {:+.2f}) | ".format(*q["shift"])
                         + f"{q['median_px']:.2f} | {q['median_px_after']:.2f} |")
    orc = [r for r in results if "oracle" in r]
    if orc:
        lines += ["", "RR (mean over pairs and the evaluation's RANSAC seeds, its own PnP settings) on all matches and "
                  "on the matches within the protocol's 5 cm only (`--oracle`):", "",
                  "| eval | PnP | threshold px | RR all matches (%) | RR 5-cm inliers only (%) |", "|---|---|---|---|---|"]
        for r in orc:
            o = r["oracle"]
            lines.append(f"| {r['eval']} | {o['backend']} ×{len(o['seeds'])} | {o['threshold_px']:.2f} | "
                         f"{o['rr_all'] * 100:.1f} | {o['rr_inliers_only'] * 100:.1f} |")
    fam = [r for r in results if "families" in r]
    if fam:
        lines += ["", "By texture family of the surface under the matched pixel (synthetic scenes, `--raw`):", "",
                  "| eval | family | share of matches | share of image | IR (5 cm) |", "|---|---|---|---|---|"]
        for r in fam:
            for k, v in r["families"].items():
                lines.append(f"| {r['eval']} | {k} | {v['share_of_matches']:.3f} | {v['share_of_image']:.3f} | "
                             f"{v['ir']:.3f} |")
    st = [r for r in results if "structure" in r]
    if st:
        edges = STRUCTURE_BINS_PX
        heads = [f"{a:g}-{b:g}" for a, b in zip(edges, edges[1:])] + [f">= {edges[-1]:g}"]
        lines += ["", f"Pull towards geometric structure (`--raw`): distance in pixels from a match's GT pixel to the "
                  f"nearest edge between surfaces (objects, room faces) of the re-rendered view. Of the near misses "
                  f"(wrong by {px:g} to {STRUCTURE_WRONG_PX:g} px), the share whose matched pixel is nearer structure "
                  "than their GT pixel, beside the same residuals turned at random; then per distance bin of the GT "
                  f"pixel: the share of matches there and the share of them right (< {px:g} px):", "",
                  "| eval | scene | near misses | nearer structure | same errors turned at random | median distance "
                  "GT / matched px | " + " | ".join(f"{h} px: share, right" for h in heads) + " |",
                  "|---" * (6 + len(heads)) + "|"]
        for r in st:
            for scene, q in r["structure"].items():
                lines.append(f"| {r['eval']} | {scene} | {q['near_misses']} | {q['nearer_structure']:.3f} | "
                             f"{q['nearer_structure_null']:.3f} | {q['median_distance_gt_px']:.1f} / "
                             f"{q['median_distance_match_px']:.1f} | "
                             + " | ".join(f"{b['share']:.3f}, {b['right']:.3f}" for b in q["bins"]) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--evals", type=Path, nargs="+", required=True, help="fsi2p eval output folders")
    ap.add_argument("--px", type=float, default=8.0, help="pixel radius of a 'right' match (default 8)")
    ap.add_argument("--min-right", type=int, default=20, help="right matches that make a pair 'many right'")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "match-quality")
    ap.add_argument("--per-pair", action="store_true", help="also write every pair's counts into the JSON")
    ap.add_argument("--raw", type=Path, default=None,
                    help="synthetic raw folder the evaluated data was prepared from: adds the per-texture-family and "
                         "the structure-pull tables")
    ap.add_argument("--oracle", action="store_true",
                    help="also PnP on the 5-cm inliers only (needs evaluations written with the cloud moments)")
    args = ap.parse_args(argv)
    results = [analyse(e, args.px, args.min_right, args.raw, args.oracle) for e in args.evals]
    if not args.per_pair:
        results = [{k: v for k, v in r.items() if k != "pairs"} for r in results]
    command = "python benchmarks/match_quality.py " + " ".join(sys.argv[1:] if argv is None else argv)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps({"command": command, "px": args.px,
                                                         "min_right": args.min_right, "results": results}, indent=1))
    text = markdown(results, args.px, args.min_right, command)
    args.out.with_suffix(".md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""fsi2p eval and the shared inference path, with a stand-in model on a toy synth -> prepare dataset.

The stand-in returns correspondences built from the batch's ground truth (or random outliers), so the expected
metrics are known: GT-like matches register every pair (RR = 1, RRE/RTE ~ 0), outliers register none.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from fsi2p import cli
from fsi2p.config import apply_overrides, load_config
from fsi2p.data.collate import CollateConfig, Collator
from fsi2p.data.dataset import PairDataset
from fsi2p.engine import checkpoint as ckpt
from fsi2p.cli.eval import main
from fsi2p.engine.diagnostics import camera_points_at, camera_points_at_ref, coarse_precision, median_valid_depth
from fsi2p.config import EvalConfig
from fsi2p.engine.inference import infer, select_correspondences, solve_correspondences
from fsi2p.errors import FsI2PError
from fsi2p.geometry.metrics import rmse_from_moments
from fsi2p.geometry.pnp import PNP_BACKENDS
from fsi2p.records import Correspondences

LIMITS = [24, 24, 24, 24]
MAX_POINTS = 3000


# --------------------------------------------------------------------------------------------------------------------
# Stand-in model


class StandIn(nn.Module):
    """Mimics the model's eval outputs from the batch.

    mode "gt": the dataset's GT matches (integer pixels, their cloud points given as corr_point_indices), score 1.
    mode "exact": the GT points with their exact projections under batch.transform (float pixels).
    mode "outliers": random pixels paired with random cloud points (global torch RNG), random scores.
    mode "mixed": 3x as many outliers (score 0) BEFORE the GT matches (score 1), for top-k selection.
    """

    def __init__(self, mode: str = "gt") -> None:
        super().__init__()
        self.mode = mode
        self.scale = nn.Parameter(torch.ones(()))  # something for the checkpoint to hold

    def _outliers(self, batch, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        h, w = batch.image_size
        pixels = torch.rand(n, 2) * torch.tensor([w - 1.0, h - 1.0])
        points = batch.points[0][torch.randint(len(batch.points[0]), (n,))]
        return pixels, points

    def forward(self, batch) -> dict[str, torch.Tensor]:
        idx = batch.corr_indices
        points = batch.points[0][idx] * self.scale
        pixels = batch.corr_pixels.float()
        if self.mode == "exact":
            T, K = batch.transform.double(), batch.K.double()
            cam = points.double() @ T[:3, :3].T + T[:3, 3]
            uv = (cam / cam[:, 2:3]) @ K.T
            pixels = uv[:, :2].float()
        scores = torch.ones(len(idx))
        if self.mode == "outliers":
            pixels, points = self._outliers(batch, 200)
            scores = torch.rand(200)
        elif self.mode == "mixed":
            op, oq = self._outliers(batch, 3 * len(idx))
            pixels, points = torch.cat([op, pixels]), torch.cat([oq, points])
            scores = torch.cat([torch.zeros(len(op)), scores])
        out = {"corr_pixels": pixels, "corr_scores": scores,
               "coarse_img_idx": torch.tensor([0, 1, 2]), "coarse_pcd_idx": torch.tensor([5, 6, 7]),
               "gt_coarse_img_idx": torch.tensor([0, 2, 9]), "gt_coarse_pcd_idx": torch.tensor([5, 1, 7])}
        if self.mode == "gt":
            out["corr_point_indices"] = idx  # the real model's form: indices into batch.points[0]
        else:
            out["corr_points"] = points
        return out


class StandInWithGTMethod(StandIn):
    """GT patch matches from a ``ground_truth_patches(batch, outputs)`` method (as the real model), not outputs."""

    def forward(self, batch) -> dict[str, torch.Tensor]:
        out = super().forward(batch)
        del out["gt_coarse_img_idx"], out["gt_coarse_pcd_idx"]
        return out

    def ground_truth_patches(self, batch, out):
        assert "coarse_img_idx" in out and torch.is_tensor(out["coarse_img_idx"])  # raw outputs, on the device
        return torch.tensor([0, 1]), torch.tensor([5, 6]), torch.ones(2), torch.ones(2)


def builder(mode: str, gt_method: bool = False):
    return lambda model_cfg: (StandInWithGTMethod if gt_method else StandIn)(mode)


# --------------------------------------------------------------------------------------------------------------------
# Fixtures: toy dataset (2 test scenes x 8 pairs, 64x48) and checkpoints


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> dict[str, Path]:
    from fsi2p.data import synth
    from fsi2p.data.prepare import prepare

    root = tmp_path_factory.mktemp("eval")
    synth.generate(root / "raw", fmt="7scenes", scenes=3, frames=16, seed=11, height=48, width=64, progress=False,
                   splits={"train": [0], "test": [1, 2]})
    prepare("7scenes", root / "raw", root / "data", frames_per_fragment=4, verbose=False)
    cfg = apply_overrides(load_config("base"), [f"data.neighbor_limits={LIMITS}", "data.num_workers=0",
                                                f"data.test_max_points={MAX_POINTS}", "name=toy",
                                                "data.pixel_reference_width=null"])  # 64-px toys: radii as given
    ck = root / "run" / "checkpoints" / "last"
    ckpt.save_weights(ck / ckpt.MODEL_FILE, StandIn(), cfg, extra={"fsi2p.step": "7"})
    no_limits = apply_overrides(cfg, ["data.neighbor_limits=null"])
    ckpt.save_weights(root / "nolimits" / ckpt.MODEL_FILE, StandIn(), no_limits)
    corrupt = root / "corrupt" / ckpt.MODEL_FILE
    corrupt.parent.mkdir()
    corrupt.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}" + bytes(64))
    return {"root": root, "data": root / "data", "run": root / "run", "ckpt": ck, "nolimits": root / "nolimits",
            "corrupt": corrupt}


def run_eval(toy, out: Path, mode: str, *extra: str, gt_method: bool = False) -> dict:
    argv = ["--checkpoint", str(toy["run"]), "--data", str(toy["data"]), "--out", str(out), *extra]
    assert main(argv, model_builder=builder(mode, gt_method)) == 0
    return json.loads((out / "metrics.json").read_text())


def strip_timings(payload: dict) -> dict:
    payload = json.loads(json.dumps(payload))
    del payload["summary"]["timings"]
    return payload


def test_dataset_pairs(toy) -> None:
    ds = PairDataset(toy["data"], "test", max_points=MAX_POINTS)
    assert len(ds) == 16 and sorted({ds[i].scene for i in (0, 15)}) == ["synth_01", "synth_02"]


# --------------------------------------------------------------------------------------------------------------------
# Helpers


def test_camera_points_at_matches_reference() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.3, 8.0, (12, 16)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    depth[0, 0] = np.nan
    K = np.array([[20.0, 0, 7.5], [0, 21.0, 5.5], [0, 0, 1]])
    pixels = rng.uniform(-2.0, 17.0, (500, 2))
    pixels[:5] = [[0.0, 0.0], [np.nan, 3.0], [15.49, 11.49], [15.5, 3.0], [2.5, 2.5]]
    for limit in (None, 6.0):
        fast = camera_points_at(pixels, depth, K, limit)
        ref = camera_points_at_ref(pixels, depth, K, limit)
        np.testing.assert_allclose(fast, ref, rtol=1e-12, atol=1e-12)
    fast = camera_points_at(pixels, depth, K, 6.0)
    assert np.all(fast[:2] == 0) and np.all(fast[3] == 0)  # NaN depth, NaN pixel, rounds to u = 16 (outside)
    assert fast[2, 2] == pytest.approx(float(depth[11, 15])) or depth[11, 15] == 0 or depth[11, 15] > 6
    assert 0.1 < np.mean(fast[:, 2] > 0) < 0.7  # some valid, many outside / empty / beyond the limit
    assert median_valid_depth(depth, 6.0) == pytest.approx(np.median(depth[(depth > 0) & (depth <= 6)]))
    assert math.isnan(median_valid_depth(np.zeros((3, 3))))


def test_select_correspondences_topk_and_errors() -> None:
    out = {"corr_pixels": np.arange(10, dtype=np.float32).reshape(5, 2), "corr_points": np.ones((5, 3)),
           "corr_scores": np.array([0.1, 0.9, 0.5, 0.9, 0.2])}
    all_ = select_correspondences(out)
    np.testing.assert_array_equal(all_.scores, out["corr_scores"])  # None keeps the model's order
    top = select_correspondences(out, 3)
    np.testing.assert_array_equal(top.scores, [0.9, 0.9, 0.5])
    np.testing.assert_array_equal(top.pixels[:, 0], [2, 6, 4])  # stable among ties
    with pytest.raises(FsI2PError, match="corr_points"):
        select_correspondences({"corr_pixels": out["corr_pixels"], "corr_scores": out["corr_scores"]})
    with pytest.raises(FsI2PError, match="disagree"):
        select_correspondences({**out, "corr_scores": np.ones(4)})
    with pytest.raises(FsI2PError, match=">= 1"):
        select_correspondences(out, 0)
    cloud = np.arange(30, dtype=np.float32).reshape(10, 3)
    by_index = {**out, "corr_point_indices": np.array([9, 0, 3, 3, 1])}
    del by_index["corr_points"]
    np.testing.assert_array_equal(select_correspondences(by_index, cloud=cloud).points, cloud[[9, 0, 3, 3, 1]])
    np.testing.assert_array_equal(select_correspondences(by_index, 2, cloud=cloud).points, cloud[[0, 3]])
    with pytest.raises(FsI2PError, match="with the cloud"):
        select_correspondences(by_index)
    with pytest.raises(FsI2PError, match="out of range"):
        select_correspondences(by_index, cloud=cloud[:5])
    assert coarse_precision({"coarse_img_idx": [0, 1, 2], "coarse_pcd_idx": [5, 6, 7],
                             "gt_coarse_img_idx": [0, 2, 9], "gt_coarse_pcd_idx": [5, 7, 7]}) == pytest.approx(2 / 3)
    assert coarse_precision({"coarse_img_idx": [0], "coarse_pcd_idx": [5]}) is None


@pytest.mark.parametrize("backend", PNP_BACKENDS)
def test_solve_correspondences_seeds_and_inlier_order(backend) -> None:
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    points = rng.uniform(-1, 1, (300, 3)) + [0, 0, 4]
    uv = (points / points[:, 2:]) @ K.T
    pixels = uv[:, :2].copy()
    outlier = rng.random(300) < 0.5
    pixels[outlier] = rng.uniform(0, 320, (int(outlier.sum()), 2))
    pixels[7] = np.nan  # dropped before PnP, never an inlier
    corr = Correspondences(pixels=pixels, points=points, scores=np.ones(300))
    reg = solve_correspondences(corr, K, pnp_backend=backend, seed=0)
    assert reg.inliers.shape == (300,) and not reg.inliers[7]
    np.testing.assert_array_equal(reg.inliers & ~outlier, reg.inliers)  # inliers index the caller's order
    assert reg.num_inliers >= 0.95 * (~outlier).sum() - 1
    # with 97 % outliers and few iterations, RANSAC's result depends on the seed, and only on the seed
    hard = Correspondences(pixels=rng.uniform(0, 320, (300, 2)), points=points, scores=np.ones(300))
    hard.pixels[:9] = uv[:9, :2]
    runs = [solve_correspondences(hard, K, pnp_backend=backend, seed=s, iterations=50).transform for s in range(4)]
    again = solve_correspondences(hard, K, pnp_backend=backend, seed=2, iterations=50).transform
    np.testing.assert_array_equal(runs[2], again)
    assert len({r.tobytes() for r in runs}) > 1


def test_find_weights_accepts_file_folder_and_run(toy) -> None:
    from fsi2p.engine.checkpoint import find_weights

    target = toy["ckpt"] / ckpt.MODEL_FILE
    assert find_weights(target) == target
    assert find_weights(toy["ckpt"]) == target
    assert find_weights(toy["run"]) == target
    with pytest.raises(FsI2PError, match="not a checkpoint"):
        find_weights(toy["data"])


def test_infer_exact_correspondences(toy) -> None:
    ds = PairDataset(toy["data"], "test", max_points=MAX_POINTS)
    pair = ds[3]
    batch = Collator(CollateConfig(neighbor_limits=LIMITS))([pair])
    out = infer(StandIn("exact"), batch, EvalConfig())
    corr, reg = out.corr, out.registration
    assert len(corr) == len(pair.corr_indices) and reg.success and reg.num_inliers == len(corr)
    R_err = np.degrees(np.arccos(np.clip((np.trace(reg.transform[:3, :3].T @ pair.transform[:3, :3]) - 1) / 2, -1, 1)))
    assert R_err < 0.05 and np.linalg.norm(reg.transform[:3, 3] - pair.transform[:3, 3]) < 1e-3
    assert set(reg.timings) == {"model", "pnp", "total"} and reg.timings["total"] >= reg.timings["pnp"]
    # top-k of "mixed": the GT matches outscore the outliers put before them
    out_k = infer(StandIn("mixed"), batch, EvalConfig(num_correspondences=100, pnp_backend="poselib"))
    corr_k, reg_k = out_k.corr, out_k.registration
    assert len(corr_k) == 100 and np.all(corr_k.scores == 1.0) and reg_k.num_inliers >= 95


# --------------------------------------------------------------------------------------------------------------------
# The evaluator


def test_eval_gt_correspondences_register_every_pair(toy, tmp_path) -> None:
    out = tmp_path / "gt"
    payload = run_eval(toy, out, "gt", "--repeats", "2", "--seed", "3")
    s = payload["summary"]
    assert s["scene_order"] == ["synth_01", "synth_02"] and s["mean"]["num_pairs"] == 16
    for name in ("synth_01", "synth_02"):
        sc = s["scenes"][name]
        assert sc["rr"] == 1.0 and sc["ir"] == 1.0 and sc["fmr"] == 1.0  # GT matches lie within 3.75 cm
        assert sc["rre_mean"] < 1.5 and sc["rte_mean"] < 0.05
    assert s["repeats"]["seeds"] == [3, 4] and s["repeats"]["mean"]["rr_mean"] == 1.0
    assert s["repeats"]["mean"]["rr_std"] == 0.0
    assert s["coarse_pir"]["mean"] == pytest.approx(1 / 3)
    # Mdpt: the median over a scene's pairs of each depth map's median valid depth
    ds = PairDataset(toy["data"], "test", max_points=MAX_POINTS)
    per_pair = [median_valid_depth(ds[i].depth, 6.0) for i in range(len(ds)) if ds[i].scene == "synth_02"]
    assert s["scenes"]["synth_02"]["mdpt"] == pytest.approx(float(np.median(per_pair)))

    st = payload["settings"]
    assert st["pnp"] == {"backend": "opencv", "max_iterations": 50000, "reprojection_error_px": 8.0,
                         "confidence": 0.99, "seed": 3}
    assert st["checkpoint"] == str(toy["run"]) and st["config"] == "toy" and st["split"] == "test"
    assert st["repeats"] == 2 and st["checkpoint_step"] == "7" and st["data"]["neighbor_limits"] == LIMITS
    md = (out / "metrics.md").read_text()
    for text in ("| Mdpt (m) |", "| RR (%) | 100.0 | 100.0 | 100.0 |", "synth_01", "## PnP repeats", "PIR (%)",
                 "checkpoint"):
        assert text in md

    assert len(s["pairs"]) == 16
    rec = s["pairs"][1]
    with np.load(out / rec["file"]) as z:
        assert rec["file"] == "pairs/synth_01/01-000_01-001.npz"
        assert set(z.files) >= {"corr_pixels", "corr_points", "corr_scores", "inliers", "T_est", "T_gt", "K",
                                "metrics", "T_est_repeats", "coarse_img_idx"}
        pair = ds[1]
        np.testing.assert_allclose(z["T_gt"], pair.transform)
        np.testing.assert_allclose(z["K"], pair.K)
        assert z["corr_pixels"].shape == (len(pair.corr_indices), 2) and z["inliers"].dtype == bool
        assert z["T_est_repeats"].shape == (2, 4, 4)
        assert json.loads(str(z["metrics"]))["rr"] == 1.0
        # the RMSE cloud's moments score the stored estimate exactly as the report did
        m = json.loads(str(z["metrics"]))
        assert rmse_from_moments(z["T_est"], z["T_gt"], z["cloud_mean"], z["cloud_second_moment"]) == \
            pytest.approx(m["rmse"], rel=1e-6, abs=1e-9)
    assert not list(tmp_path.glob(".*"))  # no staging folder left behind


def test_eval_exact_correspondences_zero_error_and_filters(toy, tmp_path) -> None:
    payload = run_eval(toy, tmp_path / "exact", "exact", "data.overlap_threshold=0.95", "--pnp", "poselib",
                       gt_method=True)
    s = payload["summary"]
    assert s["coarse_pir"]["mean"] == pytest.approx(2 / 3)  # GT patches from model.ground_truth_patches
    kept = [e for e in PairDataset(toy["data"], "test").entries if e["overlap"] >= 0.95]
    assert s["mean"]["num_pairs"] == len(kept) == 12  # the overlap filter of the config (overridden) applies
    assert s["mean"]["rr"] == 1.0 and s["mean"]["rre_mean"] < 0.01 and s["mean"]["rte_mean"] < 1e-4
    assert payload["settings"]["pnp"]["backend"] == "poselib"


def test_eval_outliers_register_nothing_and_topk_recovers(toy, tmp_path) -> None:
    s = run_eval(toy, tmp_path / "out", "outliers", "--max-pairs", "4", "eval.pnp_iterations=300")["summary"]
    assert s["mean"]["num_pairs"] == 4 and s["mean"]["rr"] == 0.0 and s["mean"]["ir"] < 0.05
    assert s["mean"]["fmr"] == 0.0 and s["mean"]["rre_mean"] is None  # no success: NaN, written as null
    # 75 % outliers scored 0 before the GT matches: the top-200 are all GT, so everything registers again
    s = run_eval(toy, tmp_path / "topk", "mixed", "--max-pairs", "4", "eval.num_correspondences=200")["summary"]
    assert s["mean"]["rr"] == 1.0 and s["mean"]["ir"] == 1.0 and s["mean"]["num_corr"] == 200


def test_eval_is_deterministic_and_replaces_old_results(toy, tmp_path) -> None:
    args = ("--max-pairs", "3", "--repeats", "2", "eval.pnp_iterations=200")
    a = run_eval(toy, tmp_path / "a", "outliers", *args)
    out = tmp_path / "b"
    (out / "pairs" / "stale").mkdir(parents=True)
    (out / "notes.txt").write_text("mine")
    b = run_eval(toy, out, "outliers", *args)
    assert strip_timings(a) == strip_timings(b)
    assert (out / "notes.txt").read_text() == "mine" and not (out / "pairs" / "stale").exists()
    for rec in a["summary"]["pairs"]:
        with np.load(tmp_path / "a" / rec["file"]) as za, np.load(out / rec["file"]) as zb:
            np.testing.assert_array_equal(za["corr_pixels"], zb["corr_pixels"])  # model RNG seeded per pair
            np.testing.assert_array_equal(za["T_est_repeats"], zb["T_est_repeats"])
            assert not np.array_equal(za["T_est_repeats"][0], za["T_est_repeats"][1])  # seeds S, S+1 differ
    c = run_eval(toy, tmp_path / "c", "outliers", *args[:-1], "--seed", "1", "eval.pnp_iterations=200")
    with np.load(tmp_path / "a" / a["summary"]["pairs"][0]["file"]) as za, \
            np.load(tmp_path / "c" / c["summary"]["pairs"][0]["file"]) as zc:
        np.testing.assert_array_equal(za["T_est_repeats"][1], zc["T_est_repeats"][0])  # seed 1 in both


MESSAGES = {"missing_checkpoint": "checkpoint not found", "corrupt": "not a safetensors file",
            "unknown_split": "no tset.pkl", "unknown_pnp": "--pnp 'magsac'", "missing_data": "dataset folder not found",
            "model_override": "only eval.*, data.*, model.matching.* and model.patches.stride",
            "frozen_override": "fixed by the checkpoint",
            "no_limits": "no data.neighbor_limits", "bad_repeats": "--repeats must be >= 1",
            "out_is_file": "is not a folder"}


@pytest.mark.parametrize("case", ["missing_checkpoint", "corrupt", "unknown_split", "unknown_pnp", "missing_data",
                                  "model_override", "frozen_override", "no_limits", "bad_repeats", "out_is_file"])
def test_cli_bad_inputs_exit_2_with_one_line(toy, tmp_path, capsys, case) -> None:
    out = tmp_path / "out"
    checkpoint, data, extra = str(toy["run"]), str(toy["data"]), []
    if case == "missing_checkpoint":
        checkpoint = str(tmp_path / "nope")
    elif case == "corrupt":
        checkpoint = str(toy["corrupt"])
    elif case == "unknown_split":
        extra = ["--split", "tset"]
    elif case == "unknown_pnp":
        extra = ["--pnp", "magsac"]
    elif case == "missing_data":
        data = str(tmp_path / "nodata")
    elif case == "model_override":
        extra = ["model.transformer.d_model=64"]
    elif case == "frozen_override":
        extra = ["data.neighbor_limits=[9,9,9,9]"]
    elif case == "no_limits":
        checkpoint = str(toy["nolimits"])
    elif case == "bad_repeats":
        extra = ["--repeats", "0"]
    elif case == "out_is_file":
        out.write_text("x")
    capsys.readouterr()
    code = cli.main(["eval", "--checkpoint", checkpoint, "--data", data, "--out", str(out), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert MESSAGES[case] in err[0], err[0]
    if case == "out_is_file":
        assert out.read_text() == "x"
    else:
        assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_matching_overrides_reach_the_model_and_nothing_else_does(toy, tmp_path) -> None:
    seen = []

    def capture(model_cfg):
        seen.append(model_cfg)
        return StandIn("gt")

    argv = ["--checkpoint", str(toy["run"]), "--data", str(toy["data"]), "--out", str(tmp_path / "o"),
            "--max-pairs", "1", "model.matching.fine_topk=2", "model.matching.coarse_threshold=0.85"]
    assert main(argv, model_builder=capture) == 0
    assert (seen[0].matching.fine_topk, seen[0].matching.coarse_threshold) == (2, 0.85)
    assert seen[0].transformer == load_config("base").model.transformer  # the rest is the checkpoint's
    settings = json.loads((tmp_path / "o" / "metrics.json").read_text())["settings"]
    assert settings["matching"]["fine_topk"] == 2 and settings["matching"]["num_correspondences"] == 96
    argv[-2:] = ["model.patches.stride=1", "model.matching.fine_topk=1"]  # inference-only too, and reported
    assert main(argv, model_builder=capture) == 0
    assert seen[1].patches.stride == 1 and seen[1].patches.coarse_size == seen[0].patches.coarse_size
    settings = json.loads((tmp_path / "o" / "metrics.json").read_text())["settings"]
    assert settings["matching"]["patch_stride"] == 1


def test_failed_pnp_is_never_a_success_even_when_gt_is_identity(toy, tmp_path, monkeypatch) -> None:
    """A failed RANSAC returns the identity; pairs whose cloud is in that camera's own frame (GT = identity) must
    still count as failures, or a model that matches nothing would score RR > 0."""
    from fsi2p.engine import inference as ev
    from fsi2p.records import Registration

    def failed(corr, K, **kwargs):
        return Registration(np.eye(4), np.zeros(len(corr), dtype=bool), 0.0, success=False)

    monkeypatch.setattr(ev, "solve_correspondences", failed)
    s = run_eval(toy, tmp_path / "out", "gt", "--max-pairs", "8")["summary"]
    assert s["mean"]["rr"] == 0.0


def test_ransac_threshold_is_scaled_to_the_image_width(toy, tmp_path, monkeypatch) -> None:
    """eval.reprojection_error (8 px) is given at data.pixel_reference_width: at 640 px the 64-px toy images get
    0.8 px, floored at 1.5 px; without a reference width (the toy checkpoint) it is used as given."""
    from fsi2p.engine import inference as ev
    from fsi2p.geometry.camera import MIN_RADIUS_PX

    seen = []
    original = ev.solve_correspondences

    def spy(corr, K, **kwargs):
        seen.append(kwargs["reprojection_error"])
        return original(corr, K, **kwargs)

    monkeypatch.setattr(ev, "solve_correspondences", spy)
    run_eval(toy, tmp_path / "out", "gt", "--max-pairs", "2")
    assert len(seen) == 2 and all(r == 8.0 for r in seen)
    run_eval(toy, tmp_path / "scaled", "gt", "--max-pairs", "2", "data.pixel_reference_width=640")
    assert len(seen) == 4 and all(r == MIN_RADIUS_PX for r in seen[2:])

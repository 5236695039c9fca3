"""fsi2p eval's FS-I2P reports: the interaction-depth distribution per level and the image/point coarse-feature MMD.

Stand-ins extend :class:`test_evaluate.StandIn` (GT correspondences) with fixed ``level_depths`` and random coarse
features under masks, and remember what they returned, so the expected tables and MMD values are known exactly.
"""

from __future__ import annotations

import functools
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fsi2p.engine.diagnostics import (MMD_BANDWIDTHS, after_forward, coarse_feature_mmd, depth_statistics,
                                      subsample_rows, valid_coarse_features)
from fsi2p.engine.inference import run_model
from fsi2p.models.analysis import depth_distribution, mmd
from test_evaluate import StandIn, run_eval, toy  # noqa: F401 - toy is the shared dataset fixture

DIM = 8


class ReportStandIn(StandIn):
    """GT correspondences plus coarse features (10 image / 7 point patches; the masked-out rows are far away, so
    including them would change the MMD) and, unless ``depths`` is None, ``level_depths``.

    depths: a fixed (L,) list, or a function of the call number (pairs are evaluated in order).
    """

    def __init__(self, depths=None) -> None:
        super().__init__("gt")
        self.depths = depths
        self.calls = 0
        self.seen: list[tuple[torch.Tensor, torch.Tensor]] = []  # valid (image, point) features of each call

    def forward(self, batch) -> dict:
        out = super().forward(batch)
        img = F.normalize(torch.randn(10, DIM), dim=1)  # global RNG: seeded per pair by the evaluator
        pcd = F.normalize(torch.randn(7, DIM) + 0.5, dim=1)
        img_mask = torch.tensor([True] * 8 + [False] * 2)
        pcd_mask = torch.tensor([True] * 5 + [False] * 2)
        img[~img_mask] = 50.0
        pcd[~pcd_mask] = -50.0
        out.update(img_feats_c=img, pcd_feats_c=pcd, patches=SimpleNamespace(node_masks=img_mask),
                   pcd_node_masks=pcd_mask)
        if self.depths is not None:
            d = self.depths(self.calls) if callable(self.depths) else self.depths
            out["level_depths"] = torch.tensor(d, dtype=torch.long)
        self.seen.append((img[img_mask].clone(), pcd[pcd_mask].clone()))
        self.calls += 1
        return out


def eval_with(toy, out, model: ReportStandIn, *extra: str) -> tuple[dict, str]:  # noqa: F811
    argv = ["--checkpoint", str(toy["run"]), "--data", str(toy["data"]), "--out", str(out), *extra]
    from fsi2p.cli.eval import main

    assert main(argv, model_builder=lambda cfg: model) == 0
    return json.loads((out / "metrics.json").read_text()), (out / "metrics.md").read_text()


# --------------------------------------------------------------------------------------------------------------------
# Through fsi2p eval


def test_fixed_depths_give_100_percent_and_mmd_matches_analysis(toy, tmp_path) -> None:  # noqa: F811
    model = ReportStandIn(depths=[0, 2, 3])
    payload, md = eval_with(toy, tmp_path / "out", model)
    s = payload["summary"]
    d = s["depths"]
    assert d["num_pairs"] == 16 and d["l_max"] == 3 and [lv["level"] for lv in d["levels"]] == [1, 2, 3]
    assert [lv["counts"] for lv in d["levels"]] == [[16, 0, 0, 0], [0, 0, 16, 0], [0, 0, 0, 16]]
    assert [lv["percent"] for lv in d["levels"]] == [[100.0, 0, 0, 0], [0, 0, 100.0, 0], [0, 0, 0, 100.0]]
    assert [lv["mean"] for lv in d["levels"]] == [0.0, 2.0, 3.0]
    assert all(rec["level_depths"] == [0, 2, 3] for rec in s["pairs"])
    with np.load(tmp_path / "out" / s["pairs"][0]["file"]) as z:
        np.testing.assert_array_equal(z["level_depths"], [0, 2, 3])

    # MMD: each pair's value is analysis.mmd on exactly the valid features the model returned (<= 512: no subsample)
    assert len(model.seen) == 16
    expected = [float(mmd(x, y, bandwidths=MMD_BANDWIDTHS)) for x, y in model.seen]
    assert [rec["mmd"] for rec in s["pairs"]] == pytest.approx(expected, rel=1e-12)
    m = s["mmd"]
    assert m["mean"] == pytest.approx(np.mean(expected), rel=1e-12)
    assert m["median"] == pytest.approx(np.median(expected), rel=1e-12)
    assert (m["kernel"], m["bandwidths"], m["num_pairs"], m["num_missing"]) == ("rbf", [0.5, 1.0, 2.0], 16, 0)
    assert 0.05 < m["mean"] < 2.0 and len(set(expected)) == 16  # a real gap, different per pair
    # the masked rows would have changed it (far beyond the 1e-12 above)
    x, y = model.seen[0]
    assert abs(float(mmd(torch.cat([x, torch.full((2, DIM), 50.0)]), y, bandwidths=MMD_BANDWIDTHS))
               - expected[0]) > 0.01

    assert "## Interaction depths" in md and "| level 1 (0.00) | 100.00 | 0.00 | 0.00 | 0.00 |" in md
    assert "| level 3 (3.00) | 0.00 | 0.00 | 0.00 | 100.00 |" in md
    assert f"mean {m['mean']:.4f}, median {m['median']:.4f} over 16 pair(s)" in md and "σ = 0.5, 1, 2" in md


def test_varying_depths_table_matches_depth_distribution(toy, tmp_path) -> None:  # noqa: F811
    model = ReportStandIn(depths=lambda k: [k % 4, k // 4, 1])  # pairs 0..5: level 1 0,1,2,3,0,1; level 2 0x4, 1x2
    s, md = eval_with(toy, tmp_path / "out", model, "--max-pairs", "6")
    d = s["summary"]["depths"]
    assert [lv["counts"] for lv in d["levels"]] == [[2, 2, 1, 1], [4, 2, 0, 0], [0, 6, 0, 0]]
    assert [lv["mean"] for lv in d["levels"]] == pytest.approx([7 / 6, 2 / 6, 1.0])
    assert d["levels"][0]["percent"] == pytest.approx([100 / 3, 100 / 3, 100 / 6, 100 / 6])
    table = depth_distribution([[k % 4, k // 4, 1] for k in range(6)], l_max=3)
    assert table.to_markdown() in md  # the markdown table is analysis's, rebuilt from metrics.json


def test_baseline_like_model_has_null_depths_but_an_mmd(toy, tmp_path) -> None:  # noqa: F811
    model = ReportStandIn(depths=None)
    payload, md = eval_with(toy, tmp_path / "base", model, "--max-pairs", "3")
    s = payload["summary"]
    assert "depths" in s and s["depths"] is None
    assert all("level_depths" not in rec for rec in s["pairs"])
    expected = [float(mmd(x, y, bandwidths=MMD_BANDWIDTHS)) for x, y in model.seen]
    assert s["mmd"]["mean"] == pytest.approx(np.mean(expected), rel=1e-12) and s["mmd"]["num_pairs"] == 3
    assert "No interaction" in md and "## Image-point feature gap (MMD)" in md
    # a model without coarse features at all: both null, the report still written
    plain = run_eval(toy, tmp_path / "plain", "gt", "--max-pairs", "2")["summary"]
    assert plain["depths"] is None and plain["mmd"] is None
    assert "No coarse features" in (tmp_path / "plain" / "metrics.md").read_text()


def test_reports_are_deterministic(toy, tmp_path) -> None:  # noqa: F811
    a, _ = eval_with(toy, tmp_path / "a", ReportStandIn([1, 1, 0]), "--max-pairs", "3")
    b, _ = eval_with(toy, tmp_path / "b", ReportStandIn([1, 1, 0]), "--max-pairs", "3")
    for key in ("depths", "mmd"):
        assert a["summary"][key] == b["summary"][key]


# --------------------------------------------------------------------------------------------------------------------
# Helpers


def test_subsampled_mmd_uses_the_seeded_draw() -> None:
    g = torch.Generator().manual_seed(1)
    img = F.normalize(torch.randn(40, DIM, generator=g), dim=1)
    pcd = F.normalize(torch.randn(30, DIM, generator=g) + 0.3, dim=1)
    mask = torch.rand(40, generator=g) > 0.3
    outputs = {"img_feats_c": img, "pcd_feats_c": pcd, "patches": SimpleNamespace(node_masks=mask)}
    vi, vp = valid_coarse_features(outputs)
    assert torch.equal(vi, img[mask]) and torch.equal(vp, pcd)  # no point mask: every point row
    # reference: the image draw, then the point draw, from one generator seeded with the pair's seed
    ref = torch.Generator().manual_seed(7)
    xi = vi[torch.randperm(len(vi), generator=ref)[:5]]
    xp = vp[torch.randperm(len(vp), generator=ref)[:5]]
    value = coarse_feature_mmd(outputs, 7, max_samples=5)
    assert value == pytest.approx(float(mmd(xi, xp, bandwidths=MMD_BANDWIDTHS)), rel=1e-12)
    assert coarse_feature_mmd(outputs, 7, max_samples=5) == value
    assert coarse_feature_mmd(outputs, 8, max_samples=5) != value
    assert coarse_feature_mmd(outputs, 7) == pytest.approx(float(mmd(vi, vp, bandwidths=MMD_BANDWIDTHS)), rel=1e-12)
    assert coarse_feature_mmd(outputs, 7, kernel="linear", bandwidths=None) == pytest.approx(
        float((vi.double().mean(0) - vp.double().mean(0)).norm()), rel=1e-9)
    # numpy inputs (CPU outputs) work too; small inputs are returned as they are
    assert coarse_feature_mmd({k: getattr(v, "numpy", lambda: v)() for k, v in outputs.items()}, 7) == \
        pytest.approx(coarse_feature_mmd(outputs, 7), rel=1e-12)
    assert subsample_rows(vi, 100, torch.Generator()) is vi
    # no features -> None; an empty side -> NaN (not counted); a mask of the wrong size is a bug, not silence
    assert coarse_feature_mmd({}, 0) is None
    assert math.isnan(coarse_feature_mmd({**outputs, "pcd_node_masks": torch.zeros(30, dtype=torch.bool)}, 0))
    with pytest.raises(ValueError, match="pcd_node_masks"):
        coarse_feature_mmd({**outputs, "pcd_node_masks": torch.ones(3, dtype=torch.bool)}, 0)


def test_depth_statistics_widens_to_the_largest_depth() -> None:
    def outcome(depths):  # depth_statistics reads only PairOutcome.level_depths
        return SimpleNamespace(level_depths=depths)

    assert depth_statistics([outcome(None)], 3) is None
    d = depth_statistics([outcome([5, 0]), outcome(None), outcome([1, 0])], 3)  # type: ignore[list-item]
    assert d["l_max"] == 5 and d["num_pairs"] == 2
    assert d["levels"][0]["counts"] == [0, 1, 0, 0, 0, 1] and d["levels"][1]["counts"] == [2, 0, 0, 0, 0, 0]


def test_real_fsi2p_model_outputs() -> None:
    """The real model's outputs (ImagePatches masks, per-level depths) go through the post-forward hook."""
    from fsi2p.models.model import build_model
    from toy import toy_batch, toy_named_config

    torch.manual_seed(0)
    model = build_model(toy_named_config("fsi2p-7scenes")).eval()
    batch = toy_batch()
    outputs, _ = run_model(model, batch, ("level_depths",), post=functools.partial(after_forward, model, 3))
    assert outputs["level_depths"].shape == (3,) and outputs["level_depths"].dtype == np.int64
    with torch.no_grad():
        raw = model(batch)
    img, pcd = valid_coarse_features(raw)
    assert 0 < len(img) < len(raw["img_feats_c"]) and len(pcd) == int(raw["pcd_node_masks"].sum())
    assert math.isfinite(outputs["coarse_mmd"]) and outputs["coarse_mmd"] == pytest.approx(
        coarse_feature_mmd(raw, 3), rel=1e-9)
    assert "gt_coarse_img_idx" in outputs  # the hook still gives the GT patches for the coarse PIR

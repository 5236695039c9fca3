"""The assembled baseline network at toy size: shapes, finite gradients, inference with/without depth, learning."""

import pytest
import torch

from fsi2p.models.matching import coarse_matching, coarse_matching_scores
from fsi2p.models.model import build_model
from toy import toy_batch, toy_model_config


@pytest.fixture(scope="module")
def batch():
    return toy_batch()


def test_forward_backward_finite_gradients(batch):
    torch.manual_seed(0)
    model = build_model(toy_model_config())
    out = model(batch)
    n_img = 12 * 16 + 6 * 8 + 3 * 4
    assert out["img_feats_c"].shape == (n_img, 32)
    assert out["similarity"].shape == (n_img, batch.points[-1].shape[0])
    assert out["img_feats_f"].shape == (96 * 128, 32)
    losses = model.compute_loss(batch, out)
    assert set(losses) >= {"loss", "coarse_loss", "fine_loss", "fine_recall"}
    assert losses["gt_patch_pairs"] > 50  # the toy view overlaps its cloud everywhere
    losses["loss"].backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name


def test_inference_without_depth_keeps_all_patches(batch):
    torch.manual_seed(0)
    model = build_model(toy_model_config()).eval()
    nodepth = toy_batch(with_depth=False)
    with torch.no_grad():
        out_d = model(batch)
        out_n = model(nodepth)
    assert bool(out_n["patches"].node_masks.all())
    assert not bool(out_d["patches"].node_masks.all())  # the toy's top rows see no surface
    for out in (out_d, out_n):
        assert out["corr_pixels"].shape[1] == 2 and out["corr_pixels"].shape[0] == out["corr_scores"].shape[0]


def test_score_map_matching_equals_feature_matching():
    g = torch.Generator().manual_seed(3)
    a = torch.nn.functional.normalize(torch.randn(40, 8, generator=g), dim=1)
    b = torch.nn.functional.normalize(torch.randn(30, 8, generator=g), dim=1)
    ma = torch.rand(40, generator=g) > 0.2
    mb = torch.rand(30, generator=g) > 0.2
    for thr in (0.75, 1.2, None):
        x = coarse_matching(a, b, ma, mb, 10, 3, thr)
        y = coarse_matching_scores(a @ b.T, ma, mb, 10, 3, thr)
        assert torch.equal(x[0], y[0]) and torch.equal(x[1], y[1])


def test_without_hts_only_finest_level_competes(batch):
    torch.manual_seed(0)
    model = build_model(toy_model_config(interaction__hts=False)).eval()
    with torch.no_grad():
        out = model(batch)
    assert int(out["coarse_img_idx"].max()) < 12 * 16


def test_losses_fall_on_one_pair(batch):
    """A few Adam steps on one pair lower both circle losses: gradients reach every branch with the right sign."""
    torch.manual_seed(0)
    model = build_model(toy_model_config())
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    history = []
    for _ in range(12):
        losses = model.compute_loss(batch, model(batch))
        history.append((float(losses["coarse_loss"]), float(losses["fine_loss"])))
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
    (c0, f0), (c1, f1) = history[0], history[-1]
    assert c1 < 0.8 * c0 and f1 < 0.8 * f0

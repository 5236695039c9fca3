"""Training-speed switches keep the computation: precomputed batch geometry, channels-last, torch.compile and bf16
autocast give the eager fp32 losses (exactly, or to fp32 / bf16 tolerance)."""

from __future__ import annotations

import pickle

import pytest
import torch
from toy import toy_batch, toy_model_config, toy_named_config

from fsi2p.engine.precision import autocast, fp32
from fsi2p.errors import FsI2PError
from fsi2p.models.model import BatchGeometry, build_model


def _losses(model, batch, seed: int = 3) -> dict[str, float]:
    torch.manual_seed(seed)  # the fine loss samples rows from the global RNG
    return {k: float(v) for k, v in model.compute_loss(batch, model(batch)).items()}


@pytest.mark.parametrize("variant", ["baseline", "ablation-m7"])
def test_precomputed_geometry_gives_identical_losses(variant):
    cfg = toy_model_config() if variant == "baseline" else toy_named_config(variant)
    torch.manual_seed(0)
    model = build_model(cfg).train()
    plain = _losses(model, toy_batch())
    # what the loader worker does: a pickled copy of the model's precompute (no parameters in it)
    pre = pickle.loads(pickle.dumps(model.precompute))
    batch = pre(toy_batch())
    assert isinstance(batch.geometry, BatchGeometry) and batch.geometry.gt_patches is not None
    assert batch.to("cpu").geometry.gt_patches[0].shape == batch.geometry.gt_patches[0].shape
    assert _losses(model, batch) == plain  # bit for bit: the same ops on the same inputs
    model.eval()
    with torch.no_grad():
        a, b = model(toy_batch()), model(pre(toy_batch()))
    assert torch.equal(a["corr_pixel_indices"], b["corr_pixel_indices"])


def test_inference_batch_without_depth_gets_geometry_without_ground_truth():
    model = build_model(toy_model_config())
    batch = model.precompute(toy_batch(with_depth=False))
    assert batch.geometry.gt_patches is None and bool(batch.geometry.img_masks.all())


@pytest.mark.parametrize("variant", ["baseline", "ablation-m7", "ablation-m7-fused"])
def test_bf16_autocast_on_cpu_gives_finite_close_losses(variant):
    if variant == "baseline":
        cfg = toy_model_config()
    elif variant == "ablation-m7":
        cfg = toy_named_config(variant)
    else:  # the numba scan (fp32/fp64 kernels) under bf16 autocast
        pytest.importorskip("numba")
        cfg = toy_named_config("ablation-m7", interaction__scan_backend="fused")
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = toy_batch()
    plain = _losses(model, batch)
    torch.manual_seed(3)
    with autocast("bf16", torch.device("cpu")):
        out = model(batch)
    assert out["img_feats_f"].dtype == torch.bfloat16 or out["similarity"].dtype == torch.bfloat16  # it did run in bf16
    losses = model.compute_loss(batch, fp32(out))
    losses["loss"].backward()
    assert losses["loss"].dtype == torch.float32
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    # bf16 keeps 8 bits of mantissa: the matching losses agree to a few per cent
    for k in ("coarse_loss", "fine_loss"):
        assert float(losses[k]) == pytest.approx(plain[k], rel=0.05), k
    with pytest.raises(FsI2PError, match="train.amp"):
        autocast("fp8", torch.device("cpu"))


def test_bf16_on_a_cpu_without_native_bf16_warns(monkeypatch, capsys):
    """Emulated bf16 is an order of magnitude slower: say so, once, instead of silently slowing a run."""
    from fsi2p.engine import precision as train_mod

    monkeypatch.setattr(train_mod, "cpu_has_native_bf16", lambda: False)
    train_mod._warn_once.cache_clear()
    for _ in range(2):
        with train_mod.autocast("bf16", torch.device("cpu")):
            pass
    err = capsys.readouterr().err
    assert err.count("without native bf16") == 1 and "train.amp=off" in err
    monkeypatch.setattr(train_mod, "cpu_has_native_bf16", lambda: True)
    train_mod._warn_once.cache_clear()
    with train_mod.autocast("bf16", torch.device("cpu")):
        pass
    assert capsys.readouterr().err == ""

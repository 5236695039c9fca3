"""Fourier embedding, post-norm transformer layer, the weight-shared fusion module and the image feature pyramid."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fsi2p.models.layers import count_parameters
from fsi2p.models.transformer import (
    FeaturePyramid,
    FourierEmbedding,
    FusionModule,
    TransformerLayer,
    coarse_image_tokens,
    normalized_grid,
    tokens_to_map,
)


def test_fourier_embedding_shapes_and_exact_values():
    emb = FourierEmbedding(10)
    assert emb(torch.rand(7, 2)).shape == (7, 42) and emb.output_dim(2) == 42
    assert emb(torch.rand(1, 5, 3)).shape == (1, 5, 63) and emb.output_dim(3) == 63
    x = torch.tensor([[0.5, -1.0]], dtype=torch.float64)
    out = FourierEmbedding(3)(x)[0].tolist()
    expect = [0.5, -1.0]
    for f in (1.0, 2.0, 4.0):  # 2^0, 2^1, 2^2, no pi
        expect += [math.sin(f * 0.5), math.sin(-f), math.cos(f * 0.5), math.cos(-f)]
    assert np.allclose(out, expect, atol=1e-15)
    with_pi = FourierEmbedding(1, k0=1.0, use_pi=True, use_input=False)(x)[0].tolist()
    assert np.allclose(with_pi, [math.sin(math.pi), math.sin(-2 * math.pi), math.cos(math.pi), math.cos(-2 * math.pi)])


def hand_post_norm_layer(layer: TransformerLayer, q: np.ndarray, kv: np.ndarray, heads: int) -> np.ndarray:
    """Post-norm attention + FFN written out in numpy float64 from the layer's weights."""
    p = {n: t.detach().double().numpy() for n, t in layer.named_parameters()}

    def lin(x, name):
        return x @ p[name + ".weight"].T + p[name + ".bias"]

    def ln(x, name):
        mu = x.mean(-1, keepdims=True)
        var = ((x - mu) ** 2).mean(-1, keepdims=True)
        return (x - mu) / np.sqrt(var + 1e-5) * p[name + ".weight"] + p[name + ".bias"]

    d = q.shape[1]
    dh = d // heads
    qq = lin(q, "attention.attention.q_token_layer")
    kk = lin(kv, "attention.attention.k_token_layer")
    vv = lin(kv, "attention.attention.v_token_layer")
    out = np.zeros_like(qq)
    for h in range(heads):
        sl = slice(h * dh, (h + 1) * dh)
        for i in range(q.shape[0]):
            scores = np.array([qq[i, sl] @ kk[j, sl] / math.sqrt(dh) for j in range(kv.shape[0])])
            w = np.exp(scores - scores.max())
            w /= w.sum()
            out[i, sl] = sum(w[j] * vv[j, sl] for j in range(kv.shape[0]))
    h1 = ln(q + lin(out, "attention.linear"), "attention.norm")
    ffn = lin(np.maximum(lin(h1, "output.expand"), 0.0), "output.squeeze")
    return ln(h1 + ffn, "output.norm")


def test_transformer_layer_matches_hand_written_post_norm():
    torch.manual_seed(0)
    layer = TransformerLayer(8, 2).double()
    with torch.no_grad():  # non-trivial LayerNorm affines
        for name, p in layer.named_parameters():
            if "norm" in name:
                p.uniform_(0.5, 1.5)
    q = torch.randn(3, 8, dtype=torch.float64)
    kv = torch.randn(5, 8, dtype=torch.float64)
    ref = hand_post_norm_layer(layer, q.numpy(), kv.numpy(), 2)
    assert np.allclose(layer(q, kv, kv).detach().numpy(), ref, atol=1e-12)
    batched = layer(q[None], kv[None], kv[None])
    assert batched.shape == (1, 3, 8) and np.allclose(batched[0].detach().numpy(), ref, atol=1e-12)
    # a key mask equals dropping those keys
    mask = torch.tensor([[False, True, False, False, True]])
    masked = layer(q[None], kv[None], kv[None], k_mask=mask)[0]
    keep = kv[~mask[0]]
    assert torch.allclose(masked, layer(q, keep, keep), atol=1e-12)


def small_fusion(**kw) -> FusionModule:
    torch.manual_seed(0)
    return FusionModule(image_in=12, point_in=20, d_model=16, num_heads=4, grid_size=(4, 6), **kw)


def test_fusion_module_has_one_set_of_layer_weights():
    fm = small_fusion()
    d = 16
    layer = 4 * (d * d + d) + 2 * (2 * d) + (d * 2 * d + 2 * d) + (2 * d * d + d)  # qkv+linear, 2 LN, FFN
    expect = (42 * d + d) + (63 * d + d) + (12 * d + d) + (20 * d + d) + 6 * layer + (d * d + d)
    assert count_parameters(fm) == expect  # one layer per block, no per-stream copies
    assert len(fm.transformer) == 6 and fm.blocks == ("self", "cross") * 3
    assert count_parameters(FusionModule()) == (42 * 256 + 256) + (63 * 256 + 256) + (512 * 256 + 256) + \
        (1024 * 256 + 256) + 6 * (4 * (256 * 256 + 256) + 4 * 256 + (256 * 512 + 512) + (512 * 256 + 256)) + \
        (256 * 256 + 256)
    with pytest.raises(ValueError):
        FusionModule(blocks=("self", "mix"))


def test_fusion_module_forward_is_shared_sequential_composition():
    fm = small_fusion().double()
    g = torch.Generator().manual_seed(1)
    img_map = torch.randn(1, 12, 8, 11, generator=g, dtype=torch.float64)
    pcd_feats = torch.randn(9, 20, generator=g, dtype=torch.float64)
    pcd_points = torch.rand(9, 3, generator=g, dtype=torch.float64) * 2
    img_out, pcd_out = fm(img_map, pcd_feats, pcd_points)
    assert img_out.shape == (24, 16) and pcd_out.shape == (9, 16)

    # the same thing spelled out: resize, row-major tokens, (u, v) grid, centred points, shared layers
    tok = torch.nn.functional.interpolate(img_map, size=(4, 6), mode="bilinear", align_corners=True)
    tok = tok[0].permute(1, 2, 0).reshape(24, 12)
    rows, cols = torch.meshgrid(torch.arange(4), torch.arange(6), indexing="ij")
    uv = torch.stack([cols.reshape(-1).double() / 5.0, rows.reshape(-1).double() / 3.0], 1)
    img = fm.img_in_proj(tok) + fm.img_emb_proj(fm.embedding(uv))
    pcd = fm.pcd_in_proj(pcd_feats) + fm.pcd_emb_proj(fm.embedding(pcd_points - pcd_points.mean(0)))
    for i, layer in enumerate(fm.transformer):
        if i % 2 == 0:
            img, pcd = layer(img, img, img), layer(pcd, pcd, pcd)
        else:
            img = layer(img, pcd, pcd)
            pcd = layer(pcd, img, img)
    assert torch.allclose(img_out, fm.out_proj(img), atol=1e-12)
    assert torch.allclose(pcd_out, fm.out_proj(pcd), atol=1e-12)

    # the 3D embedding sees centred points: translating the cloud changes nothing
    moved = fm(img_map, pcd_feats, pcd_points + torch.tensor([3.0, -1.0, 0.5], dtype=torch.float64))
    assert torch.allclose(moved[0], img_out, atol=1e-10) and torch.allclose(moved[1], pcd_out, atol=1e-10)
    # the grid is a forward argument too
    assert fm(img_map, pcd_feats, pcd_points, grid_size=(2, 3))[0].shape == (6, 16)


def test_grid_and_token_helpers():
    grid = normalized_grid(3, 5)
    assert grid.shape == (15, 2)
    assert torch.allclose(grid[2 * 5 + 4], torch.tensor([1.0, 1.0]))
    assert torch.allclose(grid[1 * 5 + 2], torch.tensor([0.5, 0.5]))
    assert torch.allclose(grid[0 * 5 + 1], torch.tensor([0.25, 0.0]))  # (u, v) = (col, row) order
    x = torch.randn(1, 4, 3, 5)
    tok = coarse_image_tokens(x, (3, 5))
    assert torch.equal(tok[1 * 5 + 2], x[0, :, 1, 2])
    assert torch.equal(tokens_to_map(tok, (3, 5)), x)
    with pytest.raises(ValueError):
        coarse_image_tokens(torch.randn(2, 4, 3, 5), (3, 5))


def test_feature_pyramid_levels_and_normalised_tokens():
    torch.manual_seed(0)
    fp = FeaturePyramid(16)
    x = torch.randn(1, 16, 24, 32)
    maps, tokens = fp(x)
    assert [tuple(m.shape) for m in maps] == [(1, 16, 24, 32), (1, 16, 12, 16), (1, 16, 6, 8)]
    assert FeaturePyramid.level_sizes((24, 32)) == [(24, 32), (12, 16), (6, 8)]
    assert tokens.shape == (768 + 192 + 48, 16)
    assert torch.allclose(tokens.norm(dim=1), torch.ones(1008), atol=1e-6)
    with torch.no_grad():
        assert torch.allclose(maps[0], fp.latent_1(x))
        assert torch.allclose(maps[2], fp.latent_3(fp.downsample2(fp.downsample1(x))), atol=1e-6)
    # level offsets 0, 768, 960: token 768 + 16 * r + c is level 2's (r, c), normalised
    assert torch.allclose(tokens[768 + 16 * 3 + 5], torch.nn.functional.normalize(maps[1][0, :, 3, 5], dim=0))
    assert torch.allclose(tokens[960 + 8 * 5 + 7], torch.nn.functional.normalize(maps[2][0, :, 5, 7], dim=0))


def test_fusion_and_pyramid_gradients_finite():
    fm = small_fusion()
    fp = FeaturePyramid(16)
    g = torch.Generator().manual_seed(3)
    img, pcd = fm(torch.randn(1, 12, 8, 12, generator=g), torch.randn(7, 20, generator=g),
                  torch.rand(7, 3, generator=g))
    maps, tokens = fp(tokens_to_map(img, (4, 6)))
    (tokens.sum() + pcd.square().sum() + sum(m.mean() for m in maps)).backward()
    for module in (fm, fp):
        for name, p in module.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name

"""KPConv, its blocks and the pack-mode helpers against loop oracles (fp64) and the spec's numbers."""

from __future__ import annotations

import math

import pytest
import torch

from fsi2p.models.kpconv import (
    KERNEL_POINTS_15,
    KPConv,
    KPConvBlock,
    KPResidualBlock,
    UnaryBlockPackMode,
    init_kernel_points,
    knn_interpolate,
    knn_interpolate_reference,
    kpconv,
    kpconv_reference,
    local_maxpool,
    local_maxpool_reference,
)
from fsi2p.models.layers import GroupNormPackMode, group_norm_groups, group_norm_pack_mode_reference


def radius_table(q: torch.Tensor, s: torch.Tensor, radius: float, limit: int) -> torch.Tensor:
    """Brute-force radius search: (M, limit) indices into s, nearest first, strict d < r, padded with len(s)."""
    d2 = torch.cdist(q.double(), s.double()) ** 2
    d2 = torch.where(d2 < radius ** 2, d2, torch.full_like(d2, float("inf")))
    order = torch.argsort(d2, dim=1, stable=True)[:, :limit]
    valid = torch.gather(d2, 1, order).isfinite()
    out = torch.where(valid, order, torch.full_like(order, s.shape[0]))
    if out.shape[1] < limit:
        out = torch.cat([out, out.new_full((out.shape[0], limit - out.shape[1]), s.shape[0])], dim=1)
    return out


def random_case(seed: int, m: int = 12, n: int = 30, c_in: int = 4, limit: int = 9, radius: float = 0.12):
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.3
    q = torch.cat([s[: m // 2], torch.rand(m - m // 2, 3, generator=g, dtype=torch.float64) * 0.3])
    q[-1] = 5.0  # a query far from everything: a row of only padding
    idx = radius_table(q, s, radius, limit)
    feats = torch.randn(n, c_in, generator=g, dtype=torch.float64)  # mixed signs: the positive-sum count matters
    return q, s, feats, idx, g


def test_kernel_point_constants():
    kp = torch.tensor(KERNEL_POINTS_15, dtype=torch.float64)
    assert kp.shape == (15, 3)
    assert torch.equal(kp[0], torch.zeros(3))
    norms = kp[1:].norm(dim=1)  # 12 at 0.6610 and one antipodal pair (points 9 and 11) at 0.6539
    assert ((norms > 0.653) & (norms < 0.662)).all()
    assert torch.allclose(kp[9], -kp[11])
    assert abs(float(kp[1:].mean(0).norm())) < 0.05  # roughly balanced around the centre


def test_kernel_point_init_is_seeded_scaled_and_rotated_about_z():
    torch.manual_seed(3)
    a = init_kernel_points(0.25)
    torch.manual_seed(3)
    b = init_kernel_points(0.25)
    torch.manual_seed(4)
    c = init_kernel_points(0.25)
    assert a.dtype == torch.float32 and a.shape == (15, 3)
    assert torch.equal(a, b) and not torch.equal(a, c)
    base = torch.tensor(KERNEL_POINTS_15)
    tol = 5 * 0.01 * 0.25  # 5 sigma of the N(0, 0.01) noise at radius 0.25
    assert torch.allclose(a[:, 2], 0.25 * base[:, 2], atol=tol)  # z untouched by a rotation about z
    assert torch.allclose(a[:, :2].norm(dim=1), 0.25 * base[:, :2].norm(dim=1), atol=2 * tol)
    # the same rotation for all points: the best 2-D rotation fits every xy pair to the noise level
    x, y = 0.25 * base[1:, :2], a[1:, :2]
    u, _, vt = torch.linalg.svd(x.T.double() @ y.double())
    rot = (u @ vt).float()
    assert torch.allclose(x @ rot, y, atol=2 * tol)
    # the module registers them as a buffer drawn from the same RNG stream
    torch.manual_seed(3)
    conv = KPConv(2, 3, 15, 0.25, 0.2)
    assert "kernel_points" in dict(conv.named_buffers()) and torch.equal(conv.kernel_points, a)
    with pytest.raises(ValueError):
        init_kernel_points(0.1, kernel_size=20)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kpconv_matches_loop_reference(seed):
    q, s, feats, idx, g = random_case(seed)
    kp = init_kernel_points(0.1, generator=g).double()
    weights = torch.randn(15, 4, 5, generator=g, dtype=torch.float64)
    bias = torch.randn(5, generator=g, dtype=torch.float64)
    fast = kpconv(q, s, feats, idx, kp, weights, sigma=0.08, bias=bias)
    ref = kpconv_reference(q, s, feats, idx, kp, weights, sigma=0.08, bias=bias)
    assert fast.shape == (12, 5)
    assert torch.allclose(fast, ref, atol=1e-10, rtol=0)
    assert torch.allclose(fast[-1], bias)  # no neighbours: 0 / max(1, 0) + bias
    counts = (idx < s.shape[0]).sum(1)
    assert counts[: 6].min() >= 1 and counts.max() >= 5  # a meaningful case: queries on points, full rows
    assert ((fast - bias).abs().sum(1) > 1e-3).sum() >= 6  # and real kernel responses


def test_kpconv_positive_neighbour_normalisation_quirk():
    """Neighbours count only when their feature SUM is > 0: all-negative features divide by 1, not by the count."""
    q, s, feats, idx, g = random_case(5)
    kp = init_kernel_points(0.1, generator=g).double()
    weights = torch.randn(15, 4, 3, generator=g, dtype=torch.float64)
    neg = -feats.abs() - 0.1
    pos = feats.abs() + 0.1
    unnormalised = kpconv(q, s, neg, idx, kp, weights, sigma=0.08)  # every count is 0 -> divided by 1
    counts = (idx < s.shape[0]).sum(1).clamp(min=1).double()
    normalised = kpconv(q, s, -neg, idx, kp, weights, sigma=0.08)  # every real neighbour counts
    assert torch.allclose(normalised * counts[:, None], -unnormalised, atol=1e-12)
    assert torch.allclose(kpconv(q, s, pos, idx, kp, weights, 0.08),
                          kpconv_reference(q, s, pos, idx, kp, weights, 0.08), atol=1e-10)


def test_kpconv_module_float64_and_gradcheck():
    q, s, feats, idx, _ = random_case(7, m=6, n=15, c_in=3, limit=5)
    torch.manual_seed(0)
    conv = KPConv(3, 4, 15, 0.1, 0.08, bias=True).double()
    out = conv(q, s, feats, idx)
    ref = kpconv_reference(q, s, feats, idx, conv.kernel_points, conv.weights, 0.08, conv.bias)
    assert torch.allclose(out, ref, atol=1e-10, rtol=0)
    # kaiming_uniform(a=sqrt 5) on (K, Cin, Cout): torch's fan_in = Cin * Cout = 12 -> bound 1/sqrt(12)
    assert conv.weights.abs().max() <= 1 / math.sqrt(12) + 1e-12
    f = feats.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x, w, b: kpconv(q, s, x, idx, conv.kernel_points, w, 0.08, b),
                                    (f, conv.weights, conv.bias))
    with pytest.raises(ValueError):
        conv(q, s, feats[:, :2], idx)


def test_local_maxpool_matches_loop_and_pads_with_zero():
    q, s, feats, idx, _ = random_case(11)
    out = local_maxpool(feats, idx)
    assert torch.allclose(out, local_maxpool_reference(feats, idx), atol=0)
    assert torch.equal(out, local_maxpool(feats, idx, fast=False))
    neg = -feats.abs() - 1.0
    pooled = local_maxpool(neg, idx)
    padded_rows = (idx == s.shape[0]).any(dim=1)
    assert padded_rows.any() and (~padded_rows).any()
    assert torch.equal(pooled[padded_rows], torch.zeros_like(pooled[padded_rows]))  # the zero row wins
    assert (pooled[~padded_rows] < 0).all()


@pytest.mark.parametrize("k", [None, 2])
def test_knn_interpolate_matches_loop(k):
    q, s, feats, idx, _ = random_case(13)
    out = knn_interpolate(q, s, feats, idx, k=k)
    assert torch.allclose(out, knn_interpolate_reference(q, s, feats, idx, k=k), atol=1e-12, rtol=0)
    assert torch.allclose(out, knn_interpolate(q, s, feats, idx, k=k, fast=False), atol=1e-12, rtol=0)
    assert torch.equal(out[-1], torch.zeros(4, dtype=torch.float64))  # only padding -> 0
    # a query sitting on a support point takes (almost exactly) that point's feature
    assert torch.allclose(out[0], feats[0], atol=1e-4)  # weight 1e8 vs ~1e3 for the others


def test_group_norm_rule_and_pack_mode():
    assert [group_norm_groups(c) for c in (32, 64, 128, 256, 512, 1024)] == [4, 8, 16, 32, 32, 32]
    assert group_norm_groups(16) == 2 and group_norm_groups(48) == 4 and group_norm_groups(8) == 1
    g = torch.Generator().manual_seed(0)
    x = torch.randn(50, 64, generator=g, dtype=torch.float64) * 3 + 1
    gn = GroupNormPackMode(64).double()
    with torch.no_grad():
        gn.norm.weight.uniform_(0.5, 1.5)
        gn.norm.bias.uniform_(-1, 1)
    assert gn.norm.num_groups == 8
    ref = group_norm_pack_mode_reference(x, 8, gn.norm.weight, gn.norm.bias)
    assert torch.allclose(gn(x), ref, atol=1e-12)


def test_blocks_shapes_names_and_gradients():
    q, s, _, sub, g = random_case(17, m=10, n=40, limit=8)
    nbr = radius_table(s, s, 0.12, 8)
    feats = torch.randn(40, 32, generator=g)
    q, s = q.float(), s.float()
    torch.manual_seed(0)
    block = KPConvBlock(32, 16, 15, 0.1, 0.08)
    strided = KPResidualBlock(16, 64, 15, 0.1, 0.08, strided=True)
    same = KPResidualBlock(64, 64, 15, 0.1, 0.08)
    unary = UnaryBlockPackMode(64, 32, act=False)
    h = block(s, s, feats, nbr)
    assert h.shape == (40, 16)
    h = strided(q, s, h, sub)
    assert h.shape == (10, 64)
    assert isinstance(same.unary_shortcut, torch.nn.Identity)
    out = unary(same(q, q, h, radius_table(q, q, 0.12, 6)))
    assert out.shape == (10, 32)
    out.square().sum().backward()
    names = {n for n, _ in strided.named_parameters()}
    assert {"unary1.mlp.weight", "conv.conv.weights", "conv.conv.bias", "conv.norm.norm.weight",
            "unary2.norm.norm.bias", "unary_shortcut.mlp.weight"} <= names
    for mod in (block, strided, same, unary):
        for name, p in mod.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_maxpool_and_interpolate_gradients_match_gather_formulation():
    """The embedding_bag fast paths give the same gradients as the plain gather formulation."""
    q, s, feats, idx, _ = random_case(19, m=8, n=20, c_in=3, limit=6)
    g = torch.randn(8, 3, dtype=torch.float64)
    for op in (lambda f, fast: local_maxpool(f, idx, fast=fast),
               lambda f, fast: knn_interpolate(q, s, f, idx, fast=fast)):
        f1 = feats.clone().requires_grad_(True)
        f2 = feats.clone().requires_grad_(True)
        (op(f1, True) * g).sum().backward()
        (op(f2, False) * g).sum().backward()
        assert torch.allclose(f1.grad, f2.grad, atol=1e-12)
        assert f1.grad.abs().sum() > 0

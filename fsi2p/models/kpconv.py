"""Rigid KPConv and the point-side blocks of the 2D3D-MATR point backbone.

KPConv is Thomas et al., "KPConv: Flexible and Deformable Convolution for Point Clouds" (ICCV 2019); the block
layout (KPConvBlock / KPResidualBlock / UnaryBlockPackMode, GroupNorm, LeakyReLU 0.2) and the "positive neighbour"
normalisation follow the vision3d / GeoTransformer code that 2D3D-MATR uses. Written here from
those papers and a reading of the baseline; no code copied.

Neighbour tables are "pack mode" (batch of one, one flat cloud): an (M, H) int64 table of indices into the support
set, padded with the shadow index ``N_s`` (= number of support points). Every gather appends one padding row to the
gathered tensor, so the shadow index is just another row: no Python loop over points, and the device follows the
inputs.

The ``*_reference`` functions are slow, obviously-correct loop oracles (float64 numpy) used by the tests.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from fsi2p.models.layers import GroupNormPackMode, gather_padded, leaky_relu, pad_rows

# Unit-scale kernel points of KPConv's ``k_015_center_3D.ply`` (centre + 14 points at radius ~0.661), copied as
# numbers so that no .ply reader is needed.
KERNEL_POINTS_15 = (
    (0.0, 0.0, 0.0),
    (-0.498206, 0.418268, 0.117367),
    (-0.241236, -0.34214, -0.511548),
    (-0.282881, -0.586143, 0.115532),
    (0.29054, -0.100932, -0.585091),
    (0.4282, 0.399299, -0.306818),
    (-0.635865, -0.081964, -0.160904),
    (-0.431811, -0.147294, 0.47831),
    (-0.044666, 0.279732, 0.597233),
    (0.225524, -0.344625, 0.507947),
    (0.638892, -0.169149, -0.011901),
    (-0.225524, 0.344625, -0.507947),
    (0.490547, 0.268807, 0.352192),
    (0.252331, -0.597067, -0.129511),
    (0.034154, 0.658583, 0.04514),
)


def init_kernel_points(radius: float, kernel_size: int = 15, noise: float = 0.01,
                       generator: torch.Generator | None = None) -> Tensor:
    """Kernel point positions as the baseline initialises them.

    Unit-scale points + N(0, ``noise``) per coordinate, scaled by ``radius``, then rotated about z by an angle drawn
    uniformly in [0, 2 pi) (row vectors times ``[[c, -s, 0], [s, c, 0], [0, 0, 1]]``). Randomness comes from torch's
    RNG (or ``generator``), so ``torch.manual_seed`` makes it deterministic. Returns (K, 3) float32.
    """
    if kernel_size != len(KERNEL_POINTS_15):
        raise ValueError(f"only the 15-point 'center' kernel is available, got kernel_size={kernel_size}")
    base = torch.tensor(KERNEL_POINTS_15, dtype=torch.float64)
    theta = float(torch.rand((), generator=generator, dtype=torch.float64)) * 2.0 * math.pi
    eps = torch.randn(base.shape, generator=generator, dtype=torch.float64) * noise
    c, s = math.cos(theta), math.sin(theta)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return (radius * (base + eps) @ rot).float()


def kpconv(q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor, kernel_points: Tensor,
           weights: Tensor, sigma: float, bias: Tensor | None = None, inf: float = 1e6) -> Tensor:
    """Rigid KPConv with linear kernel correlation, vectorised.

    q_points: (M, 3); s_points: (N, 3); s_feats: (N, Cin); neighbor_indices: (M, H) padded with N;
    kernel_points: (K, 3); weights: (K, Cin, Cout); bias: (Cout,) or None. Returns (M, Cout).

    w[m, k, h] = max(0, 1 - |p_h - q_m - kp_k| / sigma); out_m = sum_k (w[m, k] @ f[nbr]) @ W_k, divided by
    max(1, number of neighbours whose feature *sum* is > 0) (the baseline's "positive neighbour" quirk, kept).
    Padding neighbours sit at ``inf`` (weight 0) with zero features.
    """
    m, h = neighbor_indices.shape
    k, c_in, c_out = weights.shape
    nbr = gather_padded(s_points, neighbor_indices, inf) - q_points.unsqueeze(1)  # (M, H, 3)
    # direct (not |a|^2 - 2ab + |b|^2) distances: exact like the reference, and no (M, H, K, 3) temporary
    dist = torch.cdist(kernel_points.expand(m, k, 3), nbr, compute_mode="donot_use_mm_for_euclid_dist")  # (M, K, H)
    w = torch.clamp(1.0 - dist / sigma, min=0.0)
    weighted = torch.bmm(w, gather_padded(s_feats, neighbor_indices))  # (M, K, H) x (M, H, Cin) -> (M, K, Cin)
    out = weighted.reshape(m, k * c_in) @ weights.reshape(k * c_in, c_out)  # (M, Cout)
    feat_sums = pad_rows(s_feats.sum(dim=1))[neighbor_indices]  # (M, H)
    num = (feat_sums > 0).sum(dim=1).clamp(min=1)  # (M,)
    out = out / num.unsqueeze(1).to(out.dtype)
    if bias is not None:
        out = out + bias
    return out


def kpconv_reference(q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor,
                     kernel_points: Tensor, weights: Tensor, sigma: float, bias: Tensor | None = None) -> Tensor:
    """Loop oracle of :func:`kpconv`: per query point, per real neighbour, per kernel point. float64. (M, Cout)."""
    q = q_points.detach().double().cpu().numpy()
    s = s_points.detach().double().cpu().numpy()
    f = s_feats.detach().double().cpu().numpy()
    idx = neighbor_indices.cpu().numpy()
    kp = kernel_points.detach().double().cpu().numpy()
    wt = weights.detach().double().cpu().numpy()
    n = s.shape[0]
    out = np.zeros((q.shape[0], wt.shape[2]))
    for i in range(q.shape[0]):
        acc = np.zeros(wt.shape[2])
        positive = 0
        for j in idx[i]:
            if j == n:  # shadow neighbour: zero feature, infinitely far
                continue
            if f[j].sum() > 0:
                positive += 1
            for kk in range(kp.shape[0]):
                dist = math.sqrt(float(((s[j] - q[i] - kp[kk]) ** 2).sum()))
                corr = max(0.0, 1.0 - dist / sigma)
                acc += corr * (f[j] @ wt[kk])
        out[i] = acc / max(1, positive)
    if bias is not None:
        out = out + bias.detach().double().cpu().numpy()
    return torch.from_numpy(out)


class KPConv(nn.Module):
    """Rigid KPConv layer (as in 2D3D-MATR). forward: (M, 3), (N, 3), (N, Cin), (M, H) -> (M, Cout).

    ``weights`` (K, Cin, Cout) is initialised with ``kaiming_uniform_(a=sqrt(5))`` on that 3-D tensor (so torch's
    fan-in is Cin * Cout, as in the baseline); ``kernel_points`` (K, 3) is a buffer, so checkpoints carry it.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 bias: bool = False, inf: float = 1e6):
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.radius = radius
        self.sigma = sigma
        self.inf = inf
        self.weights = nn.Parameter(torch.zeros(kernel_size, in_channels, out_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        self.register_buffer("kernel_points", init_kernel_points(radius, kernel_size))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.kaiming_uniform_(self.weights, a=math.sqrt(5))
        if self.bias is not None:
            fan_in, _ = nn.init._calculate_fan_in_and_fan_out(self.weights)
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor) -> Tensor:
        if s_feats.shape[1] != self.in_channels:
            raise ValueError(f"KPConv expects {self.in_channels} input channels, got {s_feats.shape[1]}")
        return kpconv(q_points, s_points, s_feats, neighbor_indices, self.kernel_points, self.weights, self.sigma,
                      self.bias, self.inf)

    def extra_repr(self) -> str:
        return (f"kernel_size={self.kernel_size}, in_channels={self.in_channels}, out_channels={self.out_channels}, "
                f"radius={self.radius:g}, sigma={self.sigma:g}, bias={self.bias is not None}")


class KPConvBlock(nn.Module):
    """KPConv (with bias) -> pack-mode GroupNorm -> LeakyReLU(0.2). Same forward signature as :class:`KPConv`."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float):
        super().__init__()
        self.conv = KPConv(in_channels, out_channels, kernel_size, radius, sigma, bias=True)
        self.norm = GroupNormPackMode(out_channels)
        self.act = leaky_relu()

    def forward(self, q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor) -> Tensor:
        return self.act(self.norm(self.conv(q_points, s_points, s_feats, neighbor_indices)))


class UnaryBlockPackMode(nn.Module):
    """Linear (bias) -> pack-mode GroupNorm -> optional LeakyReLU(0.2). (N, Cin) -> (N, Cout)."""

    def __init__(self, in_channels: int, out_channels: int, act: bool = True):
        super().__init__()
        self.mlp = nn.Linear(in_channels, out_channels)
        self.norm = GroupNormPackMode(out_channels)
        self.act = leaky_relu() if act else nn.Identity()

    def forward(self, feats: Tensor) -> Tensor:
        return self.act(self.norm(self.mlp(feats)))


def _use_embedding_bag(x: Tensor, fast: bool | None) -> bool:
    """embedding_bag unless told otherwise; its CUDA backward is not deterministic, so deterministic mode on CUDA
    takes the plain gather path."""
    if fast is not None:
        return fast
    return not (x.is_cuda and torch.are_deterministic_algorithms_enabled())


def local_maxpool(s_feats: Tensor, neighbor_indices: Tensor, fast: bool | None = None) -> Tensor:
    """Max over each row's neighbours, the shadow index reading a zero row (so a padded row caps the max below at 0,
    as in the baseline). s_feats: (N, C); neighbor_indices: (M, H) padded with N. Returns (M, C).

    Fast path: ``embedding_bag(mode="max")``, no (M, H, C) gather (2-3x faster on CPU, forward and backward).
    ``fast=False`` is the plain gather + max; ``None`` picks (see :func:`_use_embedding_bag`).
    """
    if not _use_embedding_bag(s_feats, fast):
        return gather_padded(s_feats, neighbor_indices).max(dim=1).values
    padded = pad_rows(s_feats)
    return F.embedding_bag(neighbor_indices, padded, mode="max")


def local_maxpool_reference(s_feats: Tensor, neighbor_indices: Tensor) -> Tensor:
    """Loop oracle of :func:`local_maxpool` (float64)."""
    f = s_feats.detach().double().cpu().numpy()
    idx = neighbor_indices.cpu().numpy()
    n = f.shape[0]
    out = np.zeros((idx.shape[0], f.shape[1]))
    for i in range(idx.shape[0]):
        rows = [f[j] if j < n else np.zeros(f.shape[1]) for j in idx[i]]
        out[i] = np.max(np.stack(rows), axis=0)
    return torch.from_numpy(out)


class KPResidualBlock(nn.Module):
    """KPConv bottleneck (as in 2D3D-MATR): unary1 (Linear cin->cout/4 + GN + LReLU) -> KPConvBlock(cout/4) -> unary2
    (Linear cout/4->cout + GN). Shortcut: local max-pool over ``neighbor_indices`` if ``strided``, then Linear+GN if
    cin != cout. Output LReLU(residual + shortcut).

    forward(q_points (M, 3), s_points (N, 3), s_feats (N, Cin), neighbor_indices (M, H)) -> (M, Cout).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, radius: float, sigma: float,
                 strided: bool = False):
        super().__init__()
        if out_channels % 4 != 0:
            raise ValueError(f"KPResidualBlock needs out_channels divisible by 4, got {out_channels}")
        mid = out_channels // 4
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.strided = strided
        self.unary1 = UnaryBlockPackMode(in_channels, mid)
        self.conv = KPConvBlock(mid, mid, kernel_size, radius, sigma)
        self.unary2 = UnaryBlockPackMode(mid, out_channels, act=False)
        if in_channels != out_channels:
            self.unary_shortcut: nn.Module = UnaryBlockPackMode(in_channels, out_channels, act=False)
        else:
            self.unary_shortcut = nn.Identity()
        self.act = leaky_relu()

    def forward(self, q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor) -> Tensor:
        residual = self.unary2(self.conv(q_points, s_points, self.unary1(s_feats), neighbor_indices))
        shortcut = local_maxpool(s_feats, neighbor_indices) if self.strided else s_feats
        return self.act(residual + self.unary_shortcut(shortcut))


def knn_interpolate(q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor,
                    k: int | None = None, eps: float = 1e-8, fast: bool | None = None) -> Tensor:
    """Inverse-squared-distance interpolation over a padded neighbour table (the baseline's decoder upsampling).

    q_points: (M, 3); s_points: (N, 3); s_feats: (N, C); neighbor_indices: (M, H) padded with N (rows assumed sorted
    nearest first when ``k`` truncates them). weight = mask / (d^2 + eps), normalised by (sum + eps), so a row of
    only padding gives 0. Returns (M, C).

    Fast path: ``embedding_bag(mode="sum", per_sample_weights)``, no (M, H, C) gather (that is ~0.8 GB at paper size
    and ~10x slower forward + backward on CPU). ``fast=False`` is the plain gather + weighted sum.
    """
    idx = neighbor_indices if k is None else neighbor_indices[:, :k].contiguous()
    nbr_points = gather_padded(s_points, idx)  # padding point at the origin; masked out below
    sq_dist = ((q_points.unsqueeze(1) - nbr_points) ** 2).sum(-1)  # (M, H)
    mask = (idx != s_points.shape[0]).to(sq_dist.dtype)
    w = mask / (sq_dist + eps)
    w = w / (w.sum(dim=1, keepdim=True) + eps)
    if not _use_embedding_bag(s_feats, fast):
        return (gather_padded(s_feats, idx) * w.unsqueeze(-1)).sum(dim=1)
    padded = pad_rows(s_feats)
    return F.embedding_bag(idx, padded, mode="sum", per_sample_weights=w.to(padded.dtype))


def knn_interpolate_reference(q_points: Tensor, s_points: Tensor, s_feats: Tensor, neighbor_indices: Tensor,
                              k: int | None = None, eps: float = 1e-8) -> Tensor:
    """Loop oracle of :func:`knn_interpolate` (float64)."""
    q = q_points.detach().double().cpu().numpy()
    s = s_points.detach().double().cpu().numpy()
    f = s_feats.detach().double().cpu().numpy()
    idx = neighbor_indices.cpu().numpy()
    if k is not None:
        idx = idx[:, :k]
    n = s.shape[0]
    out = np.zeros((q.shape[0], f.shape[1]))
    for i in range(q.shape[0]):
        ws, fs = [], []
        for j in idx[i]:
            if j < n:
                ws.append(1.0 / (float(((q[i] - s[j]) ** 2).sum()) + eps))
                fs.append(f[j])
        total = sum(ws) + eps
        for wj, fj in zip(ws, fs):
            out[i] += (wj / total) * fj
    return torch.from_numpy(out)

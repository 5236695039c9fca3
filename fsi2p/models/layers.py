"""Shared building blocks of the 2D3D-MATR backbones (as in its released code).

- GroupNorm everywhere, with the group count from :func:`group_norm_groups`.
- LeakyReLU with ``negative_slope = 0.2``.
- Convolutions keep their bias (GroupNorm does not disable it).
- "Pack mode" GroupNorm normalises (N, C) point features as one sample of shape (1, C, N).

Sub-module attribute names (``conv``, ``norm``, ``act``, ``conv1``, ``identity``...) mirror the baseline's, so the
parameter names of a state dict line up with the released 2D3D-MATR checkpoints.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

LEAKY_SLOPE = 0.2
DEFAULT_MAX_ELEMENTS = 1 << 24  # elements of one chunked temporary (patch-pair GT, fine matching)


def pad_rows(values: Tensor, pad_value: float = 0.0) -> Tensor:
    """``values`` (N, *C) with one padding row appended: index N is the "shadow" neighbour / padded patch member."""
    return torch.cat([values, values.new_full((1, *values.shape[1:]), pad_value)], dim=0)


def gather_padded(values: Tensor, indices: Tensor, pad_value: float = 0.0) -> Tensor:
    """``values`` (N, *C) at ``indices`` (*I) in [0, N], where N reads ``pad_value``; returns (*I, *C).

    The baseline pads point patches with point 1e10, pixel 1e10 and feature 0, and KPConv neighbourhoods with a
    far point and a zero feature. ``index_select`` keeps the backward a single scatter-add.
    """
    padded = pad_rows(values, pad_value)
    return padded.index_select(0, indices.reshape(-1)).view(*indices.shape, *values.shape[1:])


def unit_distance(similarity: Tensor, eps: float = 1e-8) -> Tensor:
    """Distance of unit vectors from their cosine ``s``: ``sqrt(max(2 - 2 s, 0) + eps)`` (the reference's formula,
    the eps keeping the gradient finite at s = 1)."""
    return torch.sqrt((2.0 - 2.0 * similarity).clamp(min=0.0) + eps)


def group_norm_groups(channels: int) -> int:
    """Number of GroupNorm groups for ``channels``: the largest of 32, 16, 8, 4, 2 that divides ``channels`` with at
    least 8 channels per group (32 -> 4, 64 -> 8, 128 -> 16, 256 / 512 / 1024 -> 32).

    Deviation: the baseline raises when no such count > 1 exists (``channels`` < 16 or odd); we return 1 (one group,
    i.e. normalise over all channels) so reduced "cpu-small" widths still build. Paper widths never reach it.
    """
    if channels < 1:
        raise ValueError(f"GroupNorm needs a positive channel count, got {channels}")
    groups = 32
    while groups > 1:
        if channels % groups == 0 and channels // groups >= 8:
            return groups
        groups //= 2
    return 1


def group_norm(channels: int) -> nn.GroupNorm:
    """``nn.GroupNorm`` over ``channels`` with the baseline's group rule (eps 1e-5, affine)."""
    return nn.GroupNorm(group_norm_groups(channels), channels)


def leaky_relu() -> nn.LeakyReLU:
    """The baseline's activation: LeakyReLU(0.2)."""
    return nn.LeakyReLU(LEAKY_SLOPE)


class GroupNormPackMode(nn.Module):
    """GroupNorm on packed point features: (N, C) is normalised as one sample (1, C, N).

    The wrapped module is ``self.norm`` (so its parameters are ``norm.weight`` / ``norm.bias``, as the baseline's).
    """

    def __init__(self, channels: int):
        super().__init__()
        self.norm = group_norm(channels)

    def forward(self, x: Tensor) -> Tensor:
        """x: (N, C) -> (N, C)."""
        n = self.norm
        return F.group_norm(x.t().unsqueeze(0), n.num_groups, n.weight, n.bias, n.eps).squeeze(0).t()


def group_norm_pack_mode_reference(x: Tensor, num_groups: int, weight: Tensor, bias: Tensor,
                                   eps: float = 1e-5) -> Tensor:
    """Plain oracle for :class:`GroupNormPackMode`: per group, mean / biased variance over all (point, channel) pairs.

    x: (N, C); weight, bias: (C,). Returns (N, C).
    """
    n, c = x.shape
    g = x.reshape(n, num_groups, c // num_groups)
    mean = g.mean(dim=(0, 2), keepdim=True)
    var = ((g - mean) ** 2).mean(dim=(0, 2), keepdim=True)
    return ((g - mean) / torch.sqrt(var + eps)).reshape(n, c) * weight + bias


class ConvBlock(nn.Module):
    """Conv2d (bias) -> optional GroupNorm -> optional LeakyReLU(0.2). (B, Cin, H, W) -> (B, Cout, H', W')."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, padding: int = 0,
                 dilation: int = 1, norm: bool = True, act: bool = True):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=padding,
                              dilation=dilation, bias=True)
        self.norm = group_norm(out_channels) if norm else nn.Identity()
        self.act = leaky_relu() if act else nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.norm(self.conv(x)))


def conv1x1(in_channels: int, out_channels: int) -> ConvBlock:
    """A bare 1x1 conv (bias, no norm, no activation), wrapped as a ConvBlock for the baseline's parameter names."""
    return ConvBlock(in_channels, out_channels, 1, norm=False, act=False)


class BasicBlock(nn.Module):
    """ResNet basic block (§3.2): conv3x3(stride)+GN+LReLU, conv3x3+GN; identity is ``Identity`` when stride == 1
    (the baseline then assumes ``in == out``) else conv3x3(stride)+GN; output LReLU(residual + identity).

    (B, Cin, H, W) -> (B, Cout, ceil(H / stride), ceil(W / stride)).

    Padding is ``dilation`` (the baseline keeps padding 1 for any dilation, which only works for dilation 1, the
    only value it uses).
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        if stride == 1 and in_channels != out_channels:
            raise ValueError(f"BasicBlock with stride 1 needs in == out channels, got {in_channels} -> {out_channels}")
        pad = dilation
        self.conv1 = ConvBlock(in_channels, out_channels, 3, stride=stride, padding=pad, dilation=dilation)
        self.conv2 = ConvBlock(out_channels, out_channels, 3, padding=pad, dilation=dilation, act=False)
        if stride == 1:
            self.identity: nn.Module = nn.Identity()
        else:
            self.identity = ConvBlock(in_channels, out_channels, 3, stride=stride, padding=pad, dilation=dilation,
                                      act=False)
        self.act = leaky_relu()

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.conv2(self.conv1(x)) + self.identity(x))


def count_parameters(module: nn.Module) -> int:
    """Number of scalar parameters of ``module`` (buffers excluded)."""
    return sum(p.numel() for p in module.parameters())

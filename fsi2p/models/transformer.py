"""Coarse tokens, the cross-modal transformer and the post-transformer image pyramid (as in 2D3D-MATR).

- :class:`FourierEmbedding`: ``[x, sin(f0 x), cos(f0 x), sin(f1 x), cos(f1 x), ...]`` with f_l = 2^(k0 + l), no pi.
- :class:`TransformerLayer`: post-norm attention + FFN (d -> 2d -> d, ReLU), no dropout.
- :class:`FusionModule`: in-proj per stream, Fourier positional embeddings added once, ``("self", "cross") * 3``
  layers whose weights are SHARED by the image and the point stream, a shared out-proj.
- :class:`FeaturePyramid`: 3 image levels from the (1, d, Hc, Wc) token map (stride-2 BasicBlocks + 1x1 latents).

Pixel convention (deliberate difference from the baseline): the 2D embedding's input is the normalised (u, v) =
(column, row) grid, u = col / (Wc - 1), v = row / (Hc - 1); the baseline feeds (h, w) = (row, col). Swapping the
two coordinates only permutes the 42 embedding features (within each (x0, x1) pair), i.e. the input columns of
``img_emb_proj``: a baseline checkpoint loads after swapping columns 2j and 2j + 1 of ``img_emb_proj.weight`` for
j = 0..20. Tokens stay row-major (index = row * Wc + col), as in the baseline.

Parameter names mirror the baseline (``transformer.{i}.attention.attention.q_token_layer`` ...).
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from fsi2p.models.layers import BasicBlock


class FourierEmbedding(nn.Module):
    """(*, D) -> (*, D * (2L + 1)) if ``use_input`` else (*, 2 L D).

    Layout: ``[x_0..x_{D-1}, sin(f_0 x_0..), cos(f_0 x_0..), sin(f_1 x_0..), cos(f_1 x_0..), ...]`` with
    f_l = 2^(k0 + l) (times pi if ``use_pi``). The baseline uses L = 10, k0 = 0, no pi, with input: 2D -> 42, 3D -> 63.
    """

    def __init__(self, length: int = 10, k0: float = 0.0, use_pi: bool = False, use_input: bool = True):
        super().__init__()
        self.length = length
        self.k0 = k0
        self.use_pi = use_pi
        self.use_input = use_input

    def output_dim(self, input_dim: int) -> int:
        return input_dim * (2 * self.length + (1 if self.use_input else 0))

    def forward(self, x: Tensor) -> Tensor:
        freqs = 2.0 ** torch.arange(self.length, dtype=x.dtype, device=x.device).add(self.k0)
        if self.use_pi:
            freqs = freqs * torch.pi
        theta = freqs.view(-1, 1) * x.unsqueeze(-2)  # (*, L, D)
        emb = torch.cat([torch.sin(theta), torch.cos(theta)], dim=-1).flatten(-2)  # (*, L * 2D)
        return torch.cat([x, emb], dim=-1) if self.use_input else emb

    def extra_repr(self) -> str:
        return f"length={self.length}, k0={self.k0:g}, use_pi={self.use_pi}, use_input={self.use_input}"


class MultiHeadAttention(nn.Module):
    """Q, K, V projections (bias) and softmax(Q K^T / sqrt(d / heads)) V, heads concatenated; no output projection
    (that is :class:`AttentionLayer`'s ``linear``). q: (B, N, d), k / v: (B, M, d) -> (B, N, d)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        if d_model % num_heads != 0:
            raise ValueError(f"d_model={d_model} is not divisible by num_heads={num_heads}")
        self.d_model = d_model
        self.num_heads = num_heads
        self.q_token_layer = nn.Linear(d_model, d_model)
        self.k_token_layer = nn.Linear(d_model, d_model)
        self.v_token_layer = nn.Linear(d_model, d_model)

    def _split(self, x: Tensor) -> Tensor:
        b, n, _ = x.shape
        return x.view(b, n, self.num_heads, -1).transpose(1, 2)  # (B, heads, n, d_head)

    def forward(self, q: Tensor, k: Tensor, v: Tensor, k_mask: Tensor | None = None) -> Tensor:
        """k_mask: optional (B, M) bool, True = ignore that key (the baseline never passes one)."""
        qh = self._split(self.q_token_layer(q))
        kh = self._split(self.k_token_layer(k))
        vh = self._split(self.v_token_layer(v))
        attn_mask = None if k_mask is None else ~k_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=attn_mask)  # default scale 1/sqrt(d_head)
        b, _, n, _ = out.shape
        return out.transpose(1, 2).reshape(b, n, self.d_model)


class AttentionLayer(nn.Module):
    """h = LayerNorm(q + Linear(MHA(q, k, v))) (post-norm)."""

    def __init__(self, d_model: int, num_heads: int):
        super().__init__()
        self.attention = MultiHeadAttention(d_model, num_heads)
        self.linear = nn.Linear(d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, q: Tensor, k: Tensor, v: Tensor, k_mask: Tensor | None = None) -> Tensor:
        return self.norm(q + self.linear(self.attention(q, k, v, k_mask)))


class AttentionOutput(nn.Module):
    """out = LayerNorm(h + Linear_{2d->d}(ReLU(Linear_{d->2d}(h))))."""

    def __init__(self, d_model: int):
        super().__init__()
        self.expand = nn.Linear(d_model, 2 * d_model)
        self.activation = nn.ReLU()
        self.squeeze = nn.Linear(2 * d_model, d_model)
        self.norm = nn.LayerNorm(d_model)

    def forward(self, h: Tensor) -> Tensor:
        return self.norm(h + self.squeeze(self.activation(self.expand(h))))


class TransformerLayer(nn.Module):
    """Post-norm transformer layer (as in 2D3D-MATR). q: (B, N, d); k, v: (B, M, d) -> (B, N, d). Also takes (N, d)."""

    def __init__(self, d_model: int = 256, num_heads: int = 4):
        super().__init__()
        self.attention = AttentionLayer(d_model, num_heads)
        self.output = AttentionOutput(d_model)

    def forward(self, q: Tensor, k: Tensor, v: Tensor, k_mask: Tensor | None = None) -> Tensor:
        unbatched = q.dim() == 2
        if unbatched:
            q, k, v = q.unsqueeze(0), k.unsqueeze(0), v.unsqueeze(0)
            k_mask = None if k_mask is None else k_mask.unsqueeze(0)
        out = self.output(self.attention(q, k, v, k_mask))
        return out.squeeze(0) if unbatched else out


def normalized_grid(height: int, width: int, device: torch.device | str | None = None,
                    dtype: torch.dtype = torch.float32) -> Tensor:
    """Normalised pixel grid of a (height, width) token map, row-major, in (u, v) order:
    u = col / (width - 1), v = row / (height - 1) (both ``linspace(0, 1)``; 0 for a size of 1). Returns (H*W, 2)."""
    v = torch.linspace(0.0, 1.0, height, device=device, dtype=dtype)
    u = torch.linspace(0.0, 1.0, width, device=device, dtype=dtype)
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    return torch.stack([uu.reshape(-1), vv.reshape(-1)], dim=1)


def coarse_image_tokens(feats: Tensor, grid_size: tuple[int, int]) -> Tensor:
    """Resize a (1, C, h, w) map to ``grid_size`` = (Hc, Wc) (bilinear, align_corners=True) and flatten it
    row-major to (Hc*Wc, C) tokens."""
    if feats.dim() != 4 or feats.shape[0] != 1:
        raise ValueError(f"expected a (1, C, h, w) feature map, got {tuple(feats.shape)}")
    if tuple(feats.shape[-2:]) != tuple(grid_size):
        feats = F.interpolate(feats, size=tuple(grid_size), mode="bilinear", align_corners=True)
    return feats[0].flatten(1).t()


def tokens_to_map(tokens: Tensor, grid_size: tuple[int, int]) -> Tensor:
    """(Hc*Wc, d) row-major tokens -> (1, d, Hc, Wc) map."""
    hc, wc = grid_size
    return tokens.t().reshape(1, tokens.shape[1], hc, wc)


class FusionModule(nn.Module):
    """Cross-modal fusion transformer (the baseline's ``CrossModalFusionModule``).

    forward(img_feats (1, Ci, h, w), pcd_feats (Nc, Cp), pcd_points (Nc, 3) metres, grid_size=None) ->
    (img_tokens (Hc*Wc, out), pcd_tokens (Nc, out)); the image map is first resized to ``grid_size`` (Hc, Wc)
    (default: the constructor's, (24, 32) at paper size).

    Each ``TransformerLayer`` in ``self.transformer`` serves BOTH streams: "self" runs img = L(img, img, img) then
    pcd = L(pcd, pcd, pcd); "cross" runs img = L(img, pcd, pcd) then pcd = L(pcd, img_updated, img_updated).
    """

    def __init__(self, image_in: int = 512, point_in: int = 1024, d_model: int = 256, num_heads: int = 4,
                 blocks: Sequence[str] = ("self", "cross") * 3, embedding_length: int = 10,
                 out_channels: int | None = None, grid_size: tuple[int, int] = (24, 32),
                 use_embedding: bool = True):
        super().__init__()
        for block in blocks:
            if block not in ("self", "cross"):
                raise ValueError(f"unknown transformer block {block!r}; expected 'self' or 'cross'")
        out_channels = d_model if out_channels is None else out_channels
        self.blocks = tuple(blocks)
        self.grid_size = tuple(grid_size)
        self.d_model = d_model
        self.out_channels = out_channels
        self.use_embedding = use_embedding
        if use_embedding:
            self.embedding = FourierEmbedding(embedding_length, use_pi=False, use_input=True)
            self.img_emb_proj = nn.Linear(self.embedding.output_dim(2), d_model)
            self.pcd_emb_proj = nn.Linear(self.embedding.output_dim(3), d_model)
        self.img_in_proj = nn.Linear(image_in, d_model)
        self.pcd_in_proj = nn.Linear(point_in, d_model)
        self.transformer = nn.ModuleList(TransformerLayer(d_model, num_heads) for _ in self.blocks)
        self.out_proj = nn.Linear(d_model, out_channels)

    def embed_2d(self, pixels: Tensor) -> Tensor:
        """(M, 2) normalised (u, v) -> (M, d)."""
        return self.img_emb_proj(self.embedding(pixels))

    def embed_3d(self, points: Tensor) -> Tensor:
        """(N, 3) metres -> (N, d), on the points centred at their mean."""
        return self.pcd_emb_proj(self.embedding(points - points.mean(dim=0, keepdim=True)))

    def forward(self, img_feats: Tensor, pcd_feats: Tensor, pcd_points: Tensor,
                grid_size: tuple[int, int] | None = None) -> tuple[Tensor, Tensor]:
        grid = self.grid_size if grid_size is None else tuple(grid_size)
        img = self.img_in_proj(coarse_image_tokens(img_feats, grid))  # (Hc*Wc, d)
        pcd = self.pcd_in_proj(pcd_feats)  # (Nc, d)
        if self.use_embedding:
            pixels = normalized_grid(grid[0], grid[1], device=img.device, dtype=img.dtype)
            img = img + self.embed_2d(pixels)
            pcd = pcd + self.embed_3d(pcd_points)
        img, pcd = img.unsqueeze(0), pcd.unsqueeze(0)
        for layer, block in zip(self.transformer, self.blocks):
            if block == "self":
                img = layer(img, img, img)
                pcd = layer(pcd, pcd, pcd)
            else:
                img = layer(img, pcd, pcd)
                pcd = layer(pcd, img, img)  # sees the image tokens already updated by this layer
        return self.out_proj(img[0]), self.out_proj(pcd[0])


class FeaturePyramid(nn.Module):
    """Post-transformer image pyramid (as in 2D3D-MATR): s1 = x, s_{k+1} = BasicBlock(d, d, stride 2)(s_k), then a 1x1
    ``latent_k`` conv on every level.

    forward(x (1, d, Hc, Wc)) -> (maps, tokens): maps = ``num_levels`` tensors (1, d, H_k, W_k) (24x32, 12x16, 6x8
    at paper size; not normalised) and tokens = the maps flattened row-major and concatenated,
    (sum_k H_k W_k, d) = (1008, d) at paper size, L2-normalised per token.
    """

    def __init__(self, d_model: int = 256, num_levels: int = 3):
        super().__init__()
        if num_levels < 1:
            raise ValueError(f"num_levels must be >= 1, got {num_levels}")
        self.num_levels = num_levels
        for k in range(1, num_levels + 1):
            setattr(self, f"latent_{k}", nn.Conv2d(d_model, d_model, kernel_size=1))
        for k in range(1, num_levels):
            setattr(self, f"downsample{k}", BasicBlock(d_model, d_model, stride=2))

    def forward(self, x: Tensor) -> tuple[list[Tensor], Tensor]:
        levels = [x]
        for k in range(1, self.num_levels):
            levels.append(getattr(self, f"downsample{k}")(levels[-1]))
        maps = [getattr(self, f"latent_{k + 1}")(f) for k, f in enumerate(levels)]
        tokens = torch.cat([m[0].flatten(1).t() for m in maps], dim=0)
        return maps, F.normalize(tokens, p=2, dim=1)

    @staticmethod
    def level_sizes(grid_size: tuple[int, int], num_levels: int = 3) -> list[tuple[int, int]]:
        """(H_k, W_k) of each level for a (Hc, Wc) input (stride-2 3x3 conv, padding 1: ceil halves)."""
        sizes = [tuple(grid_size)]
        for _ in range(1, num_levels):
            h, w = sizes[-1]
            sizes.append(((h + 1) // 2, (w + 1) // 2))
        return sizes

"""FS-I2P's Hierarchical Mamba Interaction Module: Focus, Sweep, MLayer and the per-level stacks (paper sec. 3.1).

    per level k (24x32, 12x16, 6x8 at paper size), from the same point tokens F_P:
        F_I^k, F_P ─ MLayer_1 ─ ... ─ MLayer_{n_k} ─▶ F_I^k', F_P^k'     n_k fixed (config) or chosen by DLAS
        MLayer = Focus ─▶ Sweep    (either switchable off)

- :class:`Focus`: ``F_I' = F_I + x2 ⊙ M((1 + x1) ⊙ LN(F_I) + y)`` with ``(x1, y, x2) = MLP(mean_N F_P)`` (last layer
  zero-initialised: identity at init, DiT's adaLN-Zero) and M = VMamba SS2D over the h×w map (or self-attention /
  window attention for the ``transformer`` / ``swin`` layer types).
- :class:`Sweep`: the image is cut into t streams of o² tokens; the hybrid stream ``[F_I^1, F_P, F_I^2, F_P, ...,
  F_I^t, F_P]`` (length hw + tN) goes through one pre-norm 1-D VSS/Mamba block (causal, unidirectional); the output is
  split, the image streams are put back in place and the t point copies are merged, ``F_P^re = Σ_u λ_u F_P^{u'}``
  (λ learnable, init 1/t).
- :class:`HierarchicalInteraction`: the module :func:`fsi2p.models.model.build_interaction` plugs in; returns the
  refined maps, one point feature per level (HTS takes the max over levels of the cosine scores) and the DLAS record.

Token orders of the Sweep stream (``interaction.token_order``; image tokens are indexed row-major, i = row·w + col):
``paper`` / ``bidirectional`` windows of o×o, row-major over the (h/o)×(w/o) window grid, row-major inside a
window; ``raster`` the whole map row-major, cut into chunks of o² consecutive tokens; ``reverse`` the raster order
reversed (bottom→top, right→left), cut likewise; ``column`` column-major (top→bottom, then left→right), cut
likewise.
Every order inserts F_P after each of its t chunks. ``bidirectional`` scans the paper stream forward with one Mamba
mixer and the reversed stream with a second one (own parameters), and sums the two outputs (Vim-style).

Every reading of an ambiguity of the paper is listed in ``docs/architecture.md`` ("FS-I2P modules").
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsi2p.errors import FsI2PError
from fsi2p.models.ssm import SS2D, MambaBlock, VSSBlock1D

TOKEN_ORDERS = ("paper", "raster", "reverse", "column", "bidirectional")
LAYER_TYPES = ("mamba", "transformer", "swin")
FFN_RATIO = 2  # transformer / swin layers: d -> 2d -> d, as the baseline's fusion transformer


# --------------------------------------------------------------------------------------------------------------------
# Windows, token orders and the hybrid stream


def window_partition(x: Tensor, o: int) -> Tensor:
    """(B, h, w, C) -> (B, t, o·o, C), t = (h/o)(w/o): windows row-major over the window grid, tokens row-major
    inside each window."""
    b, h, w, c = x.shape
    x = x.view(b, h // o, o, w // o, o, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, (h // o) * (w // o), o * o, c)


def window_reverse(windows: Tensor, o: int, h: int, w: int) -> Tensor:
    """Inverse of :func:`window_partition`: (B, t, o·o, C) -> (B, h, w, C)."""
    b, _, _, c = windows.shape
    x = windows.reshape(b, h // o, w // o, o, o, c).permute(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h, w, c)


def stream_permutation(h: int, w: int, o: int, order: str) -> Tensor:
    """(h·w,) long: the row-major index of the image token at each image position of the stream (the t chunks of
    o² tokens concatenated). ``paper``/``bidirectional`` = window order (as :func:`window_partition`)."""
    idx = torch.arange(h * w).view(h, w)
    if order in ("paper", "bidirectional"):
        return idx.view(h // o, o, w // o, o).permute(0, 2, 1, 3).reshape(-1)
    if order == "raster":
        return idx.reshape(-1)
    if order == "reverse":
        return idx.reshape(-1).flip(0)
    if order == "column":
        return idx.t().reshape(-1)
    raise ValueError(f"unknown token order {order!r}; expected one of {TOKEN_ORDERS}")


def check_window(size: tuple[int, int], o: int, order: str, level: int) -> None:
    """FsI2PError unless windows of o×o (paper order) or chunks of o² tokens (other orders) tile the level."""
    h, w = size
    tiles = (h % o == 0 and w % o == 0) if order in ("paper", "bidirectional") else (h * w) % (o * o) == 0
    if not tiles:
        raise FsI2PError(f"model.interaction.window_sizes[{level}]={o} does not tile level {level} of size {h}x{w} "
                         f"(token_order={order}); choose a divisor of both sides")


def interleave(streams: Tensor, points: Tensor) -> Tensor:
    """(B, t, S, C) image streams, (B, N, C) points -> (B, t·(S+N), C) = [F_I^1, F_P, F_I^2, F_P, ..., F_I^t, F_P]."""
    b, t, _, c = streams.shape
    copies = points[:, None].expand(b, t, points.shape[1], points.shape[2])
    return torch.cat([streams, copies], dim=2).reshape(b, -1, c)


def split_stream(hybrid: Tensor, t: int, s: int) -> tuple[Tensor, Tensor]:
    """Inverse of :func:`interleave`: (B, t·(S+N), C) -> (streams (B, t, S, C), point copies (B, t, N, C))."""
    b, length, c = hybrid.shape
    seg = hybrid.view(b, t, length // t, c)
    return seg[:, :, :s], seg[:, :, s:]


# --------------------------------------------------------------------------------------------------------------------
# Mixers of the Sweep stream: (streams (B, t, S, C), points (B, N, C)) -> (streams', point copies (B, t, N, C))


def mamba_from_projection(op: MambaBlock, xz: Tensor) -> Tensor:
    """``MambaBlock.forward`` after its in_proj: xz = in_proj(x) (B, L, 2E) -> (B, L, C).

    Lets the Sweep project the N point tokens once instead of t times (the copies are identical before the
    scan). Tests check it equals ``op(x)``."""
    length = xz.shape[1]
    xs, z = xz.chunk(2, dim=-1)  # (B, L, E) each
    xs = F.silu(op.conv1d(xs.transpose(1, 2))[..., :length])  # causal conv: keep the first L outputs
    gate_inside = op.out_norm is None
    y = op.core(xs[:, None], z=z.transpose(1, 2)[:, None] if gate_inside else None)
    y = y[:, 0].transpose(1, 2)  # (B, L, E)
    if not gate_inside:
        y = op.out_norm(y) * F.silu(z)
    return op.out_proj(y)


class MambaStreamMixer(nn.Module):
    """Pre-norm 1-D VSS block over the hybrid stream (:class:`VSSBlock1D`: LN, Mamba with LN(E) before the SiLU(z)
    gate, residual, optional MLP); causal, K = 1. ``bidirectional``: a second Mamba mixer (own parameters) scans
    the reversed stream; the two outputs are summed before the residual.

    ``share_point_projection`` (default True): LN + in_proj of the N point tokens are computed once and expanded to
    the t copies, exact because the copies are identical before the scan. ``False`` runs the block on the
    materialised stream (the reference path).
    """

    def __init__(self, d_model: int, bidirectional: bool = False, mlp_ratio: float = 0.0, **mamba_kwargs: Any):
        super().__init__()
        self.block = VSSBlock1D(d_model, mlp_ratio=mlp_ratio, **mamba_kwargs)
        self.reverse = MambaBlock(d_model, **{**mamba_kwargs, "out_norm": True}) if bidirectional else None
        self.share_point_projection = True

    def forward(self, streams: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        blk = self.block
        t, s = streams.shape[1], streams.shape[2]
        residual = interleave(streams, points)  # (B, L, C)
        if self.share_point_projection:
            ns, npts = blk.norm(streams), blk.norm(points)  # points: once, not t times
            y = mamba_from_projection(blk.op, interleave(blk.op.in_proj(ns), blk.op.in_proj(npts)))
            if self.reverse is not None:
                xz = interleave(self.reverse.in_proj(ns), self.reverse.in_proj(npts))
                y = y + mamba_from_projection(self.reverse, xz.flip(1)).flip(1)
        else:
            normed = blk.norm(residual)
            y = blk.op(normed)
            if self.reverse is not None:
                y = y + self.reverse(normed.flip(1)).flip(1)
        x = residual + blk.drop_path(y)
        if blk.mlp is not None:
            x = x + blk.drop_path(blk.mlp(blk.norm2(x)))
        return split_stream(x, t, s)

    def zero_residual_(self) -> None:
        """Zero the last projection of every residual branch: the mixer becomes the identity."""
        _zero_linears(self.block.op.out_proj, self.reverse.out_proj if self.reverse is not None else None,
                      self.block.mlp.fc2 if self.block.mlp is not None else None)


def _zero_linears(*layers: nn.Linear | None) -> None:
    with torch.no_grad():
        for layer in layers:
            if layer is not None:
                layer.weight.zero_()
                if layer.bias is not None:
                    layer.bias.zero_()


def zero_transformer_residual_(layer: nn.TransformerEncoderLayer) -> None:
    """A pre-norm encoder layer as the identity: its attention and feed-forward branches end in zero projections."""
    _zero_linears(layer.self_attn.out_proj, layer.linear2)


def transformer_layer(d_model: int, heads: int) -> nn.TransformerEncoderLayer:
    """A standard pre-norm Transformer encoder layer (MHA + FFN d->2d->d, ReLU, no dropout), (B, L, C)."""
    return nn.TransformerEncoderLayer(d_model, heads, dim_feedforward=FFN_RATIO * d_model, dropout=0.0,
                                      activation="relu", batch_first=True, norm_first=True)


def _heads_mask(mask: Tensor | None, batch: int, heads: int) -> Tensor | None:
    """(t, L, L) bool (True = blocked) -> (batch·t·heads, L, L), the layout nn.MultiheadAttention wants."""
    if mask is None:
        return None
    t, length, _ = mask.shape
    return mask[None, :, None].expand(batch, t, heads, length, length).reshape(batch * t * heads, length, length)


def shifted_window_mask(h: int, w: int, o: int, shift: int, extra: int = 0) -> Tensor | None:
    """Swin's mask for cyclically shifted windows: (t, o²+extra, o²+extra) bool, True = the two tokens came from
    different regions before the roll. The ``extra`` tokens (appended point tokens) see and are seen by all."""
    if shift == 0:
        return None
    labels = torch.zeros(h, w, dtype=torch.long)
    region = 0
    for rows in (slice(0, h - o), slice(h - o, h - shift), slice(h - shift, h)):
        for cols in (slice(0, w - o), slice(w - o, w - shift), slice(w - shift, w)):
            labels[rows, cols] = region
            region += 1
    win = window_partition(labels.view(1, h, w, 1), o)[0, :, :, 0]  # (t, o²)
    s = o * o
    mask = torch.zeros(win.shape[0], s + extra, s + extra, dtype=torch.bool)
    mask[:, :s, :s] = win[:, :, None] != win[:, None, :]
    return mask


class TransformerStreamMixer(nn.Module):
    """The ``transformer`` layer type: one pre-norm Transformer encoder layer over the whole hybrid stream."""

    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.layer = transformer_layer(d_model, heads)

    def forward(self, streams: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        t, s = streams.shape[1], streams.shape[2]
        return split_stream(self.layer(interleave(streams, points)), t, s)

    def zero_residual_(self) -> None:
        zero_transformer_residual_(self.layer)


class SwinStreamMixer(nn.Module):
    """The ``swin`` layer type: a pre-norm Transformer layer inside each segment [F_I^u, F_P] (window tokens attend
    to their window and to the point tokens; the point copy u attends to window u and the points), windows
    cyclically shifted by o/2 on odd layers with Swin's mask (:class:`Sweep` does the roll)."""

    def __init__(self, d_model: int, heads: int, mask: Tensor | None = None):
        super().__init__()
        self.layer = transformer_layer(d_model, heads)
        self.heads = heads
        self.register_buffer("mask", mask, persistent=False)

    def forward(self, streams: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        b, t, s, c = streams.shape
        segments = interleave(streams, points).view(b * t, -1, c)  # (B·t, S+N, C)
        mask = self.mask
        if mask is not None and mask.shape[-1] != segments.shape[1]:  # mask built for another N: extend it
            mask = F.pad(mask[:, :s, :s], (0, segments.shape[1] - s, 0, segments.shape[1] - s), value=False)
        out = self.layer(segments, src_mask=_heads_mask(mask, b, self.heads))
        return split_stream(out.reshape(b, -1, c), t, s)

    def zero_residual_(self) -> None:
        zero_transformer_residual_(self.layer)


# --------------------------------------------------------------------------------------------------------------------
# Focus mixers: (B, h, w, C) -> (B, h, w, C)


class GlobalSelfAttention(nn.Module):
    """The ``transformer`` Focus mixer: multi-head self-attention over the h·w tokens (replaces SS2D)."""

    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(d_model, heads, batch_first=True)

    def forward(self, x: Tensor) -> Tensor:
        b, h, w, c = x.shape
        tokens = x.reshape(b, h * w, c)
        return self.attn(tokens, tokens, tokens, need_weights=False)[0].view(b, h, w, c)


class WindowSelfAttention(nn.Module):
    """The ``swin`` Focus mixer: multi-head self-attention inside o×o windows, cyclically shifted by ``shift``
    (Swin's masked shifted windows)."""

    def __init__(self, d_model: int, heads: int, size: tuple[int, int], o: int, shift: int = 0):
        super().__init__()
        self.attn = nn.MultiheadAttention(d_model, heads, batch_first=True)
        self.o, self.shift, self.heads = o, shift, heads
        self.register_buffer("mask", shifted_window_mask(size[0], size[1], o, shift), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        b, h, w, c = x.shape
        if self.shift:
            x = torch.roll(x, (-self.shift, -self.shift), dims=(1, 2))
        win = window_partition(x, self.o)
        t, s = win.shape[1], win.shape[2]
        tokens = win.reshape(b * t, s, c)
        out = self.attn(tokens, tokens, tokens, attn_mask=_heads_mask(self.mask, b, self.heads),
                        need_weights=False)[0]
        out = window_reverse(out.view(b, t, s, c), self.o, h, w)
        if self.shift:
            out = torch.roll(out, (self.shift, self.shift), dims=(1, 2))
        return out


# --------------------------------------------------------------------------------------------------------------------
# Focus, Sweep, MLayer


class Focus(nn.Module):
    """Point-conditioned global calibration of the image map (adaLN-Zero around a 2-D scan).

    forward(img (B, h, w, C), points (B, N, C)) -> (B, h, w, C):
    ``(x1, y, x2) = Linear(C,3C)(SiLU(Linear(C,C)(mean_N F_P)))``; ``img + x2 ⊙ mixer((1 + x1) ⊙ LN(img) + y)``
    with LN without affine. The last Linear is zero-initialised, so Focus is the identity at init.
    """

    def __init__(self, d_model: int, mixer: nn.Module):
        super().__init__()
        self.norm = nn.LayerNorm(d_model, elementwise_affine=False)
        self.modulation = nn.Sequential(nn.Linear(d_model, d_model), nn.SiLU(), nn.Linear(d_model, 3 * d_model))
        nn.init.zeros_(self.modulation[-1].weight)
        nn.init.zeros_(self.modulation[-1].bias)
        self.mixer = mixer

    def forward(self, img: Tensor, points: Tensor) -> Tensor:
        x1, y, x2 = (f[:, None, None] for f in self.modulation(points.mean(dim=1)).chunk(3, dim=-1))  # (B,1,1,C)
        return img + x2 * self.mixer((1 + x1) * self.norm(img) + y)


class Sweep(nn.Module):
    """Windowed hybrid-stream interaction at one level.

    forward(img (B, h, w, C), points (B, N, C)) -> (img' (B, h, w, C), points' (B, N, C)):
    t streams of o² tokens in ``order`` (module docstring), each followed by the N point tokens, one ``mixer``
    pass, image streams put back in place, ``points' = Σ_u λ_u copy_u`` with λ ∈ R^t initialised to 1/t.
    ``shift`` > 0 rolls the map by (-shift, -shift) before the windows are cut (swin layers only).
    """

    def __init__(self, size: tuple[int, int], o: int, mixer: nn.Module, order: str = "paper", shift: int = 0):
        super().__init__()
        h, w = size
        if order not in TOKEN_ORDERS:
            raise ValueError(f"unknown token order {order!r}; expected one of {TOKEN_ORDERS}")
        self.size, self.o, self.order, self.shift = (h, w), o, order, shift
        self.t = h * w // (o * o)
        self.mixer = mixer
        self.lam = nn.Parameter(torch.full((self.t,), 1.0 / self.t))
        perm = stream_permutation(h, w, o, order)
        self.register_buffer("perm", perm, persistent=False)
        self.register_buffer("inverse", torch.argsort(perm), persistent=False)

    def to_streams(self, img: Tensor) -> Tensor:
        """(B, h, w, C) -> (B, t, o², C) in this Sweep's token order."""
        b, h, w, c = img.shape
        if self.order in ("paper", "bidirectional"):
            return window_partition(img, self.o)
        return img.reshape(b, h * w, c)[:, self.perm].view(b, self.t, self.o * self.o, c)

    def from_streams(self, streams: Tensor) -> Tensor:
        """Inverse of :meth:`to_streams` (the paper's Reorganize): (B, t, o², C) -> (B, h, w, C)."""
        h, w = self.size
        b, c = streams.shape[0], streams.shape[-1]
        if self.order in ("paper", "bidirectional"):
            return window_reverse(streams, self.o, h, w)
        return streams.reshape(b, h * w, c)[:, self.inverse].view(b, h, w, c)

    def forward(self, img: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        if self.shift:
            img = torch.roll(img, (-self.shift, -self.shift), dims=(1, 2))
        streams, copies = self.mixer(self.to_streams(img), points)
        img = self.from_streams(streams)
        if self.shift:
            img = torch.roll(img, (self.shift, self.shift), dims=(1, 2))
        return img, torch.einsum("t,btnc->bnc", self.lam, copies)


class MLayer(nn.Module):
    """Focus -> Sweep (either may be None: removed). (img (B, h, w, C), points (B, N, C)) -> same shapes."""

    def __init__(self, focus: Focus | None, sweep: Sweep | None):
        super().__init__()
        self.focus = focus
        self.sweep = sweep

    def forward(self, img: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        if self.focus is not None:
            img = self.focus(img, points)
        if self.sweep is not None:
            img, points = self.sweep(img, points)
        return img, points


def build_mlayer(cfg: Any, size: tuple[int, int], o: int, index: int, level: int = 0) -> MLayer:
    """MLayer number ``index`` (0-based) of a level of ``size`` with window o, from a ModelConfig."""
    ic = cfg.interaction
    d = cfg.transformer.d_model
    if ic.layer_type not in LAYER_TYPES:
        raise ValueError(f"unknown layer type {ic.layer_type!r}; expected one of {LAYER_TYPES}")
    ssm = dict(d_state=ic.d_state, dt_rank=ic.dt_rank, backend=ic.scan_backend)
    # swin: shift the windows by o/2 on odd layers, when there is more than one window (Swin's rule)
    shift = o // 2 if (ic.layer_type == "swin" and index % 2 == 1 and (size[0] > o or size[1] > o)) else 0
    focus = sweep = None
    if ic.focus:
        if ic.layer_type == "mamba":
            mixer: nn.Module = SS2D(d, ssm_ratio=ic.expand, d_conv=ic.focus_d_conv, directions=4, **ssm)
        elif ic.layer_type == "transformer":
            mixer = GlobalSelfAttention(d, ic.heads)
        else:
            check_window(size, o, "paper", level)
            mixer = WindowSelfAttention(d, ic.heads, size, o, shift)
        focus = Focus(d, mixer)
    if ic.sweep:
        order = ic.token_order
        check_window(size, o, order, level)
        if ic.layer_type == "mamba":
            stream: nn.Module = MambaStreamMixer(d, bidirectional=order == "bidirectional", mlp_ratio=ic.mlp_ratio,
                                                 expand=ic.expand, d_conv=ic.d_conv, **ssm)
        elif ic.layer_type == "transformer":
            stream = TransformerStreamMixer(d, ic.heads)
        else:
            stream = SwinStreamMixer(d, ic.heads, shifted_window_mask(size[0], size[1], o, shift))
        sweep = Sweep(size, o, stream, order, shift)
    return MLayer(focus, sweep)


# --------------------------------------------------------------------------------------------------------------------
# The hierarchical module


class HierarchicalInteraction(nn.Module):
    """Per-level stacks of MLayers between the feature pyramid and the score map (the model's ``interaction``).

    forward(level_maps: list of (1, d, h_k, w_k), pcd_tokens (Nc, d)) ->
    (maps: same shapes, refined; level_pcd: list of (Nc, d), one per level; extra: dict) with extra =
    ``level_depths`` (L,) long (MLayers run per level) and, with DLAS, ``policy_log_prob`` (0-dim, Σ_k log p(n_k)),
    ``policy_entropy`` (0-dim, summed over levels), ``policy_probs`` (L', l_max + 1) detached.

    Depth: ``policy.enabled`` -> DLAS picks n_k ∈ {0..l_max} per level (sampled in training, argmax in eval) and
    each level holds l_max MLayers; otherwise every level runs ``interaction.depth`` MLayers. Depth 0 = identity.
    Without HTS (``interaction.hts = False``) only the finest level is matched (model.py), so only that level
    interacts; the other levels pass through and all levels report the finest level's point features.
    """

    def __init__(self, cfg: Any, level_sizes: list[tuple[int, int]]):
        super().__init__()
        ic, pc = cfg.interaction, cfg.policy
        if len(ic.window_sizes) != len(level_sizes):
            raise FsI2PError(f"model.interaction.window_sizes needs {len(level_sizes)} values, "
                             f"got {list(ic.window_sizes)}")
        self.num_levels = len(level_sizes)
        self.active_levels = self.num_levels if ic.hts else 1
        self.level_sizes = [tuple(s) for s in level_sizes]
        self.num_layers = pc.l_max if pc.enabled else ic.depth
        self.fixed_depth = ic.depth
        self.levels = nn.ModuleList(
            nn.ModuleList(build_mlayer(cfg, self.level_sizes[k], ic.window_sizes[k], i, k)
                          for i in range(self.num_layers))
            for k in range(self.active_levels))
        if ic.identity_init:  # Focus is the identity at init anyway (adaLN-Zero)
            for layer in (m for level in self.levels for m in level):
                if layer.sweep is not None:
                    layer.sweep.mixer.zero_residual_()
        self.policy = None
        if pc.enabled:
            from fsi2p.models.policy import DLAS

            self.policy = DLAS(cfg.transformer.d_model, self.active_levels, pc.l_max, hidden=pc.hidden,
                               reward_delta=pc.reward_delta, baseline_momentum=pc.baseline_momentum,
                               loss_weights=pc.reward_weights)

    def forward(self, level_maps: list[Tensor], pcd_tokens: Tensor
                ) -> tuple[list[Tensor], list[Tensor], dict[str, Tensor]]:
        if len(level_maps) != self.num_levels:
            raise ValueError(f"expected {self.num_levels} level maps, got {len(level_maps)}")
        device = pcd_tokens.device
        extra: dict[str, Tensor] = {}
        if self.policy is not None:
            from fsi2p.models.policy import policy_state

            states = torch.stack([policy_state(m[0].flatten(1).t(), pcd_tokens)
                                  for m in level_maps[: self.active_levels]]).detach()  # no RL gradient upstream
            decision = self.policy(states)
            depths = decision.actions
            extra.update(policy_log_prob=decision.log_prob, policy_entropy=decision.entropy,
                         policy_probs=decision.probs.detach())
        else:
            depths = torch.full((self.active_levels,), self.fixed_depth, dtype=torch.long, device=device)
        level_depths = torch.zeros(self.num_levels, dtype=torch.long, device=device)
        level_depths[: self.active_levels] = depths
        extra["level_depths"] = level_depths

        maps, level_pcd = list(level_maps), []
        for k, n in enumerate(depths.tolist()):
            img = level_maps[k].permute(0, 2, 3, 1)  # (1, h, w, d) channels-last
            pts = pcd_tokens[None]
            for layer in self.levels[k][:n]:
                img, pts = layer(img, pts)
            if n > 0:
                maps[k] = img.permute(0, 3, 1, 2).contiguous()
            level_pcd.append(pts[0])
        if self.active_levels < self.num_levels:
            level_pcd = level_pcd * self.num_levels  # the same object: the score map uses it once
        return maps, level_pcd, extra

    def policy_loss(self, matching_loss: Tensor, out: dict[str, Any]) -> dict[str, Tensor]:
        """``loss_total`` = ξ1·L_i + ξ2·L_r (just L_i without DLAS) and logged 0-dim scalars with DLAS:
        ``matching_loss`` (L_i), ``policy_loss``, ``reward``, ``baseline``, ``policy_entropy``, ``depth_level{k}``
        (k = 1 finest)."""
        if self.policy is None:
            return {"loss_total": matching_loss}
        losses = self.policy.loss(matching_loss, out["policy_log_prob"])
        losses["policy_entropy"] = out["policy_entropy"].detach()
        for k in range(self.num_levels):
            losses[f"depth_level{k + 1}"] = out["level_depths"][k].float()
        return losses

"""Chunked two-pass selective scan in pure PyTorch (``backend="chunked"``), for GPUs without mamba_ssm.

The stable form of the chunked scan. Split L into nc chunks of T steps:

1. Within every chunk at once, from a zero state: ``H_t = dA_t ⊙ H_{t-1} + x_t`` — a loop of T steps over
   (b, nc, E, N) slices, so each step is one big kernel on a GPU.
2. Across chunks, sequentially (nc steps): ``s_{c+1} = P_c ⊙ s_c + H_{T-1, c}`` with s_0 = h0 and the chunk decay
   ``P_c = prod_t dA_t``.
3. Correct every position: ``h_t = H_t + G_t ⊙ s_c`` with ``G_t = exp(cumsum_{s<=t} dt_s A)``.

Every exponent is dt·A summed over a chunk (≤ 0 for A ≤ 0, dt ≥ 0), so nothing overflows — unlike the rescaled
``exp(-cumsum)`` trick, which gives NaN once dt·|A|·T exceeds ~88 in fp32. Python steps: T + nc, about 2·sqrt(L).
The padded tail has dt = 0 (decay 1, no input), so the last state is exact.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from fsi2p.models.ssm.ref import check_inputs, compute_dtype, discretized_delta


def default_chunk_size(L: int) -> int:
    """T ≈ sqrt(L) minimises the T + L/T sequential steps."""
    return max(1, int(round(math.sqrt(L))))


def _to_chunks(x: Tensor, nc: int, T: int) -> Tensor:
    """(b, ..., nc·T) -> (b, T, nc, ...) contiguous (slices along dim 1 are then dense)."""
    lead = x.shape[1:-1]
    x = x.reshape(x.shape[0], *lead, nc, T)
    k = len(lead)
    return x.permute(0, k + 2, k + 1, *range(1, k + 1)).contiguous()


def selective_scan_chunked(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    h0: Tensor | None = None,
    return_last_state: bool = False,
    chunk_size: int | None = None,
) -> Tensor | tuple[Tensor, Tensor]:
    """Same contract as :func:`fsi2p.models.ssm.ref.selective_scan_ref`; y (b, E, L) [, last state (b, E, N)]."""
    B, C = check_inputs(u, delta, A, B, C, D, z, delta_bias, h0)
    out_dtype, cd = u.dtype, compute_dtype(u)
    b, E, L = u.shape
    G, N = B.shape[1], A.shape[1]
    T = default_chunk_size(L) if chunk_size is None else max(1, min(int(chunk_size), L))
    nc = -(-L // T)
    pad = nc * T - L
    u_ = u.to(cd)
    dt = discretized_delta(delta.to(cd), None if delta_bias is None else delta_bias.to(cd), delta_softplus)
    dtc = _to_chunks(F.pad(dt, (0, pad)), nc, T)  # (b, T, nc, E); padded dt = 0 -> identity steps
    uc = _to_chunks(F.pad(u_, (0, pad)), nc, T)
    Bc = _to_chunks(F.pad(B.to(cd), (0, pad)), nc, T)  # (b, T, nc, G, N)
    Cc = _to_chunks(F.pad(C.to(cd), (0, pad)), nc, T)
    log_dA = dtc[..., None] * A.to(cd)  # (b, T, nc, E, N)
    dA = torch.exp(log_dA)
    x = ((dtc * uc).reshape(b, T, nc, G, E // G, 1) * Bc[:, :, :, :, None, :]).reshape(b, T, nc, E, N)

    # Pass 1: every chunk from a zero state, all chunks in parallel.
    Hs: list[Tensor] = []
    h: Tensor | None = None
    for dA_t, x_t in zip(dA.unbind(1), x.unbind(1)):
        h = x_t if h is None else torch.addcmul(x_t, dA_t, h)
        Hs.append(h)
    H = torch.stack(Hs, dim=1)  # (b, T, nc, E, N)
    decay = torch.exp(torch.cumsum(log_dA, dim=1))  # G_t within the chunk, (b, T, nc, E, N)

    # Pass 2: carry the chunk-start states s_c across chunks.
    s = u_.new_zeros(b, E, N) if h0 is None else h0.to(cd)
    starts = [s]
    for P_c, H_c in zip(decay[:, -1].unbind(1)[:-1], H[:, -1].unbind(1)[:-1]):
        s = torch.addcmul(H_c, P_c, s)
        starts.append(s)
    S = torch.stack(starts, dim=1)  # (b, nc, E, N)
    Hfull = torch.addcmul(H, decay, S[:, None])

    y = torch.einsum("btcgkn,btcgn->bgkct", Hfull.reshape(b, T, nc, G, E // G, N), Cc)
    y = y.reshape(b, E, nc * T)[..., :L]
    if D is not None:
        y = y + D.to(cd)[None, :, None] * u_
    if z is not None:
        y = y * F.silu(z.to(cd))
    y = y.to(out_dtype)
    return (y, Hfull[:, -1, -1]) if return_last_state else y

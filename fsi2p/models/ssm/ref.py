"""Reference selective scan (the test oracle) and the input checks every backend shares.

Math (Mamba-1, Gu & Dao 2023; mamba_ssm's ``selective_scan_ref`` layout), per batch b, channel d, state n, time t::

    dt_t   = softplus(delta_t + delta_bias)            (softplus only if delta_softplus)
    h_t    = exp(dt_t * A[d, n]) * h_{t-1} + dt_t * B_t[n] * u_t        h_{-1} = h0 (default 0)
    y_t    = sum_n C_t[n] * h_t[n] + D[d] * u_t
    out_t  = y_t * silu(z_t)                           (only if z is given)

B/C may be grouped, (b, G, N, L): channel d uses group d // (E / G) (contiguous blocks, as mamba_ssm and VMamba).
The oracle is a plain loop over t with no tricks; it is exact to rounding in the compute dtype (fp64 in tests).
The loop reads time slices through ``unbind`` rather than indexing so its autograd backward stays O(L), not O(L^2)
(a known pitfall of the closed form) and the oracle stays usable at benchmark lengths.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor


def compute_dtype(u: Tensor) -> torch.dtype:
    """The dtype a scan computes in: fp64 for fp64 inputs, else fp32 (half/bf16 are promoted, like mamba_ssm)."""
    return torch.float64 if u.dtype == torch.float64 else torch.float32


def as_grouped(M: Tensor, batch: int, E: int, name: str) -> Tensor:
    """B or C as (b, G, N, L): (b, N, L) -> (b, 1, N, L); checks that G divides E."""
    if M.dim() == 3:
        M = M.unsqueeze(1)
    if M.dim() != 4 or M.shape[0] != batch:
        raise ValueError(f"selective_scan: {name} must be (B, N, L) or (B, G, N, L), got {tuple(M.shape)}")
    if E % M.shape[1] != 0:
        raise ValueError(f"selective_scan: {name} has {M.shape[1]} groups, which does not divide E={E}")
    return M


def align_groups(B: Tensor, C: Tensor) -> tuple[Tensor, Tensor]:
    """Give grouped B (b, GB, N, L) and C (b, GC, N, L) one common group count lcm(GB, GC) (exact repeat)."""
    gb, gc = B.shape[1], C.shape[1]
    g = gb * gc // math.gcd(gb, gc)
    if gb != g:
        B = B.repeat_interleave(g // gb, dim=1)
    if gc != g:
        C = C.repeat_interleave(g // gc, dim=1)
    return B, C


def check_inputs(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None,
    z: Tensor | None,
    delta_bias: Tensor | None,
    h0: Tensor | None,
) -> tuple[Tensor, Tensor]:
    """Validate shapes; return B and C as grouped (b, G, N, L) with a common G.

    u, delta, z: (b, E, L); A: (E, N); B, C: (b, N, L) or (b, G, N, L); D, delta_bias: (E,); h0: (b, E, N).
    """
    if u.dim() != 3:
        raise ValueError(f"selective_scan: u must be (B, E, L), got {tuple(u.shape)}")
    b, E, L = u.shape
    if delta.shape != u.shape:
        raise ValueError(f"selective_scan: delta {tuple(delta.shape)} must match u {tuple(u.shape)}")
    if A.dim() != 2 or A.shape[0] != E:
        raise ValueError(f"selective_scan: A must be (E={E}, N), got {tuple(A.shape)}")
    if A.is_complex():
        raise ValueError("selective_scan: complex A is not supported")
    N = A.shape[1]
    B = as_grouped(B, b, E, "B")
    C = as_grouped(C, b, E, "C")
    for name, M in (("B", B), ("C", C)):
        if M.shape[2] != N or M.shape[3] != L:
            raise ValueError(f"selective_scan: {name} {tuple(M.shape)} needs N={N} and L={L}")
    for name, v in (("D", D), ("delta_bias", delta_bias)):
        if v is not None and tuple(v.shape) != (E,):
            raise ValueError(f"selective_scan: {name} must be ({E},), got {tuple(v.shape)}")
    if z is not None and z.shape != u.shape:
        raise ValueError(f"selective_scan: z {tuple(z.shape)} must match u {tuple(u.shape)}")
    if h0 is not None and tuple(h0.shape) != (b, E, N):
        raise ValueError(f"selective_scan: h0 must be ({b}, {E}, {N}), got {tuple(h0.shape)}")
    return align_groups(B, C)


def discretized_delta(delta: Tensor, delta_bias: Tensor | None, delta_softplus: bool) -> Tensor:
    """dt = softplus(delta + bias) (or without softplus), (b, E, L). Softplus has torch's threshold 20, like the
    CUDA kernel (``delta <= 20 ? log1p(exp(delta)) : delta``)."""
    if delta_bias is not None:
        delta = delta + delta_bias[None, :, None]
    return F.softplus(delta) if delta_softplus else delta


def selective_scan_ref(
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
) -> Tensor | tuple[Tensor, Tensor]:
    """Naive loop over t; see the module docstring for the math and shapes.

    Returns y (b, E, L) in u's dtype, and with ``return_last_state`` also h_{L-1} (b, E, N) in the compute dtype.
    """
    B, C = check_inputs(u, delta, A, B, C, D, z, delta_bias, h0)
    out_dtype, dt_ = u.dtype, compute_dtype(u)
    b, E, L = u.shape
    N, G = A.shape[1], B.shape[1]
    u_, A_ = u.to(dt_), A.to(dt_)
    dt = discretized_delta(delta.to(dt_), None if delta_bias is None else delta_bias.to(dt_), delta_softplus)
    # One B/C row per channel, (b, E, N) per step; every per-step slice made contiguous (time-major) first,
    # since slicing along the last axis touches a new page per element (slow on this VM).
    Bx = B.to(dt_).repeat_interleave(E // G, dim=1)
    Cx = C.to(dt_).repeat_interleave(E // G, dim=1)

    def steps(x: Tensor) -> tuple[Tensor, ...]:
        return x.movedim(-1, 0).contiguous().unbind(0)

    h = u_.new_zeros(b, E, N) if h0 is None else h0.to(dt_)
    ys = []
    for u_t, dt_t, B_t, C_t in zip(steps(u_), steps(dt), steps(Bx), steps(Cx)):
        h = torch.exp(dt_t[..., None] * A_) * h + (dt_t * u_t)[..., None] * B_t
        ys.append((h * C_t).sum(-1))
    y = torch.stack(ys, dim=-1)
    if D is not None:
        y = y + D.to(dt_)[None, :, None] * u_
    if z is not None:
        y = y * F.silu(z.to(dt_))
    y = y.to(out_dtype)
    return (y, h) if return_last_state else y

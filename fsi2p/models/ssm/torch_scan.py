"""Sequential pure-PyTorch selective scan (``backend="torch"``): correct for training on any device, with autograd.

The direct form: precompute ``dA = exp(dt ⊗ A)`` and ``x = (dt·u) ⊗ B`` as (b, L, E, N), run
``h = dA_t ⊙ h + x_t`` over ``unbind(1)`` slices (indexing instead would make the backward O(L^2)), stack the
states once, and read y with one einsum. Memory: about 3·b·L·E·N elements kept for autograd.
"""

from __future__ import annotations

import torch
from torch import Tensor

from fsi2p.models.ssm.ref import check_inputs, compute_dtype, discretized_delta


def scan_inputs(
    u: Tensor, dt: Tensor, A: Tensor, B: Tensor
) -> tuple[Tensor, Tensor]:
    """dA = exp(dt ⊗ A) and x = (dt·u) ⊗ B, both (b, L, E, N), from u, dt (b, E, L), A (E, N), B (b, G, N, L)."""
    b, E, L = u.shape
    G, N = B.shape[1], B.shape[2]
    # Time-major and contiguous on purpose: elementwise ops keep their inputs' strides, and a transposed input
    # would give (L, E, N) tensors whose per-step slices are scattered over memory (measured 30x slower backward
    # at L=4368 on this VM, where every page touched is expensive).
    dtT = dt.transpose(1, 2).contiguous()  # (b, L, E)
    dA = torch.exp(dtT[..., None] * A)
    dtu = (dtT * u.transpose(1, 2)).reshape(b, L, G, E // G, 1)
    Bt = B.permute(0, 3, 1, 2).contiguous()[:, :, :, None, :]  # (b, L, G, 1, N)
    x = (dtu * Bt).reshape(b, L, E, N)
    return dA, x


def read_out(H: Tensor, C: Tensor) -> Tensor:
    """y[b, e, l] = sum_n H[b, l, e, n] C[b, g(e), n, l]; H (b, L, E, N), C (b, G, N, L) -> (b, E, L)."""
    b, L, E, N = H.shape
    G = C.shape[1]
    y = torch.einsum("blgkn,bgnl->bgkl", H.reshape(b, L, G, E // G, N), C)
    return y.reshape(b, E, L)


def selective_scan_torch(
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
    """Same contract as :func:`fsi2p.models.ssm.ref.selective_scan_ref`; y (b, E, L) [, last state (b, E, N)]."""
    B, C = check_inputs(u, delta, A, B, C, D, z, delta_bias, h0)
    out_dtype, cd = u.dtype, compute_dtype(u)
    u_ = u.to(cd)
    dt = discretized_delta(delta.to(cd), None if delta_bias is None else delta_bias.to(cd), delta_softplus)
    dA, x = scan_inputs(u_, dt, A.to(cd), B.to(cd))
    hs: list[Tensor] = []
    h = None if h0 is None else h0.to(cd)
    for dA_t, x_t in zip(dA.unbind(1), x.unbind(1)):
        h = x_t if h is None else torch.addcmul(x_t, dA_t, h)
        hs.append(h)
    y = read_out(torch.stack(hs, dim=1), C.to(cd))
    if D is not None:
        y = y + D.to(cd)[None, :, None] * u_
    if z is not None:
        y = y * torch.nn.functional.silu(z.to(cd))
    y = y.to(out_dtype)
    return (y, hs[-1]) if return_last_state else y

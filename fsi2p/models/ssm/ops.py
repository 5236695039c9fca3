"""``selective_scan``: one entry point in mamba_ssm's layout, dispatching to the backends.

| backend     | where            | what                                                                   |
|-------------|------------------|------------------------------------------------------------------------|
| ``ref``     | any device       | plain loop over t, the test oracle (:mod:`.ref`)                        |
| ``torch``   | any device       | sequential ``unbind`` form with autograd (:mod:`.torch_scan`)           |
| ``fused``   | CPU, needs numba | chunk-recompute kernels, (L, E, N) never stored (:mod:`.fused`)         |
| ``chunked`` | any (GPU-minded) | two-pass chunked scan, T + L/T Python steps (:mod:`.chunked`)           |
| ``mamba_ssm``| CUDA            | ``selective_scan_fn`` of the mamba_ssm package, if it imports           |
| ``auto``    |                  | CUDA: mamba_ssm if usable and no h0, else chunked;                      |
|             |                  | CPU: fused if numba imports, else torch                                 |

Aliases: ``seq`` = torch, ``cuda`` = mamba_ssm.
Every backend computes in fp32 (fp64 for fp64 inputs) with autocast disabled, and returns y in u's dtype.
"""

from __future__ import annotations

import warnings
from typing import Callable

import torch
from torch import Tensor

from fsi2p.errors import FsI2PError
from fsi2p.models.ssm import fused
from fsi2p.models.ssm.chunked import selective_scan_chunked
from fsi2p.models.ssm.ref import check_inputs, selective_scan_ref
from fsi2p.models.ssm.torch_scan import selective_scan_torch

BACKENDS = ("auto", "ref", "torch", "fused", "chunked", "mamba_ssm")
ALIASES = {"seq": "torch", "cuda": "mamba_ssm", "numba": "fused"}

_MAMBA: Callable | bool | None = None  # None: not tried yet; False: unusable


def mamba_ssm_fn() -> Callable | None:
    """mamba_ssm's ``selective_scan_fn`` if the package imports and its CUDA extension is built, else None.

    Guarded: the module imports triton at import time, and newer releases keep
    ``selective_scan_cuda`` optional (None unless installed with ``MAMBA_KEEP_CUDA_BUILD=TRUE``)."""
    global _MAMBA
    if _MAMBA is None:
        try:
            from mamba_ssm.ops import selective_scan_interface as ssi  # type: ignore[import-not-found]

            ok = getattr(ssi, "selective_scan_cuda", None) is not None and hasattr(ssi, "selective_scan_fn")
            _MAMBA = ssi.selective_scan_fn if ok else False
        except Exception:  # ImportError, missing triton, broken CUDA build ...
            _MAMBA = False
    return _MAMBA or None


def available_backends(device: torch.device | str = "cpu") -> list[str]:
    """The backends that can run on ``device`` in this environment (``auto`` excluded)."""
    dev = torch.device(device)
    names = ["ref", "torch", "chunked"]
    if dev.type == "cpu" and fused.AVAILABLE:
        names.append("fused")
    if dev.type == "cuda" and mamba_ssm_fn() is not None:
        names.append("mamba_ssm")
    return names


def resolve_backend(backend: str, device: torch.device, has_h0: bool) -> str:
    """The concrete backend ``selective_scan`` will use; raises FsI2PError for unknown or unusable ones."""
    name = ALIASES.get(backend, backend)
    if name not in BACKENDS:
        raise FsI2PError(f"selective_scan: unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if name == "auto":
        if device.type == "cuda":
            return "mamba_ssm" if (not has_h0 and mamba_ssm_fn() is not None) else "chunked"
        return "fused" if (device.type == "cpu" and fused.AVAILABLE) else "torch"
    if name == "fused":
        if not fused.AVAILABLE:
            fused._require()
        if device.type != "cpu":
            raise FsI2PError(f"selective_scan backend 'fused' runs on CPU tensors, not {device}; use 'chunked'")
    if name == "mamba_ssm":
        if device.type != "cuda" or mamba_ssm_fn() is None:
            raise FsI2PError(
                "selective_scan backend 'mamba_ssm' needs CUDA tensors and an importable mamba_ssm with its CUDA "
                "extension; use 'chunked' (GPU) or 'torch'"
            )
        if has_h0:  # the kernel has no initial state: fall back, loudly once
            warnings.warn("mamba_ssm's selective_scan_fn has no h0; using the 'chunked' backend", stacklevel=3)
            return "chunked"
    return name


def _mamba_call(u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state):
    fn = mamba_ssm_fn()
    assert fn is not None
    B, C = check_inputs(u, delta, A, B, C, D, z, delta_bias, None)
    f32 = lambda x: None if x is None else x.float()  # noqa: E731 - kernel wants fp32 A, D, delta_bias
    return fn(
        u.contiguous(), delta.contiguous(), A.float(), B.contiguous(), C.contiguous(), f32(D),
        None if z is None else z.contiguous(), f32(delta_bias), delta_softplus, return_last_state,
    )


def selective_scan(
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
    backend: str = "auto",
) -> Tensor | tuple[Tensor, Tensor]:
    """Mamba-1 selective scan (math in :mod:`fsi2p.models.ssm.ref`).

    Args:
        u, delta: (B, E, L). A: (E, N), real (negative for a decaying state).
        B, C: (B, N, L), or grouped (B, G, N, L) with G dividing E (channel d uses group d // (E/G)).
        D: (E,) skip. z: (B, E, L) gate, y·silu(z). delta_bias: (E,). delta_softplus: dt = softplus(delta + bias).
        h0: (B, E, N) initial state (not with mamba_ssm, which falls back to chunked).
        return_last_state: also return h_{L-1} (B, E, N) (mamba_ssm passes no gradient through it).
        backend: see the module table.
    Returns:
        y (B, E, L) in u's dtype, or (y, last_state).
    """
    name = resolve_backend(backend, u.device, h0 is not None)
    with torch.autocast(device_type=u.device.type, enabled=False):
        if name == "mamba_ssm":
            return _mamba_call(u, delta, A, B, C, D, z, delta_bias, delta_softplus, return_last_state)
        fn = {
            "ref": selective_scan_ref,
            "torch": selective_scan_torch,
            "chunked": selective_scan_chunked,
            "fused": fused.selective_scan_fused,
        }[name]
        return fn(u, delta, A, B, C, D, z, delta_bias, delta_softplus, h0, return_last_state)

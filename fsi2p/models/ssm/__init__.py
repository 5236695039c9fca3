"""Selective state-space (Mamba-1) scan ops and the blocks built on them.

``selective_scan`` (mamba_ssm layout, plus h0) dispatches to ``ref`` / ``torch`` / ``fused`` (numba, CPU) /
``chunked`` (pure PyTorch, GPU-minded) / ``mamba_ssm`` (CUDA, if installed); see :mod:`fsi2p.models.ssm.ops`.
Blocks: :class:`MambaBlock`, :class:`SS2D` (VMamba cross-scan), :class:`VSSBlock`, :class:`VSSLayer`,
:class:`VSSBlock1D`. Math and shapes: Mamba (Gu & Dao, 2023) and VMamba (Liu et al., 2024); the readings we chose are in docs/architecture.md.
"""

from fsi2p.models.ssm.blocks import (
    SS2D,
    MambaBlock,
    SSMCore,
    VSSBlock,
    VSSBlock1D,
    VSSLayer,
    cross_merge,
    cross_scan,
)
from fsi2p.models.ssm.ops import BACKENDS, available_backends, resolve_backend, selective_scan
from fsi2p.models.ssm.ref import selective_scan_ref

__all__ = [
    "BACKENDS",
    "SS2D",
    "MambaBlock",
    "SSMCore",
    "VSSBlock",
    "VSSBlock1D",
    "VSSLayer",
    "available_backends",
    "cross_merge",
    "cross_scan",
    "resolve_backend",
    "selective_scan",
    "selective_scan_ref",
]

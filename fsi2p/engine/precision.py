"""Numeric precision of the forward: bf16 autocast (``train.amp``) and its guard on CPUs without native bf16."""

from __future__ import annotations

import contextlib
import functools
import sys
from typing import Any

import torch

from fsi2p.errors import FsI2PError


def autocast(amp: str, device: torch.device) -> contextlib.AbstractContextManager:
    """``train.amp``: "bf16" = bf16 autocast of the forward on ``device`` (CUDA or CPU); "off" = none."""
    if amp == "off":
        return contextlib.nullcontext()
    if amp != "bf16":
        raise FsI2PError(f"train.amp must be 'off' or 'bf16', got {amp!r}")
    if device.type == "cpu" and not cpu_has_native_bf16():
        _warn_once("train.amp=bf16 on a CPU without native bf16 (no AVX512-BF16/AMX): convolutions fall back to "
                   "slow kernels, measured 13x slower per iteration than fp32 on an AVX2 CPU; use train.amp=off")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


@functools.lru_cache(maxsize=None)
def cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bf16 natively on this CPU (AVX512-BF16 or AMX); False where torch cannot tell."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@functools.lru_cache(maxsize=None)
def _warn_once(message: str) -> None:
    print(f"[fsi2p] warning: {message}", file=sys.stderr)


def fp32(outputs: Any) -> Any:
    """Floating tensors of a forward's output dict in fp32 (the losses run outside autocast); others as they are."""
    if not isinstance(outputs, dict):
        return outputs
    return {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() and v.dtype != torch.float32 else v)
            for k, v in outputs.items()}

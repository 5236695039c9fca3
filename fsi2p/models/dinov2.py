"""The ``image_encoder: dinov2`` switch ("FS-I2P+DINOv2", paper Table 5): the weight-loading contract only.

Weights are never downloaded at run time: ``model.backbone.dinov2_checkpoint`` must name a local file
(``.safetensors``, or a ``.pth``/``.pt`` state dict, read with ``torch.load(weights_only=True)`` so no code runs).
The DINOv2 ViT itself, and how its features join the ResNet-FPN features, are not implemented in this build:
:func:`build_dinov2_encoder` checks and reads the weights, then says so.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from fsi2p.errors import FsI2PError


def load_dinov2_weights(path: str | None) -> dict[str, Tensor]:
    """The state dict at ``path``; FsI2PError when the path is None, missing or unreadable."""
    if path is None or not Path(path).is_file():
        raise FsI2PError(f"DINOv2 weights not found at {path} (model.backbone.dinov2_checkpoint); "
                         f"download them yourself (no download at run time)")
    p = Path(path)
    try:
        if p.suffix == ".safetensors":
            from safetensors.torch import load_file

            state: Any = load_file(str(p))
        else:
            state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt file, pickle with code, wrong format
        raise FsI2PError(f"{p}: cannot read DINOv2 weights ({type(exc).__name__}: {exc})") from None
    if isinstance(state, dict) and "model" in state and isinstance(state["model"], dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise FsI2PError(f"{p}: not a state dict of tensors")
    return state


def build_dinov2_encoder(backbone_cfg: Any) -> None:
    """Entry point of the ``dinov2`` image encoder (called by :class:`fsi2p.models.model.I2PModel`)."""
    load_dinov2_weights(backbone_cfg.dinov2_checkpoint)
    raise FsI2PError("model.backbone.image_encoder=dinov2: the DINOv2 ViT is not implemented in this build "
                     f"(weights found at {backbone_cfg.dinov2_checkpoint}); use image_encoder=resnet")

"""The ``image_encoder: dinov2`` switch ("FS-I2P+DINOv2", paper Tables 1 and 5).

Weights are never downloaded at run time: ``model.backbone.dinov2_checkpoint`` must name a local file
(``.safetensors``, or a ``.pth``/``.pt`` state dict, read with ``torch.load(weights_only=True)`` so no code runs)
in the layout of the official DINOv2 release (``patch_embed.proj``, ``cls_token``, ``pos_embed``,
``[register_tokens]``, ``blocks.{i}.{norm1,attn.qkv,attn.proj,ls1.gamma,norm2,mlp.fc1,mlp.fc2,ls2.gamma}``,
``norm``). :class:`DinoViT` is our own implementation of that architecture (Oquab et al., 2023; ViT of
Dosovitskiy et al.), sized from the state dict (ViT-S/B/L/g: heads of 64 channels).

How the features join (the paper does not say; our reading): the ViT is **frozen**; the image, as RGB
(grey replicated) with ImageNet normalisation, is resized so the ViT's patch grid equals the 1/8 coarse grid
(h·14 × w·14 pixels for a 14-pixel patch); its final-norm patch tokens (B, D, h, w) go through a 1×1 convolution
to the coarse width and are **added** to the ResNet-FPN's 1/8 map before the fusion transformer (and so before
the FS-I2P interaction). The 1×1 convolution starts at zero, so at initialisation the model is exactly the
ResNet-only model; the fine level stays the ResNet's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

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


IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class DinoBlock(nn.Module):
    """Pre-norm ViT block with LayerScale: x + ls1(attn(norm1 x)), then x + ls2(mlp(norm2 x)); x (B, T, D)."""

    def __init__(self, dim: int, heads: int, hidden: int, layer_scale: bool):
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = nn.Module()
        self.attn.qkv = nn.Linear(dim, 3 * dim)
        self.attn.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = nn.Module()
        self.mlp.fc1 = nn.Linear(dim, hidden)
        self.mlp.fc2 = nn.Linear(hidden, dim)
        if layer_scale:
            self.ls1, self.ls2 = nn.Module(), nn.Module()
            self.ls1.gamma = nn.Parameter(torch.ones(dim))
            self.ls2.gamma = nn.Parameter(torch.ones(dim))
        else:
            self.ls1 = self.ls2 = None

    def forward(self, x: Tensor) -> Tensor:
        b, t, d = x.shape
        qkv = self.attn.qkv(self.norm1(x)).view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2]).transpose(1, 2).reshape(b, t, d)
        a = self.attn.proj(a)
        x = x + (a * self.ls1.gamma if self.ls1 is not None else a)
        m = self.mlp.fc2(F.gelu(self.mlp.fc1(self.norm2(x))))
        return x + (m * self.ls2.gamma if self.ls2 is not None else m)


class DinoViT(nn.Module):
    """DINOv2 ViT: image (B, 3, H, W), H and W multiples of the patch size -> patch tokens (B, D, H/p, W/p)."""

    def __init__(self, dim: int, depth: int, heads: int, patch: int, hidden: int, num_pos: int, registers: int = 0,
                 layer_scale: bool = True):
        super().__init__()
        self.patch, self.registers = patch, registers
        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, dim, patch, patch)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + num_pos, dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, registers, dim)) if registers else None
        self.blocks = nn.ModuleList([DinoBlock(dim, heads, hidden, layer_scale) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def _pos(self, h: int, w: int) -> Tensor:
        """(1, 1 + h·w, D) position embedding, the patch part resized (bicubic) from its square training grid."""
        cls, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        n = int(round(grid.shape[1] ** 0.5))
        if n * n != grid.shape[1]:
            raise FsI2PError(f"DINOv2 pos_embed has {grid.shape[1]} patch positions, not a square grid")
        if (n, n) != (h, w):
            g = grid.reshape(1, n, n, -1).permute(0, 3, 1, 2)
            grid = F.interpolate(g, size=(h, w), mode="bicubic", align_corners=False).flatten(2).transpose(1, 2)
        return torch.cat([cls, grid], dim=1)

    def forward(self, image: Tensor) -> Tensor:
        x = self.patch_embed.proj(image)  # (B, D, h, w)
        b, d, h, w = x.shape
        x = torch.cat([self.cls_token.expand(b, -1, -1), x.flatten(2).transpose(1, 2)], dim=1) + self._pos(h, w)
        if self.register_tokens is not None:  # after the position embedding, as the release does
            x = torch.cat([x[:, :1], self.register_tokens.expand(b, -1, -1), x[:, 1:]], dim=1)
        for blk in self.blocks:
            x = blk(x)
        x = self.norm(x)[:, 1 + self.registers:]
        return x.transpose(1, 2).reshape(b, d, h, w)


def vit_from_state(state: dict[str, Tensor]) -> DinoViT:
    """A :class:`DinoViT` sized from a DINOv2 state dict, with its weights loaded (``mask_token`` is ignored)."""
    try:
        w = state["patch_embed.proj.weight"]
        depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
        dim, patch = int(w.shape[0]), int(w.shape[-1])
        vit = DinoViT(dim, depth, max(1, dim // 64), patch, int(state["blocks.0.mlp.fc1.weight"].shape[0]),
                      int(state["pos_embed"].shape[1]) - 1,
                      int(state["register_tokens"].shape[1]) if "register_tokens" in state else 0,
                      layer_scale="blocks.0.ls1.gamma" in state)
    except (KeyError, ValueError, IndexError) as exc:
        raise FsI2PError(f"not a DINOv2 ViT state dict ({type(exc).__name__}: {exc})") from None
    own = {k: v for k, v in state.items() if k != "mask_token"}
    missing, unexpected = vit.load_state_dict(own, strict=False)
    if missing or unexpected:
        raise FsI2PError(f"DINOv2 weights do not fit a ViT: missing {list(missing)[:3]}, unexpected "
                         f"{list(unexpected)[:3]}")
    return vit


class DinoFeatures(nn.Module):
    """Frozen DINOv2 ViT + zero-initialised 1×1 projection: image (B, C, H, W) in absolute [0, 1] (grey or RGB;
    the model adds back the mean the collate removed) and a coarse grid (h, w) -> (B, out_channels, h, w), added
    by the model to the ResNet-FPN's 1/8 map. The ViT sees ImageNet-normalised RGB, as it was trained."""

    def __init__(self, vit: DinoViT, out_channels: int):
        super().__init__()
        self.vit = vit.eval()
        for p in self.vit.parameters():
            p.requires_grad_(False)
        dim = self.vit.norm.weight.shape[0]
        self.proj = nn.Conv2d(dim, out_channels, 1)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def train(self, mode: bool = True) -> "DinoFeatures":
        super().train(mode)
        self.vit.eval()  # frozen: always in inference mode
        return self

    @torch.no_grad()
    def tokens(self, image: Tensor, grid: tuple[int, int]) -> Tensor:
        """The frozen ViT's final-norm patch tokens (B, D, h, w) on the (h, w) grid (what a feature cache stores)."""
        x = image.expand(-1, 3, -1, -1) if image.shape[1] == 1 else image[:, :3]
        p = self.vit.patch
        x = F.interpolate(x, size=(grid[0] * p, grid[1] * p), mode="bilinear", align_corners=False)
        return self.vit((x - self.mean) / self.std)

    def forward(self, image: Tensor, grid: tuple[int, int]) -> Tensor:
        return self.proj(self.tokens(image, grid))


def build_dinov2_encoder(backbone_cfg: Any, out_channels: int) -> DinoFeatures:
    """The ``dinov2`` image encoder for :class:`fsi2p.models.model.I2PModel`: FsI2PError without local weights."""
    state = load_dinov2_weights(backbone_cfg.dinov2_checkpoint)
    try:
        vit = vit_from_state(state)
    except FsI2PError as exc:
        raise FsI2PError(f"{backbone_cfg.dinov2_checkpoint}: {exc}") from None
    return DinoFeatures(vit, out_channels)

"""Exponential moving average of a model's weights (``train.ema_decay``).

After every optimizer step ``ema = decay * ema + (1 - decay) * weights`` for every floating-point entry of the
state dict (parameters and BatchNorm running statistics); integer entries (``num_batches_tracked``) are copied, and
so are the buffers a module lists in ``ema_copy_buffers``: running statistics of the training process rather than
of the weights (DLAS's REINFORCE reward baseline: averaged, it would start from its placeholder 0, not the first
reward, and lag the live one for thousands of steps).
The average smooths the step-to-step swing of the weights that a small training set shows (checkpoints 250 steps
apart differ by several RR points); idea as in Polyak & Juditsky (1992) and the model EMA of common image training
code. It never feeds back into training: the optimizer sees the live weights only.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

import torch
from torch import nn


class WeightAverage:
    """EMA of ``model``'s state dict, started at its current weights (or at ``state`` when resuming)."""

    def __init__(self, model: nn.Module, decay: float, state: dict[str, torch.Tensor] | None = None) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"decay must be in (0, 1), got {decay}")
        self.decay = float(decay)
        live = model.state_dict()
        source = live if state is None else state
        missing = set(live) ^ set(source)
        if missing:
            raise KeyError(f"weight average and model differ in {sorted(missing)[:5]}")
        self.state = {k: source[k].detach().to(device=v.device, dtype=v.dtype).clone() for k, v in live.items()}
        self.copied = copied_keys(model)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """One step of the average towards ``model``'s current weights (in place, no new memory)."""
        for k, v in model.state_dict().items():
            e = self.state[k]
            if e.is_floating_point() and k not in self.copied:
                e.lerp_(v.detach(), 1.0 - self.decay)
            else:
                e.copy_(v)

    @contextlib.contextmanager
    def swapped_in(self, model: nn.Module) -> Iterator[None]:
        """Run the block with the average loaded into ``model``; the live weights are back afterwards."""
        live = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.state)
        try:
            yield
        finally:
            model.load_state_dict(live)


def copied_keys(model: nn.Module) -> set[str]:
    """State-dict keys of the buffers that modules list in ``ema_copy_buffers`` (copied, never averaged)."""
    return {f"{name}.{b}" if name else b for name, module in model.named_modules()
            for b in getattr(module, "ema_copy_buffers", ())}


def ema_reference(history: list[dict[str, torch.Tensor]], decay: float,
                  copied: set[str] = frozenset()) -> dict[str, torch.Tensor]:
    """Plain oracle of :class:`WeightAverage`: the average after visiting ``history[1:]`` from ``history[0]``."""
    out = {k: v.clone() for k, v in history[0].items()}
    for weights in history[1:]:
        for k, v in weights.items():
            averaged = v.is_floating_point() and k not in copied
            out[k] = decay * out[k] + (1.0 - decay) * v if averaged else v.clone()
    return out

"""The optimiser's parameters and the learning rate of every step (``train.lr*``, warm-up)."""

from __future__ import annotations

from typing import Any

from torch import nn


def trainable_parameters(model: nn.Module) -> list[nn.Parameter]:
    """Every parameter that trains, in ``model.parameters()`` order (the reference's one Adam group; the modules of
    ``train.freeze`` are left out)."""
    return [p for p in model.parameters() if p.requires_grad]


def learning_rate(tc: Any, step: int, epoch: int) -> float:
    """The lr of optimizer step ``step`` (0-based) in epoch ``epoch`` (0-based), for ``train.*`` config ``tc``.

    ``lr_schedule=epoch``: lr * gamma^(epoch // lr_step), the reference's StepLR stepped once per epoch (a small
    training set decays it fast: 0.95^epochs). ``iteration``: lr * gamma^(step // lr_step), independent of the
    dataset size. Both with a linear warm-up over the first ``warmup_iterations`` steps.
    """
    count = epoch if tc.lr_schedule == "epoch" else step
    lr = tc.lr * tc.lr_gamma ** (count // tc.lr_step)
    if tc.warmup_iterations and step < tc.warmup_iterations:
        lr *= (step + 1) / tc.warmup_iterations
    return float(lr)

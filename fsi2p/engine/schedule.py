"""The optimiser's parameter groups and the learning rate of every step (``train.lr*``, warm-up)."""

from __future__ import annotations

from typing import Any

from torch import nn

from fsi2p.errors import FsI2PError


def parameter_groups(model: nn.Module, multipliers: tuple[tuple[str, float], ...]) -> list[dict[str, Any]]:
    """Adam parameter groups: the parameters no prefix of ``train.lr_multipliers`` names (factor 1, first, so
    that group 0 carries the base lr), then one group per ``(name prefix, factor)`` (first match wins;
    ``lr_scale`` = factor); without multipliers one group of every trainable parameter in ``model.parameters()``
    order (the reference; ``train.freeze`` leaves the frozen ones out). A prefix that names no parameter is an error (a typo would otherwise go unnoticed)."""
    groups: list[list[nn.Parameter]] = [[] for _ in range(len(multipliers) + 1)]
    for name, param in model.named_parameters():
        if not param.requires_grad:  # train.freeze
            continue
        hit = next((i + 1 for i, (prefix, _) in enumerate(multipliers) if name.startswith(prefix)), 0)
        groups[hit].append(param)
    for (prefix, _), params in zip(multipliers, groups[1:]):
        if not params:
            raise FsI2PError(f"train.lr_multipliers: no parameter name starts with {prefix!r}")
    scales = [1.0] + [float(f) for _, f in multipliers]
    return [{"params": p, "lr_scale": f} for p, f in zip(groups, scales) if p]


def learning_rate(tc: Any, step: int, epoch: int) -> float:
    """The lr of optimizer step ``step`` (0-based) in epoch ``epoch`` (0-based), for ``train.*`` config ``tc``.

    ``lr_schedule=epoch``: lr * gamma^(epoch // lr_step), the reference's StepLR stepped once per epoch (a small
    training set decays it fast: 0.95^epochs). ``iteration``: lr * gamma^(step // lr_step), independent of the
    dataset size. Both with a linear warm-up over the first ``warmup_iterations`` steps and, with
    ``anneal_iterations`` N, a linear decay over the last N steps before ``max_iterations`` M: factor (M - step) / N
    (the "stable, then decay" shape; the last step runs at lr / N).
    """
    count = epoch if tc.lr_schedule == "epoch" else step
    lr = tc.lr * tc.lr_gamma ** (count // tc.lr_step)
    if tc.warmup_iterations and step < tc.warmup_iterations:
        lr *= (step + 1) / tc.warmup_iterations
    if tc.anneal_iterations and step >= tc.max_iterations - tc.anneal_iterations:
        lr *= max(tc.max_iterations - step, 0) / tc.anneal_iterations
    return float(lr)

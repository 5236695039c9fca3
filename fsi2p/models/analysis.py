"""Report helpers for FS-I2P: the DLAS depth distribution (rebuttal table) and MMD between image and point features
(paper Fig. 3 / appendix A).

    table = depth_distribution([out["level_depths"] for out in outputs], l_max=3)
    print(table.to_markdown())                      # % of pairs choosing each depth, per level, and the mean depth
    gap = mmd(out["img_feats_c"], out["pcd_feats_c"])   # RBF-kernel MMD between the two feature sets
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
from torch import Tensor


@dataclass
class DepthDistribution:
    """counts (L, l_max + 1) long: pairs that ran depth n at level k; percent (L, l_max + 1); mean (L,) depth."""

    counts: Tensor
    percent: Tensor
    mean: Tensor

    def to_dict(self) -> dict[str, list]:
        return {"counts": self.counts.tolist(), "percent": self.percent.tolist(), "mean": self.mean.tolist()}

    def to_markdown(self) -> str:
        """Rows = levels (1 = finest, with the mean depth), columns = depth 0..l_max in % (the rebuttal's layout)."""
        actions = self.counts.shape[1]
        lines = ["| level (mean depth) | " + " | ".join(f"depth={n}" for n in range(actions)) + " |",
                 "|---|" + "---|" * actions]
        for k in range(self.counts.shape[0]):
            cells = " | ".join(f"{p:.2f}" for p in self.percent[k].tolist())
            lines.append(f"| level {k + 1} ({float(self.mean[k]):.2f}) | {cells} |")
        return "\n".join(lines)


def depth_distribution(level_depths: Sequence[Tensor | Sequence[int]], l_max: int | None = None
                       ) -> DepthDistribution:
    """Distribution of the depths DLAS chose: ``level_depths`` = one (L,) depth vector per evaluated pair
    (the model's ``level_depths`` output). ``l_max`` defaults to the largest depth seen."""
    if len(level_depths) == 0:
        raise ValueError("depth_distribution: no depth records")
    depths = torch.stack([torch.as_tensor(d, dtype=torch.long).cpu().reshape(-1) for d in level_depths])  # (P, L)
    if int(depths.min()) < 0:
        raise ValueError("depth_distribution: negative depth")
    actions = (int(depths.max()) if l_max is None else l_max) + 1
    if int(depths.max()) >= actions:
        raise ValueError(f"depth_distribution: depth {int(depths.max())} exceeds l_max={actions - 1}")
    counts = torch.stack([torch.bincount(depths[:, k], minlength=actions) for k in range(depths.shape[1])])
    percent = 100.0 * counts.double() / depths.shape[0]
    return DepthDistribution(counts, percent, depths.double().mean(0))


def _sq_dists(a: Tensor, b: Tensor) -> Tensor:
    """(n, d), (m, d) -> (n, m) squared Euclidean distances (clamped at 0)."""
    return (a.pow(2).sum(1)[:, None] + b.pow(2).sum(1)[None] - 2.0 * a @ b.t()).clamp_min(0.0)


def mmd(x: Tensor, y: Tensor, kernel: str = "rbf", bandwidths: Sequence[float] | None = None,
        squared: bool = False) -> Tensor:
    """Maximum mean discrepancy between samples x (n, d) and y (m, d) (biased V-statistic, float64), 0-dim.

    ``MMD² = mean k(x, x') + mean k(y, y') - 2 mean k(x, y)``; returns sqrt(MMD²) (the RKHS distance of the paper's
    appendix A) unless ``squared``. Kernels: ``"rbf"`` = Σ_σ exp(-|a-b|² / (2σ²)) over ``bandwidths`` (default:
    the median pairwise distance of the pooled sample × (0.5, 1, 2)); ``"linear"`` = a·b (MMD = |mean x - mean y|).
    Identical samples give exactly 0 up to rounding; the value grows with a mean shift.
    """
    if x.dim() != 2 or y.dim() != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"mmd: expected (n, d) and (m, d), got {tuple(x.shape)} and {tuple(y.shape)}")
    x, y = x.detach().double(), y.detach().double()
    if kernel == "linear":
        value = (x.mean(0) - y.mean(0)).pow(2).sum()
    elif kernel == "rbf":
        dxx, dyy, dxy = _sq_dists(x, x), _sq_dists(y, y), _sq_dists(x, y)
        if bandwidths is None:
            pooled = torch.cat([dxx.flatten(), dyy.flatten(), dxy.flatten()])
            positive = pooled[pooled > 0]
            med = float(positive.median().sqrt()) if positive.numel() else 1.0
            bandwidths = [0.5 * med, med, 2.0 * med]
        if min(bandwidths) <= 0:
            raise ValueError(f"mmd: bandwidths must be > 0, got {list(bandwidths)}")

        def k(d: Tensor) -> Tensor:
            return sum(torch.exp(-d / (2.0 * s * s)) for s in bandwidths)

        value = k(dxx).mean() + k(dyy).mean() - 2.0 * k(dxy).mean()
    else:
        raise ValueError(f"mmd: unknown kernel {kernel!r}; expected 'rbf' or 'linear'")
    value = value.clamp_min(0.0)
    return value if squared else value.sqrt()

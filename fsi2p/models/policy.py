"""DLAS: the dynamic layer allocation strategy of FS-I2P (paper sec. 3.2), a REINFORCE policy over depths.

    per level k:  s_k = [mean F_I^k, mean F_P, max F_I^k, max F_P]  (4C, detached)
                  z_k = g_k(s_k) ∈ R^{l_max+1},  π(n | s_k) = softmax(z_k)
                  n_k ~ π (training) | argmax z_k (eval)
    reward        R = 1 / (L_i + δ)          (L_i = matching loss, detached)
    baseline      B <- m·B + (1 - m)·R       (EMA buffer; set to the first reward)
    loss          L_r = -(R - B) · Σ_k log π(n_k | s_k),   L_total = ξ1·L_i + ξ2·L_r

Sampling draws from the global torch RNG (the trainer checkpoints it) and the baseline is a registered buffer, so a
resumed run continues exactly. The baseline moves only in training mode (validation leaves it alone).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


def policy_state(img_tokens: Tensor, points: Tensor) -> Tensor:
    """(M, C) image tokens, (N, C) point tokens -> (4C,) = [mean F_I, mean F_P, max F_I, max F_P]."""
    return torch.cat([img_tokens.mean(0), points.mean(0), img_tokens.amax(0), points.amax(0)])


@dataclass
class PolicyDecision:
    """actions (L,) long depths; log_prob 0-dim Σ_k log π(n_k); entropy 0-dim Σ_k H(π_k); probs (L, A)."""

    actions: Tensor
    log_prob: Tensor
    entropy: Tensor
    probs: Tensor


class DLAS(nn.Module):
    """One small policy head per level, the EMA reward baseline and the REINFORCE loss.

    Head: LayerNorm(4C) -> Linear(4C, hidden) -> ReLU -> Linear(hidden, l_max + 1), last layer zero-initialised
    (uniform policy at init: every depth is explored equally). Buffers: ``baseline`` (0-dim float) and
    ``baseline_count`` (0-dim long, rewards seen).
    """

    ema_copy_buffers = ("baseline",)  # a weight average copies this running reward statistic

    def __init__(self, d_model: int, num_levels: int, l_max: int, hidden: int = 128, reward_delta: float = 1e-6,
                 baseline_momentum: float = 0.9, loss_weights: tuple[float, float] = (1.0, 1.0)):
        super().__init__()
        self.l_max = l_max
        self.reward_delta = reward_delta
        self.momentum = baseline_momentum
        self.loss_weights = tuple(loss_weights)
        self.heads = nn.ModuleList(self._head(4 * d_model, hidden, l_max + 1) for _ in range(num_levels))
        self.register_buffer("baseline", torch.zeros(()))
        self.register_buffer("baseline_count", torch.zeros((), dtype=torch.long))

    @staticmethod
    def _head(d_in: int, hidden: int, actions: int) -> nn.Sequential:
        head = nn.Sequential(nn.LayerNorm(d_in), nn.Linear(d_in, hidden), nn.ReLU(), nn.Linear(hidden, actions))
        nn.init.zeros_(head[-1].weight)
        nn.init.zeros_(head[-1].bias)
        return head

    def logits(self, states: Tensor) -> Tensor:
        """(L, 4C) -> (L, l_max + 1)."""
        return torch.stack([head(s) for head, s in zip(self.heads, states)])

    def forward(self, states: Tensor) -> PolicyDecision:
        """states (L, 4C) -> a depth per level: sampled in training mode, argmax in eval mode."""
        logits = self.logits(states)
        log_probs = torch.log_softmax(logits, dim=-1)
        probs = log_probs.exp()
        if self.training:
            actions = torch.multinomial(probs.detach(), 1).squeeze(1)  # global RNG
        else:
            actions = logits.argmax(dim=-1)
        log_prob = log_probs.gather(1, actions[:, None]).sum()
        entropy = -(probs * log_probs).sum()
        return PolicyDecision(actions, log_prob, entropy, probs)

    def reward(self, matching_loss: Tensor) -> Tensor:
        """R = 1 / (L_i + δ), detached (0-dim)."""
        return 1.0 / (matching_loss.detach().float() + self.reward_delta)

    @torch.no_grad()
    def update_baseline(self, reward: Tensor) -> None:
        """B <- R on the first reward, then B <- m·B + (1 - m)·R."""
        if int(self.baseline_count) == 0:
            self.baseline.copy_(reward)
        else:
            self.baseline.mul_(self.momentum).add_((1.0 - self.momentum) * reward)
        self.baseline_count += 1

    def loss(self, matching_loss: Tensor, log_prob: Tensor) -> dict[str, Tensor]:
        """``loss_total`` = ξ1·L_i + ξ2·L_r and the logged 0-dim terms ``matching_loss`` (L_i, comparable with the
        baseline's ``loss``), ``policy_loss`` (L_r), ``reward``, ``baseline`` (the B the advantage used). Updates
        the baseline after use, in training mode only."""
        reward = self.reward(matching_loss)
        baseline = self.baseline.clone() if int(self.baseline_count) > 0 else reward.clone()
        policy_loss = -(reward - baseline) * log_prob
        xi1, xi2 = self.loss_weights
        total = xi1 * matching_loss + xi2 * policy_loss
        if self.training:
            self.update_baseline(reward)
        return {"loss_total": total, "matching_loss": matching_loss.detach(), "policy_loss": policy_loss.detach(),
                "reward": reward, "baseline": baseline}

"""DLAS (REINFORCE depth policy) and the report helpers (depth distribution, MMD), at toy sizes."""

from __future__ import annotations

import pytest
import torch

from fsi2p.models.analysis import depth_distribution, mmd
from fsi2p.models.focus_sweep import HierarchicalInteraction
from fsi2p.models.policy import DLAS, policy_state
from toy import TINY_LEVELS as SIZES
from toy import tiny_interaction_config as tiny_cfg
from toy import tiny_interaction_inputs as _inputs


def test_state_is_mean_and_max_of_both_modalities():
    img = torch.tensor([[1.0, -2.0], [3.0, 0.0]])
    pts = torch.tensor([[0.0, 1.0], [2.0, 5.0], [4.0, 0.0]])
    assert policy_state(img, pts).tolist() == [2.0, -1.0, 2.0, 2.0, 3.0, 0.0, 4.0, 5.0]


def test_uniform_at_init_and_greedy_in_eval():
    torch.manual_seed(0)
    dlas = DLAS(4, num_levels=3, l_max=3, hidden=8)
    states = torch.randn(3, 16)
    d = dlas(states)
    torch.testing.assert_close(d.probs, torch.full((3, 4), 0.25))
    torch.testing.assert_close(d.log_prob, torch.tensor(3 * torch.log(torch.tensor(0.25)).item()))
    torch.testing.assert_close(d.entropy, torch.tensor(3 * torch.log(torch.tensor(4.0)).item()))
    with torch.no_grad():
        dlas.heads[1][-1].bias.copy_(torch.tensor([0.0, 0.0, 0.0, 1.0]))
    assert dlas.eval()(states).actions.tolist() == [0, 3, 0]  # argmax (ties -> first)


def test_sampling_is_deterministic_under_manual_seed():
    dlas = DLAS(4, num_levels=3, l_max=3, hidden=8)
    states = torch.randn(3, 16)

    def draws(seed):
        torch.manual_seed(seed)
        return torch.stack([dlas(states).actions for _ in range(20)])

    a, b, c = draws(5), draws(5), draws(6)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert set(a.flatten().tolist()) == {0, 1, 2, 3}  # uniform at init: all depths explored


def test_reinforce_learns_the_rewarded_depth():
    """Reward high only for depth 2 (matching loss 0.1 vs 1.0): after REINFORCE updates argmax is 2."""
    torch.manual_seed(0)
    dlas = DLAS(4, num_levels=1, l_max=3, hidden=16)
    opt = torch.optim.Adam(dlas.parameters(), lr=0.05)
    states = torch.randn(1, 16)
    for _ in range(80):
        d = dlas(states)
        matching = torch.tensor(0.1 if int(d.actions[0]) == 2 else 1.0)
        losses = dlas.loss(matching, d.log_prob)
        opt.zero_grad()
        losses["loss_total"].backward()
        opt.step()
    dlas.eval()
    final = dlas(states)
    assert final.actions.tolist() == [2] and float(final.probs[0, 2].detach()) > 0.9
    assert 1.0 < float(dlas.baseline) < 10.0  # between the two rewards, moving towards 10


def test_baseline_ema_loss_value_and_buffers():
    dlas = DLAS(4, num_levels=1, l_max=3, hidden=8, baseline_momentum=0.9, reward_delta=1e-6,
                loss_weights=(1.0, 2.0))
    log_prob = torch.tensor(-1.5, requires_grad=True)
    first = dlas.loss(torch.tensor(0.5), log_prob)  # R = 2: B initialised to R, advantage 0
    torch.testing.assert_close(first["reward"], torch.tensor(1.0 / (0.5 + 1e-6)))
    assert float(first["baseline"]) == float(first["reward"]) and float(first["policy_loss"]) == 0.0
    second = dlas.loss(torch.tensor(0.25), log_prob)  # R = 4, B = 2 (used), then B = 0.9*2 + 0.1*4 = 2.2
    torch.testing.assert_close(second["baseline"], torch.tensor(2.0), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(second["policy_loss"], torch.tensor(-(4.0 - 2.0) * -1.5), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(second["loss_total"], torch.tensor(0.25 + 2.0 * 3.0), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dlas.baseline, torch.tensor(2.2), rtol=1e-5, atol=1e-5)
    second["loss_total"].backward()
    torch.testing.assert_close(log_prob.grad, torch.tensor(-2.0 * 2.0), rtol=1e-4, atol=1e-4)  # -xi2 (R - B)
    dlas.eval()
    dlas.loss(torch.tensor(0.01), log_prob)  # validation does not move the baseline
    torch.testing.assert_close(dlas.baseline, torch.tensor(2.2), rtol=1e-5, atol=1e-5)
    state = dlas.state_dict()
    assert int(state["baseline_count"]) == 2 and "baseline" in state  # saved with the weights: exact resume
    fresh = DLAS(4, num_levels=1, l_max=3, hidden=8)
    fresh.load_state_dict(state)
    assert float(fresh.baseline) == float(dlas.baseline)


def test_policy_loss_keys_are_stable_scalars():
    torch.manual_seed(0)
    hi = HierarchicalInteraction(tiny_cfg(policy__enabled=True), SIZES)
    keys = None
    for seed in range(4):
        torch.manual_seed(seed)
        maps, pts = _inputs(seed)
        out_maps, level_pcd, extra = hi(maps, pts)
        matching = sum(m.square().mean() for m in out_maps) + sum(p.square().mean() for p in level_pcd)
        losses = hi.policy_loss(matching, extra)
        assert all(v.dim() == 0 for v in losses.values())
        keys = keys or set(losses)
        assert set(losses) == keys
        assert [float(losses[f"depth_level{k + 1}"]) for k in range(3)] == extra["level_depths"].float().tolist()
        losses["loss_total"].backward()
    assert keys == {"loss_total", "matching_loss", "policy_loss", "reward", "baseline", "policy_entropy",
                    "depth_level1", "depth_level2", "depth_level3"}
    assert all(p.grad is not None for p in hi.policy.parameters())
    fixed = HierarchicalInteraction(tiny_cfg(depth=1), SIZES)
    assert set(fixed.policy_loss(torch.tensor(1.0), {})) == {"loss_total"}


# ------------------------------------------------------------------------------------------------ reports
def test_depth_distribution_table():
    records = [torch.tensor([0, 2, 3]), torch.tensor([2, 2, 3]), [1, 2, 0], (2, 1, 3)]
    table = depth_distribution(records, l_max=3)
    assert table.counts.tolist() == [[1, 1, 2, 0], [0, 1, 3, 0], [1, 0, 0, 3]]
    assert table.percent[0].tolist() == [25.0, 25.0, 50.0, 0.0]
    assert table.mean.tolist() == [1.25, 1.75, 2.25]
    md = table.to_markdown()
    assert "| level 1 (1.25) | 25.00 | 25.00 | 50.00 | 0.00 |" in md and "depth=3" in md
    with pytest.raises(ValueError):
        depth_distribution([[4, 0, 0]], l_max=3)


def test_mmd_zero_for_identical_and_grows_with_a_mean_shift():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(200, 8, generator=g)
    y = torch.randn(200, 8, generator=g)
    assert float(mmd(x, x)) < 1e-6 and float(mmd(x, x, kernel="linear")) < 1e-12
    bw = [1.0, 2.0, 4.0]  # fixed bandwidths: values comparable across shifts
    values = [float(mmd(x, y + s, bandwidths=bw)) for s in (0.0, 0.25, 0.5, 1.0, 2.0)]
    assert all(a < b for a, b in zip(values, values[1:]))
    assert values[0] < 0.3 * values[3]  # same distribution: only the finite-sample bias (0.18 vs 0.66)
    shift = torch.zeros(8)
    shift[0] = 3.0
    torch.testing.assert_close(mmd(x, x + shift, kernel="linear"), torch.tensor(3.0, dtype=torch.float64))
    assert float(mmd(x, y + 1.0, squared=True)) == pytest.approx(float(mmd(x, y + 1.0)) ** 2, rel=1e-9)

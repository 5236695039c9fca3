"""benchmarks/interaction_change.py: an identity-started interaction reads 0; a trained one does not."""

from __future__ import annotations

import pytest
import torch

from bench_scripts import load_benchmark
from fsi2p.models.model import build_model
from toy import toy_batch, toy_named_config

ic = load_benchmark("interaction_change")


def test_relative_change_is_the_norm_ratio():
    x = torch.tensor([[3.0, 4.0]])
    assert ic.relative_change(x, x) == 0.0
    assert ic.relative_change(x, 2 * x) == pytest.approx(1.0)
    assert ic.relative_change(x, x + torch.tensor([[0.0, 0.5]])) == pytest.approx(0.1)


def test_identity_init_reads_zero_and_a_random_interaction_does_not():
    batch = toy_batch()
    summaries = {}
    for identity in (True, False):
        torch.manual_seed(1)
        model = build_model(toy_named_config("ablation-m7", interaction__identity_init=identity)).eval()
        with torch.no_grad():  # every level runs two layers (the policy's argmax)
            for head in model.interaction.policy.heads:
                head[-1].bias.copy_(torch.tensor([0, 0, 5.0, 0]))
        summaries[identity] = ic.summarise(ic.interaction_change(model, [batch, batch]))
    same = summaries[True]
    assert same["pairs"] == 2 and same["depths"] == [2, 2, 2]
    assert all(lv["image_max"] < 1e-6 and lv["points_max"] < 1e-6 for lv in same["levels"])
    moved = summaries[False]["levels"]
    assert all(lv["image_mean"] > 1e-3 and lv["points_mean"] > 1e-3 for lv in moved)
    text = ic.markdown("t", summaries[False])
    assert "| 1 |" in text and "[2, 2, 2]" in text


def test_a_baseline_has_no_interaction_to_measure():
    model = build_model(toy_named_config("ablation-m1")).eval()
    with pytest.raises(SystemExit, match="no interaction"):
        ic.interaction_change(model, [toy_batch()])

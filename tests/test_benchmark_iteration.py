"""benchmarks/iteration.py: a ``NAME+key=value`` spec times a variant of a config beside the config itself."""

from __future__ import annotations

from bench_scripts import load_benchmark

from fsi2p.config import apply_overrides, load_config


def test_spec_names_a_config_and_its_overrides():
    mod = load_benchmark("iteration")
    assert mod.parse_spec("baseline-cpu-small") == ("baseline-cpu-small", [])
    name, over = mod.parse_spec("baseline-cpu-small+data.image_size=[96,128]+model.patches.coarse_size=[12,16]")
    assert name == "baseline-cpu-small" and over == ["data.image_size=[96,128]", "model.patches.coarse_size=[12,16]"]
    cfg = apply_overrides(load_config(name), over)
    assert cfg.data.image_size == (96, 128) and cfg.model.patches.coarse_size == (12, 16)
    assert load_config(name).data.image_size == (192, 256)  # the plain config is untouched

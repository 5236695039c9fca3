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


def test_train_throughput_splits_variants_and_reads_windows(tmp_path):
    mod = load_benchmark("train_throughput")
    assert mod.split_variant("data.num_workers=2 OMP_NUM_THREADS=1 train.amp=bf16") == (
        ["data.num_workers=2", "train.amp=bf16"], {"OMP_NUM_THREADS": "1"})
    assert mod.split_variant("") == ([], {})
    metrics = tmp_path / "metrics.csv"
    metrics.write_text("split,step,epoch,lr,sec_per_iter,loss\ntrain,20,1,1e-4,2.5,3.0\ntrain,40,1,1e-4,1.0,2.9\n"
                       "val,40,1,1e-4,,2.8\ntrain,60,1,1e-4,1.2,2.7\n")
    times, losses = mod.window_times(metrics)
    assert times == [1.0, 1.2] and losses == ["3.0", "2.9", "2.7"]  # the first window (start-up) is left out


def test_write_report_writes_json_and_markdown(tmp_path, capsys):
    load_benchmark("iteration")  # puts benchmarks/ on sys.path
    from _machine import write_report

    write_report(tmp_path / "r", "x", {"rows": [1]}, ["# X", "| a |"])
    assert (tmp_path / "r" / "x.json").read_text() == '{\n  "rows": [\n    1\n  ]\n}\n'
    assert (tmp_path / "r" / "x.md").read_text() == "# X\n| a |\n" and "# X" in capsys.readouterr().out

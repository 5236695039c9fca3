"""benchmarks/screen.py: every variant is a valid one-switch change of `baseline-cpu-small`, a stopped run resumes,
and the report pairs each variant with `base` at the same seed and keeps an earlier report's rows."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from bench_scripts import load_benchmark
from fsi2p.config import apply_overrides, get_value, load_config, validate_config
from fsi2p.engine.checkpoint import STATE_FORMAT

SC = load_benchmark("screen")


@pytest.mark.parametrize("variant", list(SC.VARIANTS))
def test_every_variant_is_a_valid_config(variant):
    base = apply_overrides(load_config("baseline-cpu-small"), SC.SCREEN_BASE + SC.COMMON)
    assert base.data.grayscale and base.model.backbone.image_in_channels == 1   # the screen's base stays grey
    cfg = apply_overrides(base, SC.VARIANTS[variant])
    validate_config(cfg)
    changed = [item.split("=", 1)[0] for item in SC.VARIANTS[variant]]
    assert all(get_value(cfg, k) != get_value(base, k) for k in changed), "an override that changes nothing"


def test_fresh_run_then_resume(tmp_path):
    run = tmp_path / "rgb-s2"
    cmd = SC.train_command("rgb", 2, 1500, Path("data/seen"), run)
    assert cmd[:3] == ["train", "--config", "baseline-cpu-small"]
    assert "train.seed=2" in cmd and "train.max_iterations=1500" in cmd and "data.grayscale=false" in cmd
    (run / "checkpoints" / "last").mkdir(parents=True)
    state = {"format": STATE_FORMAT, "progress": {"step": 750}}
    (run / "checkpoints" / "last" / "state.json").write_text(json.dumps(state))
    assert SC.train_command("rgb", 2, 1500, Path("data/seen"), run) == ["train", "--resume", "--out", str(run)]
    assert SC.last_step(run) == 750


def _run(root: Path, name: str, recall: float, ir: float, sec: float = 1.5, early: float = 0.0) -> None:
    """A finished run: fine recall ``recall`` after step 1250, ``early`` before, ``sec`` s per step."""
    run = root / name
    (run / SC.EVAL_DIR).mkdir(parents=True)
    head = "split,step,epoch,lr,sec_per_iter,loss,coarse_loss,fine_loss,fine_recall"
    rows = [f"train,{s},1,1e-4,{sec},2.0,0.8,1.2,{recall if s > 1250 else early}" for s in range(20, 1501, 20)]
    (run / "metrics.csv").write_text("\n".join([head, *rows, "val,1500,4,1e-4,,2.0,0.85,1.15,0.05"]) + "\n")
    summary = {"mean": {"ir": ir, "fmr": 0.5, "rr": 0.1, "num_pairs": 143}, "coarse_pir": {"mean": 0.4}}
    (run / SC.EVAL_DIR / "metrics.json").write_text(json.dumps({"summary": summary}))


def test_report_pairs_variants_with_base_and_keeps_earlier_rows(tmp_path):
    runs = tmp_path / "runs"
    _run(runs, "base-s1", 0.02, 0.10)
    _run(runs, "base-s2", 0.04, 0.12)
    _run(runs, "rgb-s1", 0.03, 0.15)
    out = tmp_path / "screen"
    assert SC.main(["report", "--runs", str(runs), "--out", str(out)]) == 0
    # the second sitting: rgb-s1's folder is gone, rgb-s2 is new; rgb-s1 comes from the earlier report
    first = out.with_suffix(".json")
    _run(tmp_path / "later", "rgb-s2", 0.06, 0.20)
    for name in ("base-s1", "base-s2"):
        _run(tmp_path / "later", name, *(0.02, 0.10) if name == "base-s1" else (0.04, 0.12))
    assert SC.main(["report", "--runs", str(tmp_path / "later"), "--out", str(tmp_path / "screen2"),
                    "--previous", str(first)]) == 0
    data = json.loads((tmp_path / "screen2.json").read_text())
    assert sorted(r["run"] for r in data["rows"]) == ["base-s1", "base-s2", "rgb-s1", "rgb-s2"]
    rgb = next(e for e in data["summary"] if e["variant"] == "rgb")
    assert rgb["seeds"] == [1, 2]
    assert rgb["train_fine_recall"][0] == pytest.approx(0.045)          # windows after step 1250 only
    assert rgb["delta_train_fine_recall"][0] == pytest.approx(0.015)    # (+0.01, +0.02)
    assert rgb["delta_val_ir"][0] == pytest.approx(0.065)               # (+0.05, +0.08)
    assert rgb["delta_val_ir"][1] == pytest.approx(0.0212132, abs=1e-6)
    md = (tmp_path / "screen2.md").read_text()
    assert "| rgb | 1, 2 | 1.50 ± 0.00 |" in md and "| Δ vs base | | | +0.0150 ± 0.0071 |" in md


def test_report_reads_a_combination_against_its_best_single_switch(tmp_path):
    runs = tmp_path / "runs"
    for name, recall, ir in [("base-s1", 0.02, 0.10), ("base-s2", 0.04, 0.12), ("rgb-s1", 0.03, 0.15),
                             ("rgb-s2", 0.06, 0.20), ("recipe-s1", 0.05, 0.14), ("recipe-s2", 0.07, 0.24)]:
        _run(runs, name, recall, ir)
    assert SC.main(["report", "--runs", str(runs), "--out", str(tmp_path / "screen")]) == 0
    summary = {e["variant"]: e for e in json.loads((tmp_path / "screen.json").read_text())["summary"]}
    recipe = summary["recipe"]
    assert recipe["against"] == "rgb" and "against" not in summary["rgb"]
    assert recipe["delta_train_fine_recall"][0] == pytest.approx(0.03)           # (+0.03, +0.03) vs base
    assert recipe["delta_against_train_fine_recall"][0] == pytest.approx(0.015)  # (+0.02, +0.01) vs rgb
    assert recipe["delta_against_val_ir"][0] == pytest.approx(0.015)             # (−0.01, +0.04)
    md = (tmp_path / "screen.md").read_text()
    assert "| Δ vs rgb | | | +0.0150 ± 0.0071 |" in md
    assert md.count("| Δ vs rgb |") == 1


def test_equal_time_reads_a_costlier_run_where_it_had_spent_base_s_time(tmp_path):
    runs = tmp_path / "runs"
    _run(runs, "base-s1", 0.10, 0.10)
    _run(runs, "dense-30k-s1", 0.12, 0.10, sec=3.0, early=0.01)    # twice the cost: base's time = its step 750
    _run(runs, "rgb-s1", 0.13, 0.10, sec=1.2)                       # cheaper: read at its last step
    assert SC.main(["report", "--runs", str(runs), "--out", str(tmp_path / "screen")]) == 0
    rows = {r["run"]: r for r in json.loads((tmp_path / "screen.json").read_text())["rows"]}
    assert rows["base-s1"]["train_fine_recall_equal_time"] == pytest.approx(0.10)
    assert rows["dense-30k-s1"]["train_fine_recall_equal_time"] == pytest.approx(0.01)   # steps 625-750
    assert rows["dense-30k-s1"]["train_fine_recall"] == pytest.approx(0.12)
    assert rows["rgb-s1"]["train_fine_recall_equal_time"] == pytest.approx(0.13)
    summary = {e["variant"]: e for e in json.loads((tmp_path / "screen.json").read_text())["summary"]}
    assert summary["dense-30k"]["delta_train_fine_recall_equal_time"][0] == pytest.approx(-0.09)


def test_equal_time_window_is_base_s_share_of_its_steps():
    curve = [[s, s / 1000] for s in range(20, 1501, 20)]
    rows = [{"run": "base-s1", "variant": "base", "seed": 1, "steps": 1500, "sec_per_iter": 1.0,
             "fine_recall_curve": curve},
            {"run": "dense-30k-s1", "variant": "dense-30k", "seed": 1, "steps": 1500, "sec_per_iter": 2.5,
             "fine_recall_curve": curve},
            {"run": "rgb-s2", "variant": "rgb", "seed": 2, "steps": 1500, "sec_per_iter": 1.0,
             "fine_recall_curve": curve}]
    SC.add_equal_time(rows, window=250)
    # dense: base's 1500 s = its step 600; base's window is the last sixth, so steps 500 < s <= 600
    assert rows[1]["train_fine_recall_equal_time"] == pytest.approx(sum(range(520, 601, 20)) / 5 / 1000)
    assert math.isnan(rows[2]["train_fine_recall_equal_time"])        # no base at seed 2


def test_report_without_runs_fails_in_one_line(tmp_path, capsys):
    assert SC.main(["report", "--runs", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert capsys.readouterr().err.count("\n") == 1
    assert not (tmp_path / "x.json").exists()


def test_quick_check_uses_the_same_pixels_at_the_image_whatever_the_pixel_reference(tmp_path):
    """eval.reprojection_error is read at the config's pixel reference width: 20 at 640 and 8 without a reference
    are both 8 px at the 256-px images (a fixed 20 gave the unscaled-radii runs 2.5x the threshold)."""
    from fsi2p.config import save_config

    cfg = load_config("baseline-cpu-small")
    for name, extra, want in (("scaled", [], "20"), ("unscaled", ["data.pixel_reference_width=null"], "8")):
        (tmp_path / name).mkdir()
        save_config(apply_overrides(cfg, extra), tmp_path / name / "config.yaml")
        assert SC.quick_eval_args(tmp_path / name) == ["--pnp", "poselib", f"eval.reprojection_error={want}"]

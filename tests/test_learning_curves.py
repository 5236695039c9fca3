"""benchmarks/learning_curves.py on constructed runs: steps, CPU hours from the logged s/step, RR over RANSAC seeds,
and one run plotted as two labelled series (live and averaged weights)."""

from __future__ import annotations

import json
from pathlib import Path

from bench_scripts import load_benchmark

LC = load_benchmark("learning_curves")


def _eval(folder: Path, step: int, rr: list[float], ir: float) -> None:
    folder.mkdir(parents=True)
    summary = {"mean": {"rr": rr[0], "ir": ir, "fmr": 0.9, "num_pairs": 144, "rre_mean": 2.5, "rte_mean": 0.13},
               "repeats": {"mean": {"rr_mean": sum(rr) / len(rr), "rr_std": 0.01, "rr_values": rr}},
               "coarse_pir": {"mean": 0.85}}
    settings = {"checkpoint_step": step, "split": "test", "pnp": {"reprojection_error_px": 8.0},
                "data": {"pixel_reference_width": 640}}
    (folder / "metrics.json").write_text(json.dumps({"summary": summary, "settings": settings}))


def _run(tmp_path: Path) -> Path:
    run = tmp_path / "x"
    run.mkdir()
    rows = ["split,step,epoch,lr,sec_per_iter,loss"] + [f"train,{s},1,1e-4,3.6,1.0" for s in (100, 200, 300, 400)]
    (run / "metrics.csv").write_text("\n".join(rows + ["val,400,1,1e-4,,1.1"]) + "\n")
    for step, rr, rr_ema in ((200, 0.2, 0.25), (400, 0.1, 0.3)):
        _eval(run / f"eval-{step}-model-rp8", step, [rr, rr + 0.02], 0.3)
        _eval(run / f"eval-{step}-ema-rp8", step, [rr_ema, rr_ema], 0.4)
    return run


def test_parse_series_forms():
    assert LC.parse_series("runs/a", "eval-*") == ("a", Path("runs/a"), "eval-*")
    assert LC.parse_series("live=runs/a", "eval-*") == ("live", Path("runs/a"), "eval-*")
    assert LC.parse_series("ema=runs/a:eval-*-ema", "eval-*") == ("ema", Path("runs/a"), "eval-*-ema")


def test_two_labelled_series_of_one_run(tmp_path):
    run = _run(tmp_path)
    out = tmp_path / "curves" / "x"
    assert LC.main(["--runs", f"live={run}:eval-*-model-rp8", f"ema={run}:eval-*-ema-rp8", "--out", str(out)]) == 0
    data = json.loads(out.with_suffix(".json").read_text())["runs"]
    assert list(data) == ["live", "ema"]
    assert [p["step"] for p in data["live"]] == [200, 400]
    assert abs(data["live"][0]["rr"] - 0.21) < 1e-12 and data["live"][0]["repeats"] == 2
    assert [p["rr"] for p in data["ema"]] == [0.25, 0.3]
    assert abs(data["ema"][1]["cpu_hours"] - 400 * 3.6 / 3600) < 1e-12  # 4 windows of 100 steps at 3.6 s
    md = out.with_suffix(".md").read_text()
    assert "| ema | eval-400-ema-rp8 | test | 400 | 0.40 | 30.0 ± 1.0 (2 seeds) | 40.0 |" in md
    assert out.with_suffix(".png").stat().st_size > 1000


def test_a_fork_counts_its_own_hours_only(tmp_path):
    csv = tmp_path / "metrics.csv"
    csv.write_text("split,step,epoch,lr,sec_per_iter,loss\ntrain,2520,6,1e-4,2.0,1\ntrain,2540,6,1e-4,4.0,1\n"
                   "val,2540,6,1e-4,,1\n")
    assert LC.training_hours(csv) == [(2520, 40 / 3600), (2540, 120 / 3600)]
    csv.write_text("split,step,epoch,lr,sec_per_iter,loss\ntrain,20,1,1e-4,2.0,1\ntrain,40,1,1e-4,2.0,1\n")
    assert LC.training_hours(csv) == [(20, 40 / 3600), (40, 80 / 3600)]


def test_a_paused_window_counts_at_the_median(tmp_path):
    # a run stopped (SIGSTOP) for 10 minutes while its checkpoint was evaluated logs one 30 s/iter window
    csv = tmp_path / "metrics.csv"
    csv.write_text("split,step,epoch,lr,sec_per_iter,loss\ntrain,20,1,1e-4,2.0,1\ntrain,40,1,1e-4,3.0,1\n"
                   "train,60,1,1e-4,30.0,1\ntrain,80,1,1e-4,2.5,1\n")
    hours = [h * 3600 for _, h in LC.training_hours(csv)]
    assert hours == [40.0, 100.0, 155.0, 205.0]  # the paused window counts 20 x 2.75 s (the median), not 20 x 30 s

"""benchmarks/ablation_report.py on constructed runs: variants grouped by config, seeds averaged, paper tables."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fsi2p.config import load_config, save_config
from bench_scripts import load_benchmark

report = load_benchmark("ablation_report")

HEADER = "split,step,epoch,lr,sec_per_iter,loss,coarse_loss,fine_loss,fine_recall,gt_patch_pairs\n"


def make_run(root: Path, name: str, config: str, seed: int, rr: float, sec: float, *, depths=None, mmd=0.5,
             **interaction) -> Path:
    """A run folder as the trainer and `fsi2p eval --out RUN/eval` leave it, with chosen test numbers."""
    run = root / name
    (run / "eval").mkdir(parents=True)
    cfg = load_config(config)
    cfg.train.seed = seed
    for key, value in interaction.items():
        setattr(cfg.model.interaction, key, value)
    save_config(cfg, run / "config.yaml")
    (run / "metrics.csv").write_text(HEADER + f"train,20,1,1e-4,{sec},2.0,1.0,1.0,0.1,100\n"
                                     f"train,40,1,1e-4,{sec},1.9,0.9,1.0,0.1,100\n"
                                     "val,40,1,1e-4,,1.8,0.8,1.0,0.2,100\n")
    summary = {"mean": {"ir": rr / 2, "fmr": 0.9, "rr": rr, "num_pairs": 10, "num_corr": 50.0,
                        "rre_mean": 2.0, "rte_mean": 0.1},
               "coarse_pir": {"mean": 0.8}, "depths": depths, "mmd": {"mean": mmd}}
    (run / "eval" / "metrics.json").write_text(json.dumps({"summary": summary}))
    return run


def dlas_depths(counts: list[list[int]]) -> dict:
    return {"num_pairs": sum(counts[0]), "l_max": len(counts[0]) - 1,
            "levels": [{"level": k + 1, "counts": c, "percent": [], "mean": 0.0} for k, c in enumerate(counts)]}


def test_variants_grouped_by_config_and_seeds_averaged(tmp_path: Path) -> None:
    runs = [make_run(tmp_path, "a", "ablation-m1", 0, 0.20, 1.0), make_run(tmp_path, "b", "ablation-m1", 1, 0.30, 1.2),
            make_run(tmp_path, "c", "ablation-m7", 0, 0.40, 2.0, depths=dlas_depths([[1, 3], [2, 2]])),
            make_run(tmp_path, "d", "ablation-m7", 1, 0.50, 2.2, depths=dlas_depths([[3, 1], [2, 2]])),
            make_run(tmp_path, "e", "ablation-m4", 0, 0.35, 1.8),
            make_run(tmp_path, "f", "ablation-m4", 0, 0.15, 1.9, layer_type="transformer"),
            make_run(tmp_path, "g", "ablation-m7", 0, 0.45, 2.1, token_order="raster")]
    entries = report.collect(runs, "eval", None)
    assert len(entries) == 5
    m1 = next(e for e in entries if e["table2"] == "M1")
    assert m1["runs"] == ["a", "b"] and m1["seeds"] == [0, 1]
    assert m1["test_rr"]["mean"] == pytest.approx(0.25)
    assert m1["test_rr"]["sd"] == pytest.approx(0.0707107, rel=1e-5)
    assert m1["fixed_depth"] == 0 and m1["layer_type"] is None
    m7 = next(e for e in entries if e["table2"] == "M7")
    assert m7["fixed_depth"] == "dynamic" and m7["token_order"] == "paper"
    assert m7["depths_percent"] == [[50.0, 50.0], [50.0, 50.0]]  # counts pooled over the two seeds
    m4 = next(e for e in entries if e["table2"] == "M4")
    assert m4["fixed_depth"] == 2 and m4["layer_type"] == "mamba" and m4["test_rr"]["sd"] is None
    tr = next(e for e in entries if e["layer_type"] == "transformer")
    assert tr["table2"] is None and tr["fixed_depth"] is None
    raster = next(e for e in entries if e["token_order"] == "raster")
    assert raster["table2"] is None and raster["variant"]["dlas"]


def test_report_writes_the_paper_tables_with_missing_rows_marked(tmp_path: Path) -> None:
    runs = [make_run(tmp_path, "m1-s0", "ablation-m1", 0, 0.20, 1.0),
            make_run(tmp_path, "m1-s1", "ablation-m1", 1, 0.30, 1.2),
            make_run(tmp_path, "m7-s0", "ablation-m7", 0, 0.40, 2.0, depths=dlas_depths([[1, 3]]))]
    out = tmp_path / "table"
    assert report.main(["--runs", *map(str, runs), "--eval", "eval", "--out", str(out)]) == 0
    text = out.with_suffix(".md").read_text()
    assert ("| M1 | ✗ | ✗ | ✓ | ✗ | 12.5 ± 3.5 (2) | 90.0 ± 0.0 (2) | 25.0 ± 7.1 (2) | +0.0 [+0.0, +0.0] (2) | "
            "1.10 ± 0.14 (2) |") in text
    assert "| 32.4 / 90.8 / 56.4 |" in text
    assert "| M2 | ✗ | ✗ | ✗ | ✗ | not run | not run | not run | – |" in text
    assert "| M7 | 80.0 (1) | 20.0 (1) | 90.0 (1) | 40.0 (1) | +10.0 (1) | +20.0 (1) |" in text  # headline
    assert "- FS-I2P beats the baseline (M7 > M1): inconclusive at this scale (RR +20.0 points, one seed" in text
    assert "| dynamic (DLAS) | 20.0 (1) | 40.0 (1) | 2.00 (1) | 72.9 |" in text
    assert "| M7 | 1 | 25.0 | 75.0 |" in text
    data = json.loads(out.with_suffix(".json").read_text())
    assert len(data["variants"]) == 2


def test_missing_eval_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = make_run(tmp_path, "m1", "ablation-m1", 0, 0.2, 1.0)
    assert report.main(["--runs", str(run), "--eval", "eval-9", "--out", str(tmp_path / "t")]) == 2
    assert "no eval-9/metrics.json" in capsys.readouterr().err
    assert not (tmp_path / "t.md").exists()


def test_runs_table_shares_the_report_scaffolding(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    table = load_benchmark("runs_table")
    runs = [make_run(tmp_path, "m1-s0", "ablation-m1", 0, 0.20, 1.0)]
    out = tmp_path / "rows"
    assert table.main(["--runs", *map(str, runs), "--eval", "eval", "--out", str(out)]) == 0
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert rows[0]["run"] == "m1-s0" and rows[0]["test_rr"] == pytest.approx(0.2)
    assert "| m1-s0 | ablation-m1 | 40 | 1.00 |" in out.with_suffix(".md").read_text()
    assert table.main(["--runs", str(runs[0]), "--eval", "eval-9", "--out", str(tmp_path / "t")]) == 2
    assert "runs_table: no eval-9/metrics.json" in capsys.readouterr().err


def test_paired_differences_take_the_same_seeds_and_give_a_t_interval(tmp_path: Path) -> None:
    runs = [make_run(tmp_path, f"m1-s{s}", "ablation-m1", s, rr, 1.0) for s, rr in ((0, 0.20), (1, 0.30), (2, 0.25))]
    runs += [make_run(tmp_path, f"m7-s{s}", "ablation-m7", s, rr, 2.0) for s, rr in ((0, 0.30), (1, 0.42), (2, 0.33))]
    runs.append(make_run(tmp_path, "m7-s9", "ablation-m7", 9, 0.90, 2.0))  # no M1 run of seed 9: not paired
    (runs[0] / "runner.json").write_text(json.dumps({"train": [{"max_rss_mib": 700.0}, {"max_rss_mib": 710.0}]}))
    entries = report.collect(runs, "eval", None)
    m1 = next(e for e in entries if e["table2"] == "M1")
    m7 = next(e for e in entries if e["table2"] == "M7")
    d = report.paired_difference(m7, m1, "test_rr")
    assert d["n"] == 3 and d["values"] == pytest.approx([0.10, 0.12, 0.08])
    # t(0.975, 2) = 4.303; sd of the differences = 0.02; half width 4.303 * 0.02 / sqrt(3)
    assert d["lo"] == pytest.approx(0.10 - 0.049688, abs=1e-5) and d["hi"] == pytest.approx(0.10 + 0.049688, abs=1e-5)
    assert m1["max_rss_mib"]["values"] == [710.0]
    assert report.verdict(d, "claim").startswith("claim: supported (RR +10.0 points, 95 % interval [+5.0, +15.0]")
    flat = {"mean": 0.01, "lo": -0.02, "hi": 0.04, "n": 3}
    assert "inconclusive at this scale" in report.verdict(flat, "claim")
    worse = {"mean": -0.05, "lo": -0.08, "hi": -0.02, "n": 3}
    assert "not supported, the opposite holds" in report.verdict(worse, "claim")


def test_rr_is_the_mean_over_the_ransac_seeds_when_the_eval_repeated(tmp_path: Path) -> None:
    """``fsi2p eval --repeats 5``: the table's RR is the mean of the five seeds' RR, not the first seed's."""
    runs_table = load_benchmark("runs_table")
    run = make_run(tmp_path, "a", "ablation-m1", 0, 0.40, 1.0)
    file = run / "eval" / "metrics.json"
    payload = json.loads(file.read_text())
    payload["summary"]["repeats"] = {"mean": {"rr_values": [0.40, 0.50, 0.60], "rr_mean": 0.50}}
    file.write_text(json.dumps(payload))
    assert runs_table.run_row(run, "eval")["test_rr"] == pytest.approx(0.50)
    assert runs_table.run_row(make_run(tmp_path, "b", "ablation-m1", 1, 0.40, 1.0), "eval")["test_rr"] == 0.40

"""benchmarks/train_windows.py on constructed logs: window means, equal steps only, differences from the first run,
a resumed run's repeated rows, and the one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from bench_scripts import load_benchmark

TW = load_benchmark("train_windows")


def _log(folder: Path, rows: list[tuple[int, float, float]], extra: list[str] = ()) -> Path:
    folder.mkdir(parents=True)
    lines = ["split,step,epoch,lr,sec_per_iter,coarse_loss,fine_recall"]
    lines += [f"train,{s},1,1e-4,2.5,{c},{f}" for s, c, f in rows] + list(extra)
    (folder / "metrics.csv").write_text("\n".join(lines) + "\n")
    return folder


def test_window_means_and_differences(tmp_path: Path):
    a = _log(tmp_path / "a", [(s, 1.0, 0.01 * s / 20) for s in range(20, 101, 20)], ["val,100,1,1e-4,,0.9,0.5"])
    b = _log(tmp_path / "b", [(s, 0.5, 0.02 * s / 20) for s in range(20, 61, 20)])
    out = tmp_path / "rep" / "cmp"
    assert TW.main(["--runs", str(a), f"bee={b}", "--window", "40", "--out", str(out)]) == 0
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    # a logs to 100, b to 60: the common windows end at 40 only (b's 80 is not reached)
    assert [r["step"] for r in rows] == [40]
    r = rows[0]
    assert r["a:fine_recall"] == pytest.approx((0.01 + 0.02) / 2)
    assert r["bee:fine_recall"] == pytest.approx((0.02 + 0.04) / 2)
    assert r["bee-a:fine_recall"] == pytest.approx(0.015)
    assert r["bee-a:coarse_loss"] == pytest.approx(-0.5)
    md = out.with_suffix(".md").read_text()
    assert "| 40 | 0.0150 | 0.0300 | 1.0000 | 0.5000 | +0.0150 | -0.5000 |" in md


def test_resumed_rows_and_until(tmp_path: Path):
    rows = [(20, 1.0, 0.1), (40, 1.0, 0.1), (40, 2.0, 0.3), (60, 1.0, 0.1), (80, 1.0, 0.1)]
    w = TW.window_means(TW.train_rows(_log(tmp_path / "r", rows) / "metrics.csv"), 40, ["coarse_loss", "lr", "nope"])
    assert sorted(w) == [40, 80]
    assert w[40]["coarse_loss"] == pytest.approx(1.5)  # the repeated step 40: its last row
    assert w[40]["lr"] == pytest.approx(1e-4) and math.isnan(w[40]["nope"])
    out = tmp_path / "u"
    assert TW.main(["--runs", str(tmp_path / "r"), "--window", "40", "--until", "40", "--out", str(out)]) == 0
    assert [r["step"] for r in json.loads(out.with_suffix(".json").read_text())["rows"]] == [40]


def test_errors(tmp_path: Path, capsys):
    a = _log(tmp_path / "x" / "a", [(20, 1.0, 0.1)])
    assert TW.main(["--runs", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert TW.main(["--runs", str(a), str(a / "metrics.csv"), "--out", str(tmp_path / "o")]) == 2
    assert TW.main(["--runs", str(a), "--window", "0", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "no metrics.csv" in err[0] and "share a label" in err[1] and "positive" in err[2]
    assert not (tmp_path / "o.json").exists()

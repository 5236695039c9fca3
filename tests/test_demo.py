"""``fsi2p demo``: registration with a checkpoint (toy weights here; the shipped one when present), the figures,
the ground-truth-only mode and its user errors."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from fsi2p import api, cli
from fsi2p.data.synth import generate
from test_api import make_checkpoint


@pytest.fixture(scope="module")
def raw(tmp_path_factory) -> Path:
    """One small synthetic room in the raw 7-Scenes layout (what ``--data`` takes)."""
    out = tmp_path_factory.mktemp("demo") / "raw"
    generate(out, scenes=1, frames=20, seed=3, height=96, width=128, sequences=1, progress=False)
    return out


@pytest.fixture(scope="module")
def toy_ckpt(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "toy.safetensors")


def _png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, path
    return img


def test_demo_registers_pairs_and_writes_figures(raw, toy_ckpt, tmp_path, capsys):
    out = tmp_path / "demo"
    rc = cli.main(["demo", "--data", str(raw), "--checkpoint", str(toy_ckpt), "--pairs", "3", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "RRE deg" in text and "registration recall" in text
    report = json.loads((out / "demo.json").read_text())
    assert report["summary"]["pairs"] == len(report["pairs"]) == 3
    for row in report["pairs"]:
        assert row["correspondences"] >= 0 and 0.0 <= row["score"] <= 1.0
        assert row["registered"] == (row["success"] and row["rmse_m"] < 0.1)
    m, o, d = (_png(out / n) for n in ("matches.png", "overlay.png", "demo.png"))
    assert m.shape == o.shape == (96, 128, 3)
    assert d.shape == (96, 3 * 128 + 2 * 4, 3)  # matches | estimate | ground truth
    assert (out / "demo.marker").is_file()


def test_demo_is_deterministic(raw, toy_ckpt, tmp_path):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert cli.main(["demo", "--data", str(raw), "--checkpoint", str(toy_ckpt), "--pairs", "2",
                         "--out", str(out)]) == 0
        rows = json.loads((out / "demo.json").read_text())["pairs"]
        runs.append([(r["inliers"], r["rre_deg"]) for r in rows])
    assert runs[0] == runs[1] or np.allclose(np.array(runs[0], float), np.array(runs[1], float), equal_nan=True)


def test_demo_check_mode_needs_no_model(raw, tmp_path):
    out = tmp_path / "check"
    assert cli.main(["demo", "--data", str(raw), "--check", "--pairs", "2", "--out", str(out)]) == 0
    report = json.loads((out / "check.json").read_text())
    assert report["total"]["pairs"] >= 1


@pytest.mark.parametrize("args, message", [
    (["--pairs", "0"], "--pairs"),
    (["--data", "/nonexistent/raw"], "not a folder"),
    (["--checkpoint", "/nonexistent/model.safetensors"], "no such file"),
])
def test_demo_user_errors(args, message, tmp_path, capsys):
    rc = cli.main(["demo", "--out", str(tmp_path / "d"), *args])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error:") and message in err and err.count("\n") == 1
    assert not (tmp_path / "d" / "demo.json").exists()


def test_demo_refuses_a_foreign_output_folder(tmp_path, capsys):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "thesis.tex").write_text("keep me")
    rc = cli.main(["demo", "--out", str(tmp_path / "mine"), "--check"])
    assert rc == 2 and "not an earlier demo folder" in capsys.readouterr().err
    assert (tmp_path / "mine" / "thesis.tex").read_text() == "keep me"


@pytest.mark.skipif(not api.DEMO_CHECKPOINT.is_file(), reason="no shipped checkpoint in this checkout")
def test_shipped_checkpoint_loads_without_pickle_and_is_fsi2p():
    from safetensors import safe_open

    with safe_open(str(api.DEMO_CHECKPOINT), "pt") as f:  # safetensors: tensors + JSON metadata, no code
        meta = f.metadata()
    # the card names the shipped model's config (the best registering model: 2D3D-MATR at cpu-small size until an
    # FS-I2P variant registers better, issue "the paper's claims")
    name = json.loads(meta["fsi2p.config"])["name"]
    assert api.DEMO_CHECKPOINT.stat().st_size < 30 * 2 ** 20
    card = json.loads((api.DEMO_CHECKPOINT.parent / "demo.json").read_text())
    assert "command" in card and "metrics" in card and card["model"].startswith(name)
    assert card["sha256"] == hashlib.sha256(api.DEMO_CHECKPOINT.read_bytes()).hexdigest()
    reg = api.Registrator.from_checkpoint(None, device="cpu")
    assert reg.cfg.name == name and reg.cfg.data.neighbor_limits is not None


def test_export_half_keeps_config_and_halves_the_file(toy_ckpt, tmp_path, capsys):
    from fsi2p.engine import checkpoint as ckpt

    out = tmp_path / "slim.safetensors"
    assert cli.main(["export", "--checkpoint", str(toy_ckpt), "--out", str(out), "--half"]) == 0
    assert "fp16" in capsys.readouterr().out
    full, cfg_full = ckpt.load_weights(toy_ckpt)
    half, cfg_half = ckpt.load_weights(out)
    assert cfg_half.data.root is None and cfg_half.train.init_checkpoint is None  # no paths of the training machine
    cfg_half.data.root = cfg_full.data.root
    assert cfg_half == cfg_full and set(half) == set(full)
    for k, v in full.items():
        if v.is_floating_point():
            assert half[k].dtype == torch.float16 and torch.equal(half[k], v.half())
        else:
            assert torch.equal(half[k], v)
    assert out.stat().st_size < 0.6 * toy_ckpt.stat().st_size
    reg = api.Registrator.from_checkpoint(out, device="cpu")  # fp16 weights load into the fp32 model
    assert next(reg.model.parameters()).dtype == torch.float32


def test_export_stores_eval_and_matching_settings(toy_ckpt, tmp_path):
    from fsi2p.engine import checkpoint as ckpt

    out = tmp_path / "tuned.safetensors"
    assert cli.main(["export", "--checkpoint", str(toy_ckpt), "--out", str(out), "eval.reprojection_error=20",
                     "model.matching.num_correspondences=256"]) == 0
    cfg = ckpt.read_config(out)
    assert (cfg.eval.reprojection_error, cfg.model.matching.num_correspondences) == (20.0, 256)
    reg = api.Registrator.from_checkpoint(out, device="cpu")
    assert reg.model.cfg.matching.num_correspondences == 256  # the model built from the file uses them
    assert len(ckpt.read_metadata(out)["exported_from"].split("/")) <= 3  # the last path parts only


def test_export_averages_checkpoints_of_one_model(toy_ckpt, tmp_path, capsys):
    from fsi2p.engine import checkpoint as ckpt

    state, cfg = ckpt.load_weights(toy_ckpt)
    shifted = {k: v + 1.0 if v.is_floating_point() else v for k, v in state.items()}
    other = ckpt.save_weights(tmp_path / "b.safetensors", shifted, cfg)
    third = ckpt.save_weights(tmp_path / "c.safetensors", {k: v + 2.0 if v.is_floating_point() else v
                                                            for k, v in state.items()}, cfg)
    out = tmp_path / "avg.safetensors"
    assert cli.main(["export", "--checkpoint", str(toy_ckpt), str(other), str(third), "--out", str(out)]) == 0
    assert "the average of 3" in capsys.readouterr().out
    avg, cfg_avg = ckpt.load_weights(out)
    for k, v in state.items():  # (x + (x + 1) + (x + 2)) / 3 = x + 1, in the input's dtype
        if v.is_floating_point():
            assert avg[k].dtype == v.dtype and torch.allclose(avg[k], v + 1.0, atol=1e-6)
    assert "uniform mean of 3" in ckpt.read_metadata(out)["averaged"]
    assert cfg_avg.model == cfg.model
    api.Registrator.from_checkpoint(out, device="cpu")  # the average loads as a model


def test_export_refuses_to_average_different_models(toy_ckpt, tmp_path, capsys):
    from fsi2p.engine import checkpoint as ckpt

    state, cfg = ckpt.load_weights(toy_ckpt)
    name = next(k for k, v in state.items() if v.is_floating_point())
    fewer = ckpt.save_weights(tmp_path / "fewer.safetensors", {k: v for k, v in state.items() if k != name}, cfg)
    out = tmp_path / "avg.safetensors"
    rc = cli.main(["export", "--checkpoint", str(toy_ckpt), str(fewer), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "not the same model" in err and err.count("\n") == 1 and not out.exists()


@pytest.mark.parametrize("out, message", [("w.pt", "must end in .safetensors"), ("dir.safetensors", "is a folder")])
def test_export_user_errors(toy_ckpt, tmp_path, out, message, capsys):
    (tmp_path / "dir.safetensors").mkdir()
    rc = cli.main(["export", "--checkpoint", str(toy_ckpt), "--out", str(tmp_path / out)])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and err.count("\n") == 1
    rc = cli.main(["export", "--checkpoint", str(toy_ckpt), "--out", str(tmp_path / "x.safetensors"), "data.root=x"])
    err = capsys.readouterr().err
    assert rc == 2 and "model.matching.* and model.patches.stride overrides only" in err and err.count("\n") == 1


def test_demo_seen_rooms_protocol_renders_the_test_sequence(toy_ckpt, tmp_path, capsys, monkeypatch):
    from fsi2p.data import synth as S

    monkeypatch.setattr(S, "SEEN_ROOMS", dict(S.SEEN_ROOMS, frames_per_sequence=30, height=96, width=128))
    monkeypatch.setattr("fsi2p.demo.SEEN_ROOMS_PREPARE", {"frames_per_fragment": 5, "min_overlap": 0.3})
    out = tmp_path / "demo"
    rc = cli.main(["demo", "--checkpoint", str(toy_ckpt), "--protocol", "seen-rooms", "--pairs", "2",
                   "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "protocol: seen rooms, unseen sequences" in text
    report = json.loads((out / "demo.json").read_text())
    assert report["protocol"] == "seen-rooms"
    assert all("/seq-05/" in row["image"] and row["scene"] in ("synth_00", "synth_01") for row in report["pairs"])


def test_card_names_the_demo_protocol(monkeypatch, tmp_path):
    from fsi2p import demo

    assert demo.card_demo("some/other.safetensors") == ("unseen-rooms", demo.DEMO_ROOMS)
    fake = tmp_path / "demo.safetensors"
    fake.write_bytes(b"")
    (tmp_path / "demo.json").write_text(json.dumps({"protocol": "seen-rooms", "demo_rooms": 1}))
    monkeypatch.setattr(api, "DEMO_CHECKPOINT", fake)
    assert demo.card_demo(None) == ("seen-rooms", 1)


def test_demo_split_registers_that_split_only(raw, toy_ckpt, tmp_path, capsys):
    out = tmp_path / "train"
    assert cli.main(["demo", "--data", str(raw), "--checkpoint", str(toy_ckpt), "--pairs", "3", "--out", str(out),
                     "--split", "train"]) == 0
    report = json.loads((out / "demo.json").read_text())
    assert report["split"] == "train" and len(report["pairs"]) == 3
    assert {r["split"] for r in report["pairs"]} == {"train"}
    # the one-sequence room has no test pairs: one line, exit 2, no report
    capsys.readouterr()
    rc = cli.main(["demo", "--data", str(raw), "--checkpoint", str(toy_ckpt), "--out", str(tmp_path / "test"),
                   "--split", "test"])
    err = capsys.readouterr().err
    assert rc == 2 and "no image/cloud pairs to register in split 'test'" in err and err.count("\n") == 1
    assert not (tmp_path / "test" / "demo.json").exists()


def test_the_demo_registers_with_the_seen_rooms_model_unless_told_otherwise(tmp_path):
    """`fsi2p register` defaults to the real-desk model; the demo's frames are the seen rooms, so its default is the
    seen-rooms model (a demo run with the desk model registers none of them)."""
    from fsi2p import demo

    assert demo.demo_checkpoint(None) == api.DEMO_CHECKPOINT
    assert demo.demo_checkpoint(str(tmp_path / "m.safetensors")) == tmp_path / "m.safetensors"
    assert api.default_checkpoint("register") == api.REGISTER_CHECKPOINT != api.DEMO_CHECKPOINT

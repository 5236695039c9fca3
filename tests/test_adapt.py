"""``fsi2p adapt`` on a tiny TUM-layout recording: the validation block is the recording's end, rounds train as one
uninterrupted run, the best model by validation is exported with its card, the budget and early stop end the loop,
``--resume`` continues, and nothing the user has is overwritten."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from fsi2p.config import apply_overrides, load_config
from fsi2p.engine import adapt as A
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.logging import read_metrics
from fsi2p.engine.trainer import train
from fsi2p.errors import FsI2PError
from fsi2p.models.model import build_model
from test_feature_cache import TOY
from test_tum import make_recording


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Path]:
    """(recording, start model): 40 rendered frames in the TUM layout and an untrained toy model."""
    root = tmp_path_factory.mktemp("adapt")
    rec, _ = make_recording(root, frames=40)
    cfg = apply_overrides(load_config("base"), [*TOY, "data.grayscale=false"])
    torch.manual_seed(0)
    source = ckpt.save_weights(root / "start.safetensors", build_model(cfg.model), cfg)
    return rec, source


def options(scene, out: Path, **kw) -> A.AdaptOptions:
    rec, source = scene
    base = dict(raw=str(rec), out=str(out), source=str(source), minutes=30.0, eval_every=2, patience=10,
                max_steps=4, holdout="val=0.25;test=0", frames_per_fragment=5, min_overlap=0.1,
                overrides=("train.log_every=1",))
    return A.AdaptOptions(**{**base, **kw})


def test_rounds_train_as_one_run_validate_on_the_end_block_and_export_the_best(scene, tmp_path):
    out = tmp_path / "run"
    state = A.adapt(options(scene, out, max_steps=2))
    assert [r["step"] for r in state.history] == [0, 2] and state.stopped == "max_steps 2 reached"
    state = A.adapt(options(scene, out), resume=True)  # continues to 4 steps
    assert [r["step"] for r in state.history] == [0, 2, 4] and state.step == 4
    meta = json.loads((out / "data" / "prepare.json").read_text())
    assert meta["sequence_splits"] == {"rgbd_dataset_desk/seq-01": "train", "rgbd_dataset_desk/seq-02": "val"}
    # the same 4 steps as one uninterrupted run of the adapted config
    cfg = apply_overrides(A.adapt_config(options(scene, out), out), ["train.max_iterations=4"])
    train(cfg, tmp_path / "plain")
    chunked = [r["loss"] for r in read_metrics(out / "train" / "metrics.csv") if r["split"] == "train"]
    plain = [r["loss"] for r in read_metrics(tmp_path / "plain" / "metrics.csv") if r["split"] == "train"]
    assert len(chunked) == 4 and chunked == pytest.approx(plain, rel=1e-6)
    # the exported model is the best validation row's weights, and the card says so
    card = json.loads((out / A.CARD_FILE).read_text())
    best = state.best
    assert card["step"] == best["step"] and card["validation"]["RR_percent"] == round(best["rr"] * 100, 1)
    assert all((r["rr"], r["ir"]) <= (best["rr"], best["ir"]) for r in state.history)
    exported, _ = ckpt.load_weights(out / A.MODEL_FILE)
    weights = out / "train" / "checkpoints" / "last" if best["step"] == 4 else Path(scene[1])
    source, _ = ckpt.load_weights(ckpt.find_weights(weights))
    if best["step"] in (0, 4):
        assert all(torch.equal(exported[k], source[k]) for k in source)


def test_the_time_budget_ends_the_loop_after_the_start_models_validation(scene, tmp_path):
    state = A.adapt(options(scene, tmp_path / "run", minutes=1e-4))
    assert [r["step"] for r in state.history] == [0] and state.stopped.startswith("time budget")
    assert not (tmp_path / "run" / "train").exists() and (tmp_path / "run" / A.MODEL_FILE).is_file()


def test_patience_stops_after_validations_without_improvement():
    state = A.AdaptState(options={})
    a = A.Adaptation.__new__(A.Adaptation)
    a.opts, a.state = A.AdaptOptions(raw="r", out="o", source="s", patience=2), state
    rows = [(0, 0.1, 0.2), (250, 0.3, 0.2), (500, 0.3, 0.1), (750, 0.2, 0.5)]
    for step, rr, ir in rows[:3]:
        state.history.append({"step": step, "rr": rr, "ir": ir})
        state.best = state.history[-1] if A._better(state.history[-1], state.best) else state.best
    assert state.best["step"] == 250 and a._stop_reason() is None  # a lower IR at equal RR is no improvement
    state.history.append({"step": 750, "rr": 0.2, "ir": 0.5})
    assert a._stop_reason() == "no improvement in 2 validations"


def test_nothing_the_user_has_is_overwritten_and_bad_runs_are_one_line_errors(scene, tmp_path, capsys):
    from fsi2p.cli import main

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    rec, source = scene
    assert main(["adapt", "--raw", str(rec), "--out", str(mine), "--from", str(source)]) == 2
    assert "is not an adaptation folder" in capsys.readouterr().err and (mine / "notes.txt").read_text() == "keep"
    with pytest.raises(FsI2PError, match="no validation pairs"):
        A.adapt(options(scene, tmp_path / "noval", holdout="val=0;test=0"))
    out = tmp_path / "run"
    A.adapt(options(scene, out, minutes=1e-4))
    with pytest.raises(FsI2PError, match="pass --resume"):
        A.adapt(options(scene, out, minutes=1e-4))
    with pytest.raises(FsI2PError, match="holdout differs"):
        A.adapt(options(scene, out, holdout="val=0.3;test=0"), resume=True)
    assert A.detect_format(rec) == "tum" and A.detect_format(rec.parent) == "tum"


def test_fragments_record_poses_that_give_every_pairs_ground_truth(scene, tmp_path):
    import pickle

    from fsi2p.geometry.se3 import inverse
    from fsi2p.localize import read_fragments

    out = tmp_path / "run"
    A.adapt(options(scene, out, minutes=1e-4))
    frags = {f.name: f for f in read_fragments(out / "data", "all")}
    assert {f.split for f in frags.values()} == {"train", "val"}
    pairs = pickle.loads((out / "data" / "metadata" / "train.pkl").read_bytes())
    assert pairs
    for p in pairs:  # the image of a pair is its fragment's reference view
        image_frag = frags[p["image_file"].replace("color_", "cloud_").replace(".png", ".npy")]
        T = inverse(image_frag.cloud_to_world) @ frags[p["cloud_file"]].cloud_to_world
        np.testing.assert_allclose(T, p["cloud_to_image"], atol=1e-9)


class _Oracle:
    """A registrator that knows the answer: the true cloud -> camera transform for fragments within 0.2 m of the
    camera (accepted, with more inliers the nearer), a rejected wrong one for the others."""

    def __init__(self, frags, camera_to_world):
        self.frags, self.c2w = frags, camera_to_world

    def __call__(self, image, cloud, K, depth=None, **_):
        from types import SimpleNamespace

        from fsi2p.geometry.se3 import inverse

        frag = next(f for f in self.frags if f.cloud is cloud)
        T = inverse(self.c2w) @ frag.cloud_to_world
        near = float(np.linalg.norm(T[:3, 3]))
        ok = near < 0.2
        return SimpleNamespace(transform=T if ok else np.eye(4), registered=ok, num_inliers=int(1000 - 1000 * near),
                               score=0.5, match_score=0.7, reason="accepted" if ok else "too few inliers")


def test_localize_gives_the_pose_in_the_scenes_frame_from_the_best_accepted_fragment(scene, tmp_path):
    from fsi2p.geometry.se3 import inverse
    from fsi2p.localize import Localizer, read_fragments

    out = tmp_path / "run"
    A.adapt(options(scene, out, minutes=1e-4))
    frags = read_fragments(out / "data", "train")
    target = read_fragments(out / "data", "val")[0].cloud_to_world  # a held-out view's camera
    loc = Localizer(_Oracle(frags, target), frags, K=np.eye(3))
    for f in frags:
        f.points()
    res = loc(np.zeros((8, 8, 3), np.uint8), name="view")
    assert res.registered and res.candidates == len(frags)
    np.testing.assert_allclose(res.world_to_camera, inverse(target), atol=1e-9)
    np.testing.assert_allclose(res.camera_to_world, target, atol=1e-9)
    nearest = min(frags, key=lambda f: np.linalg.norm(f.cloud_to_world[:3, 3] - target[:3, 3]))
    assert res.fragment == nearest.name
    away = target.copy()
    away[:3, 3] += 10.0  # no fragment near: every candidate is rejected and no pose is given
    res = Localizer(_Oracle(frags, away), frags, K=np.eye(3))(np.zeros((8, 8, 3), np.uint8))
    assert not res.registered and res.world_to_camera is None and res.reason == "too few inliers"


def test_localize_command_writes_one_row_per_image_and_no_pose_when_not_localized(scene, tmp_path, capsys):
    from fsi2p.cli import main

    out = tmp_path / "run"
    A.adapt(options(scene, out, minutes=1e-4))
    images = sorted((out / "data" / "data").glob("*/seq-02/color_*.png"))
    code = main(["localize", "--scene", str(out), "--image", *map(str, images), "--out", str(tmp_path / "loc"),
                 "--device", "cpu"])
    payload = json.loads((tmp_path / "loc" / "localize.json").read_text())
    assert len(payload["images"]) == len(images)
    for row in payload["images"]:
        assert row["registered"] == bool(row["world_to_camera"]) and row["candidates"] >= 1
    assert code == (0 if all(r["registered"] for r in payload["images"]) else 3)
    lines = (tmp_path / "loc" / "localize.csv").read_text().splitlines()
    assert len(lines) == 1 + len(images) and lines[0].endswith("T23")
    assert main(["localize", "--scene", str(out), "--image", str(images[0]), "--out", str(tmp_path / "loc")]) == 2
    assert "not empty" in capsys.readouterr().err


def test_a_7scenes_scene_without_validation_holds_out_its_last_training_sequence(scene, tmp_path):
    from fsi2p.data import synth

    raw = tmp_path / "raw"  # TrainSplit 1, 2; TestSplit 3; an empty ValSplit.txt
    synth.generate(raw, fmt="7scenes", scenes=1, frames=30, seed=5, height=96, width=128, sequences=3,
                   progress=False)
    out = tmp_path / "run"
    A.adapt(options(scene, out, raw=str(raw / "synth_00"), minutes=1e-4))
    meta = json.loads((out / "data" / "prepare.json").read_text())
    assert meta["sequence_splits"] == {"synth_00/seq-01": "train", "synth_00/seq-02": "val",
                                       "synth_00/seq-03": "test"}
    assert A.adapt_config(options(scene, out), out).data.train_split == "train"


def test_the_localize_benchmark_scores_held_out_views_against_their_fragments_pose(scene, tmp_path):
    import argparse

    from bench_scripts import load_benchmark

    bench = load_benchmark("localize")
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    assert bench.errors(np.linalg.inv(T), T) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert bench.errors(None, T) == (float("inf"), float("inf"))
    out = tmp_path / "run"
    A.adapt(options(scene, out, minutes=1e-4))
    args = argparse.Namespace(scene=str(out), checkpoint=None, split="val", fragments="train")
    payload = bench.run(args)
    s = payload["summary"]
    assert s["images"] == len(bench.views(out / "data", "val")) == 2 and s["fragments"] == 6
    assert s["within_10cm_10deg_percent"] >= s["within_5cm_5deg_percent"]
    assert "| views |" in bench.markdown(payload)

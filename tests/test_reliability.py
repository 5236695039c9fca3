"""No silent wrong answer, no lost file: each case a user met, reproduced (docs/reliability.md has the table).

1 a pose that is not trusted is not presented as a result; 2 nothing a user gave or made is overwritten; 3 a changed
raw file is never served from an old fragment; 4 wrong units and unsupported intrinsics are named; 5 one-line
errors where tracebacks were; 6 one set of input rules for the CLI and the API; 7 a killed training run loses
minutes, not epochs.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from fsi2p import api, cli
from fsi2p.data.io import read_image, write_image
from fsi2p.errors import FsI2PError
from test_api import make_checkpoint, write_inputs
from test_bad_inputs import argv_for, base, run_cli  # noqa: F401 - base is the shared fixture
from toy import toy_pair

OUTPUTS = ("matches.png", "overlay.png", "pose.txt", "result.json")


# 1. a registration decision ------------------------------------------------------------------------------------


def test_an_untrusted_pose_exits_3_with_the_reason_and_writes_no_pose(base, tmp_path, capsys):
    strict = make_checkpoint(tmp_path / "strict.safetensors", min_inliers=10**6)
    out = tmp_path / "out"
    code, stdout, stderr = run_cli(argv_for(base, out, {"--checkpoint": strict, "--gt-pose": base["T"]}), capsys)
    assert code == 3 and stderr.startswith("not registered: ") and "fewer than 1000000" in stderr
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    assert sorted(p.name for p in out.iterdir()) == ["matches.png", "result.json"]  # no pose.txt, no overlay
    result = json.loads((out / "result.json").read_text())
    assert result["registered"] is False and "fewer than" in result["reason"]
    assert "pose (cloud -> camera" not in stdout and "the rejected estimate" in stdout


def test_the_api_result_carries_the_decision(base, tmp_path):
    pair = toy_pair()
    loose = api.Registrator.from_checkpoint(base["ckpt"], device="cpu", warn=False)
    strict = api.Registrator.from_checkpoint(make_checkpoint(tmp_path / "s.safetensors", min_inliers=10**6),
                                             device="cpu", warn=False)
    a, b = loose(pair.image, pair.cloud, pair.K), strict(pair.image, pair.cloud, pair.K)
    assert a.success and a.registered and a.reason.startswith(f"{a.num_inliers} inliers")
    assert not b.registered and np.array_equal(a.transform, b.transform)  # same pose, not trusted
    assert b.to_dict(correspondences=False)["registered"] is False


# 2. nothing overwritten ----------------------------------------------------------------------------------------


def test_a_second_run_never_replaces_the_first_and_overwrite_removes_a_stale_pose(base, tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli(argv_for(base, out, {}), capsys)[0] == 0
    first = (out / "pose.txt").read_bytes()
    code, _, err = run_cli(argv_for(base, out, {"--seed": 3}), capsys)
    assert code == 2 and "not empty" in err and (out / "pose.txt").read_bytes() == first
    strict = make_checkpoint(tmp_path / "strict.safetensors", min_inliers=10**6)
    assert run_cli(argv_for(base, out, {"--checkpoint": strict}) + ["--overwrite"], capsys)[0] == 3
    assert not (out / "pose.txt").exists()  # the earlier pose is not left to look like this run's result
    assert json.loads((out / "result.json").read_text())["registered"] is False


def test_register_never_writes_over_its_own_inputs(base, tmp_path, capsys):
    folder = tmp_path / "mine"
    folder.mkdir()
    gt = folder / "pose.txt"
    gt.write_text(base["T"].read_text())
    for extra in ([], ["--overwrite"]):
        code, _, err = run_cli(argv_for(base, folder, {"--gt-pose": gt}) + extra, capsys)
        assert code == 2 and "would write over your input" in err
    assert gt.read_text() == base["T"].read_text()


def _raw(tmp: Path, seed: int = 11) -> Path:
    from fsi2p.data import synth

    synth.generate(tmp / f"raw{seed}", fmt="7scenes", scenes=1, frames=8, seed=seed, height=48, width=64,
                   sequences=1, progress=False)
    return tmp / f"raw{seed}"


def test_prepare_refuses_another_datasets_folder_and_a_failed_run_leaves_nothing(tmp_path, capsys):
    from fsi2p.data.prepare import prepare

    a, b, out = _raw(tmp_path, 11), _raw(tmp_path, 12), tmp_path / "prepared"
    prepare("7scenes", a, out, frames_per_fragment=4, min_overlap=0.1, verbose=False)
    summary = prepare("7scenes", a, out, frames_per_fragment=4, min_overlap=0.2, verbose=False)  # its own
    assert summary["fragments_reused"] == summary["fragments"]
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(FsI2PError, match=r"holds a dataset prepared from .*raw11.*--overwrite"):
        prepare("7scenes", b, out, frames_per_fragment=4, verbose=False)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    prepare("7scenes", b, out, frames_per_fragment=4, min_overlap=0.1, verbose=False, overwrite=True)
    scenes = json.loads((out / "prepare.json").read_text())["arguments"]["raw"]
    assert scenes.endswith("raw12") and not any("raw11" in str(p) for p in out.rglob("*"))
    broken = _raw(tmp_path, 13)
    next(broken.rglob("frame-000006.depth.png")).write_bytes(b"not a png")  # fails in the second fragment
    fresh = tmp_path / "fresh"
    assert cli.main(["prepare", "--format", "7scenes", "--raw", str(broken), "--out", str(fresh),
                     "--frames-per-fragment", "4"]) == 2
    assert not fresh.exists()


# 3. content-keyed reuse ----------------------------------------------------------------------------------------


def test_a_changed_raw_image_rebuilds_its_fragment(tmp_path, capsys):
    from fsi2p.data.prepare import prepare

    raw, out = _raw(tmp_path), tmp_path / "prepared"
    prepare("7scenes", raw, out, frames_per_fragment=4, min_overlap=0.1, verbose=False)
    color = raw / "synth_00" / "seq-01" / "frame-000002.color.png"  # the reference frame of fragment 0
    changed = 255 - read_image(color)
    time.sleep(0.01)
    write_image(color, changed)
    summary = prepare("7scenes", raw, out, frames_per_fragment=4, min_overlap=0.1, verbose=False)
    assert summary["fragments_reused"] == 1  # fragment 1 (frames 4-7) is unchanged
    assert np.array_equal(read_image(out / "data" / "synth_00" / "seq-01" / "color_000.png"), changed)


def test_a_colour_frame_without_depth_is_reported_with_a_count(tmp_path, capsys):
    from fsi2p.data.prepare import prepare

    raw = _raw(tmp_path)
    for n in (6, 7):
        (raw / "synth_00" / "seq-01" / f"frame-00000{n}.depth.png").unlink()
    prepare("7scenes", raw, tmp_path / "p", frames_per_fragment=4, min_overlap=0.1, verbose=False)
    assert "2 colour frame(s) without a depth file, left out (frame-000006.color.png" in capsys.readouterr().out


# 4. units and intrinsics ---------------------------------------------------------------------------------------


def test_a_depth_scale_1000_times_off_is_named(base, tmp_path, capsys):
    code, _, err = run_cli(argv_for(base, tmp_path / "o", {"--depth": base["depth"], "--depth-scale": 1}), capsys)
    assert code == 2 and "no pixel within 0-6 m" in err and "--depth-scale" in err
    assert len(err.strip().splitlines()) == 1


def test_the_api_refuses_raw_integer_depth_unless_given_its_scale(base):
    pair = toy_pair()
    reg = api.Registrator.from_checkpoint(base["ckpt"], device="cpu", warn=False)
    millimetres = np.round(pair.depth * 1000).astype(np.uint16)
    with pytest.raises(FsI2PError, match=r"integer \(uint16\) array.*depth_scale"):
        reg(pair.image, pair.cloud, pair.K, millimetres)
    with pytest.raises(FsI2PError, match=r"no pixel within 0-6 m"):
        reg(pair.image, pair.cloud, pair.K, millimetres.astype(np.float32))
    a = reg(pair.image, pair.cloud, pair.K, millimetres, depth_scale=1000.0)
    b = reg(pair.image, pair.cloud, pair.K, millimetres / np.float32(1000.0))
    assert np.array_equal(a.transform, b.transform)


def test_intrinsics_with_skew_or_as_text_are_one_line_errors(base):
    pair = toy_pair()
    reg = api.Registrator.from_checkpoint(base["ckpt"], device="cpu", warn=False)
    skewed = pair.K.copy()
    skewed[0, 1] = 2.0
    with pytest.raises(FsI2PError, match=r"K has skew \(K\[0, 1\] = 2"):
        reg(pair.image, pair.cloud, skewed)
    with pytest.raises(FsI2PError, match=r"K must be a 3x3 array of numbers, got str"):
        reg(pair.image, pair.cloud, "fx fy cx cy")


# 5. one-line errors --------------------------------------------------------------------------------------------


def test_register_seed_minus_one_is_a_one_line_error(base, tmp_path, capsys):
    code, _, err = run_cli(argv_for(base, tmp_path / "o", {"--seed": -1}), capsys)
    assert code == 2 and err.startswith("error: seed must be an integer in [0, 2**32)") and "Traceback" not in err


def test_resume_on_a_truncated_state_names_the_last_good_checkpoint(tmp_path, capsys):
    from fsi2p.cli.train import main
    from test_train import base_overrides, tiny_model, toy_source

    run = tmp_path / "run"
    args = ["--out", str(run), "--max-iterations", "4", *base_overrides(), "train.checkpoint_every=2",
            "train.keep_step_checkpoints=true"]
    assert main(args, data=toy_source(), model_builder=tiny_model) == 0
    state = run / "checkpoints" / "last" / "state.safetensors"
    os.truncate(state, state.stat().st_size // 2)
    capsys.readouterr()
    assert main([*args[:3], "6", *args[4:], "--resume"], data=toy_source(), model_builder=tiny_model) == 2
    err = capsys.readouterr().err
    assert "unreadable, truncated or damaged" in err and "step-2" in err and "--fork" in err
    assert len(err.strip().splitlines()) == 1


# 6. one set of input rules -------------------------------------------------------------------------------------


def test_the_api_takes_what_the_cli_reads_rgba_and_extra_cloud_columns(base, tmp_path, capsys):
    pair = toy_pair()
    reg = api.Registrator.from_checkpoint(base["ckpt"], device="cpu", warn=False)
    rgba = np.dstack([pair.image, np.full(pair.image.shape[:2], 255, np.uint8)])
    xyzi = np.hstack([pair.cloud, np.ones((len(pair.cloud), 1), np.float32)])
    a, b = reg(pair.image, pair.cloud, pair.K), reg(rgba, xyzi, pair.K)
    assert np.array_equal(a.transform, b.transform) and np.array_equal(a.inliers, b.inliers)
    files = write_inputs(tmp_path / "in", pair)
    cv2.imwrite(str(files["image"]), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    np.save(files["cloud"], xyzi)
    out = tmp_path / "out"
    assert run_cli(argv_for(base, out, {"--image": files["image"], "--cloud": files["cloud"]}), capsys)[0] == 0
    assert np.allclose(np.loadtxt(out / "pose.txt"), a.transform, atol=1e-6)


# 7. step checkpoints by default --------------------------------------------------------------------------------


def test_training_saves_every_few_minutes_by_default(tmp_path, monkeypatch):
    import fsi2p.engine.trainer as trainer
    from fsi2p.config import load_config
    from fsi2p.engine.checkpoint import read_state
    from test_train import tiny_model, toy_config, toy_source
    from fsi2p.engine.trainer import train

    defaults = load_config("base").train
    assert defaults.checkpoint_every == 500 and defaults.checkpoint_minutes == 10.0
    minutes = iter(range(0, 10_000, 4))  # four minutes per clock reading: one reading per step
    monkeypatch.setattr(trainer, "_now", lambda: 60.0 * next(minutes))
    saved: list[int] = []
    cfg = toy_config(**{"train.max_iterations": 6, "train.epochs": 1})
    run = tmp_path / "run"

    def spy(step: int) -> None:
        last = run / "checkpoints" / "last"
        if last.is_dir():
            saved.append(int(read_state(last)["progress"]["step"]))

    train(cfg, run, data=toy_source(), model_builder=tiny_model, step_callbacks=[spy])
    assert 3 in saved  # 12 minutes after the start, mid-epoch: checkpoints/last is step 3


def test_depth_agreement_tells_a_right_pose_from_a_near_miss_that_slides_off_the_surfaces():
    from fsi2p.geometry import se3
    from fsi2p.geometry.metrics import depth_agreement

    pair = toy_pair()
    T = pair.transform
    assert depth_agreement(T, pair.cloud, pair.depth, pair.K, 0.05) > 0.95
    off = se3.make_transform(np.eye(3), np.array([0.0, 0.0, 0.12])) @ T  # 12 cm along the view: a near miss
    assert depth_agreement(off, pair.cloud, pair.depth, pair.K, 0.05) < 0.4  # below the shipped rule
    assert depth_agreement(T, pair.cloud, np.zeros_like(pair.depth), pair.K, 0.05) == 0.0


def test_the_decision_checks_the_depth_when_given_and_asks_for_many_inliers_without():
    from fsi2p.config import EvalConfig
    from fsi2p.engine.inference import decide
    from fsi2p.records import Correspondences, Registration

    pair = toy_pair()
    m = 200
    corr = Correspondences(np.zeros((m, 2)), np.zeros((m, 3)), np.full(m, 0.7))
    inliers = np.arange(m) < 150
    reg = Registration(pair.transform, inliers, success=True)
    rule = EvalConfig(min_inliers=60, min_inlier_ratio=0.3, min_match_score=0.62, min_depth_agreement=0.4,
                      min_inliers_without_depth=2500)
    right = decide(reg, corr, rule, cloud=pair.cloud, depth=pair.depth, K=pair.K)
    assert right.registered and right.depth_agreement > 0.95 and "of the cloud on the measured depth" in right.reason
    shifted = Registration(pair.transform @ np.diag([1.0, 1.0, 1.0, 1.0]), inliers, success=True)
    shifted.transform[2, 3] += 0.12
    assert not decide(shifted, corr, rule, cloud=pair.cloud, depth=pair.depth, K=pair.K).registered
    no_depth = decide(reg, corr, rule)
    assert not no_depth.registered and "give --depth" in no_depth.reason and no_depth.depth_agreement is None
    weak = decide(reg, Correspondences(corr.pixels, corr.points, np.full(m, 0.5)), rule, cloud=pair.cloud,
                  depth=pair.depth, K=pair.K)
    assert not weak.registered and "match score 0.50 below 0.62" in weak.reason
    failed = decide(Registration(np.eye(4), np.zeros(m, bool), success=False), corr, rule)
    assert not failed.registered and failed.reason.startswith("PnP-RANSAC found no pose")

"""Trainer: exact resume after SIGKILL (mid-epoch, across an epoch boundary), DDP (2 gloo ranks) = accumulation,
gradient accumulation = one step on the averaged gradient, safetensors checkpoints that carry their config.

Runs a tiny stand-in model (the interface of fsi2p.models.model) on an in-memory dataset of ``Batch``es.
This file is also the subprocess entry point: ``python tests/test_train.py train ...`` (the real ``fsi2p train`` CLI
code with the stand-ins injected) and ``torchrun ... tests/test_train.py ddp OUT`` for the DDP test.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from fsi2p.config import Config, apply_overrides
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.logging import read_metrics
from fsi2p.cli.train import main
from fsi2p.engine.resume import fork_run
from fsi2p.engine.seeding import seed_everything
from fsi2p.engine.sources import DataSource, ResumableSampler, SeededDataset
from fsi2p.engine.trainer import train
from fsi2p.errors import FsI2PError
from fsi2p.records import Batch

KILL_ENV = "FSI2P_TEST_KILL_AT_STEP"  # the subprocess test script kills itself after this step
HERE = Path(__file__).resolve()


# --------------------------------------------------------------------------------------------------------------------
# Stand-ins


class TinyModel(nn.Module):
    """Consumes a Batch like the real model: image (1, 1, H, W), points[0] (N, 3), transform (4, 4).

    ``random_loss`` draws from the global torch RNG inside compute_loss (as the fine loss samples correspondences),
    so exact resume also tests that RNG states are checkpointed.
    """

    def __init__(self, model_cfg, random_loss: bool = True) -> None:
        super().__init__()
        width = model_cfg.transformer.d_model  # the builder receives cfg.model
        self.conv = nn.Conv2d(1, width, 3, padding=1)
        self.point = nn.Linear(3, width)
        self.head = nn.Linear(width, width)
        self.unused = nn.Linear(2, 2)  # a branch without gradient (needs find_unused_parameters under DDP)
        self.register_buffer("kernel", torch.randn(3))  # buffers travel in checkpoints too
        self.random_loss = random_loss

    def forward(self, batch: Batch) -> dict[str, torch.Tensor]:
        img = self.head(torch.relu(self.conv(batch.image)).mean(dim=(2, 3))[0])  # (C,)
        pts = self.point(batch.points[0] + self.kernel).mean(dim=0)  # (C,)
        return {"img": img, "pts": pts}

    def compute_loss(self, batch: Batch, outputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        coarse = ((outputs["img"] - outputs["pts"]) ** 2).mean()
        target = batch.transform[:3, 3]
        if self.random_loss:
            idx = torch.randperm(outputs["img"].numel())[:3]
            fine = ((outputs["img"][idx] - target) ** 2).mean()
        else:
            fine = ((outputs["img"][:3] - target) ** 2).mean()
        return {"loss": coarse + fine, "coarse_loss": coarse, "fine_loss": fine}


def tiny_model(model_cfg) -> nn.Module:
    return TinyModel(model_cfg, random_loss=True)


def tiny_model_deterministic(model_cfg) -> nn.Module:
    return TinyModel(model_cfg, random_loss=False)


class ToyBatches(torch.utils.data.Dataset):
    """``n`` fixed pairs; augmentation noise from the GLOBAL numpy RNG (the trainer seeds it per sample)."""

    def __init__(self, n: int, augment: bool) -> None:
        self.n, self.augment, self.epoch = n, augment, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> Batch:
        rs = np.random.RandomState(1000 + i)
        image = torch.from_numpy(rs.rand(1, 1, 6, 8).astype(np.float32))
        points = rs.randn(12, 3).astype(np.float32)
        T = np.eye(4, dtype=np.float32)
        T[:3, 3] = rs.randn(3)
        if self.augment:
            points = points + np.random.randn(12, 3).astype(np.float32) * 0.05
            T[:3, 3] += np.random.rand(3).astype(np.float32) * 0.1
        return Batch(image=image, K=torch.eye(3), points=[torch.from_numpy(points)], neighbors=[], subsampling=[],
                     upsampling=[], feats=torch.ones(12, 1), depth=None, transform=torch.from_numpy(T),
                     meta={"index": i, "epoch": self.epoch})


def first_item(items: list) -> Batch:
    assert len(items) == 1
    return items[0]


def toy_dataset(cfg: Config, split: str):
    if split == cfg.data.train_split:
        return ToyBatches(int(os.environ.get("TOY_TRAIN_PAIRS", "4")), augment=cfg.data.augment)
    return ToyBatches(2, augment=False)


def toy_collate(cfg: Config, split: str):
    assert cfg.data.neighbor_limits is not None  # collate is built after calibration
    return first_item


def toy_calibrate(cfg: Config, dataset) -> list[int]:
    return [11, 12, 13, 14]


def toy_source() -> DataSource:
    return DataSource(dataset=toy_dataset, collate=toy_collate, calibrate=toy_calibrate)


def base_overrides(**extra: object) -> list[str]:
    values = {"train.lr": 1e-2, "train.log_every": 1, "train.device": "cpu", "data.num_workers": 0,
              "model.transformer.d_model": 4, "model.transformer.heads": 1, "train.seed": 123}
    values.update(extra)
    return [f"{k}={v}" for k, v in values.items()]


def toy_config(**extra: object) -> Config:
    return apply_overrides(Config(), base_overrides(**extra))


def train_rows(run: Path, split: str = "train") -> list[dict]:
    return [r for r in read_metrics(run / "metrics.csv") if r["split"] == split]


def run_cli(args: list[str], env_extra: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONHASHSEED="0", OMP_NUM_THREADS="1", **(env_extra or {}))
    return subprocess.run([sys.executable, str(HERE), "train", *args], env=env, capture_output=True, text=True,
                          timeout=120)


# --------------------------------------------------------------------------------------------------------------------
# Tests


def test_resume_after_sigkill_is_exact(tmp_path):
    """6 steps uninterrupted == 3 steps, SIGKILL, --resume to 6 (mid-epoch kill; an epoch ends at step 4)."""
    common = base_overrides(**{"train.checkpoint_every": 3})
    ref = tmp_path / "ref"
    cfg = apply_overrides(Config(), common + ["train.max_iterations=6"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the subprocesses (OMP_NUM_THREADS=1)
    try:
        train(cfg, ref, data=toy_source(), model_builder=tiny_model)
    finally:
        torch.set_num_threads(threads)

    run = tmp_path / "run"
    # the resumed run loads with 1 DataLoader worker, the others in-process: samples do not depend on workers
    # (not the killed one: its orphaned worker would hold the pipes open for the worker watchdog's 5 s)
    killed = run_cli(["--out", str(run), "--max-iterations", "6", *common], {KILL_ENV: "3"})
    assert killed.returncode == -9, killed.stderr
    state = ckpt.read_state(run / "checkpoints" / "last")
    assert state["progress"]["step"] == 3 and state["progress"]["epoch"] == 0
    assert state["progress"]["batch_in_epoch"] == 3
    assert [r["step"] for r in train_rows(run)] == [1, 2, 3]

    resumed = run_cli(["--out", str(run), "--resume", "--max-iterations", "6", *common, "data.num_workers=1"])
    assert resumed.returncode == 0, resumed.stderr
    assert "resumed from" in resumed.stderr

    a, b = train_rows(ref), train_rows(run)
    assert [r["step"] for r in a] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b, strict=True):
        for key in ("step", "epoch", "lr", "loss", "coarse_loss", "fine_loss"):
            assert ra[key] == rb[key], (key, ra, rb)  # bit-exact on CPU
    assert a[3]["lr"] == 1e-2 and a[4]["lr"] == pytest.approx(1e-2 * 0.95)  # StepLR stepped at the epoch end
    val = [(r["step"], r["lr"], r["loss"]) for r in train_rows(ref, "val")]
    assert val == [(r["step"], r["lr"], r["loss"]) for r in train_rows(run, "val")]
    assert [v[:2] for v in val] == [(4, 1e-2), (6, pytest.approx(1e-2 * 0.95))]  # lr the epoch trained with
    wa = load_file(str(ref / "checkpoints" / "last" / "model.safetensors"))
    wb = load_file(str(run / "checkpoints" / "last" / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert (run / "curves.png").stat().st_size > 1000 and (run / "config.yaml").is_file()
    assert (run / "checkpoints" / "epoch-1").is_dir()


def test_resume_with_accumulation_in_process(tmp_path):
    """Accumulation 2 over 5 pairs (groups 2, 2, 1): stop at step 2 mid-epoch, resume to 5 == straight to 5."""
    extra = {"train.grad_accumulation": 2}
    os.environ["TOY_TRAIN_PAIRS"] = "5"
    try:
        ref = tmp_path / "ref"
        train(toy_config(**extra, **{"train.max_iterations": 5}), ref, data=toy_source(), model_builder=tiny_model)
        run = tmp_path / "run"
        train(toy_config(**extra, **{"train.max_iterations": 2}), run, data=toy_source(), model_builder=tiny_model)
        assert ckpt.read_state(run / "checkpoints" / "last")["progress"]["batch_in_epoch"] == 4
        res = train(toy_config(**extra, **{"train.max_iterations": 5}), run, resume=True, data=toy_source(),
                    model_builder=tiny_model)
    finally:
        del os.environ["TOY_TRAIN_PAIRS"]
    assert res.step == 5 and res.epoch == 1  # 3 steps per epoch
    a, b = train_rows(ref), train_rows(run)
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5]
    assert [(r["loss"], r["lr"]) for r in a] == [(r["loss"], r["lr"]) for r in b]


def test_max_minutes_stops_on_the_clock_and_resume_continues_exactly(tmp_path, monkeypatch):
    """train.max_minutes: with a clock that advances one minute per reading, a 2.5-minute budget stops after step
    3 (mid-epoch), saves last with its data position, and --resume without a budget ends where a straight run does."""
    import fsi2p.engine.trainer as train_module

    minutes = iter(range(10_000))
    monkeypatch.setattr(train_module, "_now", lambda: 60.0 * next(minutes))
    ref = tmp_path / "ref"
    train(toy_config(**{"train.max_iterations": 6}), ref, data=toy_source(), model_builder=tiny_model)
    run = tmp_path / "run"
    res = train(toy_config(**{"train.max_iterations": 6, "train.max_minutes": 2.5}), run, data=toy_source(),
                model_builder=tiny_model)
    assert res.step == 3
    assert ckpt.read_state(run / "checkpoints" / "last")["progress"]["step"] == 3
    res = train(toy_config(**{"train.max_iterations": 6}), run, resume=True, data=toy_source(),
                model_builder=tiny_model)
    assert res.step == 6
    a, b = train_rows(ref), train_rows(run)
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5, 6]
    assert [(r["loss"], r["lr"]) for r in a] == [(r["loss"], r["lr"]) for r in b]
    with pytest.raises(FsI2PError, match="max_minutes"):
        toy_config(**{"train.max_minutes": 0})


def test_gradient_accumulation_equals_one_step_on_the_mean_gradient(tmp_path):
    cfg = toy_config(**{"train.grad_accumulation": 2, "train.max_iterations": 1})
    res = train(cfg, tmp_path / "run", data=toy_source(), model_builder=tiny_model_deterministic)

    # by hand: same init, the two samples the sampler gives first, mean loss, one Adam step
    seed_everything(cfg.train.seed)
    model = tiny_model_deterministic(cfg.model)
    ds = SeededDataset(toy_dataset(cfg, "train"), cfg.train.seed)
    ds.set_epoch(0)
    sampler = ResumableSampler(ds, 1, 0, seed=cfg.train.seed)
    sampler.set_epoch(0)
    order = list(sampler)[:2]
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    losses = [model.compute_loss(ds[i], model(ds[i]))["loss"] for i in order]
    (sum(losses) / 2).backward()
    opt.step()
    got, want = res.model.state_dict(), model.state_dict()
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-7)
    # and it is not what a single sample would give
    seed_everything(cfg.train.seed)
    single = tiny_model_deterministic(cfg.model)
    opt = torch.optim.Adam(single.parameters(), lr=cfg.train.lr)
    single.compute_loss(ds[order[0]], single(ds[order[0]]))["loss"].backward()
    opt.step()
    assert not torch.allclose(single.head.weight, res.model.head.weight, atol=1e-4)


def test_keep_step_checkpoints_keeps_each_periodic_and_the_final_save(tmp_path):
    """checkpoint_every 3 over 4-pair epochs to 7 steps: step-3, step-4 (an epoch end on no multiple: not kept),
    step-6, step-7 (the final save); each a hard link of what checkpoints/last held at that step."""
    cfg = toy_config(**{"train.max_iterations": 7, "train.checkpoint_every": 3, "train.keep_step_checkpoints": True,
                        "train.keep_epoch_checkpoints": False})
    train(cfg, tmp_path / "run", data=toy_source(), model_builder=tiny_model)
    root = tmp_path / "run" / "checkpoints"
    kept = sorted(p.name for p in root.iterdir() if p.name.startswith("step-"))
    assert kept == ["step-3", "step-6", "step-7"]
    for name in kept:
        assert ckpt.read_state(root / name)["progress"]["step"] == int(name.split("-")[1])
    last = root / "last" / "model.safetensors"
    assert (root / "step-7" / "model.safetensors").stat().st_ino == last.stat().st_ino  # linked, not copied
    short = train(apply_overrides(cfg, ["train.max_iterations=3", "train.keep_step_checkpoints=false"]),
                  tmp_path / "short", data=toy_source(), model_builder=tiny_model)
    kept3 = load_file(str(root / "step-3" / "model.safetensors"))
    assert all(torch.equal(kept3[k], v) for k, v in short.model.state_dict().items())
    assert not any(p.name.startswith("step-") for p in (tmp_path / "short" / "checkpoints").iterdir())


def test_checkpoint_is_safetensors_and_carries_its_config(tmp_path):
    cfg = toy_config(**{"train.max_iterations": 2, "train.checkpoint_every": 1})
    res = train(cfg, tmp_path / "run", data=toy_source(), model_builder=tiny_model)
    last = tmp_path / "run" / "checkpoints" / "last"
    names = sorted(p.name for p in last.iterdir())
    assert names == ["model.safetensors", "rng-rank0.safetensors", "state.json", "state.safetensors"]
    for p in last.iterdir():  # nothing pickled: JSON or safetensors (8-byte header length, then a JSON header)
        raw = p.read_bytes()
        if p.suffix == ".json":
            json.loads(raw)
        else:
            n = int.from_bytes(raw[:8], "little")
            json.loads(raw[8:8 + n])
    stored = ckpt.read_config(last)
    assert stored.data.neighbor_limits == [11, 12, 13, 14]  # calibrated once, stored for eval/inference
    assert stored == apply_overrides(cfg, ["data.neighbor_limits=[11,12,13,14]", "name=base"])
    state, cfg2 = ckpt.load_weights(last)
    assert cfg2 == stored and "kernel" in state
    fresh = tiny_model(cfg2.model)
    ckpt.load_model_state(fresh, state)
    assert all(torch.equal(fresh.state_dict()[k], v) for k, v in res.model.state_dict().items())
    # the config saved at the start of the run already holds the limits
    from fsi2p.config import load_config

    assert load_config(tmp_path / "run" / "config.yaml") == stored
    # weights that do not fit give a one-line error naming the keys
    with pytest.raises(FsI2PError, match="missing"):
        ckpt.load_model_state(nn.Linear(2, 2), state)
    # a crash between the two renames of a replacement leaves .old-last, which is used
    os.replace(last, last.with_name(".old-last"))
    assert ckpt.resolve_checkpoint(last) == last.with_name(".old-last")
    assert ckpt.find_last_checkpoint(tmp_path / "run") == last.with_name(".old-last")


def test_rng_and_optimizer_round_trip(tmp_path):
    model = nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.StepLR(opt, 1, 0.5)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    sched.step()
    ckpt.save_checkpoint(tmp_path / "c", model=model, cfg=Config(), optimizer=opt, scheduler=sched,
                         progress={"step": 1, "epoch": 1, "batch_in_epoch": 0})
    expect = (torch.rand(3), np.random.rand(3), __import__("random").random())
    # scramble, restore, draw again
    torch.manual_seed(0)
    np.random.seed(0)
    model2 = nn.Linear(3, 2)
    opt2 = torch.optim.Adam(model2.parameters(), lr=1e-3)
    sched2 = torch.optim.lr_scheduler.StepLR(opt2, 1, 0.5)
    out = ckpt.load_checkpoint(tmp_path / "c", model2, optimizer=opt2, scheduler=sched2)
    assert out["rng_restored"] and out["progress"]["step"] == 1
    got = (torch.rand(3), np.random.rand(3), __import__("random").random())
    assert torch.equal(expect[0], got[0]) and np.array_equal(expect[1], got[1]) and expect[2] == got[2]
    assert opt2.param_groups[0]["lr"] == 5e-4 and opt2.param_groups[0]["betas"] == (0.9, 0.999)
    for k, v in opt.state_dict()["state"][0].items():
        assert torch.equal(v, opt2.state_dict()["state"][0][k])
    assert sched2.state_dict() == sched.state_dict()


def test_tensorboard_scalars_when_available(tmp_path, monkeypatch):
    """tensorboard is an optional extra (not installed in CI): check the wiring with a stand-in SummaryWriter."""
    import types

    calls: list[tuple[str, float, int]] = []

    class Writer:
        def __init__(self, log_dir: str, purge_step=None) -> None:
            calls.append(("init", 0.0, 0 if purge_step is None else purge_step))

        def add_scalar(self, tag: str, value: float, step: int) -> None:
            calls.append((tag, value, step))

        def flush(self) -> None:
            pass

        def close(self) -> None:
            calls.append(("close", 0.0, 0))

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", types.SimpleNamespace(SummaryWriter=Writer))
    train(toy_config(**{"train.max_iterations": 2}), tmp_path / "run", data=toy_source(), model_builder=tiny_model)
    tags = {c[0] for c in calls}
    assert {"init", "train/loss", "train/coarse_loss", "train/lr", "val/loss", "close"} <= tags
    rows = train_rows(tmp_path / "run")
    assert [(c[1], c[2]) for c in calls if c[0] == "train/loss"] == [(r["loss"], r["step"]) for r in rows]


def test_cli_refuses_to_overwrite_a_run_and_reports_bad_keys(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["--out", str(run), "--max-iterations", "1", *base_overrides()]
    assert main(args, data=toy_source(), model_builder=tiny_model) == 0
    assert main(args, data=toy_source(), model_builder=tiny_model) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "x"), "train.lrr=1"], data=toy_source(), model_builder=tiny_model) == 2
    assert "'train.lr'" in capsys.readouterr().err
    # --resume with a larger budget continues; model keys from the command line cannot change a resumed run
    assert main(["--out", str(run), "--resume", "--max-iterations", "2", *base_overrides()],
                data=toy_source(), model_builder=tiny_model) == 0
    assert [r["step"] for r in train_rows(run)] == [1, 2]


def test_cli_takes_overrides_between_options():
    from fsi2p.cli import build_parser

    args = build_parser("train").parse_args(["train", "--out", "r", "train.lr=1", "--max-iterations", "2",
                                             "data.image_size=[1,2]", "--resume", "--data", "d=x"])
    assert args.overrides == ["train.lr=1", "data.image_size=[1,2]"]
    assert (args.out, args.max_iterations, args.resume, args.data) == ("r", 2, True, "d=x")


def test_device_resolution():
    from fsi2p.engine.distributed import resolve_device

    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(FsI2PError, match="train.device"):
        resolve_device("tpu-ish")
    if not torch.cuda.is_available():
        with pytest.raises(FsI2PError, match="CUDA is not available"):
            resolve_device("cuda")


def test_default_data_source_on_a_prepared_synthetic_dataset(tmp_path):
    """End to end with the real PairDataset + Collator + neighbour calibration (stand-in model only)."""
    from fsi2p.cli import main as cli

    raw, prepared, run = tmp_path / "raw", tmp_path / "prepared", tmp_path / "run"
    assert cli(["synth", "--out", str(raw), "--scenes", "1", "--frames", "10", "--sequences", "1",
                "--height", "48", "--width", "64"]) == 0
    assert cli(["prepare", "--format", "7scenes", "--raw", str(raw), "--out", str(prepared),
                "--frames-per-fragment", "5", "--min-overlap", "0.1"]) == 0
    args = ["--data", str(prepared), "--out", str(run), "--max-iterations", "3", *base_overrides(),
            "data.val_split=null", "data.train_max_points=2000"]
    assert main(args, model_builder=tiny_model) == 0
    cfg = ckpt.read_config(run / "checkpoints" / "last")
    limits = cfg.data.neighbor_limits
    assert limits is not None and len(limits) == 4 and min(limits) >= 1
    assert cfg.data.root == str(prepared)
    rows = train_rows(run)
    assert [r["step"] for r in rows] == [1, 2, 3] and all(np.isfinite(r["loss"]) for r in rows)


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed not built")
def test_ddp_two_ranks_match_each_other_and_accumulation(tmp_path):
    """torchrun, 2 gloo ranks x 2 steps: both ranks end with identical weights, equal to 1 process x accumulation 2."""
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONHASHSEED="0")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(HERE), "ddp", str(out)], env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    w0 = load_file(str(out / "weights-rank0.safetensors"))
    w1 = load_file(str(out / "weights-rank1.safetensors"))
    assert all(torch.equal(w0[k], w1[k]) for k in w0)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["epoch-1", "last"]  # rank 0 only
    assert (out / "checkpoints" / "last" / "rng-rank1.safetensors").is_file()
    assert [r["step"] for r in train_rows(out)] == [1, 2]

    single = train(toy_config(**ddp_overrides(), **{"train.grad_accumulation": 2}), tmp_path / "single",
                   data=toy_source(), model_builder=tiny_model_deterministic)
    for k, v in single.model.state_dict().items():
        torch.testing.assert_close(w0[k], v, rtol=0, atol=1e-6)
    assert [r["loss"] for r in train_rows(out)] == pytest.approx([r["loss"] for r in train_rows(tmp_path / "single")],
                                                                 rel=1e-6)


def ddp_overrides() -> dict[str, object]:
    return {"train.max_iterations": 2, "train.find_unused_parameters": True, "train.lr": 1e-3}


def _ddp_worker(out: str) -> int:
    cfg = toy_config(**ddp_overrides())
    res = train(cfg, out, data=toy_source(), model_builder=tiny_model_deterministic)
    from safetensors.torch import save_file

    rank = int(os.environ["RANK"])
    save_file({k: v.contiguous() for k, v in res.model.state_dict().items()},
              str(Path(out) / f"weights-rank{rank}.safetensors"))
    return 0


def test_init_checkpoint_starts_a_fresh_run_from_given_weights(tmp_path):
    src = train(toy_config(**{"train.max_iterations": 3}), tmp_path / "src", data=toy_source(),
                model_builder=tiny_model).model.state_dict()
    # a tiny lr: after one step the fine-tuned model still holds the source weights, a fresh one does not
    cfg = toy_config(**{"train.max_iterations": 1, "train.lr": 1e-12, "train.seed": 999,
                        "train.init_checkpoint": str(tmp_path / "src")})
    tuned = train(cfg, tmp_path / "tuned", data=toy_source(), model_builder=tiny_model).model.state_dict()
    fresh = train(apply_overrides(cfg, ["train.init_checkpoint=null"]), tmp_path / "fresh", data=toy_source(),
                  model_builder=tiny_model).model.state_dict()
    assert all(torch.allclose(tuned[k], v, atol=1e-9) for k, v in src.items())
    assert not all(torch.allclose(fresh[k], v, atol=1e-6) for k, v in src.items())
    with pytest.raises(FsI2PError, match="checkpoint not found"):
        train(apply_overrides(cfg, [f"train.init_checkpoint={tmp_path / 'none'}"]), tmp_path / "bad",
              data=toy_source(), model_builder=tiny_model)


def test_init_fine_tunes_under_the_config_stored_in_the_weights(tmp_path, capsys):
    """``--init MODEL``: the stored config (here a seed and lr the caller never typed) plus the overrides, and the
    weights as the start: what used to need a config written by hand."""
    src = tmp_path / "src"
    train(toy_config(**{"train.max_iterations": 2, "train.seed": 77, "train.lr": 3e-3}), src, data=toy_source(),
          model_builder=tiny_model)
    run = tmp_path / "tuned"
    assert main(["--init", str(src), "--out", str(run), "--max-iterations", "1", "data.num_workers=0"],
                data=toy_source(), model_builder=tiny_model) == 0
    cfg = ckpt.read_config(run / "checkpoints" / "last")
    assert (cfg.train.seed, cfg.train.lr, cfg.train.init_checkpoint) == (77, 3e-3, str(src))
    assert main(["--init", str(src), "--config", "base", "--out", str(tmp_path / "x")], data=toy_source(),
                model_builder=tiny_model) == 2
    assert "--init takes the config stored in its weights" in capsys.readouterr().err


def test_a_fine_tune_keeps_the_neighbour_limits_its_weights_were_trained_with(tmp_path):
    """init_checkpoint trained with limits [5, 6, 7, 8]: a fine-tune without data.neighbor_limits takes them (the
    toy data would calibrate [11, 12, 13, 14]); train.init_neighbor_limits=false calibrates; explicit limits win."""
    train(toy_config(**{"train.max_iterations": 1, "data.neighbor_limits": "[5,6,7,8]"}), tmp_path / "src",
          data=toy_source(), model_builder=tiny_model)
    cfg = toy_config(**{"train.max_iterations": 1, "train.init_checkpoint": str(tmp_path / "src")})
    cases = {"kept": [], "calibrated": ["train.init_neighbor_limits=false"], "explicit": ["data.neighbor_limits=[9,9,9,9]"]}
    for name, extra in cases.items():
        train(apply_overrides(cfg, extra), tmp_path / name, data=toy_source(), model_builder=tiny_model)
    limits = {name: list(ckpt.read_config(tmp_path / name / "checkpoints" / "last").data.neighbor_limits)
              for name in cases}
    assert limits == {"kept": [5, 6, 7, 8], "calibrated": [11, 12, 13, 14], "explicit": [9, 9, 9, 9]}


class GrownModel(TinyModel):
    """TinyModel plus a module the tiny model's checkpoints lack (as FS-I2P's interaction on a baseline)."""

    def __init__(self, model_cfg) -> None:
        super().__init__(model_cfg)
        self.added = nn.Linear(model_cfg.transformer.d_model, 2)


def test_init_strict_false_starts_a_larger_model_from_a_smaller_ones_weights(tmp_path, capsys):
    src = train(toy_config(**{"train.max_iterations": 2}), tmp_path / "src", data=toy_source(),
                model_builder=tiny_model).model.state_dict()
    cfg = toy_config(**{"train.max_iterations": 1, "train.lr": 1e-12, "train.init_checkpoint": str(tmp_path / "src")})
    with pytest.raises(FsI2PError, match="missing 2 .*added"):  # strict (the default): the file must fill the model
        train(cfg, tmp_path / "strict", data=toy_source(), model_builder=GrownModel)
    capsys.readouterr()
    grown = train(apply_overrides(cfg, ["train.init_strict=false"]), tmp_path / "grown", data=toy_source(),
                  model_builder=GrownModel).model.state_dict()
    assert all(torch.allclose(grown[k], v, atol=1e-9) for k, v in src.items())
    assert grown["added.weight"].abs().sum() > 0  # the added layer kept its initialisation
    assert "2 tensors it lacks keep their initialisation (added: 2)" in capsys.readouterr().err
    # the other way round is still an error: every tensor of the file must fit the model
    bigger = tmp_path / "grown" / "checkpoints" / "last"
    with pytest.raises(FsI2PError, match="unexpected 2"):
        train(apply_overrides(cfg, ["train.init_strict=false", f"train.init_checkpoint={bigger}"]),
              tmp_path / "shrunk", data=toy_source(), model_builder=tiny_model)


def kill_at(step: int):
    """Step callback: SIGKILL this process right after step ``step``'s checkpoint point (the resume test)."""
    def callback(now: int) -> None:
        if now == step:
            sys.stdout.flush()
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGKILL)
    return callback


if __name__ == "__main__":
    torch.set_num_threads(1)
    mode, rest = sys.argv[1], sys.argv[2:]
    if mode == "train":
        kill = [kill_at(int(os.environ[KILL_ENV]))] if KILL_ENV in os.environ else []
        raise SystemExit(main(rest, data=toy_source(), model_builder=tiny_model, step_callbacks=kill))
    if mode == "ddp":
        raise SystemExit(_ddp_worker(rest[0]))
    raise SystemExit(f"unknown mode {mode}")


def test_fork_continues_the_source_state_under_a_changed_config(tmp_path):
    """A fork of step 3 with the same config continues exactly as the source's own resume; with train.lr changed it
    goes on from the same step and state with the new lr. The source checkpoint is left as it was."""
    src = tmp_path / "src"
    train(toy_config(**{"train.max_iterations": 3}), src, data=toy_source(), model_builder=tiny_model)
    last = src / "checkpoints" / "last"
    before = {p.name: p.read_bytes() for p in last.iterdir()}
    train(toy_config(**{"train.max_iterations": 6}), src, resume=True, data=toy_source(), model_builder=tiny_model)
    src_rows = train_rows(src)[3:]
    # the source's step-3 state, kept aside before it moved on, is the fork's starting point
    (tmp_path / "snap").mkdir()
    for name, data in before.items():
        (tmp_path / "snap" / name).write_bytes(data)

    same = tmp_path / "same"
    cfg = toy_config(**{"train.max_iterations": 6})
    fork_run(tmp_path / "snap", same, cfg, tiny_model)
    train(cfg, same, resume=True, data=toy_source(), model_builder=tiny_model)
    assert [(r["step"], r["loss"], r["lr"]) for r in train_rows(same)] == \
        [(r["step"], r["loss"], r["lr"]) for r in src_rows]

    other = tmp_path / "other"
    cfg = toy_config(**{"train.max_iterations": 6, "train.lr": 5e-3})
    fork_run(tmp_path / "snap", other, cfg, tiny_model)
    assert ckpt.read_config(other / "checkpoints" / "last").train.lr == 5e-3
    assert ckpt.read_state(other / "checkpoints" / "last")["config"]["train"]["lr"] == 5e-3
    train(cfg, other, resume=True, data=toy_source(), model_builder=tiny_model)
    rows = train_rows(other)
    assert [r["step"] for r in rows] == [4, 5, 6] and rows[0]["lr"] == 5e-3
    assert rows[0]["loss"] == src_rows[0]["loss"]  # the first step's loss is computed before the new lr acts
    assert rows[1]["loss"] != src_rows[1]["loss"]
    assert {p.name: p.read_bytes() for p in (tmp_path / "snap").iterdir()} == before  # source untouched


def test_fork_errors_leave_nothing_behind(tmp_path, capsys):
    src = tmp_path / "src"
    train(toy_config(**{"train.max_iterations": 2}), src, data=toy_source(), model_builder=tiny_model)
    out = tmp_path / "fork"
    # an architecture change: the source weights do not fit -> refused before anything is written
    with pytest.raises(FsI2PError):
        fork_run(src, out, toy_config(**{"model.transformer.d_model": 8, "model.transformer.heads": 1}), tiny_model)
    assert not out.exists() or not any(out.rglob("*"))
    # weights only (an exported file) is not a training state
    ckpt.save_weights(tmp_path / "w.safetensors", tiny_model(toy_config().model), toy_config())
    (tmp_path / "wdir").mkdir()
    (tmp_path / "w.safetensors").rename(tmp_path / "wdir" / "model.safetensors")
    with pytest.raises(FsI2PError, match="init_checkpoint"):
        ckpt.fork_checkpoint(tmp_path / "wdir", out / "checkpoints" / "last", toy_config())
    # the CLI: a fork into a run folder that holds a run, and --fork with --resume, are one-line errors
    capsys.readouterr()
    for extra in (["--out", str(src)], ["--out", str(out), "--resume"]):
        assert main(["--fork", str(src), *extra, *base_overrides()]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and ("--fork" in err or "already holds" in err)


def test_weight_average_matches_its_reference_and_swaps_back():
    from fsi2p.engine.ema import WeightAverage, ema_reference

    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
    history = [{k: v.clone() for k, v in model.state_dict().items()}]
    avg = WeightAverage(model, 0.9)
    for _ in range(5):  # random "optimizer steps", BatchNorm statistics and its step counter included
        with torch.no_grad():
            for p in model.parameters():
                p.add_(torch.randn_like(p))
            model(torch.randn(8, 3))
        avg.update(model)
        history.append({k: v.clone() for k, v in model.state_dict().items()})
    want = ema_reference(history, 0.9)
    for k, v in want.items():
        torch.testing.assert_close(avg.state[k], v, rtol=1e-6, atol=1e-6)
    assert int(avg.state["1.num_batches_tracked"]) == 5  # integers are copied, not averaged
    live = {k: v.clone() for k, v in model.state_dict().items()}
    with avg.swapped_in(model):
        torch.testing.assert_close(model[0].weight.detach(), want["0.weight"])
    assert all(torch.equal(model.state_dict()[k], v) for k, v in live.items())
    with pytest.raises(ValueError):
        WeightAverage(model, 1.0)


def test_weight_average_copies_the_policys_reward_baseline():
    """DLAS's reward baseline is a running statistic of training: the average copies it (an average would start
    from the placeholder 0 and lag the live baseline), while the policy heads' weights are averaged."""
    from fsi2p.engine.ema import WeightAverage, copied_keys, ema_reference
    from fsi2p.models.policy import DLAS

    torch.manual_seed(0)
    policy = DLAS(8, num_levels=2, l_max=3, hidden=4)
    assert copied_keys(nn.ModuleDict({"policy": policy})) == {"policy.baseline"}
    avg = WeightAverage(policy, 0.9)
    history = [{k: v.clone() for k, v in policy.state_dict().items()}]
    for step in range(4):
        decision = policy(torch.randn(2, 32))
        policy.loss(torch.tensor(1.0 + step), decision.log_prob)  # moves the baseline
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(torch.randn_like(p))
        avg.update(policy)
        history.append({k: v.clone() for k, v in policy.state_dict().items()})
    assert float(policy.baseline) > 0.1
    torch.testing.assert_close(avg.state["baseline"], policy.baseline, rtol=0, atol=0)
    want = ema_reference(history, 0.9, copied_keys(policy))
    for k, v in want.items():
        torch.testing.assert_close(avg.state[k], v, rtol=1e-6, atol=1e-6)
    assert not torch.equal(avg.state["heads.0.1.weight"], policy.heads[0][1].weight)  # weights are averaged


def test_validation_of_live_and_average_in_one_pass_equals_two_separate_passes(tmp_path):
    """The trainer loads each validation batch once for both weight sets; with a loss that draws random numbers the
    values still equal a pass of each set alone (own RNG stream per set), so live values do not depend on the EMA."""
    from fsi2p.engine.trainer import Trainer

    t = Trainer(toy_config(**{"train.ema_decay": 0.5, "train.max_iterations": 3}), tmp_path / "run",
                data=toy_source(), model_builder=tiny_model)
    t.fit()
    both = t.validate(t.val_loader, t.ema)
    live = t.validate(t.val_loader)
    with t.ema.swapped_in(t.core):
        alone = t.validate(t.val_loader)
    assert live and both == {**live, **{f"ema_{k}": v for k, v in alone.items()}}
    assert both["ema_loss"] != both["loss"]
    # and the logged live values are those of the same run without an average
    plain = tmp_path / "plain"
    train(toy_config(**{"train.max_iterations": 3}), plain, data=toy_source(), model_builder=tiny_model)
    a, b = train_rows(tmp_path / "run", "val"), train_rows(plain, "val")
    assert a and [r["loss"] for r in a] == [r["loss"] for r in b]


def test_ema_is_checkpointed_resumed_exactly_validated_and_readable_as_weights(tmp_path):
    """train.ema_decay: ema.safetensors beside each checkpoint (a weights file with the config), the same average
    after a resume as without one, val rows with ema_* beside the live values, and fork keeps the average."""
    over = {"train.ema_decay": 0.5, "train.max_iterations": 6}
    whole = tmp_path / "whole"
    train(toy_config(**over), whole, data=toy_source(), model_builder=tiny_model)
    split = tmp_path / "split"
    train(toy_config(**{**over, "train.max_iterations": 3}), split, data=toy_source(), model_builder=tiny_model)
    train(toy_config(**over), split, resume=True, data=toy_source(), model_builder=tiny_model)
    a = ckpt.load_ema(whole / "checkpoints" / "last")
    b = ckpt.load_ema(split / "checkpoints" / "last")
    live, cfg = ckpt.load_weights(whole / "checkpoints" / "last")
    assert a is not None and a.keys() == b.keys() == live.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], live[k]) for k in a if a[k].is_floating_point())
    ema_file = whole / "checkpoints" / "last" / ckpt.EMA_FILE
    assert ckpt.find_weights(ema_file) == ema_file and ckpt.read_config(ema_file).train.ema_decay == 0.5
    assert ckpt.read_metadata(ema_file)["fsi2p.weights"] == "ema"
    val = train_rows(whole, "val")
    assert val and all(abs(r["ema_loss"] - r["loss"]) > 0 for r in val)
    # a fork rewrites the average's config like the model's, and keeps the average itself
    cfg2 = toy_config(**{**over, "train.lr": 5e-3})
    fork_run(whole, tmp_path / "fork", cfg2, tiny_model)
    f = tmp_path / "fork" / "checkpoints" / "last"
    assert ckpt.read_config(f / ckpt.EMA_FILE).train.lr == 5e-3
    assert all(torch.equal(ckpt.load_ema(f)[k], a[k]) for k in a)
    # no ema_decay: no average file; a bad decay is refused by the config
    plain = tmp_path / "plain"
    train(toy_config(**{"train.max_iterations": 2}), plain, data=toy_source(), model_builder=tiny_model)
    assert ckpt.load_ema(plain / "checkpoints" / "last") is None
    with pytest.raises(FsI2PError, match="ema_decay"):
        train(toy_config(**{"train.ema_decay": 1.5}), tmp_path / "bad", data=toy_source(), model_builder=tiny_model)

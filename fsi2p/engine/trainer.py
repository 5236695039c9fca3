"""Trainer: Adam with a per-epoch or per-step decaying lr, epochs or iterations, validation, gradient accumulation,
DDP, exact resume.

``fsi2p train`` (:mod:`fsi2p.cli.train`) builds the config and calls :func:`train`. Data come from a
:class:`fsi2p.engine.sources.DataSource`; seeding is :mod:`fsi2p.engine.seeding`; the lr of a step is
:func:`fsi2p.engine.schedule.learning_rate`; ``--resume`` / ``--fork`` are :mod:`fsi2p.engine.resume`.

Model interface (what the trainer assumes; ``fsi2p.models.model.build_model`` provides it)::

    model = build_model(cfg.model)            # an nn.Module, built on CPU, moved to the device by the trainer
    outputs = model(batch)                    # batch: fsi2p.records.Batch already on the model's device
    losses = model.compute_loss(batch, outputs)
    # -> dict[str, Tensor]: 0-dim tensors; "loss" (required) is what is minimised, every other key is logged.
    #    The same keys on every call. compute_loss must not use parameters that forward did not use (DDP hooks
    #    fire in forward); randomness must come from the global torch RNG (checkpointed for exact resume).
    model.eval(); with torch.no_grad(): the same two calls give the validation losses.

Determinism (:mod:`fsi2p.engine.seeding`): every sample is a function of (seed, epoch, index), the sampler order of
(seed, epoch), and model-side randomness uses the global RNGs, which checkpoints store per rank. Result: on CPU a
resumed run (even mid-epoch) logs the same per-step losses, bit for bit, as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn
from torch.utils.data import DataLoader

from fsi2p.config import Config
from fsi2p.engine.base_trainer import BaseTrainer, Position, to_device
from fsi2p.engine.distributed import broadcast_ints, cleanup, init_distributed, no_sync, reduce_sums, wrap_model
from fsi2p.engine.ema import WeightAverage
from fsi2p.engine.precision import autocast, fp32
from fsi2p.engine.schedule import learning_rate
from fsi2p.engine.seeding import RngStream, derive_seed, seeded
from fsi2p.engine.sources import DataSource, ResumableSampler, SeededDataset, ShardSampler
from fsi2p.errors import FsI2PError

# --------------------------------------------------------------------------------------------------------------------
# Seeding


# --------------------------------------------------------------------------------------------------------------------
# Data and model factories


# --------------------------------------------------------------------------------------------------------------------
# Trainer


@dataclass
class TrainResult:
    model: nn.Module  # unwrapped, on the training device
    step: int
    epoch: int  # completed epochs
    run_dir: Path
    last_val: dict[str, float] = field(default_factory=dict)


def _scalar(value: Any, key: str) -> float:
    if torch.is_tensor(value):
        if value.numel() != 1:
            raise FsI2PError(f"compute_loss returned {key!r} with shape {tuple(value.shape)}; expected a scalar")
        return float(value.detach().item())
    return float(value)


class _Progress:
    """tqdm bar on rank 0 when stderr is a terminal; otherwise nothing."""

    def __init__(self, enabled: bool, total: int, desc: str, initial: int = 0) -> None:
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True, leave=False)

    def update(self, loss: float | None = None) -> None:
        if self.bar is not None:
            self.bar.update(1)
            if loss is not None:
                self.bar.set_postfix(loss=f"{loss:.4f}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


@dataclass
class _Window:
    """Per-step logged values between two metrics.csv rows."""

    values: dict[str, list[float]] = field(default_factory=dict)
    start: float = field(default_factory=time.perf_counter)
    steps: int = 0

    def add(self, step_values: dict[str, float]) -> None:
        for k, v in step_values.items():
            self.values.setdefault(k, []).append(v)
        self.steps += 1


class Trainer(BaseTrainer):
    """One training run in ``run_dir``: the loop ``fit`` -> ``train_epoch`` -> ``train_step`` / ``optimizer_step``,
    validation and logging. Use :func:`train` or ``fsi2p train``; set-up and checkpoints: :class:`BaseTrainer`."""

    # ---- validation
    def validate(self, loader: DataLoader | None, average: WeightAverage | None = None) -> dict[str, float]:
        """Mean validation losses of the live weights and, given ``average``, of the average as ``ema_*``.

        Each batch is loaded once and run by both weight sets; each set draws from its own RNG stream, seeded alike,
        so the values equal two separate passes (the live ones those of a run without the average)."""
        if loader is None:
            return {}
        core = self.core
        was_training = core.training
        core.eval()
        sets: list[tuple[str, WeightAverage | None]] = [("", None)] + ([("ema_", average)] if average else [])
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        with torch.no_grad(), seeded(derive_seed(self.cfg.train.seed, 2), self.device):
            batches = iter(loader)  # first: the loader draws its base seed here, as in a pass of one set alone
            streams = {prefix: RngStream(self.device) for prefix, _ in sets}
            for batch in batches:
                batch = self._features(to_device(batch, self.device))
                for prefix, weights in sets:
                    swap = weights.swapped_in(core) if weights is not None else contextlib.nullcontext()
                    with streams[prefix].active(), swap:
                        with autocast(self.cfg.train.amp, self.device):
                            outputs = core(batch)
                        losses = core.compute_loss(batch, fp32(outputs))
                    for k, v in losses.items():
                        x = _scalar(v, k)
                        if math.isfinite(x):
                            sums[prefix + k] = sums.get(prefix + k, 0.0) + x
                            counts[prefix + k] = counts.get(prefix + k, 0) + 1
        core.train(was_training)
        return reduce_sums(sums, counts, self.dist)


    # ---- the loop: fit -> train_epoch -> train_step / optimizer_step
    def fit(self) -> TrainResult:
        model, train_ds, val_ds, pos = self._setup()
        cfg, tc = self.cfg, self.cfg.train
        self.ddp = wrap_model(model, self.dist, tc.find_unused_parameters)
        self.logger = self._start_run_dir(pos.step if self.resumed else None)
        self.train_collate = self.data.collate(cfg, cfg.data.train_split)  # after calibration: it needs the limits
        val_collate = self.data.collate(cfg, cfg.data.val_split) if val_ds is not None else None
        if tc.feature_cache:  # the datasets yield stored batches (or full ones to encode and store)
            self.train_collate = self._use_feature_cache(train_ds, self.train_collate, tc.cache_draws)
            if val_ds is not None:
                val_collate = self._use_feature_cache(val_ds, val_collate, 1)
        self.sampler = ResumableSampler(train_ds, self.dist.world_size, self.dist.rank, seed=tc.seed, shuffle=True)
        self.val_loader = None
        if val_ds is not None:
            self.val_loader = self._loader(val_ds, ShardSampler(len(val_ds), self.dist.world_size, self.dist.rank),
                                           val_collate, derive_seed(tc.seed, 3))
        self.info(f"{len(train_ds)} train / {0 if val_ds is None else len(val_ds)} val pairs, "
                  f"{self.dist.world_size} process(es) on {self.device}, effective batch "
                  f"{self.dist.world_size * tc.grad_accumulation}, stop at "
                  + (f"{tc.max_iterations} steps" if tc.max_iterations is not None else f"{tc.epochs} epochs"))
        self.window = _Window()
        self._clock_start, self._time_up = _now(), False
        self._last_save = self._clock_start
        done = self._finished(pos)
        model.train()
        while not done:
            done = self.train_epoch(train_ds, pos)
        if self.window.steps:
            self._log_window(pos.step, max(pos.epoch - 1, 0))
        self.logger.plot()
        self.logger.close()
        self.info(f"finished at step {pos.step}; checkpoints in {self.run_dir / 'checkpoints'}")
        return TrainResult(model=model, step=pos.step, epoch=pos.epoch, run_dir=self.run_dir, last_val=self.last_val)

    def _finished(self, pos: Position) -> bool:
        """The stopping rule: ``max_iterations`` optimizer steps when set, else ``epochs`` complete epochs; and
        ``max_minutes`` of this invocation, as latched by ``_check_clock`` after the last optimizer step."""
        tc = self.cfg.train
        if self._time_up:
            return True
        if tc.max_iterations is not None:
            return pos.step >= tc.max_iterations
        return pos.epoch >= tc.epochs

    def _check_clock(self, step: int, now: float) -> None:
        """Latch ``train.max_minutes`` once per optimizer step (``now`` = the step's clock reading); rank 0's clock
        decides, so DDP ranks stop together."""
        budget = self.cfg.train.max_minutes
        if budget is None or self._time_up:
            return
        up = int(now - self._clock_start >= 60.0 * budget)
        self._time_up = bool(broadcast_ints([up] if self.dist.is_main else None, 1, self.dist)[0])
        if self._time_up:
            self.info(f"train.max_minutes={budget:g} reached at step {step}: saving checkpoints/last")

    def _save_due(self, pos: Position, now: float) -> bool:
        """A periodic save now: every ``checkpoint_every`` steps or ``checkpoint_minutes`` since the last save
        (rank 0's clock decides, so DDP ranks save together)."""
        tc = self.cfg.train
        if tc.checkpoint_every is not None and pos.step % tc.checkpoint_every == 0:
            return True
        if tc.checkpoint_minutes is None:
            return False
        due = int(now - self._last_save >= 60.0 * tc.checkpoint_minutes)
        return bool(broadcast_ints([due] if self.dist.is_main else None, 1, self.dist)[0])

    def train_epoch(self, train_ds: SeededDataset, pos: Position) -> bool:
        """Train from ``pos`` to the end of its epoch, or to ``max_iterations`` mid-epoch; returns True when done."""
        tc = self.cfg.train
        self.sampler.set_epoch(pos.epoch)
        self.sampler.start = pos.batch
        train_ds.set_epoch(pos.epoch)
        n_total = self.sampler.full_length
        loader = self._loader(train_ds, self.sampler, self.train_collate, derive_seed(tc.seed, pos.epoch, 4))
        bar = _Progress(self.dist.is_main, n_total, f"epoch {pos.epoch + 1}", initial=pos.batch)
        group: dict[str, float] = {}
        stopped = False
        for batch in loader:
            group_start = (pos.batch // tc.grad_accumulation) * tc.grad_accumulation
            group_size = min(tc.grad_accumulation, n_total - group_start)
            last_in_group = pos.batch + 1 == group_start + group_size
            loss = self.train_step(batch, group, group_size, sync=last_in_group, pos=pos)
            pos.batch += 1
            bar.update(loss)
            if not last_in_group:
                continue
            self.optimizer_step(pos)
            self.window.add(group)
            group = {}
            now = _now()  # one clock reading per step (max_minutes and the timed saves)
            self._check_clock(pos.step, now)
            if pos.step % tc.log_every == 0:
                self._log_window(pos.step, pos.epoch)
            if pos.batch == n_total:
                break  # epoch end: handled below
            if self._finished(pos):
                stopped = True
                break
            if self._save_due(pos, now):
                self._save(self._names(pos), self._progress(pos))
                self._last_save = now
            self._after_step(pos.step)
        bar.close()
        done = self._finished(pos)
        if self.window.steps and (done or stopped):
            self._log_window(pos.step, pos.epoch)
        if stopped:  # at max_iterations, mid-epoch
            self.last_val = self._validate_and_log(pos.step, pos.epoch)
            self._save(self._names(pos, final=True), self._progress(pos))
            self.logger.plot()
            self._after_step(pos.step)
            return True
        return self._end_epoch(pos)

    def train_step(self, batch: Any, group: dict[str, float], group_size: int, *, sync: bool,
                   pos: Position) -> float:
        """Forward, losses and backward of one micro-batch (gradients averaged over its accumulation group)."""
        batch = self._features(to_device(batch, self.device))
        with no_sync(self.ddp, skip=not sync):
            with autocast(self.cfg.train.amp, self.device):
                outputs = self.ddp(batch)
            losses = self.core.compute_loss(batch, fp32(outputs))
            if "loss" not in losses:
                raise FsI2PError("compute_loss must return a dict with a 'loss' entry")
            loss = losses["loss"]
            if not torch.isfinite(loss.detach()).all():
                raise FsI2PError(f"non-finite loss at step {pos.step + 1} (epoch {pos.epoch + 1}, batch {pos.batch}); "
                                 f"values: { {k: _scalar(v, k) for k, v in losses.items()} }")
            (loss / group_size).backward()
        for k, v in losses.items():
            group[k] = group.get(k, 0.0) + _scalar(v, k) / group_size
        return _scalar(loss, "loss")

    def optimizer_step(self, pos: Position) -> None:
        tc = self.cfg.train
        if tc.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.core.parameters(), tc.grad_clip_norm)
        lr = learning_rate(tc, pos.step, pos.epoch)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            self.ema.update(self.core)
        pos.step += 1

    def _end_epoch(self, pos: Position) -> bool:
        """Validation, epoch checkpoint and curves after a complete epoch; returns True when training is done."""
        tc = self.cfg.train
        pos.epoch += 1
        pos.batch = 0
        done = self._finished(pos)
        if pos.epoch % tc.val_every == 0 or done:
            self.last_val = self._validate_and_log(pos.step, pos.epoch - 1)
        names = self._names(pos, final=done) + ([f"epoch-{pos.epoch}"] if tc.keep_epoch_checkpoints else [])
        self._save(names, self._progress(pos))
        self.logger.plot()
        self._after_step(pos.step)
        return done

    def _after_step(self, step: int) -> None:
        for callback in self.step_callbacks:
            callback(step)

    def _log_window(self, step: int, epoch: int) -> None:
        w = self.window
        sums = {k: float(sum(v)) for k, v in w.values.items()}
        counts = {k: len(v) for k, v in w.values.items()}
        means = reduce_sums(sums, counts, self.dist)
        self.logger.log("train", step, epoch + 1, means, lr=self._base_lr(),
                        sec_per_iter=(time.perf_counter() - w.start) / max(w.steps, 1))
        self.window = _Window()

    def _base_lr(self) -> float:
        """The lr of the last step (what metrics.csv logs)."""
        group = self.optimizer.param_groups[0]
        return float(group["lr"])

    def _validate_and_log(self, step: int, epoch: int) -> dict[str, float]:
        if self.val_loader is None:
            return {}
        t0 = time.perf_counter()
        values = self.validate(self.val_loader, self.ema)  # the average on the same pairs as ema_*
        self.logger.log("val", step, epoch + 1, values, lr=self._base_lr())
        shown = ", ".join(f"{k} {v:.4f}" for k, v in values.items())
        self.info(f"validation after epoch {epoch + 1} / step {step}: {shown} ({time.perf_counter() - t0:.1f} s)")
        return values


_now = time.monotonic  # the clock of train.max_minutes (tests replace it)


def train(cfg: Config, run_dir: str | os.PathLike, *, resume: bool = False, data: DataSource | None = None,
          model_builder: Callable[[Any], nn.Module] | None = None,
          step_callbacks: list[Callable[[int], None]] | None = None) -> TrainResult:
    """Train ``cfg`` into ``run_dir`` (single process, or one rank under torchrun). See the module docstring."""
    info = init_distributed(cfg.train.device)
    try:
        return Trainer(cfg, run_dir, resume=resume, data=data, model_builder=model_builder, dist_info=info,
                       step_callbacks=step_callbacks).fit()
    finally:
        cleanup(info)


# --------------------------------------------------------------------------------------------------------------------
# CLI

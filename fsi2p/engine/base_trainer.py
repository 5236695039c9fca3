"""What every training run sets up before its loop, and how it saves and restores itself: the run folder, config,
seeds, datasets and loaders, neighbour limits, model, optimizer, weight average, feature cache, checkpoints.
:class:`fsi2p.engine.trainer.Trainer` adds the loop (the manner of GeoTransformer's engine: a base trainer with
the set-up and checkpoints, a trainer with ``train_step`` / ``validate``)."""

from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import torch
from torch import nn
from torch.utils.data import DataLoader, Subset

from fsi2p.config import Config, save_config
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.distributed import DistInfo, barrier, broadcast_ints, init_distributed
from fsi2p.engine.ema import WeightAverage
from fsi2p.engine.logging import MetricsLogger
from fsi2p.engine.resume import RESUME_MAY_CHANGE, merge_resumed_config
from fsi2p.engine.schedule import trainable_parameters
from fsi2p.engine.seeding import derive_seed, isolated_rng, seed_everything, worker_init_fn
from fsi2p.engine.sources import DataSource, SeededDataset, Then, default_data_source, default_model_builder
from fsi2p.errors import FsI2PError


def to_device(batch: Any, device: torch.device) -> Any:
    return batch.to(device) if hasattr(batch, "to") else batch


@dataclass
class Position:
    """Where training is: optimizer steps done, epoch (0-based), next batch of that epoch."""

    step: int = 0
    epoch: int = 0
    batch: int = 0


class BaseTrainer:
    """Set-up, data loaders and checkpoints of one training run in ``run_dir`` (see the module docstring).

    ``step_callbacks`` are called with the step number after every checkpoint point (tests kill the process there).
    """

    def __init__(self, cfg: Config, run_dir: str | os.PathLike, *, resume: bool = False,
                 data: DataSource | None = None, model_builder: Callable[[Any], nn.Module] | None = None,
                 dist_info: DistInfo | None = None, step_callbacks: list[Callable[[int], None]] | None = None) -> None:
        self.cfg = cfg
        self.step_callbacks = list(step_callbacks or [])
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.data = data or default_data_source()
        self.model_builder = model_builder or default_model_builder
        self.dist = dist_info or init_distributed(cfg.train.device)
        self.device = self.dist.device
        self.log_info = self.dist.is_main

    # ---- messages
    def info(self, message: str) -> None:
        if self.log_info:
            from tqdm import tqdm

            tqdm.write(f"[fsi2p train] {message}", file=sys.stderr)

    # ---- set-up
    def _check_run_dir(self) -> Path | None:
        last = ckpt.find_last_checkpoint(self.run_dir)
        if last is not None and not self.resume:
            raise FsI2PError(f"{self.run_dir}: already holds a run (checkpoints/last); pass --resume to continue it "
                             f"or choose another --out")
        if self.resume and last is None:
            self.info(f"{self.run_dir}: no checkpoint to resume from; starting a new run")
        return last if self.resume else None

    def _datasets(self) -> tuple[SeededDataset, SeededDataset | None]:
        cfg = self.cfg
        train_ds = self.data.dataset(cfg, cfg.data.train_split)
        if train_ds is None or len(train_ds) == 0:  # type: ignore[arg-type]
            raise FsI2PError(f"the {cfg.data.train_split!r} split is empty")
        val_ds = self.data.dataset(cfg, cfg.data.val_split) if cfg.data.val_split else None
        if val_ds is not None and cfg.train.max_val_pairs is not None:
            val_ds = Subset(val_ds, range(min(len(val_ds), cfg.train.max_val_pairs)))  # type: ignore[arg-type]
        if val_ds is not None and len(val_ds) == 0:  # type: ignore[arg-type]
            val_ds = None
        return (SeededDataset(train_ds, cfg.train.seed),
                None if val_ds is None else SeededDataset(val_ds, derive_seed(cfg.train.seed, 1)))

    def _calibrate(self, train_ds: SeededDataset) -> None:
        d = self.cfg.data
        if d.neighbor_limits is not None:
            return
        inherited = self._init_neighbor_limits()
        if inherited is not None:  # the weights keep the neighbourhood sizes they were trained with
            d.neighbor_limits = inherited
            self.info(f"neighbour limits {inherited} from {self.cfg.train.init_checkpoint} (the weights were "
                      f"trained with them; train.init_neighbor_limits=false calibrates on this data instead)")
            return
        if self.data.calibrate is None:
            raise FsI2PError("data.neighbor_limits is not set and this data source cannot calibrate them")
        limits = None
        if self.dist.is_main:
            t0 = time.perf_counter()
            with isolated_rng(derive_seed(self.cfg.train.seed, 0xCA11)):
                limits = [int(k) for k in self.data.calibrate(self.cfg, train_ds)]
            if len(limits) != d.num_stages:
                raise FsI2PError(f"neighbour calibration returned {limits}, expected {d.num_stages} limits")
            self.info(f"calibrated neighbour limits {limits} in {time.perf_counter() - t0:.1f} s "
                      f"(stored in the config)")
        d.neighbor_limits = broadcast_ints(limits, d.num_stages, self.dist)

    def _init_neighbor_limits(self) -> list[int] | None:
        """``train.init_checkpoint``'s stored neighbour limits, when the run should take them (else None)."""
        tc = self.cfg.train
        if not (tc.init_checkpoint and tc.init_neighbor_limits):
            return None
        limits = ckpt.read_config(ckpt.find_weights(tc.init_checkpoint)).data.neighbor_limits
        if limits is None or len(limits) != self.cfg.data.num_stages:
            return None
        return [int(k) for k in limits]

    def _loader(self, dataset: SeededDataset, sampler: torch.utils.data.Sampler, collate: Callable,
                seed: int) -> DataLoader:
        precompute = getattr(self.core, "precompute", None)
        if self.cfg.train.precompute_geometry and callable(precompute):
            collate = Then(collate, precompute)
        g = torch.Generator()
        g.manual_seed(seed)
        workers = self.cfg.data.num_workers
        return DataLoader(dataset, batch_size=1, sampler=sampler, collate_fn=collate, num_workers=workers,
                          worker_init_fn=worker_init_fn,
                          generator=g, persistent_workers=False,
                          prefetch_factor=2 if workers > 0 else None)

    # ---- checkpoints
    def _save(self, names: list[str], progress: dict[str, Any]) -> None:
        """Write one checkpoint and publish it under each of ``names`` (e.g. ["last", "epoch-3"])."""
        root = self.run_dir / "checkpoints"
        tmp = root / f".tmp-step{progress['step']}"
        barrier(self.dist)
        if self.dist.is_main:
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
        barrier(self.dist)
        ckpt.write_rng_file(tmp, self.dist.rank, self.device)
        barrier(self.dist)
        if self.dist.is_main:
            ckpt.write_checkpoint_files(tmp, model=self.core, cfg=self.cfg, optimizer=self.optimizer,
                                        scheduler=None, progress=progress,
                                        ema=None if self.ema is None else self.ema.state)
            for name in names[1:]:
                extra = root / f".tmp-{name}"
                if extra.exists():
                    shutil.rmtree(extra)
                ckpt.copy_directory(tmp, extra)
                ckpt.commit_directory(extra, root / name)
            ckpt.commit_directory(tmp, root / names[0])
        barrier(self.dist)

    def _names(self, pos: Position, final: bool = False) -> list[str]:
        """Folders a save publishes: ``last``, and ``step-N`` for a periodic (``train.checkpoint_every``) or the
        final save with ``train.keep_step_checkpoints`` (hard links to the same files: snapshots cost no disk)."""
        tc = self.cfg.train
        periodic = tc.checkpoint_every is not None and pos.step % tc.checkpoint_every == 0
        keep = tc.keep_step_checkpoints and (final or periodic)
        return ["last"] + ([f"step-{pos.step}"] if keep else [])

    def _progress(self, pos: Position) -> dict[str, Any]:
        return {"step": pos.step, "epoch": pos.epoch, "batch_in_epoch": pos.batch,
                "world_size": self.dist.world_size, "last_val": self.last_val, "time": time.time()}

    def _initialise(self, model: nn.Module, source: str) -> None:
        """Fine-tuning: the model's weights from ``source`` (the optimizer starts fresh). Same architecture, or with
        ``train.init_strict`` false a larger one: the tensors ``source`` lacks keep their initialisation."""
        weights = ckpt.find_weights(source)
        state, _ = ckpt.load_weights(weights, device="cpu")
        new = ckpt.load_model_state(model, state, str(weights), allow_missing=not self.cfg.train.init_strict)
        self.info(f"initialised the model from {weights}" + (f"; {len(new)} tensors it lacks keep their "
                                                             f"initialisation ({ckpt.module_counts(new)})" if new else ""))

    # ---- set-up of the run
    def _setup(self) -> tuple[nn.Module, SeededDataset, SeededDataset | None, Position]:
        """Config (the run's own on resume), seeds, datasets, neighbour limits, model, optimizer, restored state."""
        last = self._check_run_dir()
        if last is not None:
            # the run's own config (neighbour limits included) wins; the caller's cfg only changes train.* keys
            self.cfg, ignored = merge_resumed_config(ckpt.read_config(last), self.cfg)
            if ignored:
                self.info(f"resume keeps the run's own values of {', '.join(ignored)} (only "
                          f"{', '.join(RESUME_MAY_CHANGE)} may change)")
        tc = self.cfg.train
        if self.device.type == "cuda":
            torch.backends.cudnn.deterministic = tc.deterministic
            torch.backends.cudnn.benchmark = not tc.deterministic
        seed_everything(tc.seed)
        train_ds, val_ds = self._datasets()
        self._calibrate(train_ds)

        seed_everything(tc.seed)  # model init does not depend on what calibration consumed
        model = self.model_builder(self.cfg.model).to(self.device)
        if not hasattr(model, "compute_loss"):
            raise FsI2PError(f"{type(model).__name__} has no compute_loss(batch, outputs)")
        self.core = model
        self.cache = None  # train.feature_cache, opened in fit
        if last is None and tc.init_checkpoint:
            self._initialise(model, tc.init_checkpoint)
        if tc.freeze:
            if not hasattr(model, "freeze"):
                raise FsI2PError(f"train.freeze: {type(model).__name__} has no freeze(names)")
            model.freeze(tc.freeze)
        self.optimizer = torch.optim.Adam(trainable_parameters(model), lr=tc.lr,
                                          weight_decay=tc.weight_decay)
        self.last_val: dict[str, float] = {}
        self.resumed = last is not None  # the lr needs no scheduler state: it is learning_rate(step, epoch)
        self.ema: WeightAverage | None = None
        if last is None:
            self._start_ema(model, None)
            seed_everything(derive_seed(tc.seed, self.dist.rank))  # training RNG stream of this rank
            return model, train_ds, val_ds, Position()
        pos = self._restore(last, model)
        self._start_ema(model, last)
        return model, train_ds, val_ds, pos

    def _start_ema(self, model: nn.Module, last: Path | None) -> None:
        """The weight average (train.ema_decay): the checkpoint's own, else started at the current weights."""
        decay = self.cfg.train.ema_decay
        if decay is None:
            return
        state = None if last is None else ckpt.load_ema(last, device=self.device)
        if last is not None and state is None:
            self.info(f"{last} has no weight average: it starts at the resumed weights")
        self.ema = WeightAverage(model, float(decay), state)

    def _restore(self, last: Path, model: nn.Module) -> Position:
        state = ckpt.load_checkpoint(last, model, optimizer=self.optimizer, rank=self.dist.rank, device=self.device)
        prog = state["progress"]
        pos = Position(int(prog["step"]), int(prog["epoch"]), int(prog["batch_in_epoch"]))
        self.last_val = dict(prog.get("last_val") or {})
        if not state["rng_restored"]:
            self.info(f"no RNG state for rank {self.dist.rank} in {last}: resumed run is not bit-exact")
            seed_everything(derive_seed(self.cfg.train.seed, pos.step, self.dist.rank))
        if int(prog.get("world_size", 1)) != self.dist.world_size:
            self.info(f"world size changed {prog.get('world_size')} -> {self.dist.world_size}: the position in "
                      f"the epoch is approximate")
        self.info(f"resumed from {last} at step {pos.step} (epoch {pos.epoch + 1}, batch {pos.batch})")
        return pos

    def _start_run_dir(self, resumed_at: int | None) -> MetricsLogger:
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            save_config(self.cfg, self.run_dir / "config.yaml")
            for stale in (self.run_dir / "checkpoints").glob(".tmp-*"):  # from a save that was killed
                shutil.rmtree(stale, ignore_errors=True)
        return MetricsLogger(self.run_dir, enabled=self.dist.is_main, keep_until_step=resumed_at)

    def _use_feature_cache(self, dataset: SeededDataset, collate: Callable, draws: int) -> Callable:
        """Put a :class:`~fsi2p.engine.feature_cache.CachedPairs` inside ``dataset``; returns the loader's collate."""
        from fsi2p.engine import feature_cache as fc

        if self.cache is None:
            self.cache = fc.FeatureCache(self.cfg.train.feature_cache, self.core, fc.collate_settings(collate))
            self.info(f"feature cache {self.cache.dir}")
        dataset.dataset = fc.CachedPairs(dataset.dataset, collate, self.cache, draws)
        return fc.first_item

    def _features(self, batch: Any) -> Any:
        """With a feature cache: a missed entry is encoded by the frozen backbones and stored."""
        if self.cache is None:
            return batch
        from fsi2p.engine.feature_cache import fill_features

        return fill_features(self.core, batch)

"""Trainer: Adam with a per-epoch or per-step decaying lr, epochs or iterations, validation, gradient accumulation, DDP, exact resume.

``fsi2p train --config CFG --data DIR --out RUN [key=value ...] [--resume] [--max-iterations N]``
(or ``torchrun --nproc_per_node N -m fsi2p.train ...`` for DDP).

Model interface (what the trainer assumes; ``fsi2p.models.model.build_model`` provides it)::

    model = build_model(cfg.model)            # an nn.Module, built on CPU, moved to the device by the trainer
    outputs = model(batch)                    # batch: fsi2p.records.Batch already on the model's device
    losses = model.compute_loss(batch, outputs)
    # -> dict[str, Tensor]: 0-dim tensors; "loss" (required) is what is minimised, every other key is logged.
    #    The same keys on every call. compute_loss must not use parameters that forward did not use (DDP hooks
    #    fire in forward); randomness must come from the global torch RNG (checkpointed for exact resume).
    model.eval(); with torch.no_grad(): the same two calls give the validation losses.

Data interface (:class:`DataSource`; tests swap it for an in-memory one)::

    dataset = source.dataset(cfg, split)      # a torch Dataset (or None: no such split); split = cfg.data.*_split
    collate_fn = source.collate(cfg, split)   # list of dataset items (batch size 1) -> Batch; built AFTER the
                                              # neighbour limits are known
    limits = source.calibrate(cfg, dataset)   # per-stage neighbour limits, used when cfg.data.neighbor_limits is None

Determinism: every sample is a pure function of (seed, epoch, index): the trainer seeds python/numpy/torch-CPU
RNGs per sample around ``dataset[index]`` (and restores the previous state), so augmentation does not depend on the
number of workers, on DDP sharding or on where a run was resumed. The sampler order is a function of (seed, epoch).
Model-side randomness uses the global RNGs, which checkpoints store per rank. Result: on CPU a resumed run (even
mid-epoch) logs the same per-step losses, bit for bit, as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import os
import random
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Subset

from fsi2p.config import Config, apply_overrides, load_config, save_config
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.distributed import (DistInfo, barrier, broadcast_ints, cleanup, init_distributed, no_sync,
                                      reduce_sums, wrap_model)
from fsi2p.engine.ema import WeightAverage
from fsi2p.engine.logging import MetricsLogger
from fsi2p.errors import FsI2PError

# --------------------------------------------------------------------------------------------------------------------
# Seeding


def derive_seed(*parts: int) -> int:
    """A 32-bit seed from integers (numpy SeedSequence: well mixed, platform independent)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0])


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (CPU and every CUDA device)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@contextlib.contextmanager
def isolated_rng(seed: int) -> Iterator[None]:
    """Run the block with python/numpy/torch-CPU RNGs seeded from ``seed``; restore the previous states after."""
    saved = _rng_states(None)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.default_generator.manual_seed(seed)  # CPU only: CUDA RNG state is left alone
    try:
        yield
    finally:
        _set_rng_states(saved, None)


def _rng_states(cuda_index: int | None) -> tuple:
    """The python / numpy / torch-CPU RNG states, and CUDA device ``cuda_index``'s (None: no CUDA)."""
    cuda = torch.cuda.get_rng_state(cuda_index) if cuda_index is not None else None
    return random.getstate(), np.random.get_state(), torch.get_rng_state(), cuda


def _set_rng_states(states: tuple, cuda_index: int | None) -> None:
    """Restore what :func:`_rng_states` returned for the same ``cuda_index``."""
    random.setstate(states[0])
    np.random.set_state(states[1])
    torch.set_rng_state(states[2])
    if cuda_index is not None:
        torch.cuda.set_rng_state(states[3], cuda_index)


@contextlib.contextmanager
def seeded(seed: int, device: torch.device) -> Iterator[None]:
    """:func:`isolated_rng` plus the CUDA RNG of ``device``: one pair's evaluation or registration is a function of
    its seed (a sampling model such as DLAS stays deterministic per pair, whatever ran before)."""
    cuda = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=cuda), isolated_rng(seed):
        if cuda:
            torch.cuda.manual_seed(seed)
        yield


class _RngStream:
    """A saved set of the python / numpy / torch-CPU (and ``device``'s CUDA) RNG states, started at the current ones.

    ``active()`` runs a block on this stream and keeps where it got to, so two computations can be interleaved batch
    by batch and each still sees the random numbers it would have seen alone."""

    def __init__(self, device: torch.device) -> None:
        self.cuda_index = (device.index or 0) if device.type == "cuda" else None
        self.state = _rng_states(self.cuda_index)

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        outside = _rng_states(self.cuda_index)
        _set_rng_states(self.state, self.cuda_index)
        try:
            yield
        finally:
            self.state = _rng_states(self.cuda_index)
            _set_rng_states(outside, self.cuda_index)


def worker_init_fn(worker_id: int, nice: int = 0) -> None:
    """DataLoader workers: numpy/python RNGs from torch's per-worker seed (as the reference does); ``nice`` is
    added to the worker's niceness (``data.worker_nice``)."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)
    if nice > 0 and hasattr(os, "nice"):
        os.nice(nice)


class SeededDataset(Dataset):
    """Wraps a dataset so item ``i`` of epoch ``e`` is computed under RNGs seeded by (seed, e, i)."""

    def __init__(self, dataset: Dataset, seed: int) -> None:
        self.dataset = dataset
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> Any:
        with isolated_rng(derive_seed(self.seed, self.epoch, index)):
            return self.dataset[index]


class ResumableSampler(DistributedSampler):
    """``DistributedSampler`` (order = f(seed, epoch), padded to equal shards) that can skip its first ``start`` items.

    Also used for one process (num_replicas=1), so a single-GPU run and a DDP run draw the same permutation.
    """

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int, seed: int, shuffle: bool = True) -> None:
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed, drop_last=False)
        self.start = 0

    def __iter__(self) -> Iterator[int]:
        indices = list(super().__iter__())
        return iter(indices[self.start:])

    def __len__(self) -> int:
        return self.num_samples - self.start

    @property
    def full_length(self) -> int:
        return self.num_samples


class ShardSampler(torch.utils.data.Sampler):
    """Validation: rank r takes items r, r + W, ... in order (no padding, so no sample counts twice)."""

    def __init__(self, length: int, num_replicas: int, rank: int) -> None:
        self.indices = list(range(rank, length, num_replicas))

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices)

    def __len__(self) -> int:
        return len(self.indices)


# --------------------------------------------------------------------------------------------------------------------
# Data and model factories


@dataclass
class DataSource:
    """How the trainer gets data; see the module docstring. ``calibrate=None`` requires fixed neighbour limits."""

    dataset: Callable[[Config, str], Dataset | None]
    collate: Callable[[Config, str], Callable[[list], Any]]
    calibrate: Callable[[Config, Dataset], list[int]] | None = None


def _default_dataset(cfg: Config, split: str) -> Dataset | None:
    """``fsi2p.data.dataset.PairDataset`` of ``split``; the train split is augmented and subsampled to
    ``data.train_max_points``, the others use ``data.test_max_points`` (as the reference validates)."""
    from fsi2p.data.dataset import PairDataset

    d = cfg.data
    if not d.root:
        raise FsI2PError("no dataset given: pass --data DIR (or set data.root)")
    is_train = split == d.train_split
    return PairDataset(d.root, split, image_size=d.image_size,
                       max_points=d.train_max_points if is_train else d.test_max_points,
                       augment=d.augment and is_train, overlap_threshold=d.overlap_threshold,
                       depth_scale=d.depth_scale, seed=cfg.train.seed, r2d=d.gt_radius_2d, r3d=d.gt_radius_3d,
                       depth_limit=d.depth_limit, pixel_reference_width=d.pixel_reference_width,
                       zoom=d.zoom_augment, color=d.color_augment, aspect=d.aspect_augment)


def _default_collate(cfg: Config, split: str) -> Callable[[list], Any]:
    from fsi2p.data.collate import CollateConfig, Collator

    d = cfg.data
    return Collator(CollateConfig(grayscale=d.grayscale, num_stages=d.num_stages, voxel_size=d.voxel_size,
                                  radius_factor=d.radius_factor, pixel_reference_width=d.pixel_reference_width,
                                  neighbor_limits=None if d.neighbor_limits is None else list(d.neighbor_limits)))


def _item_cloud(item: Any) -> np.ndarray:
    cloud = getattr(item, "cloud", None)
    if cloud is None and isinstance(item, dict):
        cloud = item.get("cloud", item.get("points"))
    if cloud is None:
        raise FsI2PError(f"cannot calibrate neighbour limits: dataset items ({type(item).__name__}) have no cloud")
    return np.asarray(cloud)


def _default_calibrate(cfg: Config, dataset: Dataset) -> list[int]:
    from fsi2p.data.collate import calibrate_neighbor_limits

    d = cfg.data
    n = len(dataset)  # type: ignore[arg-type]
    order = np.random.default_rng(derive_seed(cfg.train.seed, 0xCA11)).permutation(n)
    clouds = (_item_cloud(dataset[int(i)]) for i in order)  # SeededDataset: per-sample seeded augmentation
    return calibrate_neighbor_limits(clouds, num_stages=d.num_stages, voxel_size=d.voxel_size,
                                     radius_factor=d.radius_factor)


def default_data_source() -> DataSource:
    """``fsi2p.data.dataset`` + ``fsi2p.data.collate`` (imported lazily)."""
    return DataSource(dataset=_default_dataset, collate=_default_collate, calibrate=_default_calibrate)


def default_model_builder(model_cfg: Any) -> nn.Module:
    try:
        from fsi2p.models.model import build_model
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("fsi2p"):
            raise FsI2PError(f"the model is not available in this build ({exc.name} is missing)") from None
        raise
    return build_model(model_cfg)


# --------------------------------------------------------------------------------------------------------------------
# Trainer


@dataclass
class TrainResult:
    model: nn.Module  # unwrapped, on the training device
    step: int
    epoch: int  # completed epochs
    run_dir: Path
    last_val: dict[str, float] = field(default_factory=dict)


def autocast(amp: str, device: torch.device) -> contextlib.AbstractContextManager:
    """``train.amp``: "bf16" = bf16 autocast of the forward on ``device`` (CUDA or CPU); "off" = none."""
    if amp == "off":
        return contextlib.nullcontext()
    if amp != "bf16":
        raise FsI2PError(f"train.amp must be 'off' or 'bf16', got {amp!r}")
    if device.type == "cpu" and not cpu_has_native_bf16():
        _warn_once("train.amp=bf16 on a CPU without native bf16 (no AVX512-BF16/AMX): convolutions fall back to "
                   "slow kernels, measured 13x slower per iteration than fp32 on an AVX2 CPU; use train.amp=off")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


@functools.lru_cache(maxsize=None)
def cpu_has_native_bf16() -> bool:
    """Whether oneDNN runs bf16 natively on this CPU (AVX512-BF16 or AMX); False where torch cannot tell."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@functools.lru_cache(maxsize=None)
def _warn_once(message: str) -> None:
    print(f"[fsi2p] warning: {message}", file=sys.stderr)


def _fp32(outputs: Any) -> Any:
    """Floating tensors of a forward's output dict in fp32 (the losses run outside autocast); others as they are."""
    if not isinstance(outputs, dict):
        return outputs
    return {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() and v.dtype != torch.float32 else v)
            for k, v in outputs.items()}


class _Then:
    """``second(first(items))``: a picklable collate_fn for the loader workers."""

    def __init__(self, first: Callable[[list], Any], second: Callable[[Any], Any]) -> None:
        self.first, self.second = first, second

    def __call__(self, items: list) -> Any:
        return self.second(self.first(items))


def _to_device(batch: Any, device: torch.device) -> Any:
    return batch.to(device) if hasattr(batch, "to") else batch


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
class _Position:
    """Where training is: optimizer steps done, epoch (0-based), next batch of that epoch."""

    step: int = 0
    epoch: int = 0
    batch: int = 0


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


class Trainer:
    """One training run in ``run_dir``. Use :func:`train` or ``fsi2p train``.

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
            collate = _Then(collate, precompute)
        g = torch.Generator()
        g.manual_seed(seed)
        workers = self.cfg.data.num_workers
        return DataLoader(dataset, batch_size=1, sampler=sampler, collate_fn=collate, num_workers=workers,
                          worker_init_fn=functools.partial(worker_init_fn, nice=self.cfg.data.worker_nice),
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

    def _names(self, pos: _Position, final: bool = False) -> list[str]:
        """Folders a save publishes: ``last``, and ``step-N`` for a periodic (``train.checkpoint_every``) or the
        final save with ``train.keep_step_checkpoints`` (hard links to the same files: snapshots cost no disk)."""
        tc = self.cfg.train
        periodic = tc.checkpoint_every is not None and pos.step % tc.checkpoint_every == 0
        keep = tc.keep_step_checkpoints and (final or periodic)
        return ["last"] + ([f"step-{pos.step}"] if keep else [])

    def _progress(self, pos: _Position) -> dict[str, Any]:
        return {"step": pos.step, "epoch": pos.epoch, "batch_in_epoch": pos.batch,
                "world_size": self.dist.world_size, "last_val": self.last_val, "time": time.time()}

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
            streams = {prefix: _RngStream(self.device) for prefix, _ in sets}
            for batch in batches:
                batch = self._features(_to_device(batch, self.device))
                for prefix, weights in sets:
                    swap = weights.swapped_in(core) if weights is not None else contextlib.nullcontext()
                    with streams[prefix].active(), swap:
                        with autocast(self.cfg.train.amp, self.device):
                            outputs = core(batch)
                        losses = core.compute_loss(batch, _fp32(outputs))
                    for k, v in losses.items():
                        x = _scalar(v, k)
                        if math.isfinite(x):
                            sums[prefix + k] = sums.get(prefix + k, 0.0) + x
                            counts[prefix + k] = counts.get(prefix + k, 0) + 1
        core.train(was_training)
        return reduce_sums(sums, counts, self.dist)

    def _initialise(self, model: nn.Module, source: str) -> None:
        """Fine-tuning: the model's weights from ``source`` (the optimizer starts fresh). Same architecture, or with
        ``train.init_strict`` false a larger one: the tensors ``source`` lacks keep their initialisation."""
        weights = ckpt.find_weights(source)
        state, _ = ckpt.load_weights(weights, device="cpu")
        new = ckpt.load_model_state(model, state, str(weights), allow_missing=not self.cfg.train.init_strict)
        self.info(f"initialised the model from {weights}" + (f"; {len(new)} tensors it lacks keep their "
                                                             f"initialisation ({ckpt.module_counts(new)})" if new else ""))

    # ---- set-up of the run
    def _setup(self) -> tuple[nn.Module, SeededDataset, SeededDataset | None, _Position]:
        """Config (the run's own on resume), seeds, datasets, neighbour limits, model, optimizer, restored state."""
        last = self._check_run_dir()
        if last is not None:
            # the run's own config (neighbour limits included) wins; the caller's cfg only changes train.* keys
            self.cfg, ignored = _merge_resumed_config(ckpt.read_config(last), self.cfg)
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
        if hasattr(model, "set_speed_options") and (tc.channels_last or tc.compile):
            model.set_speed_options(channels_last=tc.channels_last, compile=tc.compile)
        self.core = model
        self.cache = None  # train.feature_cache, opened in fit
        if last is None and tc.init_checkpoint:
            self._initialise(model, tc.init_checkpoint)
        if tc.freeze:
            if not hasattr(model, "freeze"):
                raise FsI2PError(f"train.freeze: {type(model).__name__} has no freeze(names)")
            model.freeze(tc.freeze)
        self.optimizer = torch.optim.Adam(parameter_groups(model, tc.lr_multipliers), lr=tc.lr,
                                          weight_decay=tc.weight_decay)
        self.last_val: dict[str, float] = {}
        self.resumed = last is not None  # the lr needs no scheduler state: it is learning_rate(step, epoch)
        self.ema: WeightAverage | None = None
        if last is None:
            self._start_ema(model, None)
            seed_everything(derive_seed(tc.seed, self.dist.rank))  # training RNG stream of this rank
            return model, train_ds, val_ds, _Position()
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

    def _restore(self, last: Path, model: nn.Module) -> _Position:
        state = ckpt.load_checkpoint(last, model, optimizer=self.optimizer, rank=self.dist.rank, device=self.device)
        prog = state["progress"]
        pos = _Position(int(prog["step"]), int(prog["epoch"]), int(prog["batch_in_epoch"]))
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

    def _finished(self, pos: _Position) -> bool:
        """The stopping rule: ``max_iterations`` optimizer steps when set, else ``epochs`` complete epochs; and
        ``max_minutes`` of this invocation, as latched by ``_check_clock`` after the last optimizer step."""
        tc = self.cfg.train
        if self._time_up:
            return True
        if tc.max_iterations is not None:
            return pos.step >= tc.max_iterations
        return pos.epoch >= tc.epochs

    def _check_clock(self, step: int) -> None:
        """Latch ``train.max_minutes`` once per optimizer step; rank 0's clock decides, so DDP ranks stop together."""
        budget = self.cfg.train.max_minutes
        if budget is None or self._time_up:
            return
        up = int(_now() - self._clock_start >= 60.0 * budget)
        self._time_up = bool(broadcast_ints([up] if self.dist.is_main else None, 1, self.dist)[0])
        if self._time_up:
            self.info(f"train.max_minutes={budget:g} reached at step {step}: saving checkpoints/last")

    def train_epoch(self, train_ds: SeededDataset, pos: _Position) -> bool:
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
            self._check_clock(pos.step)
            if pos.step % tc.log_every == 0:
                self._log_window(pos.step, pos.epoch)
            if pos.batch == n_total:
                break  # epoch end: handled below
            if self._finished(pos):
                stopped = True
                break
            if tc.checkpoint_every is not None and pos.step % tc.checkpoint_every == 0:
                self._save(self._names(pos), self._progress(pos))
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
                   pos: _Position) -> float:
        """Forward, losses and backward of one micro-batch (gradients averaged over its accumulation group)."""
        batch = self._features(_to_device(batch, self.device))
        with no_sync(self.ddp, skip=not sync):
            with autocast(self.cfg.train.amp, self.device):
                outputs = self.ddp(batch)
            losses = self.core.compute_loss(batch, _fp32(outputs))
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

    def optimizer_step(self, pos: _Position) -> None:
        tc = self.cfg.train
        if tc.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(self.core.parameters(), tc.grad_clip_norm)
        lr = learning_rate(tc, pos.step, pos.epoch)
        for group in self.optimizer.param_groups:
            group["lr"] = lr * group.get("lr_scale", 1.0)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            self.ema.update(self.core)
        pos.step += 1

    def _end_epoch(self, pos: _Position) -> bool:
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
        """The lr of the last step before ``train.lr_multipliers`` (what metrics.csv logs)."""
        group = self.optimizer.param_groups[0]
        return float(group["lr"]) / group.get("lr_scale", 1.0)

    def _validate_and_log(self, step: int, epoch: int) -> dict[str, float]:
        if self.val_loader is None:
            return {}
        t0 = time.perf_counter()
        values = self.validate(self.val_loader, self.ema)  # the average on the same pairs as ema_*
        self.logger.log("val", step, epoch + 1, values, lr=self._base_lr())
        shown = ", ".join(f"{k} {v:.4f}" for k, v in values.items())
        self.info(f"validation after epoch {epoch + 1} / step {step}: {shown} ({time.perf_counter() - t0:.1f} s)")
        return values


def parameter_groups(model: nn.Module, multipliers: tuple[tuple[str, float], ...]) -> list[dict[str, Any]]:
    """Adam parameter groups: the parameters no prefix of ``train.lr_multipliers`` names (factor 1, first, so
    that group 0 carries the base lr), then one group per ``(name prefix, factor)`` (first match wins;
    ``lr_scale`` = factor); without multipliers one group of every trainable parameter in ``model.parameters()``
    order (the reference; ``train.freeze`` leaves the frozen ones out). A prefix that names no parameter is an error (a typo would otherwise go unnoticed)."""
    groups: list[list[nn.Parameter]] = [[] for _ in range(len(multipliers) + 1)]
    for name, param in model.named_parameters():
        if not param.requires_grad:  # train.freeze
            continue
        hit = next((i + 1 for i, (prefix, _) in enumerate(multipliers) if name.startswith(prefix)), 0)
        groups[hit].append(param)
    for (prefix, _), params in zip(multipliers, groups[1:]):
        if not params:
            raise FsI2PError(f"train.lr_multipliers: no parameter name starts with {prefix!r}")
    scales = [1.0] + [float(f) for _, f in multipliers]
    return [{"params": p, "lr_scale": f} for p, f in zip(groups, scales) if p]


def learning_rate(tc: Any, step: int, epoch: int) -> float:
    """The lr of optimizer step ``step`` (0-based) in epoch ``epoch`` (0-based), for ``train.*`` config ``tc``.

    ``lr_schedule=epoch``: lr * gamma^(epoch // lr_step), the reference's StepLR stepped once per epoch (a small
    training set decays it fast: 0.95^epochs). ``iteration``: lr * gamma^(step // lr_step), independent of the
    dataset size. Both with a linear warm-up over the first ``warmup_iterations`` steps and, with
    ``anneal_iterations`` N, a linear decay over the last N steps before ``max_iterations`` M: factor (M - step) / N
    (the "stable, then decay" shape; the last step runs at lr / N).
    """
    count = epoch if tc.lr_schedule == "epoch" else step
    lr = tc.lr * tc.lr_gamma ** (count // tc.lr_step)
    if tc.warmup_iterations and step < tc.warmup_iterations:
        lr *= (step + 1) / tc.warmup_iterations
    if tc.anneal_iterations and step >= tc.max_iterations - tc.anneal_iterations:
        lr *= max(tc.max_iterations - step, 0) / tc.anneal_iterations
    return float(lr)


_now = time.monotonic  # the clock of train.max_minutes (tests replace it)


RESUME_MAY_CHANGE = ("train.epochs", "train.max_iterations", "train.max_minutes", "train.log_every", "train.val_every",
                     "train.checkpoint_every", "train.max_val_pairs", "train.keep_epoch_checkpoints",
                     "train.keep_step_checkpoints", "train.device",
                     "data.num_workers", "data.root")


def _merge_resumed_config(saved: Config, given: Config) -> tuple[Config, list[str]]:
    """Resume: the saved config, with only the keys in RESUME_MAY_CHANGE taken from ``given``.

    Returns (config, keys of ``given`` that differ from the saved run and were ignored).
    """
    import copy

    from fsi2p.config import config_to_dict

    out = copy.deepcopy(saved)
    for key in RESUME_MAY_CHANGE:
        section, name = key.split(".")
        value = getattr(getattr(given, section), name)
        if key == "data.root" and not value:
            continue
        setattr(getattr(out, section), name, value)

    def flat(d: dict, prefix: str = "") -> dict[str, Any]:
        items: dict[str, Any] = {}
        for k, v in d.items():
            if isinstance(v, dict):
                items.update(flat(v, f"{prefix}{k}."))
            else:
                items[prefix + k] = v
        return items

    a, b = flat(config_to_dict(out)), flat(config_to_dict(given))
    ignored = [k for k in a if k != "name" and a[k] != b.get(k)
               and not (k == "data.neighbor_limits" and b.get(k) is None)]
    return out, ignored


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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help="config name (fsi2p/configs/<name>.yaml) or YAML path (default: base; on --resume: "
                             "the run's own config)")
    parser.add_argument("--data", default=None, help="prepared dataset folder (sets data.root)")
    parser.add_argument("--format", default=None, help="dataset layout (sets data.format)")
    parser.add_argument("--out", required=True, help="run folder: config.yaml, metrics.csv, curves.png, checkpoints/")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/checkpoints/last exactly where it stopped (starts fresh if none)")
    parser.add_argument("--fork", default=None, metavar="CKPT",
                        help="start OUT as an exact continuation of the full checkpoint CKPT (a checkpoint or run "
                             "folder: weights, Adam state, RNG, data position) under CKPT's config plus the given "
                             "overrides: a side-by-side variant of a run from the same state")
    parser.add_argument("--max-iterations", type=int, default=None,
                        help="stop after N optimizer steps in total (sets train.max_iterations)")
    parser.add_argument("overrides", nargs="*", metavar="key=value",
                        help="config overrides, e.g. train.lr=3e-4 data.image_size=[240,320] (anywhere on the line)")
    _accept_overrides_anywhere(parser)


_OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z0-9_]+)+=")


def _accept_overrides_anywhere(parser: argparse.ArgumentParser) -> None:
    """Let ``key.sub=value`` tokens sit between options (argparse alone takes one contiguous run of positionals).

    The parser's ``parse_known_args`` (which the top-level CLI's sub-command dispatch calls) first pulls out every
    token that looks like an override and is not the value of an option, then parses the rest.
    """
    original = parser.parse_known_args

    def parse_known_args(args: list[str] | None = None, namespace: argparse.Namespace | None = None):
        args = list(sys.argv[1:] if args is None else args)
        takes_value = {s for a in parser._actions if a.option_strings and a.nargs != 0 for s in a.option_strings}
        overrides: list[str] = []
        rest: list[str] = []
        i = 0
        while i < len(args):
            token = args[i]
            if token == "--":
                rest.extend(args[i:])
                break
            if token in takes_value and i + 1 < len(args):
                rest.extend(args[i:i + 2])
                i += 2
                continue
            (overrides if _OVERRIDE.match(token) else rest).append(token)
            i += 1
        ns, extras = original(rest, namespace)
        ns.overrides = list(getattr(ns, "overrides", None) or []) + overrides
        return ns, extras

    parser.parse_known_args = parse_known_args  # type: ignore[method-assign]


def build_config(args: argparse.Namespace) -> Config:
    """Config from --config (or the run's saved config on --resume) + overrides + --data/--format/--max-iterations."""
    out = Path(args.out)
    cfg: Config | None = None
    if getattr(args, "fork", None):
        if args.resume:
            raise FsI2PError("--fork starts a new run from another run's checkpoint; it does not go with --resume")
        if ckpt.find_last_checkpoint(out) is not None:
            raise FsI2PError(f"{out}: already holds a run (checkpoints/last); --fork needs a new run folder")
        if args.config:
            sys.stderr.write(f"[fsi2p train] --fork: using the config stored in {args.fork}; --config ignored\n")
        cfg = ckpt.read_config(_fork_source(args.fork))
    elif args.resume:
        last = ckpt.find_last_checkpoint(out)
        if last is not None:
            cfg = ckpt.read_config(last)
            if args.config:
                sys.stderr.write(f"[fsi2p train] --resume: using the config stored in {last}; --config ignored\n")
    if cfg is None:
        cfg = load_config(args.config or "base")
    extra = list(args.overrides)
    if args.data is not None:
        extra.append(f"data.root={args.data}")
    if args.format is not None:
        extra.append(f"data.format={args.format}")
    if args.max_iterations is not None:
        if args.max_iterations < 1:
            raise FsI2PError(f"--max-iterations must be >= 1, got {args.max_iterations}")
        extra.append(f"train.max_iterations={args.max_iterations}")
    return apply_overrides(cfg, extra)


def _fork_source(path: str | os.PathLike) -> Path:
    """--fork CKPT: a checkpoint folder, or a run folder (its checkpoints/last)."""
    last = ckpt.find_last_checkpoint(path)
    return last if last is not None else ckpt.resolve_checkpoint(path)


def fork_run(src: str | os.PathLike, run_dir: str | os.PathLike, cfg: Config,
             model_builder: Callable[[Any], nn.Module] | None = None) -> Path:
    """Write ``run_dir/checkpoints/last`` as ``src`` under ``cfg``, after checking that ``cfg``'s model takes
    ``src``'s weights (so a config that changes the architecture fails here, before anything is written)."""
    source = _fork_source(src)
    weights, _ = ckpt.load_weights(source)
    ckpt.load_model_state((model_builder or default_model_builder)(cfg.model), weights, str(source))
    return ckpt.fork_checkpoint(source, Path(run_dir) / "checkpoints" / "last", cfg, weights)


def run(args: argparse.Namespace, *, data: DataSource | None = None,
        model_builder: Callable[[Any], nn.Module] | None = None,
        step_callbacks: list[Callable[[int], None]] | None = None) -> int:
    cfg = build_config(args)
    resume = args.resume
    if getattr(args, "fork", None):
        fork_run(args.fork, args.out, cfg, model_builder)
        resume = True
    train(cfg, args.out, resume=resume, data=data, model_builder=model_builder, step_callbacks=step_callbacks)
    return 0


def main(argv: list[str] | None = None, *, data: DataSource | None = None,
         model_builder: Callable[[Any], nn.Module] | None = None,
         step_callbacks: list[Callable[[int], None]] | None = None) -> int:
    """``fsi2p train`` with injectable data/model/step callbacks (tests run stand-ins through the real CLI code)."""
    from fsi2p.cli import run_subcommand

    return run_subcommand("fsi2p train", add_arguments, run, argv, data=data, model_builder=model_builder,
                          step_callbacks=step_callbacks)

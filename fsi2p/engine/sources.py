"""Where the trainer gets its data: datasets, samplers and the default data and model factories.

Data interface (:class:`DataSource`; tests swap it for an in-memory one)::

    dataset = source.dataset(cfg, split)      # a torch Dataset (or None: no such split); split = cfg.data.*_split
    collate_fn = source.collate(cfg, split)   # list of dataset items (batch size 1) -> Batch; built AFTER the
                                              # neighbour limits are known
    limits = source.calibrate(cfg, dataset)   # per-stage neighbour limits, used when cfg.data.neighbor_limits is None

The sampler order is a function of (seed, epoch); every item of :class:`SeededDataset` a function of
(seed, epoch, index)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset, DistributedSampler

from fsi2p.config import Config
from fsi2p.engine.seeding import derive_seed, isolated_rng
from fsi2p.errors import FsI2PError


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


@dataclass
class DataSource:
    """How the trainer gets data; see the module docstring. ``calibrate=None`` requires fixed neighbour limits."""

    dataset: Callable[[Config, str], Dataset | None]
    collate: Callable[[Config, str], Callable[[list], Any]]
    calibrate: Callable[[Config, Dataset], list[int]] | None = None


def default_dataset(cfg: Config, split: str) -> Dataset | None:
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
                       color=d.color_augment)


def default_collate(cfg: Config, split: str) -> Callable[[list], Any]:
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


def default_calibrate(cfg: Config, dataset: Dataset) -> list[int]:
    from fsi2p.data.collate import calibrate_neighbor_limits

    d = cfg.data
    n = len(dataset)  # type: ignore[arg-type]
    order = np.random.default_rng(derive_seed(cfg.train.seed, 0xCA11)).permutation(n)
    clouds = (_item_cloud(dataset[int(i)]) for i in order)  # SeededDataset: per-sample seeded augmentation
    return calibrate_neighbor_limits(clouds, num_stages=d.num_stages, voxel_size=d.voxel_size,
                                     radius_factor=d.radius_factor)


def default_data_source() -> DataSource:
    """``fsi2p.data.dataset`` + ``fsi2p.data.collate`` (imported lazily)."""
    return DataSource(dataset=default_dataset, collate=default_collate, calibrate=default_calibrate)


def default_model_builder(model_cfg: Any) -> nn.Module:
    try:
        from fsi2p.models.model import build_model
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.startswith("fsi2p"):
            raise FsI2PError(f"the model is not available in this build ({exc.name} is missing)") from None
        raise
    return build_model(model_cfg)


class Then:
    """``second(first(items))``: a picklable collate_fn for the loader workers."""

    def __init__(self, first: Callable[[list], Any], second: Callable[[Any], Any]) -> None:
        self.first, self.second = first, second

    def __call__(self, items: list) -> Any:
        return self.second(self.first(items))

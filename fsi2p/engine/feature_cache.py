"""Frozen backbones, their outputs stored once per pair (``train.freeze``, ``train.feature_cache``).

Matchers are compared on fixed features (SuperGlue and LightGlue on one keypoint detector): with both backbones
frozen, what the trainable part after them reads — :class:`fsi2p.models.model.BackboneFeatures` — is a function of
the frozen weights and of the backbone inputs alone, so it is computed once per (pair, draw), written as fp16 and
read in every later epoch and by every variant and seed of a comparison that starts from the same backbones.

Layout (``DIR`` = ``train.feature_cache``)::

    DIR/<key>/key.json                    what the key covers (weights digest, collate settings), for people
    DIR/<key>/<split>/<entry>.safetensors one pair and draw: the slim batch (what the trainable part reads) + features

``<key>`` digests the frozen backbones' weights and the settings that turn a pair into backbone inputs (colour or
grey, point pyramid, neighbour limits); ``<entry>`` digests the pair's metadata entry, the size and modification
time of its image, depth and cloud files, the split's dataset settings (image size, point subset, augmentation) and
the draw. A changed weight, setting or input file gives another name, so a stale entry is never read.

Augmentation: the random subset, rigid jitter and colour change of a training pair are drawn ``train.cache_draws``
times, each from a stream fixed by (pair, draw) and independent of ``train.seed`` (so every seed of a comparison
reads the same entries); epoch e reads draw e mod cache_draws. Validation and test pairs have one draw.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn
from torch.utils.data import Dataset

from fsi2p.atomic import atomic_path, write_text
from fsi2p.models.model import BACKBONE_FEATURE_KEYS, BACKBONES, BackboneFeatures
from fsi2p.records import Batch

CACHE_VERSION = 1
DRAW_SEED = 0x5EED_CAC4E  # the draws' stream: not train.seed, so all seeds of a comparison share the entries
_BATCH_TENSORS = ("image", "image_mean", "K", "depth", "transform", "corr_pixels", "corr_indices")
_DATASET_SETTINGS = ("image_size", "max_points", "augment", "color", "depth_scale", "r2d", "r3d", "depth_limit",
                     "pixel_reference_width", "overlap_threshold")


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def weights_digest(model: nn.Module, names: tuple[str, ...] = BACKBONES) -> str:
    """SHA-256 over the named modules' state (names, dtypes, shapes and bytes, in sorted order)."""
    h = hashlib.sha256()
    for name in names:
        module = getattr(model, name, None)
        if module is None:
            continue
        for key, t in sorted(module.state_dict().items()):
            t = t.detach().to("cpu").contiguous()
            h.update(f"{name}.{key}:{t.dtype}:{tuple(t.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def file_stamp(path: Path) -> list[int]:
    """[size, mtime in ns] of a file ([-1, -1] when it is missing: the entry is then never found twice)."""
    try:
        st = path.stat()
    except OSError:
        return [-1, -1]
    return [int(st.st_size), int(st.st_mtime_ns)]


class FeatureCache:
    """Entries of one set of frozen backbones and collate settings under ``root/<key>/``."""

    def __init__(self, root: str | os.PathLike, model: nn.Module, collate_settings: dict[str, Any]) -> None:
        names = BACKBONES + (("dino",) if getattr(model, "dino", None) is not None else ())
        self.key_info = {"version": CACHE_VERSION, "weights": weights_digest(model, names),
                         "collate": collate_settings}
        self.dir = Path(root) / _digest(self.key_info)[:16]
        self.dir.mkdir(parents=True, exist_ok=True)
        if not (self.dir / "key.json").is_file():
            write_text(self.dir / "key.json", json.dumps(self.key_info, indent=1, default=str) + "\n")

    def entry_path(self, split: str, settings: dict[str, Any], entry: dict[str, Any], stamps: list[list[int]],
                   draw: int) -> Path:
        """Where (pair ``entry`` of ``split``, ``draw``) lives; the name changes with anything that shapes it."""
        name = _digest({"settings": settings, "entry": entry, "files": stamps, "draw": int(draw)})[:32]
        return self.dir / split / f"{name}.safetensors"

    @staticmethod
    def read(path: Path) -> Batch | None:
        """The stored slim batch (features as fp32, rounded through fp16) or None when absent or unreadable."""
        if not path.is_file():
            return None
        try:
            tensors = load_file(str(path))
            from safetensors import safe_open

            with safe_open(str(path), framework="pt") as f:
                info = json.loads((f.metadata() or {})["fsi2p.cache"])
        except (SafetensorError, OSError, ValueError, KeyError):
            return None
        feats = BackboneFeatures(*(tensors[f"feat.{k}"].float() if f"feat.{k}" in tensors else None
                                   for k in BACKBONE_FEATURE_KEYS))  # type: ignore[arg-type]
        fields = {k: tensors.get(k) for k in _BATCH_TENSORS}
        points = [tensors["points.first"], tensors["points.last"]]
        return Batch(points=points, neighbors=[], subsampling=[], upsampling=[], feats=None, features=feats,
                     pixel_scale=float(info["pixel_scale"]), meta=info["meta"], **fields)

    @staticmethod
    def write(path: Path, batch: Batch, features: BackboneFeatures) -> None:
        """Store ``batch``'s slim part and ``features`` (fp16) at ``path``, atomically."""
        tensors = {k: getattr(batch, k) for k in _BATCH_TENSORS if getattr(batch, k) is not None}
        tensors["points.first"], tensors["points.last"] = batch.points[0], batch.points[-1]
        for k in BACKBONE_FEATURE_KEYS:
            value = getattr(features, k)
            if value is not None:
                tensors[f"feat.{k}"] = value.detach().to(torch.float16)
        meta = {k: v for k, v in batch.meta.items() if k != "cache_path"}
        info = json.dumps({"pixel_scale": float(batch.pixel_scale), "meta": meta}, default=str)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            save_file({k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}, str(tmp),
                      metadata={"fsi2p.cache": info})


def rounded(features: BackboneFeatures) -> BackboneFeatures:
    """``features`` through fp16 and back: what a later read of the entry gives, so first and later epochs agree."""
    return BackboneFeatures(*(None if (x := getattr(features, k)) is None else x.to(torch.float16).float()
                              for k in BACKBONE_FEATURE_KEYS))  # type: ignore[arg-type]


def dataset_settings(dataset: Any) -> dict[str, Any]:
    """The :class:`~fsi2p.data.dataset.PairDataset` attributes that shape a pair's backbone inputs."""
    return {k: getattr(dataset, k, None) for k in _DATASET_SETTINGS}


def collate_settings(collate: Any) -> dict[str, Any]:
    """The collate config (colour or grey, pyramid, neighbour limits) as a plain dict."""
    cfg = getattr(collate, "cfg", None)
    return asdict(cfg) if cfg is not None else {"collate": repr(collate)}


class CachedPairs(Dataset):
    """A split whose item i (epoch e) is the stored slim :class:`Batch` of draw e mod ``draws``, with features; on a
    miss the full collated batch, with ``meta["cache_path"]`` set, for the trainer to encode and store
    (:func:`fill_features`). ``base`` is a PairDataset, or a ``Subset`` of one."""

    def __init__(self, base: Any, collate: Callable[[list], Batch], cache: FeatureCache, draws: int = 1) -> None:
        indices = getattr(base, "indices", None)
        self.pairs = base.dataset if indices is not None else base
        self.indices = list(indices) if indices is not None else list(range(len(base)))
        self.pairs.seed = DRAW_SEED
        self.collate, self.cache, self.draws = collate, cache, int(draws)
        self.split = str(getattr(self.pairs, "split", "split"))
        self.settings = dataset_settings(self.pairs)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def path(self, index: int) -> Path:
        i = self.indices[index]
        e = self.pairs.entries[i]
        entry = {k: e[k] for k in ("scene_name", "image_file", "depth_file", "cloud_file")}
        entry["cloud_to_image"] = [[float(x) for x in row] for row in e["cloud_to_image"]]
        root = self.pairs.data_dir
        stamps = [file_stamp(root / str(e[k])) for k in ("image_file", "depth_file", "cloud_file")]
        return self.cache.entry_path(self.split, self.settings, entry, stamps, self.epoch % self.draws)

    def __getitem__(self, index: int) -> Batch:
        path = self.path(index)
        batch = self.cache.read(path)
        if batch is not None:
            return batch
        self.pairs.set_epoch(self.epoch % self.draws)
        batch = self.collate([self.pairs[self.indices[index]]])
        batch.meta["cache_path"] = str(path)
        return batch


def fill_features(model: nn.Module, batch: Batch) -> Batch:
    """A batch from :class:`CachedPairs`: on a miss, run the (frozen) backbones, store the entry and attach the
    features (rounded as a later read would give them); a hit passes through."""
    path = batch.meta.get("cache_path")
    if batch.features is not None or path is None:
        return batch
    with torch.no_grad():
        features = model.encode(batch)  # type: ignore[operator]
    FeatureCache.write(Path(path), batch, features)
    batch.features = rounded(features)
    return batch


def first_item(items: list) -> Any:
    """collate_fn of a dataset whose items are already batches (batch size 1)."""
    return items[0]

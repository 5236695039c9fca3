"""Distributed data parallel (DDP) set-up for ``torchrun``, and no-ops for a single process.

``torchrun --nproc_per_node N -m fsi2p.train ...`` sets RANK, WORLD_SIZE and LOCAL_RANK; :func:`init_distributed`
reads them, picks the backend (NCCL on CUDA, Gloo on CPU) and the device (``cuda:LOCAL_RANK``). Without those
variables everything here degrades to a single process: barriers and reductions return at once.

LR rule: DDP averages gradients over ranks, so the effective batch is ``world_size * grad_accumulation`` pairs at the
same learning rate; we do NOT scale the LR with the world size (GeoTransformer does; say so if you compare).
"""

from __future__ import annotations

import contextlib
import datetime
import os
from dataclasses import dataclass
from typing import Any, Iterator

import torch
import torch.distributed as dist
from torch import nn

from fsi2p.errors import FsI2PError


@dataclass
class DistInfo:
    """Where this process stands. ``device`` is the one it computes on."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None  # None = not distributed
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    value = os.environ.get(name)
    if value is None or value == "":
        return default
    try:
        return int(value)
    except ValueError:
        raise FsI2PError(f"environment variable {name}={value!r} is not an integer") from None


def resolve_device(preference: str = "auto", local_rank: int = 0) -> torch.device:
    """"auto" -> ``cuda:local_rank`` when CUDA is available, else cpu; "cuda" -> ``cuda:local_rank``; else as given."""
    pref = preference.strip().lower()
    if pref == "auto":
        pref = "cuda" if torch.cuda.is_available() else "cpu"
    if pref == "cuda":
        if not torch.cuda.is_available():
            raise FsI2PError("train.device=cuda but CUDA is not available (use train.device=cpu or auto)")
        return torch.device("cuda", local_rank % max(1, torch.cuda.device_count()))
    try:
        device = torch.device(pref)
    except RuntimeError:
        raise FsI2PError(f"train.device={preference!r} is not a device (auto, cpu, cuda, cuda:0, ...)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise FsI2PError(f"train.device={preference} but CUDA is not available")
    return device


def init_distributed(device_preference: str = "auto", timeout_minutes: float = 30.0) -> DistInfo:
    """Initialise the process group from torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK), if any."""
    world_size = _env_int("WORLD_SIZE", 1)
    rank = _env_int("RANK", 0)
    local_rank = _env_int("LOCAL_RANK", 0)
    device = resolve_device(device_preference, local_rank)
    if world_size <= 1:
        return DistInfo(0, 1, 0, None, device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        for var in ("MASTER_ADDR", "MASTER_PORT"):
            if var not in os.environ:
                raise FsI2PError(f"WORLD_SIZE={world_size} but {var} is not set: launch with torchrun")
        dist.init_process_group(backend=backend, init_method="env://", rank=rank, world_size=world_size,
                                timeout=datetime.timedelta(minutes=timeout_minutes))
    return DistInfo(rank, world_size, local_rank, backend, device)


def cleanup(info: DistInfo) -> None:
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if not info.enabled:
        return
    if info.backend == "nccl":
        dist.barrier(device_ids=[info.device.index or 0])
    else:
        dist.barrier()


def all_gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """Every rank's ``obj`` (picklable, small), in rank order; ``[obj]`` for a single process."""
    if not info.enabled:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def reduce_sums(sums: dict[str, float], counts: dict[str, int], info: DistInfo) -> dict[str, float]:
    """Mean of each key over all ranks' samples: sum(sums) / sum(counts). Keys may differ between ranks."""
    total: dict[str, float] = {}
    number: dict[str, int] = {}
    for s, c in all_gather_objects((sums, counts), info):
        for k, v in s.items():
            total[k] = total.get(k, 0.0) + float(v)
            number[k] = number.get(k, 0) + int(c[k])
    return {k: total[k] / number[k] for k in total if number[k] > 0}


def broadcast_ints(values: list[int] | None, length: int, info: DistInfo) -> list[int]:
    """Rank 0's ``values`` (``length`` ints) on every rank."""
    if not info.enabled:
        assert values is not None
        return list(values)
    device = info.device if info.backend == "nccl" else torch.device("cpu")
    t = torch.zeros(length, dtype=torch.int64, device=device)
    if info.is_main:
        assert values is not None and len(values) == length
        t.copy_(torch.tensor(values, dtype=torch.int64))
    dist.broadcast(t, src=0)
    return [int(v) for v in t.cpu().tolist()]


def wrap_model(model: nn.Module, info: DistInfo, find_unused_parameters: bool = False) -> nn.Module:
    """DDP-wrap ``model`` (already on ``info.device``) when distributed; the model itself otherwise."""
    if not info.enabled:
        return model
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=device_ids, find_unused_parameters=find_unused_parameters)


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside a DDP wrapper (or ``model`` itself)."""
    return getattr(model, "module", model) if type(model).__name__ == "DistributedDataParallel" else model


@contextlib.contextmanager
def no_sync(model: nn.Module, skip: bool) -> Iterator[None]:
    """DDP's ``no_sync`` when ``skip`` (a non-final micro-batch of an accumulation group), else nothing."""
    if skip and hasattr(model, "no_sync"):
        with model.no_sync():
            yield
    else:
        yield

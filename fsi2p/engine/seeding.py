"""Seeds and random streams: every sample, step and evaluation is a function of its seed.

Every sample is a pure function of (seed, epoch, index): the trainer seeds python/numpy/torch-CPU RNGs per sample
around ``dataset[index]`` (and restores the previous state), so augmentation does not depend on the number of
workers, on DDP sharding or on where a run was resumed. Model-side randomness uses the global RNGs, which
checkpoints store per rank."""

from __future__ import annotations

import contextlib
import random
from typing import Iterator

import numpy as np
import torch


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
    saved = rng_states(None)
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.default_generator.manual_seed(seed)  # CPU only: CUDA RNG state is left alone
    try:
        yield
    finally:
        set_rng_states(saved, None)


def rng_states(cuda_index: int | None) -> tuple:
    """The python / numpy / torch-CPU RNG states, and CUDA device ``cuda_index``'s (None: no CUDA)."""
    cuda = torch.cuda.get_rng_state(cuda_index) if cuda_index is not None else None
    return random.getstate(), np.random.get_state(), torch.get_rng_state(), cuda


def set_rng_states(states: tuple, cuda_index: int | None) -> None:
    """Restore what :func:`rng_states` returned for the same ``cuda_index``."""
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


class RngStream:
    """A saved set of the python / numpy / torch-CPU (and ``device``'s CUDA) RNG states, started at the current ones.

    ``active()`` runs a block on this stream and keeps where it got to, so two computations can be interleaved batch
    by batch and each still sees the random numbers it would have seen alone."""

    def __init__(self, device: torch.device) -> None:
        self.cuda_index = (device.index or 0) if device.type == "cuda" else None
        self.state = rng_states(self.cuda_index)

    @contextlib.contextmanager
    def active(self) -> Iterator[None]:
        outside = rng_states(self.cuda_index)
        set_rng_states(self.state, self.cuda_index)
        try:
            yield
        finally:
            self.state = rng_states(self.cuda_index)
            set_rng_states(outside, self.cuda_index)


def worker_init_fn(worker_id: int) -> None:
    """DataLoader workers: numpy/python RNGs from torch's per-worker seed (as the reference does)."""
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)

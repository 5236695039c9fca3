"""Continuing a run: ``--resume`` (the run's own config, only some keys may change) and ``--fork`` (an exact
continuation of another run's checkpoint under a changed config, in a new folder)."""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Callable

from torch import nn

from fsi2p.config import Config, config_to_dict
from fsi2p.engine import checkpoint as ckpt
from fsi2p.engine.sources import default_model_builder


RESUME_MAY_CHANGE = ("train.epochs", "train.max_iterations", "train.max_minutes", "train.log_every", "train.val_every",
                     "train.checkpoint_every", "train.checkpoint_minutes", "train.max_val_pairs",
                     "train.keep_epoch_checkpoints",
                     "train.keep_step_checkpoints", "train.device",
                     "data.num_workers", "data.root")


def merge_resumed_config(saved: Config, given: Config) -> tuple[Config, list[str]]:
    """Resume: the saved config, with only the keys in RESUME_MAY_CHANGE taken from ``given``.

    Returns (config, keys of ``given`` that differ from the saved run and were ignored).
    """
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


def fork_source(path: str | os.PathLike) -> Path:
    """--fork CKPT: a checkpoint folder, or a run folder (its checkpoints/last)."""
    last = ckpt.find_last_checkpoint(path)
    return last if last is not None else ckpt.resolve_checkpoint(path)


def fork_run(src: str | os.PathLike, run_dir: str | os.PathLike, cfg: Config,
             model_builder: Callable[[Any], nn.Module] | None = None) -> Path:
    """Write ``run_dir/checkpoints/last`` as ``src`` under ``cfg``, after checking that ``cfg``'s model takes
    ``src``'s weights (so a config that changes the architecture fails here, before anything is written)."""
    source = fork_source(src)
    weights, _ = ckpt.load_weights(source)
    ckpt.load_model_state((model_builder or default_model_builder)(cfg.model), weights, str(source))
    return ckpt.fork_checkpoint(source, Path(run_dir) / "checkpoints" / "last", cfg, weights)

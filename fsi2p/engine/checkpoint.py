"""Checkpoints that never execute code on load: safetensors for tensors, JSON for everything else.

A checkpoint is a folder::

    model.safetensors     weights; metadata "fsi2p.config" = the full config JSON, so a checkpoint knows its model
    state.safetensors     optimizer tensors (Adam moments, steps)
    state.json            step, epoch, position in the epoch, optimizer param groups + scalars, scheduler, last
                          validation, world size
    rng-rank<R>.safetensors   RNG states of rank R (torch CPU, CUDA, numpy, python) for an exact resume

Folders are written beside their target (``.tmp-*``) and renamed into place, so ``checkpoints/last`` is always a
complete checkpoint; a crash between the two renames of a replacement leaves ``.old-last``, which
:func:`resolve_checkpoint` falls back to. No pickle anywhere: loading is ``safetensors`` + ``json``.
"""

from __future__ import annotations

import json
import math
import os
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from fsi2p import __version__
from fsi2p.atomic import atomic_path, fsync_dir, replace_folder, write_bytes
from fsi2p.config import Config, config_from_json, config_to_dict, config_to_json
from fsi2p.errors import FsI2PError

MODEL_FILE = "model.safetensors"
EMA_FILE = "ema.safetensors"  # the weight average (train.ema_decay): a weights file like MODEL_FILE
STATE_TENSORS_FILE = "state.safetensors"
STATE_FILE = "state.json"
RNG_FILE = "rng-rank{rank}.safetensors"
WEIGHTS_FORMAT = "fsi2p-weights-1"
STATE_FORMAT = "fsi2p-train-state-1"
CONFIG_KEY = "fsi2p.config"


# --------------------------------------------------------------------------------------------------------------------
# Small file helpers


def _cpu_tensors(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU copies; tensors that share storage are cloned (safetensors refuses aliasing)."""
    out: dict[str, torch.Tensor] = {}
    seen: set[tuple[int, int]] = set()
    for k, v in tensors.items():
        t = v.detach().to("cpu").contiguous()
        key = (t.untyped_storage().data_ptr(), t.untyped_storage().nbytes())
        if t.numel() and key in seen:
            t = t.clone()
        elif t.numel():
            seen.add(key)
        out[k] = t
    return out


# --------------------------------------------------------------------------------------------------------------------
# Weights (+ config) — also the format for released models


def save_weights(path: str | os.PathLike, model: nn.Module | dict[str, torch.Tensor], cfg: Config,
                 extra: dict[str, str] | None = None) -> Path:
    """Write the model's state dict as safetensors with the config JSON in the metadata (atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = model.state_dict() if isinstance(model, nn.Module) else model
    metadata = {"format": WEIGHTS_FORMAT, "fsi2p.version": __version__, CONFIG_KEY: config_to_json(cfg)}
    for k, v in (extra or {}).items():
        metadata[str(k)] = str(v)
    with atomic_path(path, fsync=True) as tmp:
        save_file(_cpu_tensors(state), str(tmp), metadata=metadata)
    return path


def _weights_file(path: str | os.PathLike) -> Path:
    p = Path(path)
    if p.is_dir():
        p = resolve_checkpoint(p) / MODEL_FILE
    if not p.is_file():
        raise FsI2PError(f"{p}: checkpoint weights not found")
    return p


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """The safetensors metadata of a weights file (or of a checkpoint folder's model.safetensors)."""
    p = _weights_file(path)
    try:
        with safe_open(str(p), framework="pt") as f:
            return dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError) as exc:
        raise FsI2PError(f"{p}: not a safetensors file ({exc})") from None


def read_config(path: str | os.PathLike) -> Config:
    """The config stored in a checkpoint (file or folder) — the model it was trained as, neighbour limits included."""
    meta = read_metadata(path)
    if CONFIG_KEY not in meta:
        raise FsI2PError(f"{_weights_file(path)}: no fsi2p config in the metadata (not an fsi2p checkpoint)")
    try:
        return config_from_json(meta[CONFIG_KEY])
    except FsI2PError as exc:
        raise FsI2PError(f"{_weights_file(path)}: stored config is not valid for this fsi2p version ({exc})") from None


def load_weights(path: str | os.PathLike, device: str | torch.device = "cpu"
                 ) -> tuple[dict[str, torch.Tensor], Config]:
    """(state_dict, config) from a weights file or a checkpoint folder; no code runs while loading."""
    p = _weights_file(path)
    cfg = read_config(p)
    try:
        state = load_file(str(p), device=str(device))
    except (SafetensorError, OSError, ValueError) as exc:
        raise FsI2PError(f"{p}: cannot read weights ({exc})") from None
    return state, cfg


def load_model_state(model: nn.Module, state: dict[str, torch.Tensor], source: str = "checkpoint",
                     allow_missing: bool = False) -> list[str]:
    """``model.load_state_dict(state)`` with a one-line error naming missing/unexpected keys.

    ``allow_missing``: the model may hold tensors ``state`` lacks (modules added to a trained network, e.g. FS-I2P's
    interaction on a baseline); they keep their initialisation. Every tensor of ``state`` must still fit the model
    (name and shape), so a file of another architecture still fails. Returns the model's keys left as initialised.
    """
    missing, unexpected = _key_diff(model.state_dict().keys(), state.keys())
    refused = [] if allow_missing else missing
    if refused or unexpected:
        parts = []
        if refused:
            parts.append(f"missing {len(refused)} (e.g. {', '.join(refused[:3])})")
        if unexpected:
            parts.append(f"unexpected {len(unexpected)} (e.g. {', '.join(unexpected[:3])})")
        raise FsI2PError(f"{source}: weights do not fit this model: {'; '.join(parts)}")
    try:
        model.load_state_dict(state, strict=not allow_missing)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise FsI2PError(f"{source}: weights do not fit this model ({first[-1].strip() if first else exc})") from None
    return missing


def module_counts(keys: list[str], depth: int = 2) -> str:
    """``"interaction.levels: 261, interaction.policy: 20"``: state-dict keys counted by the first ``depth`` parts of
    their module's name (the key without its tensor name)."""
    counts: dict[str, int] = {}
    for key in keys:
        prefix = ".".join(key.split(".")[:-1][:depth]) or key
        counts[prefix] = counts.get(prefix, 0) + 1
    return ", ".join(f"{k}: {n}" for k, n in counts.items())


def _key_diff(have: Any, got: Any) -> tuple[list[str], list[str]]:
    have, got = set(have), set(got)
    return sorted(have - got), sorted(got - have)


# --------------------------------------------------------------------------------------------------------------------
# Optimizer / scheduler / RNG as tensors + JSON


def _jsonable(value: Any, where: str) -> Any:
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        if math.isfinite(value):
            return value
        return {"__float__": repr(value)}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v, where) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v, where) for k, v in value.items()}
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return _jsonable(float(value), where)
    raise FsI2PError(f"{where}: cannot store a {type(value).__name__} in a checkpoint")


def _from_json(value: Any) -> Any:
    if isinstance(value, dict):
        if set(value) == {"__float__"}:
            return float(value["__float__"])
        return {k: _from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


def optimizer_to_flat(state_dict: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Optimizer ``state_dict()`` -> (tensors "optimizer.<param id>.<name>", JSON part)."""
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, entry in state_dict["state"].items():
        for name, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"optimizer.{pid}.{name}"] = value
            else:
                scalars.setdefault(str(pid), {})[name] = _jsonable(value, f"optimizer state {name}")
    groups = _jsonable(state_dict["param_groups"], "optimizer param_groups")
    return tensors, {"param_groups": groups, "scalars": scalars}


def optimizer_from_flat(tensors: dict[str, torch.Tensor], data: dict[str, Any],
                        template: dict[str, Any]) -> dict[str, Any]:
    """Inverse of :func:`optimizer_to_flat`; ``template`` (the live optimizer's state_dict) restores tuple types."""
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if not key.startswith("optimizer."):
            continue
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    for pid, entry in data.get("scalars", {}).items():
        state.setdefault(int(pid), {}).update(_from_json(entry))
    groups = _from_json(data["param_groups"])
    for group, live in zip(groups, template.get("param_groups", [])):
        for k, v in live.items():  # JSON turned tuples (Adam's betas) into lists
            if isinstance(v, tuple) and isinstance(group.get(k), list):
                group[k] = tuple(group[k])
    return {"state": state, "param_groups": groups}


def capture_rng_state(device: torch.device | None = None) -> dict[str, torch.Tensor]:
    """The global RNG states (torch CPU, CUDA of ``device``, numpy, python) as tensors."""
    out = {"torch_cpu": torch.get_rng_state()}
    if device is not None and device.type == "cuda":
        out["torch_cuda"] = torch.cuda.get_rng_state(device)
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    assert kind == "MT19937"
    out["numpy_keys"] = torch.from_numpy(np.asarray(keys, dtype=np.int64))
    out["numpy_misc"] = torch.tensor([pos, has_gauss], dtype=torch.int64)
    out["numpy_gauss"] = torch.tensor([cached], dtype=torch.float64)
    version, internal, gauss_next = random.getstate()
    out["python_state"] = torch.tensor([version, *internal], dtype=torch.int64)
    out["python_gauss"] = torch.tensor([math.nan if gauss_next is None else gauss_next], dtype=torch.float64)
    return out


def restore_rng_state(state: dict[str, torch.Tensor], device: torch.device | None = None) -> None:
    """Inverse of :func:`capture_rng_state`."""
    torch.set_rng_state(state["torch_cpu"].to(torch.uint8))
    if device is not None and device.type == "cuda" and "torch_cuda" in state:
        torch.cuda.set_rng_state(state["torch_cuda"].to(torch.uint8), device)
    keys = state["numpy_keys"].numpy().astype(np.uint32)
    pos, has_gauss = (int(v) for v in state["numpy_misc"].tolist())
    np.random.set_state(("MT19937", keys, pos, has_gauss, float(state["numpy_gauss"][0])))
    values = [int(v) for v in state["python_state"].tolist()]
    gauss = float(state["python_gauss"][0])
    random.setstate((values[0], tuple(values[1:]), None if math.isnan(gauss) else gauss))


# --------------------------------------------------------------------------------------------------------------------
# Checkpoint folders


def write_rng_file(directory: str | os.PathLike, rank: int, device: torch.device | None = None) -> None:
    """Each rank writes its own RNG states into the (temporary) checkpoint folder."""
    path = Path(directory) / RNG_FILE.format(rank=rank)
    with atomic_path(path, fsync=True) as tmp:
        save_file(capture_rng_state(device), str(tmp))


def write_checkpoint_files(directory: str | os.PathLike, *, model: nn.Module, cfg: Config,
                           optimizer: torch.optim.Optimizer | None, scheduler: Any | None,
                           progress: dict[str, Any], ema: dict[str, torch.Tensor] | None = None) -> None:
    """Write weights, optimizer/scheduler state and ``progress`` (JSON-able) into ``directory`` (state.json last).

    ``ema``: the weight average's state dict, written as :data:`EMA_FILE` (a weights file any command reads).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    where = {"fsi2p.step": str(progress.get("step", 0)), "fsi2p.epoch": str(progress.get("epoch", 0))}
    save_weights(directory / MODEL_FILE, model, cfg, extra=where)
    if ema is not None:
        save_weights(directory / EMA_FILE, ema, cfg, extra={**where, "fsi2p.weights": "ema"})
    tensors: dict[str, torch.Tensor] = {}
    state: dict[str, Any] = {"format": STATE_FORMAT, "fsi2p_version": __version__,
                             "progress": _jsonable(progress, "progress"), "config": config_to_dict(cfg)}
    if optimizer is not None:
        t, data = optimizer_to_flat(optimizer.state_dict())
        tensors.update(t)
        state["optimizer"] = data
        state["optimizer_class"] = type(optimizer).__name__
    if scheduler is not None:
        state["scheduler"] = _jsonable(scheduler.state_dict(), "scheduler state")
        state["scheduler_class"] = type(scheduler).__name__
    with atomic_path(directory / STATE_TENSORS_FILE, fsync=True) as tmp:
        save_file(_cpu_tensors(tensors), str(tmp), metadata={"format": STATE_FORMAT})
    write_bytes(directory / STATE_FILE, json.dumps(state, indent=1).encode(), fsync=True)
    fsync_dir(directory)


def commit_directory(tmp: str | os.PathLike, target: str | os.PathLike) -> Path:
    """Rename the finished folder ``tmp`` onto ``target`` (replacing it) so that a complete one always exists."""
    return replace_folder(tmp, target)


def copy_directory(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy a checkpoint folder (hard links when possible: checkpoints are never modified in place)."""
    def link_or_copy(s: str, d: str) -> None:
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    shutil.copytree(src, dst, copy_function=link_or_copy)


def save_checkpoint(directory: str | os.PathLike, *, model: nn.Module, cfg: Config,
                    optimizer: torch.optim.Optimizer | None = None, scheduler: Any | None = None,
                    progress: dict[str, Any] | None = None, device: torch.device | None = None) -> Path:
    """Single-process convenience: write a complete checkpoint folder atomically at ``directory``."""
    target = Path(directory)
    tmp = target.with_name(f".tmp-{target.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    write_rng_file(tmp, 0, device)
    write_checkpoint_files(tmp, model=model, cfg=cfg, optimizer=optimizer, scheduler=scheduler,
                           progress=progress or {})
    return commit_directory(tmp, target)


def find_weights(path: str | os.PathLike) -> Path:
    """The ``model.safetensors`` of a weights file, a checkpoint folder or a run folder (its ``checkpoints/last``)."""
    p = Path(path)
    if not p.exists():
        raise FsI2PError(f"{p}: checkpoint not found")
    if p.is_file():
        return p
    if (p / MODEL_FILE).is_file() or (p / STATE_FILE).is_file():
        d = resolve_checkpoint(p)
    elif (p / "checkpoints").is_dir():
        last = find_last_checkpoint(p)
        if last is None:
            raise FsI2PError(f"{p}: run folder without a complete checkpoints/last")
        d = last
    else:
        raise FsI2PError(f"{p}: not a checkpoint (no {MODEL_FILE}) nor a run folder (no checkpoints/)")
    if not (d / MODEL_FILE).is_file():
        raise FsI2PError(f"{d}: checkpoint folder without {MODEL_FILE}")
    return d / MODEL_FILE


def resolve_checkpoint(directory: str | os.PathLike) -> Path:
    """The complete checkpoint folder at ``directory`` (or its ``.old-`` twin after a crash mid-replacement)."""
    d = Path(directory)
    if (d / STATE_FILE).is_file() or (d / MODEL_FILE).is_file():  # folders appear by rename: always complete
        return d
    old = d.with_name(f".old-{d.name}")
    if (old / STATE_FILE).is_file():
        return old
    raise FsI2PError(f"{d}: no checkpoint here (expected {STATE_FILE} and {MODEL_FILE})")


def find_last_checkpoint(run_dir: str | os.PathLike) -> Path | None:
    """``RUN/checkpoints/last`` when a complete one exists, else None."""
    try:
        return resolve_checkpoint(Path(run_dir) / "checkpoints" / "last")
    except FsI2PError:
        return None


def fork_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, cfg: Config,
                    weights: dict[str, torch.Tensor] | None = None) -> Path:
    """Copy the full checkpoint folder ``src`` to ``dst`` with ``cfg`` as its stored config (weights metadata and
    state.json); everything else (weights, optimizer, RNG, position in the data) stays ``src``'s, so a run resumed
    from ``dst`` sees exactly what ``src``'s own continuation sees, under the changed config. Atomic: ``dst``
    appears complete or not at all; ``src`` is never modified (the rewritten files are new files, not links).
    weights: ``src``'s state dict when the caller has already loaded it (read from ``src`` otherwise).
    """
    src = resolve_checkpoint(src)
    if not (src / STATE_FILE).is_file():
        raise FsI2PError(f"{src}: not a full training checkpoint (no {STATE_FILE}); to start from weights only, set "
                         f"train.init_checkpoint")
    dst = Path(dst)
    state = read_state(src)
    tmp = dst.with_name(f".tmp-{dst.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        copy_directory(src, tmp)
        (tmp / STATE_FILE).unlink()  # break the hard link before writing the new version
        _restamp(src / MODEL_FILE, tmp / MODEL_FILE, cfg, weights)
        if (src / EMA_FILE).is_file():  # the weight average carries the config too
            _restamp(src / EMA_FILE, tmp / EMA_FILE, cfg)
        state["progress"] = _jsonable(state["progress"], "progress")
        state["config"] = config_to_dict(cfg)
        write_bytes(tmp / STATE_FILE, json.dumps(state, indent=1).encode(), fsync=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return commit_directory(tmp, dst)


def _restamp(src: Path, dst: Path, cfg: Config, weights: dict[str, torch.Tensor] | None = None) -> None:
    """Write ``src``'s weights (or ``weights``) to ``dst`` with ``cfg`` as the stored config, its other metadata kept.
    ``dst`` is removed first, so a hard link to ``src`` is broken and ``src`` never changes."""
    if weights is None:
        weights, _ = load_weights(src)
    keep = {k: v for k, v in read_metadata(src).items() if k not in ("format", "fsi2p.version", CONFIG_KEY)}
    dst.unlink(missing_ok=True)
    save_weights(dst, weights, cfg, extra=keep)


def load_ema(directory: str | os.PathLike, device: str | torch.device = "cpu") -> dict[str, torch.Tensor] | None:
    """The weight average stored in a checkpoint folder (:data:`EMA_FILE`), or None when it has none."""
    path = resolve_checkpoint(directory) / EMA_FILE
    return load_weights(path, device=device)[0] if path.is_file() else None


def read_state(directory: str | os.PathLike) -> dict[str, Any]:
    """state.json of a checkpoint folder (progress, optimizer JSON part, scheduler, config dict)."""
    d = resolve_checkpoint(directory)
    try:
        state = json.loads((d / STATE_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise FsI2PError(f"{d / STATE_FILE}: unreadable training state ({exc})") from None
    if state.get("format") != STATE_FORMAT:
        raise FsI2PError(f"{d / STATE_FILE}: unknown state format {state.get('format')!r}")
    state["progress"] = _from_json(state.get("progress", {}))
    return state


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        return load_file(str(path), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise FsI2PError(f"{path}: unreadable, truncated or damaged ({exc})") from None


def _step_of(folder: Path) -> int:
    """The step of a checkpoint folder whose files all read (snapshots are hard links: a damaged file damages
    every folder that shares it), or -1."""
    try:
        step = int(read_state(folder)["progress"].get("step", -1))
        _load_tensors(folder / STATE_TENSORS_FILE)
        load_weights(folder / MODEL_FILE)
        return step
    except (FsI2PError, AttributeError, TypeError, ValueError):
        return -1


def fallback_hint(damaged: Path) -> str:
    """"; the latest other checkpoint ..." naming the newest complete ``step-N`` / ``epoch-N`` folder beside a
    damaged checkpoint (and how to continue from it), or "" when there is none."""
    root = damaged.parent
    others = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(("step-", "epoch-"))
              and p.resolve() != damaged.resolve() and (p / MODEL_FILE).is_file()] if root.is_dir() else []
    steps = sorted(((_step_of(p), p) for p in others), key=lambda x: x[0], reverse=True)
    for step, folder in steps:
        if step >= 0:
            return (f"; the latest other checkpoint is {folder} (step {step}): continue from it with "
                    f"`fsi2p train --fork {folder} --out NEW_RUN`, or copy it over {damaged}")
    return "; no other checkpoint of this run was found"


def load_checkpoint(directory: str | os.PathLike, model: nn.Module, *,
                    optimizer: torch.optim.Optimizer | None = None, scheduler: Any | None = None,
                    rank: int = 0, restore_rng: bool = True, device: torch.device | None = None
                    ) -> dict[str, Any]:
    """Restore model (+ optimizer, scheduler, this rank's RNG) from a checkpoint folder; return its progress.

    The returned dict has ``progress`` (step, epoch, batch_in_epoch, ...), ``config`` (a :class:`Config`) and
    ``rng_restored`` (False when no RNG file matched this rank, e.g. after changing the world size).
    """
    d = resolve_checkpoint(directory)
    try:
        state = read_state(d)
        weights, cfg = load_weights(d / MODEL_FILE)
        tensors = _load_tensors(d / STATE_TENSORS_FILE) if optimizer is not None else {}
    except FsI2PError as exc:
        raise FsI2PError(f"{exc}{fallback_hint(d)}") from None
    load_model_state(model, weights, str(d / MODEL_FILE))
    if optimizer is not None:
        if "optimizer" not in state:
            raise FsI2PError(f"{d}: checkpoint has no optimizer state")
        try:
            optimizer.load_state_dict(optimizer_from_flat(tensors, state["optimizer"], optimizer.state_dict()))
        except (ValueError, KeyError) as exc:
            raise FsI2PError(f"{d}: optimizer state does not fit ({exc})") from None
    if scheduler is not None and "scheduler" in state:
        scheduler.load_state_dict(_from_json(state["scheduler"]))
    rng_restored = False
    if restore_rng:
        rng_path = d / RNG_FILE.format(rank=rank)
        if rng_path.is_file():
            restore_rng_state(load_file(str(rng_path)), device)
            rng_restored = True
    return {"progress": state["progress"], "config": cfg, "rng_restored": rng_restored,
            "config_dict": state.get("config")}

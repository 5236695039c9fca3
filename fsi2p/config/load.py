"""Named and file configs (YAML with ``inherit:``), ``key.sub=value`` overrides, YAML / JSON round trips."""

from __future__ import annotations

import copy
import dataclasses
import difflib
import importlib.resources
import json
import os
import typing
from pathlib import Path
from typing import Any

import yaml

from fsi2p.config.convert import (all_keys, coerce, config_from_dict, config_to_dict, dataclass_in, derive,
                                  field_types, is_union, unknown_key_message)
from fsi2p.config.schema import DERIVED_KEYS, LEGACY_KEYS, REMOVED_KEYS, Config
from fsi2p.config.validate import validate_config
from fsi2p.errors import FsI2PError

CONFIG_DIR_PACKAGE = "fsi2p"


def config_dir() -> Path:
    """The folder of shipped named configs (package data ``fsi2p/configs``)."""
    return Path(str(importlib.resources.files(CONFIG_DIR_PACKAGE).joinpath("configs")))


def available_configs() -> list[str]:
    """Names accepted by :func:`load_config` without a path."""
    d = config_dir()
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def _resolve(path_or_name: str | os.PathLike, relative_to: Path | None = None) -> Path:
    """A file path, a path relative to the including file, or a bare name of a shipped config."""
    text = str(path_or_name)
    candidates = [Path(text)]
    if relative_to is not None and not Path(text).is_absolute():
        candidates.insert(0, relative_to / text)
    is_name = os.sep not in text and "/" not in text and not text.endswith((".yaml", ".yml"))
    if is_name:
        if relative_to is not None:
            candidates.insert(0, relative_to / f"{text}.yaml")
        candidates.append(config_dir() / f"{text}.yaml")
    for c in candidates:
        if c.is_file():
            return c
    if is_name:
        names = available_configs()
        close = difflib.get_close_matches(text, names, n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise FsI2PError(f"config {text!r} not found: not a file and not a shipped config{hint}; "
                         f"shipped: {', '.join(names) or 'none'}")
    raise FsI2PError(f"{text}: config file not found")


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise FsI2PError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FsI2PError(f"{path}: cannot read ({exc})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise FsI2PError(f"{path}: a config must be a YAML mapping")
    return data


def _deep_merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``; mappings merge recursively, everything else (lists too) is replaced."""
    out = copy.deepcopy(base)
    for k, v in top.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _load_raw(path: Path, chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The file's mapping with its ``inherit:`` parents merged underneath (in order; later parents win)."""
    path = path.resolve()
    if path in chain:
        cycle = " -> ".join(str(p) for p in (*chain, path))
        raise FsI2PError(f"config inheritance cycle: {cycle}")
    data = _read_yaml(path)
    parents = data.pop("inherit", None)
    if parents is None:
        return data
    if isinstance(parents, str):
        parents = [parents]
    if not isinstance(parents, list) or not all(isinstance(p, str) for p in parents):
        raise FsI2PError(f"{path}: 'inherit' must be a config name/path or a list of them")
    merged: dict[str, Any] = {}
    for parent in parents:
        merged = _deep_merge(merged, _load_raw(_resolve(parent, path.parent), (*chain, path)))
    merged.pop("name", None)  # a child is its own config, not its parent
    return _deep_merge(merged, data)


def load_config(path_or_name: str | os.PathLike) -> Config:
    """Load a YAML config: a path, or a bare name of a shipped config (``fsi2p/configs/<name>.yaml``).

    ``inherit: other`` (or a list) merges the parent(s) underneath; keys missing everywhere keep the dataclass
    defaults. ``name`` defaults to the file's stem.
    """
    path = _resolve(path_or_name)
    raw = _load_raw(path)
    try:
        cfg = config_from_dict(raw)
    except FsI2PError as exc:
        raise FsI2PError(f"{path}: {exc}") from None
    if "name" not in raw:
        cfg.name = path.stem
    validate_config(cfg)
    return cfg


def save_config(cfg: Config, path: str | os.PathLike) -> None:
    """Write ``cfg`` as YAML (atomic), readable back with :func:`load_config`."""
    from fsi2p.atomic import write_text

    write_text(path, config_to_yaml(cfg))


class _Dumper(yaml.SafeDumper):
    """Block-style mappings, one-line lists (``image_size: [480, 640]``)."""


_Dumper.add_representer(list, lambda d, v: d.represent_sequence("tag:yaml.org,2002:seq", v, flow_style=True))


def config_to_yaml(cfg: Config) -> str:
    return yaml.dump(config_to_dict(cfg), Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=120)


def config_to_json(cfg: Config) -> str:
    """Compact JSON (stored in checkpoint metadata)."""
    return json.dumps(config_to_dict(cfg), separators=(",", ":"))


def config_from_json(text: str) -> Config:
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise FsI2PError(f"config JSON is not valid ({exc})") from None
    cfg = config_from_dict(data)
    validate_config(cfg)
    return cfg


# --------------------------------------------------------------------------------------------------------------------
# Overrides


def _parse_override(item: str) -> tuple[str, str]:
    if "=" not in item:
        raise FsI2PError(f"override {item!r} must look like key.sub=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key:
        raise FsI2PError(f"override {item!r} has no key")
    return key, raw.strip()


def apply_overrides(cfg: Config, overrides: list[str] | tuple[str, ...]) -> Config:
    """Return a copy of ``cfg`` with ``key.sub=value`` overrides applied in order.

    Values are parsed as YAML (``[120,160]``, ``null``, ``true``, ``3e-4``) and coerced to the field's type;
    string fields take the text as written. Unknown keys raise FsI2PError with close matches.
    """
    cfg = copy.deepcopy(cfg)
    known = all_keys(Config)
    for item in overrides:
        key, raw = _parse_override(item)
        key = LEGACY_KEYS.get(key, key)  # an old flat loss key names its new place
        if key in DERIVED_KEYS:
            raise FsI2PError(f"{key} follows {DERIVED_KEYS[key]}; set that instead")
        if key in REMOVED_KEYS:
            raise FsI2PError(f"{key}: this option was removed (it did not help; docs/lab/record.md has its results)")
        parts = key.split(".")
        obj: Any = cfg
        for i, part in enumerate(parts):
            if not (dataclasses.is_dataclass(obj) and part in field_types(type(obj))):
                raise FsI2PError(unknown_key_message(key, known))
            if i < len(parts) - 1:
                obj = getattr(obj, part)
        leaf = parts[-1]
        tp = field_types(type(obj))[leaf]
        try:
            value = yaml.safe_load(raw) if raw else None
        except yaml.YAMLError:
            value = raw
        if _accepts_str(tp) and isinstance(value, (int, float, bool)) and not isinstance(value, str):
            value = raw  # e.g. name=2024 stays the text "2024"
        if dataclass_in(tp) is not None and isinstance(value, dict):
            value = config_from_dict(_deep_merge(config_to_dict(getattr(obj, leaf)), value), tp, prefix=f"{key}.")
        setattr(obj, leaf, coerce(value, tp, key))
    derive(cfg)
    validate_config(cfg)
    return cfg


def _accepts_str(tp: Any) -> bool:
    if tp is str:
        return True
    return is_union(tp) and str in typing.get_args(tp) and not any(
        a in (int, float, bool) for a in typing.get_args(tp))


def get_value(cfg: Config, key: str) -> Any:
    """``get_value(cfg, "train.lr")``; unknown keys raise FsI2PError."""
    obj: Any = cfg
    for part in key.split("."):
        if not (dataclasses.is_dataclass(obj) and part in field_types(type(obj))):
            raise FsI2PError(unknown_key_message(key, all_keys(Config)))
        obj = getattr(obj, part)
    return obj


# --------------------------------------------------------------------------------------------------------------------
# Validation

"""Plain dicts <-> the config dataclasses, with each value coerced to its field's type (one error naming the key)."""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any, Literal, Union

from fsi2p.config.schema import DERIVED_KEYS, LEGACY_KEYS, REMOVED_INFERENCE_KEYS, REMOVED_KEYS, Config
from fsi2p.errors import FsI2PError

_PLAIN = (str, int, float, bool, type(None))


def config_to_dict(obj: Any) -> Any:
    """Dataclass (or nested value) -> plain dicts/lists/scalars that YAML and JSON write as is (tuples -> lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: config_to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not f.metadata.get("derived")}
    if isinstance(obj, (list, tuple)):
        return [config_to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): config_to_dict(v) for k, v in obj.items()}
    if isinstance(obj, _PLAIN):
        return obj
    raise TypeError(f"cannot serialise {type(obj).__name__} in a config")


def config_from_dict(data: dict[str, Any], cls: type = Config, prefix: str = "") -> Any:
    """Plain dict -> dataclass ``cls``; missing keys keep their defaults, unknown keys raise FsI2PError."""
    if not isinstance(data, dict):
        raise FsI2PError(f"{prefix or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = field_types(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs: dict[str, Any] = {}
    data = _nest_legacy_keys(data, prefix)
    for key, value in data.items():
        full = f"{prefix}{key}"
        if full in DERIVED_KEYS or _dropped(full, value):
            continue
        if key not in hints or key not in names:
            raise FsI2PError(unknown_key_message(full, all_keys(cls, prefix)))
        kwargs[key] = coerce(value, hints[key], full)
    out = cls(**kwargs)
    if cls is Config:
        derive(out)
    return out


def _dropped(key: str, value: Any) -> bool:
    """True for a key of :data:`REMOVED_KEYS` (an old file's); FsI2PError where its value would change what the
    stored weights compute."""
    if key not in REMOVED_KEYS:
        return False
    if key in REMOVED_INFERENCE_KEYS and value != REMOVED_KEYS[key]:
        raise FsI2PError(f"{key}={value!r}: this option was removed from fsi2p (docs/lab/record.md), and these "
                         f"weights were made with it; an earlier fsi2p version reads them")
    return True


def derive(cfg: Config) -> Config:
    """Fill in the derived keys (:data:`DERIVED_KEYS`): the image input channels from ``data.grayscale``."""
    cfg.model.backbone.image_in_channels = 1 if cfg.data.grayscale else 3
    return cfg


def _nest_legacy_keys(data: dict[str, Any], prefix: str) -> dict[str, Any]:
    """Move keys of :data:`LEGACY_KEYS` found at this level into their nested sections (old run configs)."""
    moved = {k: v for k, v in data.items() if f"{prefix}{k}" in LEGACY_KEYS}
    if not moved:
        return data
    out = {k: v for k, v in data.items() if k not in moved}
    for k, v in moved.items():
        section, leaf = LEGACY_KEYS[f"{prefix}{k}"][len(prefix):].split(".")
        out[section] = {**(out.get(section) or {}), leaf: v}
    return out


def field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def all_keys(cls: type, prefix: str = "") -> list[str]:
    """Every dotted key below ``cls`` (sections included)."""
    out: list[str] = []
    derived = {f.name for f in dataclasses.fields(cls) if f.metadata.get("derived")}
    for name, tp in field_types(cls).items():
        if name in derived:
            continue
        out.append(prefix + name)
        sub = dataclass_in(tp)
        if sub is not None:
            out.extend(all_keys(sub, f"{prefix}{name}."))
    return out


def dataclass_in(tp: Any) -> type | None:
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return tp
    return None


def unknown_key_message(key: str, known: list[str]) -> str:
    depth = key.count(".")
    same_depth = [k for k in known if k.count(".") == depth] or known
    close = difflib.get_close_matches(key, same_depth, n=3, cutoff=0.6)
    if not close:  # typo in the last part only: compare leaf names within the same section
        head, _, leaf = key.rpartition(".")
        siblings = [k for k in known if k.rpartition(".")[0] == head]
        leaves = difflib.get_close_matches(leaf, [k.rpartition(".")[2] for k in siblings], n=3, cutoff=0.5)
        close = [f"{head}.{x}" if head else x for x in leaves]
    hint = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
    return f"unknown config key {key!r}{hint}"


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (Union, types.UnionType)


# YAML 1.1 reads these words as booleans; a Literal field that has the word as a choice gets the word back
_YAML_BOOL_WORDS = {False: ("off", "no", "false"), True: ("on", "yes", "true")}


def coerce(value: Any, tp: Any, key: str) -> Any:
    """Check/convert ``value`` (parsed from YAML) to the annotated type ``tp``; raise FsI2PError naming ``key``."""
    bad = FsI2PError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if is_union(tp):
        return _coerce_union(value, tp, key, bad)
    if origin is Literal:
        return _coerce_literal(value, tp, key)
    sub = dataclass_in(tp)
    if sub is not None:
        if dataclasses.is_dataclass(value) and isinstance(value, sub):
            return value
        return config_from_dict(value, sub, prefix=f"{key}.")
    if origin in (list, tuple):
        return _coerce_sequence(value, tp, key, bad)
    scalar = _SCALARS.get(tp)
    if scalar is None:
        raise FsI2PError(f"{key}: unsupported config type {_type_name(tp)}")
    return scalar(value, bad)


def _coerce_union(value: Any, tp: Any, key: str, bad: FsI2PError) -> Any:
    args = typing.get_args(tp)
    if value is None or (isinstance(value, str) and value.lower() in ("none", "null") and type(None) in args):
        if type(None) in args:
            return None
        raise bad
    real = [a for a in args if a is not type(None)]
    if len(real) == 1:  # Optional[X]: X's own error is the informative one
        return coerce(value, real[0], key)
    for arg in real:
        try:
            return coerce(value, arg, key)
        except FsI2PError:
            continue
    raise bad


def _coerce_literal(value: Any, tp: Any, key: str) -> Any:
    choices = typing.get_args(tp)
    if isinstance(value, bool):  # `train.amp=off` arrives as False
        words = [w for w in _YAML_BOOL_WORDS[value] if w in choices]
        if words:
            return words[0]
    if value in choices:
        return value
    raise FsI2PError(f"{key}: expected one of {', '.join(repr(c) for c in choices)}, got {value!r}")


def _coerce_sequence(value: Any, tp: Any, key: str, bad: FsI2PError) -> Any:
    if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
        raise bad
    args = typing.get_args(tp)
    if typing.get_origin(tp) is list:
        item = args[0] if args else Any
        return [coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(coerce(v, args[0], f"{key}[{i}]") for i, v in enumerate(value))
    if args and len(args) != len(value):
        raise FsI2PError(f"{key}: expected {len(args)} values, got {len(value)} ({value!r})")
    return tuple(coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args or [Any] * len(value))))


def _to_bool(value: Any, bad: FsI2PError) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
        return value.lower() in ("true", "yes", "on", "1")
    raise bad


def _to_number(kind: type) -> Any:
    """int or float from a number or its text (PyYAML reads "1e-4", without a dot, as a string); never a bool."""
    def convert(value: Any, bad: FsI2PError) -> Any:
        if isinstance(value, bool):
            raise bad
        if kind is int and isinstance(value, float):
            if value.is_integer():
                return int(value)
            raise bad
        if isinstance(value, (int, float)):
            return kind(value)
        if isinstance(value, str):
            try:
                return kind(value)
            except ValueError:
                raise bad from None
        raise bad
    return convert


def _to_str(value: Any, bad: FsI2PError) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return str(value)
    raise bad


_SCALARS = {bool: _to_bool, int: _to_number(int), float: _to_number(float), str: _to_str}


# --------------------------------------------------------------------------------------------------------------------
# YAML files

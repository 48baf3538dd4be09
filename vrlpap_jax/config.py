"""Configs: frozen dataclasses built by one Python file per use under configs/.

A config file defines `get_config()` returning the config object. `load_config` finds it by
name (`tiny` -> configs/tiny.py) or path; `apply_overrides` changes single fields from the
command line (`train.learning_rate=3e-4`, `tiles.patch.size_px=32`); `save_config` writes the
resolved config as JSON next to an output, and `config_from_dict` reads it back.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import types
import typing
from pathlib import Path

import yaml

from vrlpap_jax.errors import ConfigError
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.validate import validate_config

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"


def config_path(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".py":
        return path
    return CONFIG_DIR / f"{name_or_path}.py"


def load_config(name_or_path: str = "default", overrides: typing.Sequence[str] = ()):
    """Runs the config file's `get_config()` and applies `overrides` ("a.b=value")."""
    path = config_path(name_or_path)
    if not path.is_file():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.py") if not p.stem.startswith("_"))
        raise ConfigError(f"{path}: no such config file (built-in configs: {', '.join(known)})")
    spec = importlib.util.spec_from_file_location(f"vrlpap_config_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path}: a config file must define get_config()")
    return apply_overrides(module.get_config(), overrides)


def _coerce(value: str, current, field: str):
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError as e:
        raise ConfigError(f"override {field}={value}: not a valid value ({e})") from e
    if isinstance(current, bool):
        if not isinstance(parsed, bool):
            raise ConfigError(f"override {field}={value}: expected true or false")
        return parsed
    if isinstance(current, int) and not isinstance(current, bool):
        if not isinstance(parsed, int) or isinstance(parsed, bool):
            raise ConfigError(f"override {field}={value}: expected an integer")
        return parsed
    if isinstance(current, float):
        if isinstance(parsed, bool) or not isinstance(parsed, int | float):
            raise ConfigError(f"override {field}={value}: expected a number")
        return float(parsed)
    if isinstance(current, tuple):
        if not isinstance(parsed, list) or (current and len(parsed) != len(current)):
            raise ConfigError(f"override {field}={value}: expected a list like {list(current)}")
        return tuple(type(c)(p) if current else p for c, p in zip(current or parsed, parsed, strict=False))
    if isinstance(current, str) or current is None:
        return value if isinstance(parsed, int | float | bool) or (parsed is None and current is not None) else parsed
    raise ConfigError(f"override {field}: cannot override a field of type {type(current).__name__}")


def _replace_path(obj, keys: list[str], value: str, full: str):
    if not dataclasses.is_dataclass(obj):
        raise ConfigError(f"override {full}: {'.'.join(keys)} is not inside a config section")
    names = {f.name for f in dataclasses.fields(obj)}
    if keys[0] not in names:
        raise ConfigError(f"override {full}: unknown field {keys[0]!r} (fields: {', '.join(sorted(names))})")
    current = getattr(obj, keys[0])
    new = _coerce(value, current, full) if len(keys) == 1 else _replace_path(current, keys[1:], value, full)
    return dataclasses.replace(obj, **{keys[0]: new})


def apply_overrides(config, overrides: typing.Sequence[str]):
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected field.path=value")
        key, value = item.split("=", 1)
        config = _replace_path(config, key.strip().split("."), value.strip(), item)
    return validate_config(config)  # every field's type and range, once the config is resolved


def config_to_dict(config) -> dict:
    return dataclasses.asdict(config)


def save_config(config, path: str | os.PathLike) -> Path:
    """Writes the resolved config as JSON (atomically)."""
    doc = {"type": f"{type(config).__module__}.{type(config).__qualname__}", "config": config_to_dict(config)}
    return atomic_write_text(path, json.dumps(doc, indent=2, default=str))


def config_from_dict(cls, data: dict, where: str = "config"):
    """Rebuilds a (nested) config dataclass of type `cls` from `config_to_dict` output."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(data) - names
    if unknown:
        raise ConfigError(f"{where}: unknown fields {sorted(unknown)} for {cls.__name__}")
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        kwargs[f.name] = _from_value(hints[f.name], data[f.name], f"{where}.{f.name}")
    return cls(**kwargs)


def _from_value(hint, value, where):
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return config_from_dict(hint, value, where)
    if origin is tuple:
        return tuple(value)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            if dataclasses.is_dataclass(arg) and isinstance(value, dict):
                return config_from_dict(arg, value, where)
        return tuple(value) if isinstance(value, list) else value
    return value

"""Configs: frozen dataclasses, one Python module per use, loaded by name.

Two kinds, one per side of the house (docs/architecture.md):

- the **robot config** (`RobotConfig`, here): camera, tiles, model, triplets, training, planner,
  bag import: everything a robot needs. Built-in ones are the modules `configs.robot.<name>`
  (default, tiny, full); loading one imports no simulator.
- the **experiment config** (`sim.config.ExperimentConfig`): a robot config plus the simulator
  and evaluation sections, in `configs.experiment.<name>`.

A config module defines `get_config()`. `load_config` finds it by name (`tiny` ->
configs.robot.tiny), by path to a `.py` file, or takes a `config.json` that `save_config` wrote
(the resolved config saved next to every output); `apply_overrides` changes single fields from
the command line (`train.learning_rate=3e-4`, `tiles.patch.size_px=32`).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import json
import os
import types
import typing
from pathlib import Path

import yaml

import configs
from vrlpap_jax.calibration import CameraConfig
from vrlpap_jax.errors import ConfigError
from vrlpap_jax.io.atomic import atomic_write_text
from vrlpap_jax.io.bags import BagImportConfig
from vrlpap_jax.models import ModelConfig
from vrlpap_jax.planner.config import PlannerConfig
from vrlpap_jax.projection import BevSpec, TileSpec
from vrlpap_jax.training import TrainConfig
from vrlpap_jax.triplets import TripletConfig
from vrlpap_jax.validate import validate_config


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Everything the robot side needs; each section is the config dataclass of the module that uses it,
    with its fields commented there."""

    seed: int = 0  # root of every random key in a run
    camera: CameraConfig = CameraConfig()  # the robot's camera (vrlpap_jax/calibration.py)
    bev: BevSpec = BevSpec()  # bird's-eye views for people to look at (vrlpap_jax/projection.py)
    tiles: TileSpec = TileSpec()  # patch size and the per-frame tile grid (vrlpap_jax/projection.py)
    planner: PlannerConfig = PlannerConfig()  # arcs, costs, robot limits, cost map (vrlpap_jax/planner/config.py)
    model: ModelConfig = ModelConfig()  # f_vis and J_c dimensions (vrlpap_jax/models.py)
    triplets: TripletConfig = TripletConfig()  # triplet mining from demos (vrlpap_jax/triplets.py)
    train: TrainConfig = TrainConfig()  # losses, optimiser, steps, checkpoints (vrlpap_jax/training.py)
    bag_import: BagImportConfig = BagImportConfig()  # ROS bag -> demos: rate, clocks, splits (vrlpap_jax/io/bags.py)


def robot_part(config) -> RobotConfig:
    """The RobotConfig inside a config of any kind (an experiment config extends it)."""
    if type(config) is RobotConfig:
        return config
    return RobotConfig(**{f.name: getattr(config, f.name) for f in dataclasses.fields(RobotConfig)})


def _config_module(name_or_path: str, package: str) -> types.ModuleType:
    path = Path(name_or_path)
    if path.suffix == ".py":
        if not path.is_file():
            raise ConfigError(f"{path}: no such config file")
        spec = importlib.util.spec_from_file_location(f"vrlpap_config_{path.stem}", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module
    known = configs.builtin(package)
    if name_or_path not in known:
        raise ConfigError(f"--config {name_or_path}: no such config (built-in: {', '.join(known)}; or a path to a "
                          f".py file defining get_config(), or to a config.json written by vrlpap)")
    return importlib.import_module(f"{package}.{name_or_path}")


def load_config(name_or_path: str = "default", overrides: typing.Sequence[str] = (), *,
                config_type: type = RobotConfig, package: str = "configs.robot"):
    """The config named `name_or_path` (a module of `package`, a .py file, or a saved config.json) as a
    `config_type`, with `overrides` ("a.b=value") applied. A richer config (an experiment config asked
    for as a robot config) gives its robot part."""
    if Path(name_or_path).suffix == ".json":
        config = read_saved_config(name_or_path, config_type)
    else:
        module = _config_module(name_or_path, package)
        if not hasattr(module, "get_config"):
            raise ConfigError(f"{module.__file__}: a config file must define get_config()")
        config = module.get_config()
        if config_type is RobotConfig and isinstance(config, RobotConfig):
            config = robot_part(config)
        elif type(config) is RobotConfig and issubclass(config_type, RobotConfig):
            config = config_type.extend(config)  # a robot config run with the default world-side sections
        if not isinstance(config, config_type):
            raise ConfigError(f"{module.__file__}: get_config() returned a {type(config).__name__}, expected a "
                              f"{config_type.__name__}")
    return apply_overrides(config, overrides)


def _coerce(value: str, current, hint, field: str):  # noqa: C901  # one branch per config field type
    """The override `value` read as the field's type: that of its current value, or where that is None,
    the non-None type of its annotation `hint` (`int | None` reads "3" as 3). "null" or "none" sets a
    field that may be None to None."""
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError as e:
        raise ConfigError(f"override {field}={value}: not a valid value ({e})") from e
    others = [a for a in typing.get_args(hint) if a is not type(None)]
    if len(others) < len(typing.get_args(hint)) and (parsed is None or value.strip().lower() == "none"):
        return None
    if current is None and len(others) == 1:
        current = _PROTOTYPES.get(typing.get_origin(others[0]) or others[0])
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


# A value of each type an override can take, standing in for a field that is None now.
_PROTOTYPES = {bool: False, int: 0, float: 0.0, str: "", tuple: ()}


def _replace_path(obj, keys: list[str], value: str, full: str):
    if not dataclasses.is_dataclass(obj):
        raise ConfigError(f"override {full}: {'.'.join(keys)} is not inside a config section")
    names = {f.name for f in dataclasses.fields(obj)}
    if keys[0] not in names:
        raise ConfigError(f"override {full}: unknown field {keys[0]!r} (fields: {', '.join(sorted(names))})")
    current = getattr(obj, keys[0])
    if len(keys) == 1:
        new = _coerce(value, current, typing.get_type_hints(type(obj))[keys[0]], full)
    else:
        new = _replace_path(current, keys[1:], value, full)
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


def read_saved_config(path: str | os.PathLike, config_type: type = RobotConfig):
    """A config.json written by `save_config`, as `config_type` (sections it does not have are dropped,
    so a saved experiment config serves as a robot config)."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError as e:
        raise ConfigError(f"{path}: no such config file") from e
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a config JSON written by vrlpap ({e})") from e
    if not isinstance(doc, dict) or not isinstance(doc.get("config"), dict):
        raise ConfigError(f"{path}: expected a JSON object with a \"config\" object (a config.json written by vrlpap)")
    names = {f.name for f in dataclasses.fields(config_type)}
    data = {k: v for k, v in doc["config"].items() if k in names or config_type is not RobotConfig}
    return config_from_dict(config_type, data, str(path))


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

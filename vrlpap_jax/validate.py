"""Config validation at the boundary: type and range rules declared on each config dataclass.

    @checked(at_least(1, "size_px"), above(0, "resolution_m"), within(0, 1, "min_validity", low_open=True))
    @dataclasses.dataclass(frozen=True)
    class PatchSpec: ...

`validate_config(config)` walks a resolved config once (after the config file, `--set` overrides
and command-line flags), checks every field's value against its type annotation (floats must be
finite, integers are not booleans, tuples have the annotated length) and every rule its section
declares, and raises ConfigError naming the field path, the value and the allowed range in one
line, e.g. `config field train.batch_size = -5: expected an integer >= 1`. Fields named `seed` or
ending in `_seed` must be non-negative integers everywhere (NumPy's generators refuse negative
seeds), so sections without a decorator are covered too.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any

from vrlpap_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Rule:
    """`ok(value)` must hold for each named field; `expected` says what is allowed."""

    fields: tuple[str, ...]
    ok: Callable[[Any], bool]
    expected: str
    refused: Any = None  # an example value the rule refuses (tests/test_cli_fuzz.py types it in)


@dataclasses.dataclass(frozen=True)
class Relation:
    """A rule between fields of one section: `ok(section)` must hold; reported on `field`."""

    field: str
    ok: Callable[[Any], bool]
    expected: Callable[[Any], str] | str


def checked(*rules: Rule | Relation):
    """Class decorator: attaches `rules` to a config dataclass for `validate_config`."""

    def attach(cls):
        cls.__config_rules__ = tuple(rules)
        return cls

    return attach


def _number(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def at_least(low, *fields: str) -> Rule:
    kind = "an integer" if isinstance(low, int) else "a number"
    return Rule(fields, lambda v: v >= low, f"{kind} >= {_number(low)}", refused=low - 1)


def above(low, *fields: str) -> Rule:
    return Rule(fields, lambda v: v > low, f"a number > {_number(low)}", refused=low)


def within(low, high, *fields: str, low_open: bool = False, high_open: bool = False) -> Rule:
    def ok(v):
        return (v > low if low_open else v >= low) and (v < high if high_open else v <= high)

    brackets = ("(" if low_open else "[", ")" if high_open else "]")
    return Rule(fields, ok, f"a number in {brackets[0]}{_number(low)}, {_number(high)}{brackets[1]}",
                refused=high + 1)


def odd_at_least(low: int, *fields: str) -> Rule:
    """An odd integer >= low (a filter's width in cells)."""
    return Rule(fields, lambda v: v >= low and v % 2 == 1, f"an odd integer >= {low}", refused=low + 1)


def one_of(choices: Sequence[str], *fields: str) -> Rule:
    return Rule(fields, lambda v: v in choices, f"one of {', '.join(map(str, choices))}", refused="no-such-choice")


def each(rule: Rule, non_empty: bool = False) -> Rule:
    """The rule applied to every entry of a tuple field (optionally: at least one entry)."""
    return Rule(rule.fields, lambda v: (len(v) > 0 or not non_empty) and all(rule.ok(x) for x in v),
                ("a non-empty list, " if non_empty else "a list, ") + f"each entry {rule.expected}",
                refused=None if rule.refused is None else (rule.refused,))


def increasing(*fields: str) -> Rule:
    """A (low, high) pair with low < high (a metric range)."""
    return Rule(fields, lambda v: v[0] < v[1], "a pair [low, high] with low < high", refused=(2.0, 1.0))


def seed_field(name: str) -> bool:
    return name == "seed" or name.endswith("_seed")


# --------------------------------------------------------------------------- the walk


def validate_config(config, path: str = ""):
    """Checks a (nested) config dataclass; returns it unchanged, or raises ConfigError."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        where = path or "config"
        raise ConfigError(f"{where}: expected a config dataclass (what get_config() returns), "
                          f"got {type(config).__name__} {config!r:.60}")
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        field_path = f"{path}.{f.name}" if path else f.name
        problem = _type_problem(hints.get(f.name, Any), value)
        if problem:
            _fail(field_path, value, problem)
        if seed_field(f.name) and isinstance(value, int) and value < 0:
            _fail(field_path, value, "an integer >= 0 (a random seed)")
        if dataclasses.is_dataclass(value):
            validate_config(value, field_path)
    for rule in getattr(type(config), "__config_rules__", ()):
        _apply(rule, config, path)
    return config


def _apply(rule: Rule | Relation, section, path: str) -> None:
    prefix = f"{path}." if path else ""
    if isinstance(rule, Relation):
        if not rule.ok(section):
            expected = rule.expected(section) if callable(rule.expected) else rule.expected
            _fail(prefix + rule.field, getattr(section, rule.field), expected)
        return
    for name in rule.fields:
        value = getattr(section, name)
        if value is not None and not rule.ok(value):
            _fail(prefix + name, value, rule.expected)


def _fail(field_path: str, value, expected: str):
    shown = list(value) if isinstance(value, tuple) else value
    raise ConfigError(f"config field {field_path} = {shown!r}: expected {expected}")


def _type_problem(hint, value) -> str | None:  # noqa: C901  # one branch per config field type
    """What is wrong with `value` for the annotation `hint` (None: nothing)."""
    if hint is Any:
        return None
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        problems = [_type_problem(a, value) for a in args]
        if any(p is None for p in problems):
            return None
        return " or ".join(p for p in problems if p)
    if hint is type(None):
        return None if value is None else "none"
    if dataclasses.is_dataclass(hint):
        return None if isinstance(value, hint) else f"a {hint.__name__} section"
    if hint is bool:
        return None if isinstance(value, bool) else "true or false"
    if hint is int:
        return None if isinstance(value, numbers.Integral) and not isinstance(value, bool) else "an integer"
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            return "a number"
        return None if math.isfinite(value) else "a finite number"
    if hint is str:
        return None if isinstance(value, str) else "a string"
    if origin is tuple:
        return _tuple_problem(args, value)
    return None


def _tuple_problem(args: tuple, value) -> str | None:
    if not isinstance(value, tuple):
        return "a list"
    if len(args) == 2 and args[1] is Ellipsis:
        inner = [_type_problem(args[0], v) for v in value]
        bad = next((p for p in inner if p), None)
        return f"a list, each entry {bad}" if bad else None
    if len(value) != len(args):
        return f"a list of {len(args)} entries"
    bad = next((p for p in (_type_problem(a, v) for a, v in zip(args, value, strict=True)) if p), None)
    return f"a list of {len(args)} entries, each {bad}" if bad else None

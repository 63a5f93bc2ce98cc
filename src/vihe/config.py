"""Typed, locked configuration: frozen dataclasses built from dicts, JSON files and ``--set`` overrides.

Keys are locked (as robomimic's): an unknown key anywhere, in a file or an override, is a
:class:`ConfigError` that names the key path and suggests the closest valid key. Values are
checked against the field's annotation (bool, int, float, str, Literal, tuples, nested configs,
``X | None``), so ``--set model.depth=eight`` fails at parse time, not in the middle of training.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from vihe.errors import ConfigError
from vihe.io import write_json

C = TypeVar("C")


def _type_hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _describe(tp) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against annotation ``tp`` (converting lists to tuples, ints to floats)."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(value, option, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: {value!r} matches none of {_describe(tp)}")
    if origin is typing.Literal:
        allowed = typing.get_args(tp)
        if value not in allowed:
            raise ConfigError(f"{where}: expected one of {', '.join(map(repr, allowed))}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported config type {_describe(tp)}")  # pragma: no cover


def _unknown(key: str, valid: list[str], where: str) -> ConfigError:
    close = difflib.get_close_matches(key, valid, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else f"; valid keys: {', '.join(valid)}"
    return ConfigError(f"{where + '.' if where else ''}{key}: unknown config key{hint}")


def from_dict(cls: type[C], data: dict, where: str = "") -> C:
    """Build config ``cls`` from a (possibly partial) dict; missing keys keep their defaults."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or cls.__name__}: expected a mapping, got {type(data).__name__}")
    hints = _type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    kwargs = {}
    for key, value in data.items():
        if key not in names:
            raise _unknown(key, names, where)
        kwargs[key] = _coerce(value, hints[key], f"{where}.{key}" if where else key)
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or cls.__name__}: {exc}") from exc


def to_dict(config) -> dict:
    """Plain nested dict (tuples as lists), ready for JSON."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        return v

    return plain(config)


def _parse_value(text: str) -> Any:
    """``--set`` values are JSON (numbers, true/false, null, lists); anything else is a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(config: C, overrides: list[str]) -> C:
    """Apply ``key.sub=value`` overrides; every key path is checked and every value typed."""
    data = to_dict(config)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"overrides {item!r}: expected key=value", param="overrides")
        path, text = item.split("=", 1)
        keys = path.strip().split(".")
        node, cls, where = data, type(config), ""
        for key in keys[:-1]:
            names = [f.name for f in dataclasses.fields(cls)]
            if key not in names:
                raise _unknown(key, names, where)
            sub = _type_hints(cls)[key]
            if not dataclasses.is_dataclass(sub):
                raise ConfigError(f"{where + '.' if where else ''}{key}: is a value, not a section")
            node, cls, where = node[key], sub, f"{where}.{key}" if where else key
        names = [f.name for f in dataclasses.fields(cls)]
        if keys[-1] not in names:
            raise _unknown(keys[-1], names, where)
        node[keys[-1]] = _parse_value(text)
    return from_dict(type(config), data)


def save_json(config, path: str | Path) -> None:
    """Write the config as JSON atomically."""
    write_json(path, to_dict(config))


def load_json(cls: type[C], path: str | Path, migrate=None) -> C:
    """Read a config JSON file (``migrate``: a function from the file's dict to the current
    layout, for saved configs); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON ({exc})") from exc
    try:
        if not isinstance(data, dict):
            raise ConfigError("expected a JSON object")
        return from_dict(cls, migrate(data) if migrate else data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc

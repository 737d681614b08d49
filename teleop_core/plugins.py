"""The plug-in registry: leader devices and follower backends, found through entry points.

A third party adds one with a pip install that declares it under ``telescale.leaders`` or
``telescale.followers``. Backends are imported only when asked for. Options come as strings
(``KEY=VALUE`` flags) or TOML values and are converted to the config dataclass's field types.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Iterable, Mapping
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from robots.base import FollowerBackend, LeaderDevice

FOLLOWERS = "telescale.followers"
LEADERS = "telescale.leaders"


def installed(group: str) -> list[str]:
    return sorted(ep.name for ep in entry_points(group=group))


def load(group: str, name: str) -> type:
    found = [ep for ep in entry_points(group=group) if ep.name == name]
    if not found:
        raise ValueError(
            f"unknown {group.rsplit('.', 1)[1][:-1]} {name!r}; installed: {', '.join(installed(group))}"
        )
    return found[0].load()


def parse_options(options: Iterable[str] | Mapping[str, Any] | None) -> dict[str, Any]:
    if options is None:
        return {}
    if isinstance(options, Mapping):
        return dict(options)
    parsed = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep:
            raise ValueError(f"options take KEY=VALUE, got {option!r}")
        parsed[key.strip().replace("-", "_")] = value.strip()
    return parsed


def make_config(config_class: type, options: Mapping[str, Any]) -> Any:
    """Build a config dataclass from options, converting strings to each field's type."""
    hints = typing.get_type_hints(config_class)
    fields = {f.name for f in dataclasses.fields(config_class) if f.init}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise ValueError(
            f"{config_class.__name__} has no option {unknown}; options: {', '.join(sorted(fields))}"
        )
    values = {}
    for key, value in options.items():
        try:
            values[key] = _convert(value, hints[key])
        except (TypeError, ValueError):
            raise ValueError(f"{config_class.__name__}.{key}: cannot use {value!r} as {hints[key]}") from None
    return config_class(**values)


def _convert(value: Any, hint: Any) -> Any:
    if not isinstance(value, str):
        return value
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return None if value.lower() in ("", "none") else _convert(value, args[0])
    if origin is tuple:
        inner = typing.get_args(hint)[0]
        return tuple(_convert(part, inner) for part in value.split(",") if part)
    if hint is bool:
        if value.lower() not in ("1", "0", "true", "false", "yes", "no"):
            raise ValueError(value)
        return value.lower() in ("1", "true", "yes")
    if hint in (int, float, str):
        return hint(value)
    if hint is Path:
        return Path(value)
    raise TypeError(hint)


def make_follower(name: str, options: Mapping[str, Any]) -> FollowerBackend:
    backend_class = load(FOLLOWERS, name)
    return backend_class(make_config(backend_class.config_class, options))


def make_leader(name: str, options: Mapping[str, Any]) -> LeaderDevice:
    device_class = load(LEADERS, name)
    return device_class(make_config(device_class.config_class, options))

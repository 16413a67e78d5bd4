"""Stage configurations from TOML files and options, checked key by key (see `soundservo.pipeline`).

A config is a frozen dataclass. `build_config` fills it from a mapping (a TOML section, then command
line options on top), checking every key and type, so a typo in a file is an error that names the
file and the key instead of a silently ignored setting.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from soundservo.errors import BadInput
from soundservo.settings import OFF, declarations

__all__ = ["OFF", "build_config", "config_dict", "load_toml"]


C = TypeVar("C")


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; a missing or malformed file is BadInput naming it."""
    import tomllib  # here: most runs read no file, and need not pay for the parser's import

    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as err:
        raise BadInput(f"{path}: no such file") from err
    except OSError as err:
        raise BadInput(f"{path}: cannot read ({err.strerror})") from err
    except tomllib.TOMLDecodeError as err:
        raise BadInput(f"{path}: not valid TOML ({err})") from err


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None or (value == OFF and type(None) in typing.get_args(hint)):
            return None  # TOML has no null: "off" turns an optional setting off
        return _coerce(value, args[0], where) if len(args) == 1 else value
    if origin is tuple:
        (inner, *rest) = typing.get_args(hint) or (Any,)
        if not isinstance(value, (list, tuple)):
            raise BadInput(f"{where}: expected a list, got {value!r}")
        if rest != [Ellipsis] and len(value) != 1 + len(rest):  # tuple[float, float]: exactly two
            raise BadInput(f"{where}: expected {1 + len(rest)} values, got {len(value)}: {value!r}")
        return tuple(_coerce(v, inner, where) for v in value)
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        try:
            return hint(value)
        except ValueError:
            choices = ", ".join(repr(m.value) for m in hint)  # type: ignore[var-annotated]
            raise BadInput(f"{where}: expected one of {choices}, got {value!r}") from None
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise BadInput(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise BadInput(f"{where}: must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise BadInput(f"{where}: expected an integer, got {value!r}")
        return int(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise BadInput(f"{where}: expected true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise BadInput(f"{where}: expected a string, got {value!r}")
        return value
    return value


def _sub_source(source: str, key: str) -> str:
    """The name of a layer's sub-table: "c.toml: [track]" -> "c.toml: [track.grid]"."""
    return f"{source[:-1]}.{key}]" if source.endswith("]") else f"{source}: [{key}]"


def build_config(cls: type[C], *layers: tuple[str, Mapping[str, Any] | None]) -> C:
    """Build `cls` from its defaults overlaid by each (source name, mapping) layer in turn.

    Unknown keys, wrong types and values the dataclass rejects (ValueError in __post_init__) raise
    BadInput naming the source and the key. Keys may use '-' or '_'. A field whose type is itself a
    config dataclass (a group, TOML sub-table) is built the same way from the layers' sub-tables.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    values: dict[str, Any] = {}
    groups: dict[str, list[tuple[str, Mapping[str, Any]]]] = {}
    origin: dict[str, str] = {}  # the layer each value came from
    for source, mapping in layers:
        for key, value in (mapping or {}).items():
            name = key.replace("-", "_")
            if name not in fields:
                known = sorted(f for f in fields if declarations(cls)[f].kind != "derived")  # derived: [model]'s
                raise BadInput(f"{source}: unknown setting {key!r} (known: {', '.join(known)})")
            if dataclasses.is_dataclass(hints[name]):
                if not isinstance(value, Mapping):
                    raise BadInput(f"{_sub_source(source, key)} must be a table, got {value!r}")
                groups.setdefault(name, []).append((_sub_source(source, key), value))
                continue
            # an explicit None (a log's parameters) is kept; options not given are dropped before
            values[name] = None if value is None else _coerce(value, hints[name], f"{source}: {key}")
            origin[name] = source
    for name, sub_layers in groups.items():
        values[name] = build_config(hints[name], *sub_layers)
    given = [source for source, mapping in layers if mapping]
    where = given[-1] if given else cls.__name__
    try:
        return cls(**values)
    except BadInput as err:  # the config's own range checks do not know where the values came from
        where = origin.get(str(err).split(" ", 1)[0], where)  # a bound's message starts with its field
        raise err if str(err).startswith(where) else BadInput(f"{where}: {err}") from err
    except (ValueError, TypeError) as err:
        raise BadInput(f"{where}: {err}") from err


def _plain(value: Any) -> Any:
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):  # a group (a sub-table)
        return {k: _plain(v) for k, v in value.items()}
    return list(value) if isinstance(value, tuple) else value


def config_dict(config: Any) -> dict[str, Any]:
    """A config as a JSON-friendly dict (for the log's metadata); enums as their values."""
    return {k: _plain(v) for k, v in dataclasses.asdict(config).items()}

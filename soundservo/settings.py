"""Settings declared once: each field of a stage's config says its default, paper value, unit, bounds and help.

A config is a frozen dataclass that subclasses `Settings`; each field is declared with `setting()` (a
value a preset or a `--config` file may set), `derived()` (filled by `soundservo.pipeline` from another
table, e.g. d and c from `[model]`), `run_value()` (belongs to one run: the goal, the number of sources)
or `group()` (a nested config, a TOML sub-table such as `[track.grid]`). From these declarations come:

- the checks: `Settings.__post_init__` coerces enum values and tuples and checks every bound, then calls
  the class's own `validate()` for rules that tie several fields together;
- both presets (`soundservo.presets`): `default` is the declared defaults, `paper` the declared paper values;
- `soundservo presets`, each command's `--help` (`soundservo.cli.options.setting_option`), the TOML schema
  (`soundservo.config.build_config`) and the reference table in docs/design.md (`python -m soundservo.settings
  --write`).

Example::

    @dataclass(frozen=True)
    class TrackerConfig(Settings):
        gate: float = setting(2.5, paper=1.5, unit="samples", gt=0, help="Half-width of each gate.")
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import re
import sys
import types
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from soundservo.errors import BadInput

__all__ = [
    "OFF",
    "Setting",
    "Settings",
    "declarations",
    "derived",
    "group",
    "markdown_table",
    "paper_values",
    "run_value",
    "setting",
]

_KEY = "soundservo.setting"
# How None (an optional setting turned off) is written: TOML has no null, `--help` and the docs print it.
OFF = "off"


@dataclass(frozen=True)
class Setting:
    """One declared setting.

    Attributes:
        default: the value of the `default` preset (the best measured).
        paper: the value of the `paper` preset (the paper's, or the feature off where the paper has none).
        help: one line for `--help`, `soundservo presets` and the docs.
        unit: the SI unit, or a count ("samples", "windows"); "" for a choice or a plain number.
        ge, gt, le, lt: bounds (>=, >, <=, <); None = unbounded on that side. Checked on every element of a
            tuple, never on None (a field typed `X | None` is off when None).
        kind: "setting", "derived" (filled from table `source`), "run" (one run's value) or "group".
        source: for a derived field, the table it is filled from.
    """

    default: Any
    paper: Any = None
    help: str = ""
    unit: str = ""
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    kind: str = "setting"
    source: str = ""

    def bounds_text(self) -> str:
        """The bounds as written in the docs, e.g. '> 0', '[0, 1)'."""
        low = f"[{self.ge:g}" if self.ge is not None else f"({self.gt:g}" if self.gt is not None else None
        high = f"{self.le:g}]" if self.le is not None else f"{self.lt:g})" if self.lt is not None else None
        if low and high:
            return f"{low}, {high}"
        if low:
            return f">= {self.ge:g}" if self.ge is not None else f"> {self.gt:g}"
        if high:
            return f"<= {self.le:g}" if self.le is not None else f"< {self.lt:g}"
        return ""

    def requirement(self) -> str:
        """The bounds as an error says them: 'in [0, 1)', '> 0'."""
        text = self.bounds_text()
        return f"in {text}" if text.startswith(("[", "(")) else text

    def check(self, name: str, value: Any) -> None:
        """Raise BadInput when `value` (or an element of a tuple) is outside the bounds or not finite."""
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if v is None or isinstance(v, (bool, str, enum.Enum)) or not isinstance(v, (int, float)):
                continue
            if isinstance(v, float) and not math.isfinite(v):
                raise BadInput(f"{name} must be finite, got {value!r}")
            if not self._within(v):
                raise BadInput(f"{name} must be {self.requirement()}, got {value!r}")

    def _within(self, v: float) -> bool:
        return not (
            (self.ge is not None and v < self.ge)
            or (self.gt is not None and v <= self.gt)
            or (self.le is not None and v > self.le)
            or (self.lt is not None and v >= self.lt)
        )


def setting(
    default: Any,
    *,
    paper: Any,
    help: str,
    unit: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """Declare a setting: a dataclass field whose metadata is its `Setting`."""
    decl = Setting(default, paper, help, unit, ge, gt, le, lt)
    return dataclasses.field(default=default, metadata={_KEY: decl})


def derived(
    default: Any,
    *,
    source: str,
    help: str,
    unit: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """Declare a field filled from another table (`source`) by `soundservo.pipeline`; no preset sets it."""
    decl = Setting(default, default, help, unit, ge, gt, le, lt, kind="derived", source=source)
    return dataclasses.field(default=default, metadata={_KEY: decl})


def run_value(
    default: Any,
    *,
    help: str,
    unit: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """Declare a value of one run (the goal, the number of sources): set by options, never by a preset."""
    decl = Setting(default, default, help, unit, ge, gt, le, lt, kind="run")
    return dataclasses.field(default=default, metadata={_KEY: decl})


def group(cls: type, *, help: str) -> Any:
    """Declare a nested config (a TOML sub-table), e.g. `grid: GridConfig = group(GridConfig, help=...)`."""
    decl = Setting(None, None, help, kind="group")
    return dataclasses.field(default_factory=cls, metadata={_KEY: decl})


@functools.cache
def declarations(cls: type) -> dict[str, Setting]:
    """Every init field of `cls` with its declaration; a field without one is a TypeError (declare it)."""
    out: dict[str, Setting] = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if _KEY not in f.metadata:
            raise TypeError(f"{cls.__name__}.{f.name} has no declaration (use soundservo.settings.setting)")
        out[f.name] = f.metadata[_KEY]
    return out


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _enum_of(hint: Any) -> type[enum.Enum] | None:
    args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    return next((a for a in args if isinstance(a, type) and issubclass(a, enum.Enum)), None)


def _tuple_of_floats(hint: Any) -> bool:
    args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    return any(typing.get_origin(a) is tuple and float in typing.get_args(a) for a in args)


class Settings:
    """Base of every config dataclass: checks the declared bounds, then `validate()`.

    Enum fields given as their value (a TOML string) become the enum; a tuple of floats is made of floats.
    """

    def __post_init__(self) -> None:
        cls = type(self)
        hints = _hints(cls)
        for name, decl in declarations(cls).items():
            value = getattr(self, name)
            kind = _enum_of(hints[name])
            if kind is not None and value is not None and not isinstance(value, kind):
                try:
                    object.__setattr__(self, name, kind(value))
                except ValueError:
                    choices = " or ".join(repr(m.value) for m in kind)
                    raise BadInput(f"{name} must be {choices}, got {value!r}") from None
            elif _tuple_of_floats(hints[name]) and value is not None:
                object.__setattr__(self, name, tuple(float(v) for v in value))
            decl.check(name, getattr(self, name))
        self.validate()

    def validate(self) -> None:
        """Rules that tie several fields together; raise BadInput. Nothing by default."""


def paper_values(cls: type) -> dict[str, Any]:
    """The `paper` preset's table for `cls`: every setting's paper value, groups as sub-tables."""
    out: dict[str, Any] = {}
    hints = _hints(cls)
    for name, decl in declarations(cls).items():
        if decl.kind == "setting":
            out[name] = decl.paper.value if isinstance(decl.paper, enum.Enum) else decl.paper
        elif decl.kind == "group":
            out[name] = paper_values(hints[name])
    return out


def walk(cls: type, prefix: str = "") -> Iterator[tuple[str, type, str, Setting]]:
    """(dotted path, config class, field name, declaration) of every setting of `cls`, groups flattened."""
    hints = _hints(cls)
    for name, decl in declarations(cls).items():
        if decl.kind == "group":
            yield from walk(hints[name], f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", cls, name, decl


def value_text(value: Any, unit: str = "") -> str:
    """A value as `--help` and the docs write it: 'off' for None, enums by value, numbers with %g."""
    if value is None:
        return OFF
    if isinstance(value, enum.Enum):
        return str(value.value)
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return ",".join(value_text(v) for v in value)
    text = f"{value:.6g}" if isinstance(value, float) else str(value)
    return f"{text} {unit}".rstrip() if unit and unit not in ("samples", "windows") else text


def _type_text(hint: Any) -> str:
    kind = _enum_of(hint)
    if kind is not None:
        return " \\| ".join(f"`{m.value}`" for m in kind)
    text = re.sub(r"\b(?:typing|builtins)\.", "", getattr(hint, "__name__", None) or str(hint))
    return text.replace("|", "\\|").replace("NoneType", "None")


def markdown_table() -> str:
    """The settings reference: one row per setting of every table, from the declarations."""
    from soundservo.pipeline import SECTIONS

    lines = []
    for section, cls in SECTIONS.items():
        lines += [f"### [{section}]", "", "| setting | type | default | paper | unit | bounds | meaning |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for path, owner, name, decl in walk(cls):
            if decl.kind != "setting":
                continue
            hint = _hints(owner)[name]
            row = [f"`{path}`", _type_text(hint), value_text(decl.default), value_text(decl.paper), decl.unit,
                   decl.bounds_text(), decl.help.replace("|", "\\|")]  # fmt: skip
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


BEGIN = "<!-- BEGIN GENERATED SETTINGS (python -m soundservo.settings) -->"
END = "<!-- END GENERATED SETTINGS -->"
DESIGN = Path(__file__).resolve().parent.parent / "docs" / "design.md"


def render_design(text: str) -> str:
    """`text` (docs/design.md) with the table between its markers regenerated."""
    head, sep, rest = text.partition(BEGIN)
    _old, sep2, tail = rest.partition(END)
    if not (sep and sep2):
        raise ValueError(f"{DESIGN}: the markers {BEGIN!r} and {END!r} are missing")
    return f"{head}{BEGIN}\n{markdown_table()}{END}{tail}"


def main(argv: list[str]) -> int:
    """`python -m soundservo.settings [--write]`: print the table, or refresh it in docs/design.md."""
    if "--write" in argv:
        DESIGN.write_text(render_design(DESIGN.read_text()))
        print(f"{DESIGN}: settings reference written")
    else:
        print(markdown_table())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

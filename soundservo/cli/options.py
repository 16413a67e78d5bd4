"""Options shared by every subcommand, defined once (input and output logs, config, overwrite)."""

from __future__ import annotations

import enum
import math
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from soundservo.errors import BadInput
from soundservo.presets import PRESETS
from soundservo.settings import OFF

if TYPE_CHECKING:
    from soundservo.pipeline import Layer, PipelineConfig
    from soundservo.settings import Setting

__all__ = [
    "SECONDS",
    "config_option",
    "field_option",
    "float_list",
    "input_log",
    "output_log",
    "overwrite_option",
    "passthrough_option",
    "pipeline_config",
    "pipeline_options",
    "preset_option",
    "stage_options",
]

F = Callable[..., Any]


def _check_input(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    if value is None or value == "-":
        return value
    p = Path(value)
    if not p.exists():
        raise BadInput(f"{value}: no such file")
    if p.is_dir():
        raise BadInput(f"{value}: is a directory, not a log")
    return value


class PositiveSeconds(click.ParamType):
    """A duration in seconds: a finite number above 0 (-5, 0, nan and inf are refused)."""

    name = "seconds"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        try:
            seconds = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number of seconds", param, ctx)
        if not (math.isfinite(seconds) and seconds > 0):
            self.fail(f"{value!r} is not a positive, finite number of seconds", param, ctx)
        return seconds


SECONDS = PositiveSeconds()


def input_log(name: str = "input", required: bool = True) -> Callable[[F], F]:
    """A positional input log: a path, or '-' for a stream on standard input."""
    return click.argument(name, metavar="LOG", required=required, callback=_check_input)


def float_list(ctx: click.Context, param: click.Parameter, value: str | None) -> tuple[float, ...] | None:
    """Callback: '1e-4,-2e-4' -> (1e-4, -2e-4)."""
    if value is None:
        return None
    try:
        return tuple(float(v) for v in value.split(","))
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {value!r}") from None


def output_log(f: F) -> F:
    return click.option(
        "-o",
        "--output",
        required=True,
        metavar="LOG",
        help="Output MCAP log: a path (chunked, indexed; zstd unless it carries /audio) or '-' for a stream on "
        "standard output.",
    )(f)


def overwrite_option(f: F) -> F:
    return click.option("--overwrite", is_flag=True, help="Replace the output file if it exists.")(f)


def passthrough_option(f: F) -> F:
    return click.option(
        "--passthrough/--no-passthrough",
        default=True,
        show_default=True,
        help="Copy the input log's topics to the output, so the last log of a chain holds every stage; "
        "the topics this stage writes are not copied but replaced by its own.",
    )(f)


def config_option(f: F) -> F:
    return click.option(
        "--config",
        "config_file",
        metavar="TOML",
        type=click.Path(dir_okay=False),
        help="TOML file of parameters, one table per stage ([tdoa], [track], ...); options override it.",
    )(f)


def preset_option(f: F) -> F:
    return click.option(
        "--preset",
        type=click.Choice(list(PRESETS)),
        help="Start from this preset: default (the best measured) or paper (the paper's values); "
        'a --config file may say preset = "..."; `soundservo presets` lists them. [default: default]',
    )(f)


def stage_options(f: F) -> F:
    """The options every log-to-log stage takes: --preset, --config, -o/--output, --overwrite, --passthrough."""
    for option in (passthrough_option, overwrite_option, output_log, config_option, preset_option):
        f = option(f)
    return f


def _section_class(section: str) -> type:
    from soundservo.pipeline import SECTIONS

    return SECTIONS[section]


def setting_option(section: str, name: str, *flags: str, help: str | None = None, **kwargs: Any) -> Callable[[F], F]:
    """A click option for one declared setting: its type (choices from the field's enum), its help (the
    declaration's, unless `help` says more) and its `[default: ...]`, all from the declaration, so `--help`
    cannot drift. `name` may be dotted into a group ("grid.sigma").

    The option's value goes to `options[section][name]` via `pipeline_options`; None = not given.
    """
    from soundservo.settings import _hints, declarations, value_text

    cls = _section_class(section)
    *groups, leaf = name.split(".")
    for g in groups:
        cls = _hints(cls)[g]
    decl = declarations(cls)[leaf]
    hint = _hints(cls)[leaf]
    args = [a for a in typing.get_args(hint) if a is not type(None)] or [hint]
    kind = args[0]
    flags = flags or (f"--{leaf.replace('_', '-')}",)
    if isinstance(kind, type) and issubclass(kind, enum.Enum):
        kwargs.setdefault("type", click.Choice([m.value for m in kind]))
    elif kind in (int, float) and "callback" not in kwargs:
        kwargs.setdefault("type", SettingNumber(kind, decl, optional=type(None) in typing.get_args(hint)))
    elif "callback" in kwargs:
        kwargs["callback"] = _within_bounds(kwargs["callback"], decl)
    text = f"{help or decl.help} [default: {value_text(decl.default, decl.unit)}]"
    dest = f"{section}__{name.replace('.', '__')}"
    return click.option(*flags, dest, help=text, **kwargs)


class SettingNumber(click.ParamType):
    """The number of one declared setting, checked against the declaration's bounds as it is parsed, so
    that a bad value is an error naming its flag; `off` turns an optional setting off (None)."""

    def __init__(self, kind: type[int] | type[float], decl: Setting, *, optional: bool) -> None:
        self.kind, self.decl, self.optional = kind, decl, optional
        self.name = "integer" if kind is int else "float"

    def get_metavar(self, param: click.Parameter, ctx: click.Context) -> str:
        return f"{self.name.upper()}{'|off' if self.optional else ''}"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        if self.optional and value == OFF:
            return OFF  # the options layer's word for None (TOML has no null): `config._coerce`
        flag = _flag(param)
        try:
            number = self.kind(value)
        except (TypeError, ValueError):
            what = "an integer" if self.kind is int else "a number"
            raise BadInput(f"{flag}: expected {what}{' or off' if self.optional else ''}, got {value!r}") from None
        self.decl.check(f"{flag}:", number)
        return number


def _flag(param: click.Parameter | None) -> str:
    """The option's long flag, as a message names it."""
    if param is None:
        return "value"
    return max(param.opts, key=len)


def _within_bounds(callback: Callable[..., Any], decl: Setting) -> Callable[..., Any]:
    """`callback`, then the declaration's bounds on what it made (each element of a tuple)."""

    def checked(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
        value = callback(ctx, param, value)
        if value is not None:
            decl.check(f"{_flag(param)}:", value)
        return value

    return checked


field_option = setting_option  # the name the commands use


def pipeline_options(options: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The `field_option` values of a command, as tables: {"tdoa": {"pooling": "sum"}, ...}, None dropped."""
    tables: dict[str, dict[str, Any]] = {}
    for key, value in options.items():
        parts = key.split("__")
        if len(parts) < 2 or value is None:
            continue
        section, *groups, name = parts
        table = tables.setdefault(section, {})
        for g in groups:
            table = table.setdefault(g, {})
        table[name] = value
    return tables


def pipeline_config(
    preset: str | None,
    config_file: str | None,
    options: Mapping[str, Mapping[str, Any]],
    *,
    before: tuple[Layer, ...] = (),
    fixed: Layer | None = None,
) -> PipelineConfig:
    """The one config path of a command: preset, `before` (a scenario, a log's own parameters), the
    `--config` file, then the options; checked before any output exists."""
    from soundservo.pipeline import file_layer, resolve_config

    layers = [*before, *([file_layer(config_file)] if config_file else []), ("options", options)]
    return resolve_config(*layers, preset=preset, fixed=fixed)

"""Options shared by every subcommand, defined once (input and output logs, config, overwrite)."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from soundservo.config import load_toml
from soundservo.errors import BadInput

__all__ = [
    "SECONDS",
    "config_layers",
    "config_option",
    "float_list",
    "input_log",
    "output_log",
    "overwrite_option",
    "passthrough_option",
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
        help="Output MCAP log: a path (chunked, zstd, indexed) or '-' for a stream on standard output.",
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


def stage_options(f: F) -> F:
    """The options every log-to-log stage takes: --config, -o/--output, --overwrite, --passthrough."""
    for option in (passthrough_option, overwrite_option, output_log, config_option):
        f = option(f)
    return f


def config_layers(
    config_file: str | None, section: str, options: dict[str, Any]
) -> list[tuple[str, dict[str, Any] | None]]:
    """The layers for `build_config`: the TOML table `section` of `config_file`, then the options."""
    layers: list[tuple[str, dict[str, Any] | None]] = []
    if config_file:
        table = load_toml(config_file).get(section, {})
        if not isinstance(table, dict):
            raise BadInput(f"{config_file}: [{section}] must be a table")
        layers.append((f"{config_file} [{section}]", table))
    layers.append(("options", {k: v for k, v in options.items() if v is not None}))
    return layers

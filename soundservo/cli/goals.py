"""Goals and initial TDOAs from the command line, shared by `servo` and `track`."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import click

from soundservo.cli.options import float_list
from soundservo.errors import BadInput

__all__ = ["check_source_count", "desired_options", "load_init", "resolve_desired"]

F = Callable[..., Any]


def desired_options(f: F) -> F:
    """--desired, --desired-bearing, --desired-from: one way to give tau*, turned by `resolve_desired`."""
    f = click.option(
        "--desired-from",
        metavar="LOG",
        help="Desired TDOAs from the /tdoa/init of an init-cluster --desired log.",
    )(f)
    f = click.option(
        "--desired-bearing",
        callback=float_list,
        metavar="DEG[,DEG]",
        help="Desired bearings (deg, left > 0); tau* = A sin(bearing), A = d / c of the [model].",
    )(f)
    return click.option(
        "--desired",
        callback=float_list,
        metavar="S[,S]",
        help="Desired TDOAs tau* (s), one per source, label order.",
    )(f)


def load_init(path: str, *, desired: bool | None = None) -> object:
    """The first `/tdoa/init` of the log at `path` (optionally only one marked desired or not)."""
    from soundservo.log import topics
    from soundservo.log.reader import LogReader
    from soundservo.log.records import TdoaInit

    with LogReader(path, topics={topics.INIT}) as reader:
        for msg in reader:
            rec = msg.record
            if isinstance(rec, TdoaInit) and (desired is None or rec.desired == desired):
                return rec
    kind = "" if desired is None else (" marked desired" if desired else " (not desired)")
    raise BadInput(f"{path}: no /tdoa/init{kind}; make one with `soundservo init-cluster`")


def resolve_desired(
    values: tuple[float, ...] | None,
    bearings: tuple[float, ...] | None,
    from_log: str | None,
    *,
    a: float,
) -> tuple[float, ...] | None:
    """tau* from --desired (s), --desired-bearing (deg: tau* = A sin) or --desired-from LOG, checked in [-A, A]."""
    from soundservo.stages.features import check_tdoa_range

    given = [v for v in (values, bearings, from_log) if v is not None]
    if len(given) > 1:
        raise click.UsageError("give only one of --desired, --desired-bearing, --desired-from")
    if bearings is not None:
        _check_bearings(bearings)
        values = tuple(a * math.sin(math.radians(b)) for b in bearings)
    elif from_log is not None:
        values = tuple(float(v) for v in load_init(from_log, desired=True).tdoa)  # type: ignore[attr-defined]
    if values is not None:
        check_tdoa_range(values, a)  # before any robot is opened
    return values


def _check_bearings(bearings: tuple[float, ...]) -> None:
    """Bearings a TDOA can stand for: within +-90 deg (behind the pair, 120 deg gives the TDOA of 60)."""
    for b in bearings:
        if not (math.isfinite(b) and -90.0 <= b <= 90.0):
            twin = math.copysign(180.0, b) - b
            mirror = f"; {b:g} deg gives the same TDOA as {twin:g} deg" if math.isfinite(b) else ""
            raise BadInput(
                f"--desired-bearing {b:g}: outside -90..90 deg (a TDOA does not tell front from back{mirror})"
            )


def check_source_count(
    given: tuple[float, ...] | None, configured: tuple[float, ...], sources: int | None, init_log: str | None
) -> None:
    """More than one --desired value (`given`) servoes more than one source, and the first step then
    turns the robot in place: only when --sources says so. `configured`: the desired values of the
    config (a --config file's); an --init gives the sources itself (checked against it by the stage)."""
    values = given if given is not None else configured
    k = len(values)
    if init_log is None and sources is not None and sources != k:
        raise BadInput(f"--sources {sources} needs {sources} desired values (--desired), one per source; got {k}")
    if init_log is None and sources is None and given is not None and k > 1:
        raise BadInput(
            f"--desired gives {k} values for 1 source; servoing {k} sources (the robot first turns in place "
            f"to tell them apart) needs --sources {k}"
        )
    if any(b <= a for a, b in itertools.pairwise(values)):  # before the robot is connected, not mid-run
        shown = ",".join(f"{v:g}" for v in values)
        raise BadInput(f"--desired {shown}: the values must be ascending (label i is the i-th smallest TDOA)")

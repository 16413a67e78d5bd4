"""Goals and initial TDOAs from the command line, shared by `servo` and `track`."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import click

from soundservo.cli.options import float_list
from soundservo.errors import BadInput

__all__ = ["desired_options", "load_init", "resolve_desired"]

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
        values = tuple(a * math.sin(math.radians(b)) for b in bearings)
    elif from_log is not None:
        values = tuple(float(v) for v in load_init(from_log, desired=True).tdoa)  # type: ignore[attr-defined]
    if values is not None:
        check_tdoa_range(values, a)  # before any robot is opened
    return values

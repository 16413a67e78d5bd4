"""The `soundservo` command: one subcommand per stage, shared logging and error handling.

Exit status: 0 success; 2 bad usage or bad input (one line `Error: ...` naming the file and the
problem, no traceback unless --debug); 1 a failure at run time (after the robot is stopped and the
log closed); after a signal 128 + its number (same guarantees): 130 Ctrl-C (SIGINT), 143 SIGTERM,
129 SIGHUP. A run cut short (a signal or a failure) says on one `Info:` line where its log was kept
(the writer's ending rule: `soundservo.log.writer`). Standard error carries `Error:`, `Warning:` and
`Info:` lines only.
"""

from __future__ import annotations

import gc
import importlib
import logging
import sys
import threading
from collections.abc import Collection
from typing import Any

import click

from soundservo import __version__, signals
from soundservo.errors import BadInput, RunFailure
from soundservo.signals import Stopped, stopping

__all__ = ["cli", "main"]

log = logging.getLogger("soundservo")

# subcommand name -> module in soundservo.cli; imported only when the subcommand runs
COMMANDS: dict[str, str] = {
    "analyze": "analyze",
    "calibrate": "calibrate",
    "capture": "capture",
    "check": "check",
    "devices": "devices",
    "distance": "distance",
    "info": "info",
    "init-cluster": "init_cluster",
    "presets": "presets",
    "servo": "servo",
    "sim": "sim",
    "track": "track",
    "tdoa": "tdoa",
    "view": "view",
}


class SoundservoGroup(click.Group):
    """A group whose subcommands load lazily and whose errors become one line and an exit status."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        command: click.Command = importlib.import_module(f"soundservo.cli.{COMMANDS[name]}").command
        _started()
        if not any(p.name == "debug" for p in command.params):  # `--debug` after the subcommand too
            command.params.append(
                click.Option(["--debug"], is_flag=True, expose_value=False, callback=_set_debug, is_eager=True,
                             help="Show the traceback of an error (also before the subcommand).")
            )  # fmt: skip
        return command

    def invoke(self, ctx: click.Context) -> Any:
        spare = _callers_writers()
        # SIGINT, SIGTERM, SIGHUP: Stopped, raised between two writes of a log; the handlers stay in place
        # while the run ends (a signal then is ignored: the first cause wins, docs/design.md)
        with stopping():
            try:
                try:
                    result = super().invoke(ctx)
                finally:
                    signals.ending()
            except click.exceptions.NoArgsIsHelpError:
                raise
            except click.UsageError as err:  # one line, like every other error (the usage is in -h)
                where = err.ctx.command_path if err.ctx is not None else "soundservo"
                _fail(RuntimeError(f"{err.format_message()} (see '{where} -h')"), 2, _debug(ctx), spare=spare)
            except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
                raise
            except BadInput as err:
                _fail(BadInput(f"{err}{_cli_hint(err)}"), 2, _debug(ctx), err, spare=spare)
            except RunFailure as err:
                _fail(err, 1, _debug(ctx), spare=spare)
            except KeyboardInterrupt as err:  # Stopped, or Ctrl-C before the handlers were in place
                stop = err if isinstance(err, Stopped) else Stopped()
                _report_endings(f"stopped by {stop.name}", always=not stop.said, spare=spare)
                sys.exit(stop.exit_status)
            except BrokenPipeError as err:
                _fail(RunFailure("the output pipe was closed by the next stage"), 1, _debug(ctx), err, spare=spare)
            except Exception as err:
                if _debug(ctx):
                    raise
                why = f"internal error: {type(err).__name__}: {err} (run with --debug for details)"
                _fail(RunFailure(why), 1, False, spare=spare)
            _report_endings(None, spare=spare)
        return result


def _callers_writers() -> Collection[Any]:
    """The log writers open before the run (an in-process caller's: a test's, a notebook's): not the
    run's to close nor to report; the endings of earlier runs are forgotten."""
    writer = sys.modules.get("soundservo.log.writer")  # not loaded: no writer is open
    if writer is None:
        return ()
    spare = writer.open_writers()
    writer.take_endings(spare=spare)
    return spare


def _report_endings(why: str | None, *, always: bool = False, spare: Collection[Any] = ()) -> None:
    """One `Info:` line saying what the run kept where: after a signal, and after a failure that kept
    a partial log (not with -q); for a run that ended, at -v only (the log is where it was asked).
    The writers in `spare` (open before the run) stay open."""
    writer = sys.modules.get("soundservo.log.writer")  # not loaded: the command wrote no log
    endings = writer.take_endings(spare=spare) if writer is not None else []
    said = "; ".join(e.describe() for e in endings)
    if why is None and all(e.complete for e in endings):
        if said:
            log.info("%s", said)
        return
    why = why or "cut short"
    if (always or any(e.kept is not None for e in endings)) and log.isEnabledFor(logging.WARNING):  # not -q
        click.echo(f"Info: {why}: {said or 'no log written'}", err=True)


def _set_debug(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    if value:
        ctx.meta["soundservo.debug"] = True  # meta is shared by the group's context and its subcommand's


def _debug(ctx: click.Context) -> bool:
    return bool(ctx.params.get("debug") or ctx.meta.get("soundservo.debug"))


class _Prefix(logging.Formatter):
    """`Error: ...`, `Warning: ...`: the style of the one-line errors, for every logged message."""

    def format(self, record: logging.LogRecord) -> str:
        return f"{record.levelname.capitalize()}: {record.getMessage()}"


def _cli_hint(err: BadInput) -> str:
    """The command-line words a library error leaves out (the library never names a flag)."""
    from soundservo.log.errors import LogExistsError
    from soundservo.stages.init_cluster import TooFewSources

    if isinstance(err, LogExistsError):
        return " (use --overwrite to replace it)"
    if isinstance(err, TooFewSources) and err.zero_excluded:
        return "; keep it with --keep-zero"
    return ""


def _fail(
    err: Exception, status: int, debug: bool, cause: BaseException | None = None, *, spare: Collection[Any] = ()
) -> None:
    if debug:
        import traceback

        traceback.print_exception(cause or err, file=sys.stderr)
    click.echo(f"Error: {err}", err=True)
    _report_endings("cut short", spare=spare)
    sys.exit(status)


@click.group(cls=SoundservoGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="soundservo")
@click.option("-v", "--verbose", count=True, help="More messages on standard error (-vv for debug).")
@click.option("-q", "--quiet", is_flag=True, help="Only errors on standard error.")
@click.option("--debug", is_flag=True, help="Show the traceback of an error.")
def cli(verbose: int, quiet: bool, debug: bool) -> None:
    """soundservo: steer a two-microphone robot by the TDOAs of the sound sources.

    Stages exchange MCAP logs (a path, or '-' for a stream), so each runs alone on files or
    chained by pipes:

      soundservo capture --wav rec.wav -o - | soundservo tdoa - -o peaks.mcap
    """
    level = logging.ERROR if quiet else [logging.WARNING, logging.INFO, logging.DEBUG][min(verbose, 2)]
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Prefix())
    logging.basicConfig(level=level, handlers=[handler])


# glibc malloc: mallopt parameters, and the values the commands run with (bytes)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 32 << 20  # glibc's largest: blocks below it come from the heap, whose pages are reused
_TRIM_THRESHOLD = 128 << 20  # free memory the heap keeps for the next blocks instead of returning it


def _tune_malloc() -> None:
    """Let the heap keep and reuse the memory of the large, short-lived arrays and buffers a command
    makes per message (up to ~1 MB each: audio blocks, chunks), instead of mapping fresh zeroed pages
    for each and unmapping them after, a page fault per page and system time in every command that
    reads a long log (docs/benchmarks.md, "Tuned constants"). At most _TRIM_THRESHOLD of free memory
    stays with the process. glibc only; elsewhere nothing happens."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)
    mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD)


_STARTING = threading.Event()  # set by main(): the cyclic garbage collector is off until the subcommand is loaded


def _started() -> None:
    """The subcommand's modules are loaded: the objects made so far (modules, classes, the stage
    configs, tens of thousands) live as long as the process, so they leave the collector's generations
    for good (gc.freeze) and the collector runs again. Collections during the start then had nothing to
    find, and each later one no longer walks them all (docs/benchmarks.md, "Tuned constants")."""
    if _STARTING.is_set():
        _STARTING.clear()
        gc.freeze()
        gc.enable()


def main() -> None:
    """Console entry point."""
    gc.disable()
    _STARTING.set()
    _tune_malloc()
    cli(prog_name="soundservo")

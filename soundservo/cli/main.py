"""The `soundservo` command: one subcommand per stage, shared logging and error handling.

Exit status: 0 success; 2 bad usage or bad input (one line `Error: ...` naming the file and the
problem, no traceback unless --debug); 1 a failure at run time (after the robot is stopped and the
log closed); 130 after Ctrl-C (same guarantees).
"""

from __future__ import annotations

import importlib
import logging
import sys
from typing import Any

import click

from soundservo import __version__
from soundservo.errors import BadInput, RunFailure

__all__ = ["cli", "main"]

log = logging.getLogger("soundservo")

# subcommand name -> module in soundservo.cli; imported only when the subcommand runs
COMMANDS: dict[str, str] = {
    "analyze": "analyze",
    "capture": "capture",
    "devices": "devices",
    "info": "info",
    "init-cluster": "init_cluster",
    "presets": "presets",
    "servo": "servo",
    "sim": "sim",
    "track": "track",
    "tdoa": "tdoa",
}


class SoundservoGroup(click.Group):
    """A group whose subcommands load lazily and whose errors become one line and an exit status."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in COMMANDS:
            return None
        module = importlib.import_module(f"soundservo.cli.{COMMANDS[name]}")
        return module.command  # type: ignore[no-any-return]

    def invoke(self, ctx: click.Context) -> Any:
        debug = bool(ctx.params.get("debug"))
        try:
            return super().invoke(ctx)
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except BadInput as err:
            _fail(BadInput(f"{err}{_cli_hint(err)}"), 2, debug, err)
        except RunFailure as err:
            _fail(err, 1, debug)
        except KeyboardInterrupt:
            click.echo("Interrupted.", err=True)
            ctx.exit(130)
        except BrokenPipeError as err:
            _fail(RunFailure("the output pipe was closed by the next stage"), 1, debug, err)
        except Exception as err:
            if debug:
                raise
            _fail(RunFailure(f"internal error: {type(err).__name__}: {err} (run with --debug for details)"), 1, debug)


def _cli_hint(err: BadInput) -> str:
    """The command-line words a library error leaves out (the library never names a flag)."""
    from soundservo.log.errors import LogExistsError
    from soundservo.stages.init_cluster import TooFewSources

    if isinstance(err, LogExistsError):
        return " (use --overwrite to replace it)"
    if isinstance(err, TooFewSources) and err.zero_excluded:
        return "; keep it with --keep-zero"
    return ""


def _fail(err: Exception, status: int, debug: bool, cause: BaseException | None = None) -> None:
    if debug:
        import traceback

        traceback.print_exception(cause or err, file=sys.stderr)
    click.echo(f"Error: {err}", err=True)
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
    logging.basicConfig(level=level, format="%(levelname)s: %(message)s", stream=sys.stderr)


def main() -> None:
    """Console entry point."""
    cli(prog_name="soundservo")

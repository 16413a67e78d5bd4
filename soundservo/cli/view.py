"""`soundservo view LOG`: serve a finished log to Foxglove at its recorded pace; and `--view`, the
live view option of servo, sim, tdoa and capture (a Foxglove WebSocket server fed by the log writer).

Both need the optional extra `soundservo[view]` (foxglove-sdk); without it they stop with one line
naming the extra (exit 2) before any output is made.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

from soundservo.cli.options import input_log
from soundservo.errors import BadInput
from soundservo.log import topics as t

__all__ = ["WRITES", "command", "open_view", "view_options"]

F = Callable[..., Any]

# the table topics each command writes (passed-through inputs included), advertised as soon as the
# view starts so that a viewer can subscribe to all of them at once; others come with their first message
_TRUTH = (t.TRUTH_ROBOT, t.TRUTH_SOURCES, t.TRUTH_TDOA)
_CONTROL = (t.INIT, t.TRACK, t.CMD_VEL, t.ODOM, t.TF)
WRITES: dict[str, tuple[str, ...]] = {
    "capture": (t.AUDIO,),
    "tdoa": (t.AUDIO, t.PEAKS),
    "servo": (t.PEAKS, *_CONTROL),
    "sim": (t.AUDIO, t.PEAKS, *_CONTROL, *_TRUTH),
    "sim-world": (t.AUDIO, *_TRUTH),
}


def _address(ctx: click.Context, param: click.Parameter, value: str | None) -> Any:
    if value is None:
        return None
    from soundservo.view.server import import_foxglove, parse_address

    try:
        address = parse_address(value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None
    import_foxglove()  # a missing extra is reported before any output is made
    return address


def view_options(stop: bool = False) -> Callable[[F], F]:
    """--view [HOST:]PORT and --view-wait (and --view-stop for a command that drives a robot)."""

    def decorate(f: F) -> F:
        if stop:
            f = click.option(
                "--view-stop",
                is_flag=True,
                help="Let a viewer stop the run by publishing any message on /soundservo/stop (as Ctrl-C does).",
            )(f)
        f = click.option(
            "--view-wait", is_flag=True, help="With --view: start once a viewer has subscribed to a topic."
        )(f)
        return click.option(
            "--view",
            metavar="[HOST:]PORT",
            callback=_address,
            help="Serve every topic written, live, to Foxglove (WebSocket on HOST [127.0.0.1]:PORT; 0: any free "
            "port). Needs soundservo[view].",
        )(f)

    return decorate


def open_view(writer: Any, address: Any, *, command: str, wait: bool = False, stop: bool = False) -> Any:
    """`writer` itself without --view; else a ViewTee serving what it writes (closes `writer` if the
    view cannot start). Says the URL on standard error; with `wait`, returns once a viewer subscribed."""
    if address is None:
        return writer
    from soundservo.view import LiveView, ViewTee

    try:
        view = LiveView(address, name=f"soundservo {command}", topics=WRITES.get(command, ()), allow_stop=stop)
    except BaseException:
        writer.discard()  # nothing written yet: the target stays as it was
        raise
    tee = ViewTee(writer, view)
    click.echo(f"Info: view: serving on {view.url} (Foxglove: Open connection > Foxglove WebSocket)", err=True)
    if wait:
        click.echo("Info: view: waiting for a viewer to subscribe", err=True)
        try:
            view.wait_for_viewer()
        except BaseException:
            tee.close(keep=False)  # stopped before anything of its own was written
            raise
    return tee


@click.command("view")
@input_log()
@click.option(
    "--view",
    "address",
    default="8765",
    show_default=True,
    metavar="[HOST:]PORT",
    callback=_address,
    help="Where to serve (WebSocket; host 127.0.0.1 unless given).",
)
@click.option("--rate", type=float, default=1.0, show_default=True, help="Pace: 1 as recorded, 2 twice as fast.")
@click.option("--wait/--no-wait", default=True, show_default=True, help="Start once a viewer has subscribed.")
def command(input: str, address: Any, rate: float, wait: bool) -> None:
    """Serve LOG to Foxglove at its recorded pace: its topics, schemas, CDR bytes and log times as stored.

    Open Foxglove, Open connection > Foxglove WebSocket > ws://127.0.0.1:8765 (the layout in
    data/foxglove-layout.json shows every panel); the log starts playing when a viewer subscribes.
    """
    from soundservo.view import LiveView
    from soundservo.view.replay import log_channels, replay

    if not rate > 0:
        raise BadInput(f"--rate {rate}: must be > 0")
    view = LiveView(address, name="soundservo view")
    try:
        channels = log_channels(input)
        for topic, schema_name, schema_data in channels:
            view.advertise(topic, schema_name, schema_data)
        how = "Foxglove: Open connection > Foxglove WebSocket"
        click.echo(f"Info: view: serving {input} on {view.url} ({how})", err=True)
        if wait and not channels:  # nothing to subscribe to before the first message: waiting would never end
            click.echo(f"Info: view: {input} has no summary (a stream or a cut log): starting without a viewer",
                       err=True)  # fmt: skip
        elif wait:
            click.echo("Info: view: waiting for a viewer to subscribe", err=True)
            view.wait_for_viewer()
        served = replay(input, view, rate=rate)
        click.echo(f"Info: view: served {served} messages", err=True)
    finally:
        view.close()

"""`soundservo devices`: the input devices PortAudio sees."""

from __future__ import annotations

import click

__all__ = ["command"]


@click.command("devices")
def command() -> None:
    """List sound input devices (index, name, input channels, default rate)."""
    from soundservo.cli._live import import_sounddevice

    sd = import_sounddevice()
    for i, dev in enumerate(sd.query_devices()):
        if dev["max_input_channels"] > 0:
            click.echo(f"{i:3d}  {dev['name']}  ({dev['max_input_channels']} in, {dev['default_samplerate']:.0f} Hz)")

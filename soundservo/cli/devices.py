"""`soundservo devices`: the input devices PortAudio sees."""

from __future__ import annotations

import click

__all__ = ["NO_DEVICE", "command"]

NO_DEVICE = (
    "Warning: PortAudio sees no sound input device. Plug in a sound card or USB microphone and check that "
    "the system lists it (`arecord -l`); for a PulseAudio or PipeWire server's 'pulse' device install "
    "libasound2-plugins and pulseaudio (Debian/Ubuntu: sudo apt install libasound2-plugins pulseaudio); "
    "in a container, pass the sound devices (/dev/snd) in."
)


@click.command("devices")
def command() -> None:
    """List sound input devices (index, name, input channels, default rate); say what to check when
    there is none."""
    from soundservo.cli._live import import_sounddevice

    sd = import_sounddevice()
    inputs = [(i, dev) for i, dev in enumerate(sd.query_devices()) if dev["max_input_channels"] > 0]
    for i, dev in inputs:
        click.echo(f"{i:3d}  {dev['name']}  ({dev['max_input_channels']} in, {dev['default_samplerate']:.0f} Hz)")
    if not inputs:
        click.echo(NO_DEVICE, err=True)

"""Options made from declared settings: an optional one takes `off` (what `--help` prints as its
default), every one takes only numbers within its declaration's bounds, and a bad value is one line
naming the flag (not the options layer)."""

from __future__ import annotations

import importlib
import json
import math
import typing

import click
import numpy as np
import pytest
import soundfile as sf
from hypothesis import given
from hypothesis import strategies as st

from soundservo.cli.main import COMMANDS
from soundservo.cli.options import SettingNumber, _section_class
from soundservo.errors import BadInput
from soundservo.log.reader import LogReader
from soundservo.settings import OFF, _hints


def _setting_options() -> list[tuple[str, click.Option, typing.Any]]:
    """(command, option, the field's type hint) of every option made by setting_option."""
    found = []
    for name, module in sorted(COMMANDS.items()):
        command = importlib.import_module(f"soundservo.cli.{module}").command
        for p in command.params:
            if isinstance(p, click.Option) and p.name and "__" in p.name:
                section, *groups, leaf = p.name.split("__")
                cls = _section_class(section)
                for g in groups:
                    cls = _hints(cls)[g]
                found.append((name, p, _hints(cls)[leaf]))
    return found


OPTIONAL = [(c, p) for c, p, hint in _setting_options() if type(None) in typing.get_args(hint)]


def test_the_optional_settings_are_found():
    assert {(c, p.opts[0]) for c, p in OPTIONAL} >= {("servo", "--stop-error"), ("capture", "--file-frame")}


@pytest.mark.parametrize(("command", "option"), OPTIONAL, ids=[f"{c}{p.opts[0]}" for c, p in OPTIONAL])
def test_every_optional_setting_takes_off(command, option):
    assert isinstance(option.type, SettingNumber)
    assert option.type.convert(OFF, option, None) == OFF
    assert "|off" in option.type.get_metavar(option, None)  # type: ignore[arg-type]
    with pytest.raises(BadInput, match=f"^{option.opts[0]}: expected .* or off, got 'of'$"):
        option.type.convert("of", option, None)


def _option(command: str, flag: str) -> click.Option:
    return next(p for c, p, _ in _setting_options() if c == command and flag in p.opts)


@given(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**6), 10**6))
def test_a_number_is_taken_only_within_the_declaration_s_bounds(x):
    option = _option("servo", "--stop-error")  # a float > 0, or off
    text = repr(x)
    if math.isfinite(x) and x > 0:
        assert option.type.convert(text, option, None) == float(text)
    else:
        with pytest.raises(BadInput, match=r"^--stop-error: must be (> 0|finite), got "):
            option.type.convert(text, option, None)


@given(st.integers(-50, 50) | st.floats(-50, 50).filter(lambda v: not v.is_integer()))
def test_an_integer_setting_takes_integers_within_bounds(x):
    option = _option("capture", "--file-frame")  # an integer >= 1, or off
    text = repr(x)
    if isinstance(x, int) and x >= 1:
        assert option.type.convert(text, option, None) == x
    else:
        with pytest.raises(BadInput, match=r"^--file-frame: (must be >= 1|expected an integer or off), got "):
            option.type.convert(text, option, None)


@pytest.fixture
def wav(tmp_path):
    path = tmp_path / "in.wav"
    sf.write(path, np.zeros((4800, 2)), 48000, subtype="PCM_16")
    return path


def _parameters(path, stage: str) -> dict:
    reader = LogReader(path)
    list(reader)
    return next(json.loads(dict(v)["parameters"]) for _, v in reader.metadata if dict(v).get("stage") == stage)


def test_off_at_the_command_line_turns_the_setting_off(run_cli, tmp_path, wav, peaks_log):
    out = tmp_path / "a.mcap"
    res = run_cli("capture", "--wav", wav, "--file-frame", "off", "--frame", "1000", "-o", out)
    assert res.exit_code == 0, res.stderr
    assert [len(m.record.samples) for m in LogReader(out)] == [1000] * 4 + [800]  # off = --frame's
    for value, expected in (("off", None), ("2e-5", 2e-5)):
        run = tmp_path / f"run-{value}.mcap"
        res = run_cli("servo", peaks_log, "--robot", "none", "--desired", "0", "--stop-error", value, "-o", run)
        assert res.exit_code == 0, res.stderr
        assert _parameters(run, "servo")["servo"]["stop_error"] == expected


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["servo", "PEAKS", "--stop-error", "-1"], "Error: --stop-error: must be > 0, got -1.0"),
        (["servo", "PEAKS", "--stop-error", "nan"], "Error: --stop-error: must be finite, got nan"),
        (["servo", "PEAKS", "--stop-error", "never"], "Error: --stop-error: expected a number or off, got 'never'"),
        (["servo", "PEAKS", "--max-u", "0"], "Error: --max-u: must be > 0, got 0.0"),
        (["servo", "PEAKS", "--max-u", "off"], "Error: --max-u: expected a number, got 'off'"),
        (["servo", "PEAKS", "--sources", "0"], "Error: --sources: must be >= 1, got 0"),
        (["capture", "--wav", "WAV", "--file-frame", "0"], "Error: --file-frame: must be >= 1, got 0"),
        (["capture", "--wav", "WAV", "--channels", "0,-1"], "Error: --channels: must be >= 0, got (0, -1)"),
    ],
    ids=lambda v: "-".join(map(str, v)) if isinstance(v, list) else None,
)
def test_a_bad_value_names_its_flag(run_cli, tmp_path, peaks_log, wav, args, expected):
    args = [{"PEAKS": peaks_log, "WAV": wav}.get(a, a) for a in args]
    extra = ["--robot", "none", "--desired", "0"] if args[0] == "servo" else []
    out = tmp_path / "out.mcap"
    res = run_cli(*args, *extra, "-o", out)
    assert res.exit_code == 2, res.stderr
    assert res.stderr == f"{expected}\n"
    assert not out.exists()

"""The start of a command: the garbage collector is off while the subcommand loads, then on again
with what was loaded frozen (never walked again), and a run that loads nothing leaves it as it was."""

from __future__ import annotations

import gc
import subprocess
import sys

import pytest

from soundservo.cli import main as main_module


@pytest.fixture
def restore_gc():
    enabled = gc.isenabled()
    yield
    gc.unfreeze()
    main_module._STARTING.clear()
    (gc.enable if enabled else gc.disable)()


def test_the_collector_runs_again_once_the_subcommand_is_loaded(restore_gc):
    gc.disable()
    main_module._STARTING.set()
    before = gc.get_freeze_count()
    assert main_module.cli.get_command(None, "info") is not None  # type: ignore[arg-type]
    assert gc.isenabled() and gc.get_freeze_count() > before
    gc.disable()
    main_module.cli.get_command(None, "tdoa")  # type: ignore[arg-type]
    assert not gc.isenabled()  # once only: later look-ups leave it alone


def test_in_process_use_never_touches_the_collector(restore_gc, run_cli):
    gc.enable()
    before = gc.get_freeze_count()
    assert run_cli("presets").exit_code == 0
    assert gc.isenabled() and gc.get_freeze_count() == before


def test_a_command_line_run_collects_garbage_again():
    code = (
        "import gc, sys; from soundservo.cli import main as m; "
        "sys.argv = ['soundservo', 'presets']; "
        "import atexit; atexit.register(lambda: print('enabled', gc.isenabled(), gc.get_freeze_count() > 0)); m.main()"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert "enabled True True" in out.stdout, out.stderr

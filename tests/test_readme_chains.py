"""The README's rig chains, run by a shell as written: `check` and `calibrate` against the simulated world.

Each chain starts the world (`sim --serve-robot`) and the client at once, as a reader pastes it; only the
port is changed to a free one and the outputs go to a temporary folder. The world runs in real time
(tens of seconds): this is the one end-to-end run of each command through its README line.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from soundservo.pipeline import file_layer, resolve_config

ROOT = Path(__file__).resolve().parents[1]
HANG = 300  # s: only guards against a hang


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def readme_chain(scenario: str) -> str:
    """The README's chain that serves `scenario`, as one shell line."""
    text = (ROOT / "README.md").read_text()
    block = re.search(rf"```\n(soundservo sim data/scenarios/{re.escape(scenario)} --serve-robot[^`]*)```", text)
    assert block, f"the README's {scenario} chain is missing"
    return " ".join(block.group(1).split())


def _run(chain: str, tmp_path: Path) -> subprocess.CompletedProcess:
    port = str(_free_port())
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    script = chain.replace("8101", port) + "\necho status ${PIPESTATUS[*]} >&2\n"
    return subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=HANG)


@pytest.fixture
def data(tmp_path: Path) -> Path:
    (tmp_path / "data").symlink_to(ROOT / "data")
    return tmp_path


def test_check_as_written_fails_the_swapped_pair_and_says_the_fix(data: Path) -> None:
    res = _run(readme_chain("rig-swapped.toml"), data)
    assert re.search(r"status \d+ 1\b", res.stderr), res.stderr  # check exits 1: a line failed
    order = next(line for line in res.stdout.splitlines() if line.startswith("channels: order"))
    assert " fail " in order and "--channels 1,0" in res.stdout, res.stdout
    assert "Traceback" not in res.stderr


def test_calibrate_as_written_writes_the_rig(data: Path) -> None:
    res = _run(readme_chain("rig-d025.toml"), data)
    assert re.search(r"status \d+ 0\b", res.stderr), res.stderr  # calibrate exits 0
    config = resolve_config(file_layer(data / "rig.toml"))
    assert config.model.d == pytest.approx(0.25, rel=0.01) and config.capture.channels == (0, 1)
    assert config.model.d_x == pytest.approx(0.05, abs=0.02)

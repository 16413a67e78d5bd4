"""The README's commands, run as a reader pastes them, on the bundled data (data/).

Every ```bash block of README.md runs in order with `bash -euo pipefail`, in one fresh temporary
directory that holds data/ (a link to the repository's) and a stand-in for the .venv that
scripts/setup makes (bin/python, bin/soundservo as pip writes the console script of
[project.scripts], bin/activate); the blocks share their outputs (out/) as a reader's shell does.
A block that fails (any command of it, any stage of a pipe) fails the test with its README line.

What is not run as written, and why:
- `bash scripts/setup && ` at the start of the first command: this test runs inside the environment
  it makes (tests/test_setup_script.py tests the script itself);
- the test command `.venv/bin/python -m pytest -q`: it is this suite (checked against .ci/run);
- a block whose first line is `# hardware: ...` runs with stand-ins: the sound card (`--device 1`)
  by the bundled stereo file (`--wav data/stereo/...`), the Pioneer (`/dev/ttyUSB0`) by the ARCOS
  emulator on a pty, AMRISim (`socket://localhost:8101`) by the emulator on TCP, a Dask scheduler by
  one in this process, Foxglove by a protocol client (tests/view/foxglove_ws_client.py) that
  watches `soundservo view`; after each emulator session the robot must have been stopped last;
- commands that run in real time (`sim --serve-robot`, `sim --realtime`) run 3 s (`--duration 3`)
  on a free port: the whole runs are tests/sim/test_live.py's and the benchmarks' business;
- the PulseAudio block runs as written, with HOME and XDG_RUNTIME_DIR private to the test (skipped
  without pulseaudio, a failure under CI, as in tests/cli/test_live_capture.py);
- untagged ``` blocks are shown, not run: system set-up, and the live chain that
  tests/sim/test_live.py runs as written (checked below: no other command escapes a test).
"""

from __future__ import annotations

import importlib.util
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from contextlib import ExitStack, suppress
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from soundservo.log.reader import LogReader
from soundservo.robot.emulator import ArcosEmulator

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
HANG = 300  # s per block: only guards against a hang
STAND_IN_WAV = "data/stereo/voice_left_bursts_right.wav"
SHUTDOWN = [("VEL", 0), ("RVEL", 0), ("ENABLE", 0), ("CLOSE", None)]
SAMPLE = 1 / 16000  # s, one sample at the processing rate


@dataclass(frozen=True)
class Block:
    line: int  # README line of the opening fence
    lang: str
    text: str

    @property
    def hardware(self) -> str | None:
        first = self.text.lstrip().splitlines()[0] if self.text.strip() else ""
        return first.removeprefix("# hardware:").strip() if first.startswith("# hardware:") else None


def readme_blocks() -> list[Block]:
    """Every fenced block of README.md, in order."""
    blocks, lines = [], README.read_text().splitlines()
    i = 0
    while i < len(lines):
        m = re.match(r"^```(\w*)\s*$", lines[i])
        if m:
            j = i + 1
            while not lines[j].startswith("```"):
                j += 1
            blocks.append(Block(i + 1, m.group(1), "\n".join(lines[i + 1 : j]) + "\n"))
            i = j
        i += 1
    return blocks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stand_in_venv(home: Path) -> Path:
    """home/.venv/bin with python, soundservo (pip's console script of [project.scripts]), activate."""
    bin_dir = home / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    module, _, func = scripts["soundservo"].partition(":")
    files = {
        "python": f'#!/bin/sh\nexec "{sys.executable}" "$@"\n',
        "soundservo": f"#!{sys.executable}\nimport sys\nfrom {module} import {func}\n"
        f"if __name__ == '__main__':\n    sys.exit({func}())\n",
        "activate": f'VIRTUAL_ENV="{home / ".venv"}"\nexport VIRTUAL_ENV\nPATH="$VIRTUAL_ENV/bin:$PATH"\nexport PATH\n',
    }
    for name, text in files.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    return bin_dir


def _path_without_soundservo() -> str:
    """The PATH of this process without any directory that holds a `soundservo` command."""
    dirs = os.environ.get("PATH", "").split(os.pathsep)
    return os.pathsep.join(d for d in dirs if d and not (Path(d) / "soundservo").exists())


def _cap_realtime(text: str) -> str:
    """`sim --serve-robot PORT` / `sim --realtime`: a free port, 3 s (replacing any --duration)."""
    for port in set(re.findall(r"--serve-robot (\d+)", text)):
        text = text.replace(port, str(_free_port()))

    def cap(m: re.Match[str]) -> str:
        command = re.sub(r" --duration \S+", "", m.group(0))
        return re.sub(r"( --serve-robot \d+| --realtime)", r"\1 --duration 3", command, count=1)

    return re.sub(r"soundservo sim [^|\n]*(?:--serve-robot \d+|--realtime)[^|\n]*", cap, text)


def _stopped_last(emu: ArcosEmulator) -> None:
    """The robot's session was opened (SYNC0-2, ENABLE 1) and ended with VEL 0, RVEL 0, ENABLE 0, CLOSE
    (the command has exited; the emulator handles what it received at its next 100 ms cycle)."""

    def sequence(received: list) -> list[tuple[str, object]]:
        return [(r.name, None if r.name == "CLOSE" else r.arg) for r in received if r.name != "PULSE"]

    assert emu.wait_for(lambda r: sequence(r)[-4:] == SHUTDOWN, timeout=10.0), sequence(emu.received())[-8:]
    seq = sequence(emu.received())
    assert [n for n, _ in seq[:3]] == ["SYNC0", "SYNC1", "SYNC2"] and ("ENABLE", 1) in seq, seq[:8]


def _foxglove_client() -> object:
    """tests/view/foxglove_ws_client.py: a Foxglove protocol client that is not soundservo's code."""
    path = ROOT / "tests" / "view" / "foxglove_ws_client.py"
    spec = importlib.util.spec_from_file_location("foxglove_ws_client", path)
    assert spec and spec.loader
    client = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = client  # its dataclasses look their module up there
    spec.loader.exec_module(client)
    return client


def _watch(client: object, url: str, got: list) -> None:
    """Connect once the server is up, subscribe, and collect into `got` until the server closes."""
    deadline = time.monotonic() + HANG
    while True:  # the command may take long to start on a loaded machine
        try:
            viewer = client.Viewer(url)  # type: ignore[attr-defined]
            break
        except AssertionError:  # no server yet after the client's own retries
            if time.monotonic() > deadline:
                raise
    viewer.subscribe({"/track", "/cmd_vel"})
    got.extend(viewer.collect().messages)


class Workspace:
    """The temporary directory the README's blocks run in, and how each kind of block is run."""

    def __init__(self, home: Path) -> None:
        self.home = home
        (home / "data").symlink_to(ROOT / "data")
        self.bin = _stand_in_venv(home)
        self.activated = False

    def env(self, **extra: str) -> dict[str, str]:
        path = _path_without_soundservo()
        if self.activated:  # `. .venv/bin/activate` was a block: the blocks after it assume it
            path = f"{self.bin}{os.pathsep}{path}"
        env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
        return {**env, "PATH": path, "MPLBACKEND": "Agg", **extra}

    def bash(self, block: Block, script: str, env: dict[str, str] | None = None) -> str:
        """Run `script` (block's text, adapted) in its own session; the block's stdout, or a failure."""
        proc = subprocess.Popen(
            ["bash", "-euo", "pipefail", "-c", script],
            cwd=self.home,
            env=env or self.env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            out, err = proc.communicate(timeout=HANG)
        finally:
            with suppress(ProcessLookupError, PermissionError, ValueError):
                os.killpg(proc.pid, signal.SIGKILL)  # anything the block left in the background
        if proc.returncode != 0:
            pytest.fail(f"README.md line {block.line}: exit status {proc.returncode}\n{script}\n{err[-3000:]}")
        return out

    def run(self, block: Block) -> None:
        text = block.text
        if block.line == readme_blocks()[0].line:
            assert text.startswith("bash scripts/setup && "), text
            text = text.removeprefix("bash scripts/setup && ")
        if re.fullmatch(r"\.venv/bin/python -m pytest -q\n", text):
            return  # this suite (test_the_two_commands_come_first checks it)
        if "pulseaudio " in text:
            return self._pulse(block)
        text = _cap_realtime(text)
        if block.hardware is not None:
            return self._hardware(block, text)
        self.bash(block, text)
        if text.strip().startswith(". .venv/bin/activate"):
            self.activated = True

    def _hardware(self, block: Block, text: str) -> None:
        text = text.replace("--device 1", f"--wav {STAND_IN_WAV}")
        with ExitStack() as stack:
            emulators = []
            for spec, transport in (("/dev/ttyUSB0", "pty"), ("socket://localhost:8101", "tcp")):
                if spec in text:
                    emu = stack.enter_context(ArcosEmulator(transport=transport))
                    text = text.replace(spec, emu.url)
                    emulators.append(emu)
            if "tcp://HOST:8786" in text:
                distributed = pytest.importorskip("distributed")
                cluster = stack.enter_context(
                    distributed.LocalCluster(
                        n_workers=1, threads_per_worker=2, processes=False, protocol="tcp", dashboard_address=None
                    )
                )
                text = text.replace("tcp://HOST:8786", cluster.scheduler_address)
            if "--view 8765" in text:
                return self._foxglove(block, text)
            self.bash(block, text)
            for emu in emulators:
                _stopped_last(emu)

    def _foxglove(self, block: Block, text: str) -> None:
        """Each command on a free port; `soundservo view` watched by a client until it has served the log."""
        client = _foxglove_client()
        for line in text.splitlines():
            if not line.startswith("soundservo "):
                continue
            port = _free_port()
            command = line.replace("--view 8765", f"--view {port}")
            if not command.startswith("soundservo view "):
                self.bash(block, command)  # serves while it runs, watched or not
                continue
            got: list = []
            watcher = threading.Thread(target=_watch, args=(client, f"ws://127.0.0.1:{port}", got), daemon=True)
            watcher.start()
            self.bash(block, command)  # `view` waits for a subscriber, then plays the log and ends
            watcher.join(HANG)
            assert len(got) > 10, f"README.md line {block.line}: the viewer received {len(got)} messages"

    def _pulse(self, block: Block) -> None:
        for tool in ("pulseaudio", "paplay", "pactl"):
            if shutil.which(tool) is None:
                if os.environ.get("CI"):
                    pytest.fail(f"{tool} is not installed (scripts/setup installs it)")
                pytest.skip(f"{tool} not installed")
        runtime, home = self.home / "pulse-runtime", self.home / "pulse-home"
        runtime.mkdir(mode=0o700)
        home.mkdir()
        env = self.env(HOME=str(home), XDG_RUNTIME_DIR=str(runtime))
        try:
            self.bash(block, block.text, env)
        finally:  # the block stops its server; if it failed before, stop it here, by its pid
            pid_file = runtime / "pulse" / "pid"
            if pid_file.exists():
                with suppress(ProcessLookupError, PermissionError, ValueError):
                    os.kill(int(pid_file.read_text().split()[0]), signal.SIGTERM)


def _tdoas(path: Path, topic: str = "/tdoa/init") -> list:
    return [m.record for m in LogReader(path, topics={topic})]


def test_the_readme_is_a_guide_of_at_most_400_lines() -> None:
    assert len(README.read_text().splitlines()) <= 400


def test_the_two_commands_come_first() -> None:
    first, second, third = (b.text for b in readme_blocks()[:3])
    one_line = r"bash scripts/setup && \.venv/bin/soundservo sim \S+ .*-o (\S+) .*&& "
    assert re.fullmatch(one_line + r"\.venv/bin/soundservo analyze \1 --plots \S+\n", first), first
    assert second == ".venv/bin/python -m pytest -q\n"
    assert "\n.venv/bin/python -m pytest -q\n" in (ROOT / ".ci" / "run").read_text()  # what CI runs
    assert third.startswith(". .venv/bin/activate\n")


def test_every_command_shown_is_run_by_a_test() -> None:
    """Untagged blocks are not run here: besides system set-up, only the chain tests/sim/test_live.py runs."""
    shown = [b for b in readme_blocks() if b.lang != "bash" and "soundservo " in b.text]
    chains = [
        "soundservo sim data/scenarios/paper-a.toml --serve-robot",  # tests/sim/test_live.py
        "pip install '.[ros2]'",  # then the chain of tests/robot/test_ros2_sim.py
        "soundservo sim data/scenarios/rig-swapped.toml --serve-robot",  # tests/test_readme_chains.py
        "soundservo sim data/scenarios/rig-d025.toml --serve-robot",  # tests/test_readme_chains.py
    ]
    assert len(shown) == len(chains), [b.text for b in shown]
    assert all(b.text.startswith(c) for b, c in zip(shown, chains, strict=True)), [b.text for b in shown]
    assert all(b.lang in ("", "bash") for b in readme_blocks())


def test_the_readme_workflows_run_on_the_bundled_data(tmp_path: Path) -> None:
    ws = Workspace(tmp_path)
    for block in readme_blocks():
        if block.lang == "bash":
            ws.run(block)
    out = tmp_path / "out"
    # a few results that say the commands did their job, not only that they exited 0
    assert {"/track", "/sim/truth/tdoa"} <= {m.topic for m in LogReader(out / "paper-a.mcap")}
    assert len(list((out / "plots").glob("*.png"))) >= 8
    (rec,) = _tdoas(out / "rec-init.mcap")
    assert rec.tdoa == pytest.approx([125e-6], abs=0.5 * SAMPLE)  # the ReSpeaker's loudspeaker, on the left
    two = [-9 * SAMPLE, 5 * SAMPLE]  # data/stereo: the bursts 9 samples ahead on the right, the voice 5 on the left
    assert _tdoas(out / "two-init.mcap")[0].tdoa == pytest.approx(two, abs=0.5 * SAMPLE)
    (goal,) = _tdoas(out / "goal.mcap")
    assert goal.desired and goal.tdoa == pytest.approx([-562e-6, 562e-6], abs=0.5 * SAMPLE)  # paper-b's goal
    if (out / "live-init.mcap").exists():  # the PulseAudio block ran
        assert _tdoas(out / "live-init.mcap")[0].tdoa == pytest.approx(two, abs=0.5 * SAMPLE)
    assert len(list((out / "runs").glob("*.mcap"))) == 4 and len(list((out / "runs-dask").glob("*.mcap"))) == 2
    assert np.isfinite([m.record.value for m in LogReader(out / "approach.mcap", topics={"/distance"})]).any()

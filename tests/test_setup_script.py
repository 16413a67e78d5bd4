"""scripts/setup installs only what is missing: pip runs on a new .venv or a changed pyproject.toml,
not on every run. Runs the real script against stand-ins for dpkg and the venv's python."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _executable(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


def _setup(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    repo = tmp_path / "repo"
    (repo / "scripts").mkdir(parents=True)
    shutil.copy(ROOT / "scripts" / "setup", repo / "scripts" / "setup")
    shutil.copy(ROOT / "pyproject.toml", repo / "pyproject.toml")
    calls = tmp_path / "calls"
    # every system package is installed; the venv's python records what it is asked to do
    _executable(tmp_path / "bin" / "dpkg", "#!/bin/sh\nexit 0\n")
    _executable(repo / ".venv" / "bin" / "python", f'#!/bin/sh\necho "$*" >> {calls}\nexit 0\n')
    _executable(repo / ".venv" / "bin" / "soundservo", "#!/bin/sh\nexit 0\n")
    env = {**os.environ, "PATH": f"{tmp_path / 'bin'}:{os.environ['PATH']}"}
    return repo, env


def _pip_runs(tmp_path: Path) -> int:
    calls = tmp_path / "calls"
    return sum("pip install" in line for line in calls.read_text().splitlines()) if calls.exists() else 0


def test_a_second_run_skips_the_install_and_a_changed_pyproject_does_not(tmp_path):
    repo, env = _setup(tmp_path)
    run = ["bash", str(repo / "scripts" / "setup")]
    assert subprocess.run(run, env=env, capture_output=True, text=True, timeout=60).returncode == 0
    assert _pip_runs(tmp_path) == 1  # no stamp yet: installed
    res = subprocess.run(run, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and "up to date" in res.stdout and _pip_runs(tmp_path) == 1
    with (repo / "pyproject.toml").open("a") as f:
        f.write("\n# a new dependency would change this file\n")
    assert subprocess.run(run, env=env, capture_output=True, text=True, timeout=60).returncode == 0
    assert _pip_runs(tmp_path) == 2


def test_the_licence_is_an_spdx_expression_for_a_setuptools_that_reads_it():
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "BSD-3-Clause"  # a table is deprecated (setuptools, Feb 2027)
    assert "setuptools>=77" in meta["build-system"]["requires"]  # the first to read PEP 639 strings

"""bench/ as a package: every bench runs as `python -m bench.NAME`, with no path tricks, one cache root
and the seed syntax of `soundservo sim --seeds`."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bench import cache
from bench.options import BenchParser, add_seeds, seeds_text
from soundservo.cli.sim import parse_seeds

TREE = Path(__file__).resolve().parents[2]
BENCH = TREE / "bench"
SCRIPTS = sorted(p.stem for p in BENCH.glob("*.py") if 'if __name__ == "__main__":' in p.read_text())
CACHING = {  # the benches that keep rendered audio or responses, each with --cache
    "bench_commands", "bench_distance", "bench_first_step", "bench_harmonic", "bench_perception", "bench_track",
    "bench_turn", "fit_confidence",
}  # fmt: skip
SEEDED = {
    "bench_approach", "bench_calibrate", "bench_check", "bench_distance", "bench_edge", "bench_first_step",
    "bench_harmonic", "bench_sim", "bench_track", "bench_turn",
}  # fmt: skip


def _run(module: str, *args: str, home: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, cache.ENV: str(home / "cache"), "HOME": str(home)}
    command = [sys.executable, "-m", f"bench.{module}", *args]
    return subprocess.run(command, cwd=TREE, env=env, capture_output=True, text=True, timeout=120)


def test_no_bench_file_edits_the_import_path():
    files = [*BENCH.rglob("*.py"), *(TREE / "tests" / "bench").rglob("*.py")]
    assert len(files) > 15
    offenders = [str(p.relative_to(TREE)) for p in files if p != Path(__file__) and "sys.path" in p.read_text()]
    assert offenders == []


def test_bench_texts_name_what_they_measure_not_issues_or_temp_folders():
    pattern = re.compile(r"\bissues? \d|/tmp\b|\bi\d\d[a-z]?-cache|gettempdir\(\)\s*/")
    hits = [f"{p.name}: {m.group()}" for p in BENCH.glob("*.py") for m in pattern.finditer(p.read_text())]
    assert hits == []


# One process runs every bench as `python -m bench.NAME --help` would (runpy with run_name "__main__"
# and the module's spec, so `prog` and the guard are those of -m), each with its own stdout and stderr:
# the imports, not the help, are what costs, and a process per bench paid them 25 times.
_HELP_ALL = """
import contextlib, io, json, runpy, sys
out = {}
for name in sys.argv[1:]:
    stdout, stderr, code = io.StringIO(), io.StringIO(), 0
    sys.argv = [name, "--help"]
    sys.modules.pop(f"bench.{name}", None)  # imported by an earlier bench: run afresh, as -m would
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        try:
            runpy.run_module(f"bench.{name}", run_name="__main__", alter_sys=True)
        except SystemExit as stop:
            code = stop.code or 0
    out[name] = [code, stdout.getvalue(), stderr.getvalue()]
print(json.dumps(out))
"""


def test_every_bench_answers_help_quickly_without_doing_anything(tmp_path):
    assert {"bench_first_step", "bench_track", "bench_turn", "bench_sim", "fit_confidence"} <= set(SCRIPTS)
    assert "rooms" not in SCRIPTS and "cache" not in SCRIPTS
    env = {**os.environ, cache.ENV: str(tmp_path / "cache"), "HOME": str(tmp_path)}
    run = subprocess.run([sys.executable, "-c", _HELP_ALL, *SCRIPTS], cwd=TREE, env=env, capture_output=True,
                         text=True, timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-2000:]
    results = json.loads(run.stdout)
    assert set(results) == set(SCRIPTS)
    failed = {m: err[-500:] for m, (code, _, err) in results.items() if code != 0 or err}
    assert failed == {}
    for m, (_, out, _) in results.items():
        assert out.startswith(f"usage: python -m bench.{m} "), m
    assert {m for m, (_, out, _) in results.items() if "--cache DIR" in out} == CACHING
    assert {m for m, (_, out, _) in results.items() if "--seeds A-B" in out} == SEEDED
    assert not (tmp_path / "cache").exists() and not (tmp_path / ".cache").exists()  # nothing made for --help


def test_a_bad_seed_range_is_one_line_and_exit_2(tmp_path, capsys):
    """Every bench's --seeds is add_seeds' (the help test checks its metavar): one run through the
    command line, and each kind of bad range through the parser."""
    r = _run("bench_turn", "--seeds", "5-3", home=tmp_path)
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr == (
        "Error: argument --seeds: '5-3' is an empty range (A-B needs A <= B) (see 'python -m bench.bench_turn -h')\n"
    )
    parser = BenchParser(prog="bench")
    add_seeds(parser, "0-39", "tuning 0-39")
    for text in ("3:3", "0-9,5", "1,", "ten"):
        with pytest.raises(SystemExit) as stop:
            parser.parse_args(["--seeds", text])
        (line,) = capsys.readouterr().err.splitlines()
        assert stop.value.code == 2 and line.startswith("Error: argument --seeds: ")
        assert line.endswith("(see 'bench -h')")


@pytest.mark.parametrize(("dash", "colon"), [("0-39", "0:40"), ("1000-1039", "1000:1040"), ("7-7", "7:8")])
def test_a_bench_reads_a_range_either_way(dash, colon):
    parser = BenchParser(prog="bench")
    add_seeds(parser, "0-39", "tuning 0-39")
    assert parser.parse_args(["--seeds", dash]).seeds == parser.parse_args(["--seeds", colon]).seeds
    assert parser.parse_args(["--seeds", dash]).seeds == parse_seeds(dash)
    assert parser.parse_args([]).seeds == list(range(40))


@given(st.lists(st.integers(0, 10**6), min_size=1, max_size=40, unique=True))
def test_printed_seeds_read_back_as_the_same_seeds(seeds):
    text = seeds_text(seeds)
    assert parse_seeds(text) == seeds
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        assert text == f"{seeds[0]}-{seeds[-1]}"  # as the benches printed a range before: "0-39", "5-5"


def test_the_cache_root_is_the_option_else_the_variable_else_the_platforms(tmp_path, monkeypatch):
    monkeypatch.delenv(cache.ENV, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    assert cache.root() == tmp_path / "home" / ".cache" / "soundservo-bench"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")  # the XDG rule: only an absolute path counts
    assert cache.root() == tmp_path / "home" / ".cache" / "soundservo-bench"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.root() == tmp_path / "xdg" / "soundservo-bench"
    monkeypatch.setenv(cache.ENV, str(tmp_path / "variable"))
    assert cache.root() == tmp_path / "variable"
    cache.use(None)  # no --cache: the variable stays
    assert cache.root() == tmp_path / "variable"
    cache.use(tmp_path / "option")
    assert cache.root() == tmp_path / "option" and os.environ[cache.ENV] == str(tmp_path / "option")
    folder = cache.cache_dir("rooms-sim-16k")
    assert folder == tmp_path / "option" / "rooms-sim-16k" and folder.is_dir()


def test_a_cache_folder_that_cannot_be_made_is_one_line(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(cache.ENV, str(tmp_path / "file"))
    with pytest.raises(SystemExit, match=r"^Error: cache folder .*/file/rooms: Not a directory$"):
        cache.cache_dir("rooms")


def test_a_cached_array_is_made_once_and_read_back_as_made(tmp_path):
    made = []

    def make() -> np.ndarray:
        made.append(1)
        return np.arange(12, dtype=np.float32).reshape(6, 2) / 7

    path = tmp_path / "a.npy"
    first = cache.cached_array(path, make)
    again = cache.cached_array(path, make)
    assert made == [1] and again.dtype == np.float32
    np.testing.assert_array_equal(first, again)
    assert [p.name for p in tmp_path.iterdir()] == ["a.npy"]  # no temporary file left
    arrays = cache.cached_arrays(tmp_path / "b.npz", lambda: {"h": np.ones((2, 3)), "rt60": np.float64(0.4)})
    back = cache.cached_arrays(tmp_path / "b.npz", dict)
    assert set(back) == set(arrays) == {"h", "rt60"} and float(back["rt60"]) == 0.4
    np.testing.assert_array_equal(back["h"], np.ones((2, 3)))


def test_a_digest_changes_with_each_part_and_each_files_content(tmp_path):
    f = tmp_path / "code.py"
    f.write_text("x = 1\n")
    base = cache.digest({"rt60": 0.5}, [1, 2], np.arange(3), files=[f])
    assert base == cache.digest({"rt60": 0.5}, [1, 2], np.arange(3), files=[f])
    others = {
        cache.digest({"rt60": 0.6}, [1, 2], np.arange(3), files=[f]),
        cache.digest({"rt60": 0.5}, [1, 3], np.arange(3), files=[f]),
        cache.digest({"rt60": 0.5}, [1, 2], np.arange(4), files=[f]),
        cache.digest({"rt60": 0.5}, [1, 2], np.arange(3)),
    }
    g = tmp_path / "code2.py"
    g.write_text("x = 2\n")
    others.add(cache.digest({"rt60": 0.5}, [1, 2], np.arange(3), files=[g]))
    assert len(others) == 5 and base not in others


def test_bench_check_scores_one_seed_right_on_every_rig():
    """One seed through the bench's own path (render, the four rigs, the check): a real run, small."""
    from bench.bench_check import RIGS, _one

    out = _one(0)
    assert all(out[rig]["right"] for rig in RIGS), {rig: out[rig]["failed"] for rig in RIGS}

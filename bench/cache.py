"""The benches' one cache: a folder per kind of cached data, under one root.

The root is, in order: `--cache DIR` of the bench that runs, the environment variable
SOUNDSERVO_BENCH_CACHE, else the platform's cache folder ($XDG_CACHE_HOME/soundservo-bench, by default
~/.cache/soundservo-bench). Each folder under it is named for what it holds (`cache_dir("rooms-sim-16k")`).

A cached file is named by a digest of all that makes it (`digest`): the parameters of the render,
the source code that renders (the soundservo modules, and the bench's own rendering code), the data
files it reads and the versions of the libraries that compute it. Change any of them and the file
is made anew: a bench never reads a stale render. Files are written whole or not at all (a temporary
name, then renamed), so an interrupted or concurrent run leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import importlib.util
import json
import os
from collections.abc import Callable, Iterable
from importlib import metadata
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = [
    "ENV", "SIMULATOR", "add_option", "cache_dir", "cached_array", "cached_arrays", "digest", "module_files",
    "root", "scenario_digest", "use",
]  # fmt: skip

ENV = "SOUNDSERVO_BENCH_CACHE"
NAME = "soundservo-bench"
TREE = Path(__file__).resolve().parents[1]
LIBRARIES = ("numpy", "scipy", "pyroomacoustics", "soundfile")  # what computes and reads the audio
SIMULATOR = ("soundservo.sim.acoustics", "soundservo.sim.signals", "soundservo.sim.geometry")  # renders rooms


def add_option(parser: argparse.ArgumentParser) -> None:
    """`--cache DIR` on a bench that caches (call `use(args.cache)` after parsing)."""
    parser.add_argument(
        "--cache", type=Path, metavar="DIR",
        help=f"cache root (rendered audio and responses, made when absent) [${ENV}, else {default_root()}]",
    )  # fmt: skip


def use(folder: Path | None) -> None:
    """Make `folder` (a bench's --cache) the root for this process and the ones it starts."""
    if folder is not None:
        os.environ[ENV] = str(folder.resolve())


def default_root() -> Path:
    """The platform's cache folder for the benches (XDG on Linux: $XDG_CACHE_HOME, else ~/.cache)."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    return (Path(base) if os.path.isabs(base) else Path.home() / ".cache") / NAME


def root() -> Path:
    """The cache root: --cache, else $SOUNDSERVO_BENCH_CACHE, else `default_root()`."""
    chosen = os.environ.get(ENV, "")
    return Path(chosen) if chosen else default_root()


def cache_dir(name: str) -> Path:
    """The folder `name` under the root (created): where one kind of cached data lives."""
    folder = root() / name
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SystemExit(f"Error: cache folder {folder}: {err.strerror}") from None
    return folder


@functools.cache
def _file_digest(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()


@functools.cache
def _versions() -> list[str]:
    return [metadata.version(lib) for lib in LIBRARIES]


def _plain(value: object) -> object:
    """JSON for what json does not know: arrays and numpy numbers as lists and numbers, else the text."""
    return value.tolist() if hasattr(value, "tolist") else str(value)


def digest(*parts: object, files: Iterable[str | Path] = ()) -> str:
    """16 hex digits naming a cached item: the JSON of `parts` (parameters, source text), the content
    of `files` (modules, recordings) and the versions of LIBRARIES."""
    contents = [_file_digest(Path(f).resolve()) for f in files]
    text = json.dumps([parts, contents, _versions()], sort_keys=True, default=_plain)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def module_files(*names: str) -> list[str]:
    """The source files of the modules `names` (not imported), for `digest(files=...)`."""
    return [str(importlib.util.find_spec(name).origin) for name in names]


def scenario_digest(scenario: object, *parts: object, files: Iterable[str | Path] = ()) -> str:
    """`digest` of audio rendered from a loaded scenario: every resolved value of it (its repr, with
    this tree's path left out, so that worktrees share it), `parts`, the simulator's and the scenario
    loader's code, the scenario's recordings and `files`."""
    code = module_files(*SIMULATOR, "soundservo.sim.scenario")
    recordings = [src.signal.path for src in scenario.sources if src.signal.path is not None]  # type: ignore[attr-defined]
    return digest(repr(scenario).replace(str(TREE), "<tree>"), *parts, files=[*code, *recordings, *files])


def _save_whole(path: Path, save: Callable[[BinaryIO], None]) -> None:
    """`save` into a temporary file beside `path`, then renamed to it (atomic on one file system)."""
    part = path.with_name(f".{path.name}.{os.getpid()}.part")
    with open(part, "wb") as f:
        save(f)
    os.replace(part, path)


def cached_array(path: Path, make: Callable[[], np.ndarray]) -> np.ndarray:
    """The array saved at `path` (.npy), else `make()`, saved there and returned as saved."""
    if path.exists():
        return np.load(path)
    out = make()
    _save_whole(path, lambda f: np.save(f, out))
    return out


def cached_arrays(path: Path, make: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The named arrays saved at `path` (.npz), else `make()`, saved there and returned as saved."""
    if path.exists():
        with np.load(path) as f:
            return {name: f[name] for name in f.files}
    out = {name: np.asarray(a) for name, a in make().items()}
    _save_whole(path, lambda f: np.savez(f, **out))
    return out

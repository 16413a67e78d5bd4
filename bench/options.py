"""The benches' command-line conventions: errors as soundservo prints them, and `--seeds`.

Seeds are written as for `soundservo sim --seeds` (soundservo.cli.sim.parse_seeds, the one parser):
`A-B` (both ends included), `A:B` (B excluded, as Python's range) or a list such as `1,5,7`.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, NoReturn

from soundservo.cli.sim import parse_seeds, seed_ranges

__all__ = ["BenchParser", "add_seeds", "seeds_text"]


class BenchParser(argparse.ArgumentParser):
    """argparse named `python -m bench.NAME`, its errors one line `Error: ...` and exit 2."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        spec = getattr(sys.modules["__main__"], "__spec__", None)
        if "prog" not in kwargs and spec is not None:
            kwargs["prog"] = f"python -m {spec.name}"
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"Error: {message} (see '{self.prog} -h')\n")


def _seeds(text: str) -> list[int]:
    try:
        return parse_seeds(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_seeds(parser: argparse.ArgumentParser, default: str, uses: str) -> None:
    """`--seeds` (a list of seeds, parsed), `uses` telling which seeds serve for what."""
    parser.add_argument(
        "--seeds", type=_seeds, default=default, metavar="A-B",
        help=f"seeds: A-B (both included), A:B (B excluded) or 1,5,7 ({uses}) [{default}]",
    )  # fmt: skip


def seeds_text(seeds: list[int]) -> str:
    """Seeds as a bench prints them: `A-B` for a run of consecutive ones, runs joined by commas."""
    one = len(seeds) == 1  # one seed: "5-5", as the benches printed it
    return f"{seeds[0]}-{seeds[0]}" if one else seed_ranges(seeds)

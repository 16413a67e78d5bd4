"""`--seeds` of `soundservo sim` (and of the benches, which use the same parse_seeds): A-B includes B,
A:B does not, lists and mixtures in the order given; anything else is one line and exit 2."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from soundservo.cli.sim import MAX_SEEDS, parse_seeds

SCENARIO = Path(__file__).resolve().parents[2] / "data" / "scenarios" / "paper-a.toml"
seed = st.integers(0, 10**6)


@given(seed, st.integers(0, 300))
def test_a_dash_range_includes_both_ends_and_a_colon_range_excludes_the_last(start, extra):
    stop = start + extra
    assert parse_seeds(f"{start}-{stop}") == list(range(start, stop + 1))
    assert parse_seeds(f"{start}:{stop + 1}") == parse_seeds(f"{start}-{stop}")
    assert parse_seeds(f" {start} : {stop + 1} ") == parse_seeds(f"{start}:{stop + 1}")
    assert parse_seeds(str(start)) == [start]


@given(st.lists(st.tuples(seed, st.integers(0, 20), st.sampled_from(["-", ":", ""])), min_size=1, max_size=6))
def test_a_list_is_its_parts_in_order(parts):
    """Built from the parts' own meaning, independently of the parser: N; A-B = A..B; A:B = A..B-1."""
    text, expected = [], []
    for start, extra, sep in parts:
        if sep == "":
            text.append(str(start))
            expected.append(start)
        elif sep == "-":
            text.append(f"{start}-{start + extra}")
            expected += range(start, start + extra + 1)
        else:
            text.append(f"{start}:{start + extra + 1}")
            expected += range(start, start + extra + 1)
    if len(set(expected)) < len(expected):
        with pytest.raises(ValueError, match="twice"):
            parse_seeds(",".join(text))
    else:
        assert parse_seeds(",".join(text)) == expected


@given(st.text(max_size=12))
def test_any_text_is_seeds_or_one_line_value_error(text):
    try:
        seeds = parse_seeds(text)
    except ValueError as err:
        assert "\n" not in str(err) and str(err)
    else:
        assert seeds and all(s >= 0 for s in seeds) and len(set(seeds)) == len(seeds)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("3-1", "'3-1' is an empty range (A-B needs A <= B)"),
        ("3:3", "'3:3' is an empty range (A:B needs A < B)"),
        ("5:2", "'5:2' is an empty range (A:B needs A < B)"),
        ("0-9,5", "'0-9,5' names seed 5 twice"),
        ("", "expected seeds like 0-99, 0:100 or 1,5,7; got ''"),
        ("1,", "expected seeds like 0-99, 0:100 or 1,5,7; got '1,'"),
        ("-3", "expected seeds like 0-99, 0:100 or 1,5,7; got '-3'"),
        ("1-2-3", "expected seeds like 0-99, 0:100 or 1,5,7; got '1-2-3'"),
        ("0..9", "expected seeds like 0-99, 0:100 or 1,5,7; got '0..9'"),
        ("ten", "expected seeds like 0-99, 0:100 or 1,5,7; got 'ten'"),
        (f"0:{MAX_SEEDS + 1}", f"'0:{MAX_SEEDS + 1}' names more than {MAX_SEEDS} seeds"),
    ],
)
def test_bad_seeds_are_one_line_and_exit_2(run_cli, tmp_path, text, message):
    with pytest.raises(ValueError) as err:
        parse_seeds(text)
    assert str(err.value) == message
    res = run_cli("sim", SCENARIO, "--seeds", text, "-o", tmp_path / "out")
    assert res.exit_code == 2 and res.stdout == ""
    (line,) = res.stderr.splitlines()
    assert line.startswith(f"Error: Invalid value for '--seeds': {message} (see '") and line.endswith(" sim -h')")
    assert not (tmp_path / "out").exists()


def test_sim_sweeps_the_same_seeds_written_either_way(run_cli, tmp_path):
    logs = {}
    for text in ("3-4", "3:5"):
        folder = tmp_path / text.replace(":", "colon")
        res = run_cli("sim", SCENARIO, "--seeds", text, "--duration", "0.2", "-o", folder)
        assert res.exit_code == 0 and res.stderr.splitlines()[-1] == f"Info: 2 logs in {folder}"
        logs[text] = sorted(p.name for p in folder.iterdir())
    assert logs["3-4"] == logs["3:5"] == ["paper-a-seed003.mcap", "paper-a-seed004.mcap"]

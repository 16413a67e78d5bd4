"""bench/bench_turn.py's `--set` ablations: InitClusterConfig fields, values read as JSON."""

from __future__ import annotations

import pytest

from bench.bench_turn import overrides
from soundservo.stages.init_cluster import InitClusterConfig


def test_set_pairs_become_config_fields() -> None:
    got = overrides(["turned_anchor_reach=0", "straight_onset=null", "selection=coactivity", "candidates=12"])
    assert got == {"turned_anchor_reach": 0, "straight_onset": None, "selection": "coactivity", "candidates": 12}
    config = InitClusterConfig(sources=2, **got)
    assert config.turned_anchor_reach == 0 and config.straight_onset is None and config.candidates == 12
    assert overrides([]) == {}


@pytest.mark.parametrize("pair", ["turned_anchor_reach", "no_such_field=1", "=1"])
def test_set_refuses_what_is_not_a_field(pair: str) -> None:
    with pytest.raises(SystemExit, match="InitClusterConfig"):
        overrides([pair])

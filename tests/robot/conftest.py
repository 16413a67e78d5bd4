"""Shared by the robot tests: every odometry() a test reads, on any ArcosRobot, has stamps that never
go back (before and after its first command: one clock from the first SIP)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator

import pytest

from soundservo.log.records import Odometry
from soundservo.robot.driver import ArcosRobot


@pytest.fixture(autouse=True)
def _odometry_stamps_never_go_back(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Every odometry() a test reads, before and after its first command: stamps never go back."""
    seen: dict[int, list[int]] = {}
    original = ArcosRobot.odometry

    def recording(self: ArcosRobot) -> Odometry | None:
        odom = original(self)
        if odom is not None:
            seen.setdefault(id(self), []).append(odom.stamp)
        return odom

    monkeypatch.setattr(ArcosRobot, "odometry", recording)
    yield
    for stamps in seen.values():
        assert all(b >= a for a, b in itertools.pairwise(stamps)), stamps

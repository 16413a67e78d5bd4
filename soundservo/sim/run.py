"""Run a scenario into a log: one seed to one file or stream, or a sweep of seeds to a folder."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from soundservo.cli.runner import stage_metadata
from soundservo.log.writer import LogWriter
from soundservo.sim.loop import SimRun
from soundservo.sim.scenario import load_scenario

__all__ = ["SimJob", "run_job", "run_to_writer"]


@dataclass(frozen=True)
class SimJob:
    """One simulation: scenario file, seed (None = the file's), duration override, output path."""

    scenario: str
    output: str
    seed: int | None = None
    duration: float | None = None
    servo: tuple[tuple[str, Any], ...] = ()
    overwrite: bool = False
    realtime: bool = False


def run_to_writer(job: SimJob, writer: LogWriter) -> dict[str, Any]:
    """Run `job` into an open writer; returns a small summary (simulated and wall seconds)."""
    scenario = load_scenario(job.scenario)
    if job.seed is not None:
        scenario = dataclasses.replace(scenario, seed=job.seed)
    run = SimRun(scenario, duration=job.duration, servo_overrides=dict(job.servo))
    writer.write_metadata(stage_metadata("sim", run.parameters()))
    t0, last = time.monotonic(), 0
    for msg in run.messages():
        if job.realtime:  # pace like a sound card: a message is written once its time has come
            time.sleep(max(0.0, t0 + msg.log_time * 1e-9 - time.monotonic()))
        writer.write(msg)
        last = msg.log_time
    return {"simulated_s": last * 1e-9, "wall_s": time.monotonic() - t0, "goal_reached": run.servo.done}


def run_job(job: SimJob) -> str:
    """Run `job` into its own file (what a sweep's workers call); returns the path."""
    Path(job.output).parent.mkdir(parents=True, exist_ok=True)
    with LogWriter(job.output, overwrite=job.overwrite) as writer:
        run_to_writer(job, writer)
    return job.output

"""Run a scenario into a log: one seed to one file or stream, or a sweep of seeds to a folder."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from soundservo.log.writer import LogWriter, stage_metadata
from soundservo.pipeline import Layer, file_layer
from soundservo.sim.loop import SimRun
from soundservo.sim.scenario import load_scenario

__all__ = ["SimJob", "job_layers", "run_job", "run_to_writer", "sim_run"]


@dataclass(frozen=True)
class SimJob:
    """One simulation: scenario file, seed (None = the file's), duration override, output path.

    `preset` replaces the scenario's preset; `config` is a TOML file of [model], [tdoa], [track],
    [init_cluster] and [servo] tables applied on top of the scenario's (the same tables as the stages'
    own `--config`); `options` holds {table: {field: value}} applied last.
    """

    scenario: str
    output: str
    seed: int | None = None
    duration: float | None = None
    options: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = ()
    overwrite: bool = False
    realtime: bool = False
    config: str | None = None
    preset: str | None = None


def job_layers(job: SimJob) -> tuple[Layer, ...]:
    """The config layers of a job on top of its scenario: its --config file, then its options."""
    options = {table: dict(values) for table, values in job.options}
    return (*([file_layer(job.config)] if job.config else []), ("options", options))


def sim_run(job: SimJob) -> SimRun:
    """The `SimRun` of a job: its scenario (and seed), preset, the config file's tables, the options."""
    scenario = load_scenario(job.scenario)
    if job.seed is not None:
        scenario = dataclasses.replace(scenario, seed=job.seed)
    return SimRun(scenario, duration=job.duration, layers=job_layers(job), preset=job.preset)


def run_to_writer(
    job: SimJob, writer: LogWriter, *, progress: Callable[[float, float], None] | None = None
) -> dict[str, Any]:
    """Run `job` into an open writer; returns a small summary (simulated and wall seconds).

    `progress(simulated_s, total_s)` is called every 0.1 simulated second (log time), and at the end.
    """
    run = sim_run(job)
    writer.write_metadata(stage_metadata("sim", run.parameters()))
    start, last, reported = time.monotonic(), 0, 0
    clock: float | None = None  # wall time of sample 0, set by the first message (after the set-up)
    for msg in run.messages():
        if job.realtime:  # pace like a sound card: a message is written once its time has come
            clock = time.monotonic() - msg.log_time * 1e-9 if clock is None else clock
            time.sleep(max(0.0, clock + msg.log_time * 1e-9 - time.monotonic()))
        writer.write(msg)
        last = max(last, msg.log_time)
        if progress is not None and last - reported >= 100_000_000:
            reported = last
            progress(last * 1e-9, run.seconds)
    if progress is not None:
        progress(last * 1e-9, run.seconds)
    return {"simulated_s": last * 1e-9, "wall_s": time.monotonic() - start, "goal_reached": run.servo.done}


def run_job(job: SimJob) -> str:
    """Run `job` into its own file (what a sweep's workers call); returns the path."""
    Path(job.output).parent.mkdir(parents=True, exist_ok=True)
    with LogWriter(job.output, overwrite=job.overwrite) as writer:
        run_to_writer(job, writer)
    return job.output

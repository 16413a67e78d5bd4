"""Run a scenario into a log: one seed to one file or stream, or a sweep of seeds to a folder."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from soundservo.config import load_toml
from soundservo.errors import BadInput
from soundservo.log.writer import LogWriter, stage_metadata
from soundservo.sim.loop import SimRun
from soundservo.sim.scenario import load_scenario

__all__ = ["CONFIG_TABLES", "SimJob", "config_file_layers", "run_job", "run_to_writer", "sim_run"]


# the tables of a `--config` file that `soundservo sim` reads, and the SimRun layers they feed
CONFIG_TABLES = {"tdoa": "tdoa_overrides", "track": "track_overrides", "init_cluster": "init_overrides",
                 "servo": "servo_overrides"}  # fmt: skip


@dataclass(frozen=True)
class SimJob:
    """One simulation: scenario file, seed (None = the file's), duration override, output path.

    `config` is a TOML file whose [tdoa], [track], [init_cluster] and [servo] tables apply on top of
    the scenario's (the same tables as the stages' own `--config`); `servo` holds option overrides
    applied last.
    """

    scenario: str
    output: str
    seed: int | None = None
    duration: float | None = None
    servo: tuple[tuple[str, Any], ...] = ()
    overwrite: bool = False
    realtime: bool = False
    config: str | None = None


def sim_run(job: SimJob) -> SimRun:
    """The `SimRun` of a job: its scenario (and seed), the config file's tables, then the options."""
    scenario = load_scenario(job.scenario)
    if job.seed is not None:
        scenario = dataclasses.replace(scenario, seed=job.seed)
    layers = config_file_layers(job.config)
    layers["servo_overrides"] = [*layers.get("servo_overrides", []), ("options", dict(job.servo))]
    return SimRun(scenario, duration=job.duration, **layers)  # type: ignore[arg-type]


def config_file_layers(path: str | None) -> dict[str, list[tuple[str, dict[str, Any] | None]]]:
    """The build_config layers of each SimRun stage from a `--config` TOML file (none without a file).

    Raises:
        BadInput: the file is missing or malformed, or has a table sim does not know.
    """
    if path is None:
        return {}
    data = load_toml(path)
    unknown = sorted(set(data) - set(CONFIG_TABLES))
    if unknown:
        raise BadInput(f"{path}: unknown table [{unknown[0]}] (sim reads {', '.join(f'[{t}]' for t in CONFIG_TABLES)})")
    out: dict[str, list[tuple[str, dict[str, Any] | None]]] = {}
    for table, layer in CONFIG_TABLES.items():
        if table in data:
            if not isinstance(data[table], dict):
                raise BadInput(f"{path}: [{table}] must be a table")
            out[layer] = [(f"{path} [{table}]", data[table])]
    return out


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

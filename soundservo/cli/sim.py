"""`soundservo sim`: the closed loop in a simulated reverberant room, one seed or a sweep."""

from __future__ import annotations

import functools
import logging
import re
from pathlib import Path

import click

from soundservo.cli._ros2 import ros2_options
from soundservo.cli.options import SECONDS, config_option, output_log, overwrite_option, preset_option
from soundservo.cli.view import open_view, view_options
from soundservo.errors import BadInput
from soundservo.log.errors import LogExistsError

__all__ = ["MAX_SEEDS", "command", "parse_seeds", "seed_ranges"]

log = logging.getLogger("soundservo")


MAX_SEEDS = 1_000_000  # a sweep larger than this is a typo, not a plan (and would fill the memory)
_SEED_PART = re.compile(r"([0-9]+)\s*(?:([-:])\s*([0-9]+))?")


def parse_seeds(text: str) -> list[int]:
    """The seeds a `--seeds` text names, in the order given.

    Comma-separated parts, each one seed `N`, a range `A-B` (A to B, both included: "0-39" is 40
    seeds) or a range `A:B` (A to B - 1, as Python's range(A, B): "0:40" is the same 40 seeds).
    Raises ValueError with a one-line message for anything else, an empty range, a seed named twice
    or more than MAX_SEEDS seeds.
    """
    seeds: list[int] = []
    for raw in text.split(","):
        part = raw.strip()
        match = _SEED_PART.fullmatch(part)
        if match is None:
            raise ValueError(f"expected seeds like 0-99, 0:100 or 1,5,7; got {text!r}")
        first, sep, last = match.groups()
        start = int(first)
        stop = start + 1 if sep is None else int(last) + (sep == "-")  # A-B includes B, A:B does not
        if stop <= start:
            need = "A <= B" if sep == "-" else "A < B"
            raise ValueError(f"{part!r} is an empty range (A{sep}B needs {need})")
        if len(seeds) + stop - start > MAX_SEEDS:
            raise ValueError(f"{text!r} names more than {MAX_SEEDS} seeds")
        seeds += range(start, stop)
    seen: set[int] = set()
    for seed in seeds:
        if seed in seen:
            raise ValueError(f"{text!r} names seed {seed} twice")
        seen.add(seed)
    return seeds


def _seeds(ctx: click.Context, param: click.Parameter, value: str | None) -> list[int] | None:
    if value is None:
        return None
    try:
        return parse_seeds(value)
    except ValueError as err:
        raise click.BadParameter(str(err)) from None


@click.command("sim")
@click.argument("scenario", metavar="SCENARIO.toml", type=click.Path(dir_okay=False))
@click.option("--seed", type=click.IntRange(min=0),
              help="Replace the scenario's seed (start heading, noises, sensor noise).")  # fmt: skip
@click.option("--seeds", callback=_seeds, metavar="A-B",
              help="Sweep seeds, one log per seed in the -o folder: A-B (both included), A:B (B excluded) "
                   "or a list such as 1,5,7.")  # fmt: skip
@click.option("--duration", type=SECONDS, help="Simulated seconds [the scenario's].")
@click.option("--realtime", is_flag=True, help="Pace the output like a sound card (for live pipe chains).")
@click.option("--jobs", type=click.IntRange(min=0), default=1, show_default=True,
              help="Worker processes for --seeds (0: one per core).")  # fmt: skip
@click.option("--scheduler", metavar="tcp://HOST:8786", help="Run --seeds on a Dask cluster.")
@click.option("--serve-robot", "serve_robot", type=int, metavar="PORT",
              help="Be the world for an external controller: an ARCOS robot on 127.0.0.1:PORT and the "
                   "room's audio paced like a sound card (see soundservo.sim.live).")  # fmt: skip
@click.option("--serve-ros2", "serve_ros2", is_flag=True,
              help="Be the world as a ROS 2 robot: cmd_vel in, odom out over DDS (ROS_DOMAIN_ID), the room's "
                   "audio paced like a sound card (see soundservo.sim.live_ros2).")  # fmt: skip
@ros2_options(rate=False)
@click.option("--controller-timeout", type=SECONDS, default=60.0, show_default=True,
              help="With --serve-robot: fail (exit 1) if no controller enabled the robot within this (s).")  # fmt: skip
@config_option
@preset_option
@output_log
@overwrite_option
@view_options()
def command(scenario: str, seed: int | None, seeds: list[int] | None, duration: float | None, realtime: bool,
            jobs: int, scheduler: str | None, serve_robot: int | None, serve_ros2: bool,
            ros_namespace: str | None, ros_twist: str | None, controller_timeout: float, config_file: str | None,
            preset: str | None, output: str, overwrite: bool, view: object, view_wait: bool) -> None:  # fmt: skip
    """Run SCENARIO.toml in closed loop and log what the live path logs plus /sim/truth/*.

    The robot (a kinematic unicycle with the scenario's limits, accelerations and latency) is driven by
    the same capture, tdoa and servo stages as a live run; see data/scenarios/ for the paper's two
    experiments and a harder one. Stage settings: the preset (--preset, else the scenario's
    `preset`, else default), then the scenario's [task.servo], [task.tdoa], [task.track],
    [task.init_cluster] and [task.model], then the --config file's tables ([model], [tdoa], [track],
    [init_cluster], [servo]). The model's d, c and D_x are the simulated robot's. As on the robot, a
    scenario with two or more sources starts with the first step: the robot listens still, then turns
    in place (init_cluster.turn, 30 deg each way and back; 0 = still) before it servos.
    """
    from soundservo.log.writer import LogWriter
    from soundservo.sim.loop import sim_config
    from soundservo.sim.run import SimJob, job_layers, run_job, run_to_writer
    from soundservo.sim.scenario import load_scenario

    loaded = load_scenario(scenario)  # a bad scenario or config is reported before any output is made
    sim_config(loaded, *job_layers(SimJob(scenario, output, config=config_file)), preset=preset)
    if view is not None and seeds is not None:
        raise BadInput("--view serves one run: it does not take --seeds")
    if not serve_ros2 and (ros_namespace is not None or ros_twist is not None):
        raise BadInput("--ros-namespace and --ros-twist need --serve-ros2")
    if serve_ros2:
        ros = {"namespace": ros_namespace or "", "twist": ros_twist or "plain"}
        _serve_ros2(loaded, seed, duration, ros, serve_robot, seeds, output, overwrite, view, view_wait)
        return
    if serve_robot is not None:
        _serve(loaded, seed, duration, serve_robot, seeds, output, overwrite, view, view_wait, controller_timeout)
        return
    if seeds is None:
        job = SimJob(scenario, output, seed, duration, overwrite=overwrite, realtime=realtime, config=config_file,
                     preset=preset)  # fmt: skip
        with open_view(LogWriter(output, overwrite=overwrite), view, command="sim", wait=view_wait) as writer:
            summary = _with_progress(job, writer, run_to_writer)
        log.info("simulated %.1f s in %.1f s", summary["simulated_s"], summary["wall_s"])
        return
    make = functools.partial(SimJob, config=config_file, preset=preset, overwrite=overwrite)
    _sweep(scenario, seeds, duration, output, jobs, scheduler, make, run_job)


def _with_progress(job: object, writer: object, run: object) -> dict[str, object]:
    """Run one simulation with a progress bar (simulated seconds) on a terminal, for a file output."""
    import sys

    from soundservo.cli.progress import Progress

    show = sys.stderr.isatty() and not writer.streaming  # type: ignore[attr-defined]
    total = job.duration or load_duration(job.scenario)  # type: ignore[attr-defined]
    with Progress(total, enabled=show, label="sim: simulated", unit="s") as bar:
        return run(job, writer, progress=lambda t, _total: bar.update(t))  # type: ignore[operator]


def load_duration(path: str) -> float:
    from soundservo.sim.scenario import load_scenario

    return load_scenario(path).task.duration


def _serve(scenario: object, seed: int | None, duration: float | None, port: int, seeds: list[int] | None,
           output: str, overwrite: bool, view: object = None, view_wait: bool = False,
           controller_timeout: float = 60.0) -> None:  # fmt: skip
    import dataclasses

    from soundservo.log.writer import LogWriter
    from soundservo.sim.live import serve_world

    if seeds is not None:
        raise BadInput("--serve-robot runs one world: it does not take --seeds")
    if seed is not None:
        scenario = dataclasses.replace(scenario, seed=seed)  # type: ignore[type-var]
    seconds = duration if duration is not None else scenario.task.duration  # type: ignore[attr-defined]
    with open_view(LogWriter(output, overwrite=overwrite), view, command="sim-world", wait=view_wait) as writer:
        serve_world(scenario, writer, port=port, duration=seconds, wait_controller=controller_timeout)  # type: ignore[arg-type]


def _serve_ros2(scenario: object, seed: int | None, duration: float | None, ros: dict[str, str],
                serve_robot: int | None, seeds: list[int] | None, output: str, overwrite: bool, view: object,
                view_wait: bool) -> None:  # fmt: skip
    import dataclasses

    from soundservo.log.writer import LogWriter
    from soundservo.robot.ros2_dds import domain_id, load, qualified_topic
    from soundservo.sim.live_ros2 import serve_world_ros2

    if seeds is not None or serve_robot is not None:
        raise BadInput("--serve-ros2 runs one world: it does not take --seeds or --serve-robot")
    qualified_topic("odom", ros["namespace"])  # bad settings or a missing extra: exit 2 before any output
    domain_id()
    load()
    if seed is not None:
        scenario = dataclasses.replace(scenario, seed=seed)  # type: ignore[type-var]
    seconds = duration if duration is not None else scenario.task.duration  # type: ignore[attr-defined]
    with open_view(LogWriter(output, overwrite=overwrite), view, command="sim-world", wait=view_wait) as writer:
        serve_world_ros2(scenario, writer, duration=seconds, **ros)  # type: ignore[arg-type]


def _sweep(scenario: str, seeds: list[int], duration: float | None, folder: str, jobs: int,
           scheduler: str | None, make_job: object, run_job: object) -> None:  # fmt: skip
    from soundservo.analysis.batch import SweepStopped, default_jobs, map_logs

    stem = Path(scenario).stem
    targets = _sweep_targets(folder, stem, seeds, overwrite=make_job.keywords["overwrite"])  # type: ignore[attr-defined]
    jobs_list = [make_job(scenario, str(t), s, duration) for s, t in zip(seeds, targets, strict=True)]  # type: ignore[operator]
    try:
        outcomes = map_logs(run_job, jobs_list, jobs=jobs or default_jobs(), scheduler=scheduler, label=f"sim {stem}")  # type: ignore[arg-type]
    except SweepStopped as stop:
        _say_stopped(stop, seeds, folder)
        stop.said = True
        raise
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        click.echo(f"Error: {o.error}", err=True)
    if failed:
        raise (
            BadInput(f"{len(failed)} of {len(outcomes)} simulations failed")
            if all(o.bad_input for o in failed)
            else click.ClickException(f"{len(failed)} of {len(outcomes)} simulations failed")
        )
    click.echo(f"Info: {len(outcomes)} logs in {folder}", err=True)


def _sweep_targets(folder: str, stem: str, seeds: list[int], *, overwrite: bool) -> list[Path]:
    """The seeds' log paths in the -o folder, checked before any simulation starts."""
    if folder == "-":
        raise BadInput("--seeds writes one log per seed: -o must be a folder, not '-'")
    where = Path(folder)
    if where.exists() and not where.is_dir():
        raise BadInput(f"-o {folder}: is a file; --seeds writes one log per seed into a folder")
    if not where.exists() and where.suffix.lower() == ".mcap":
        raise BadInput(f"-o {folder}: names a log file; --seeds writes one log per seed into a folder (-o DIR)")
    targets = [where / f"{stem}-seed{s:03d}.mcap" for s in seeds]
    existing = [t for t in targets if t.exists()]
    if existing and not overwrite:
        more = f" (and {len(existing) - 1} more)" if len(existing) > 1 else ""
        raise LogExistsError(f"{existing[0]}: exists{more}")
    if any(t.is_dir() for t in existing):
        raise BadInput(f"{next(t for t in existing if t.is_dir())}: is a directory, not a log file")
    return targets


def _say_stopped(stop: object, seeds: list[int], folder: str) -> None:
    """The one summary line of a sweep a signal stopped: the seeds complete, cut, not started."""
    from soundservo.analysis.batch import NOT_STARTED
    from soundservo.log.writer import take_endings

    take_endings()  # the seeds run in this process said their own endings: the summary says them all
    kinds: dict[str, list[int]] = {"complete": [], "cut": [], "not started": [], "failed": []}
    for seed, o in zip(seeds, stop.outcomes, strict=True):  # type: ignore[attr-defined]
        kind = ("complete" if o.ok else "not started" if o.stopped == NOT_STARTED
                else "cut" if o.stopped else "failed")  # fmt: skip
        kinds[kind].append(seed)
    parts = [f"{k} {seed_ranges(v)}" for k, v in kinds.items() if v]
    click.echo(f"Info: sweep stopped by {stop.name} ({folder}): seeds {'; '.join(parts)}"  # type: ignore[attr-defined]
               " (a cut seed's partial log is at its name, or at NAME.interrupted.mcap beside a log it would replace)",
               err=True)  # fmt: skip


def seed_ranges(seeds: list[int]) -> str:
    """'1-3,7': consecutive seeds as ranges."""
    runs: list[list[int]] = []
    for s in seeds:
        if runs and s == runs[-1][-1] + 1:
            runs[-1].append(s)
        else:
            runs.append([s])
    return ",".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)

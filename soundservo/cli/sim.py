"""`soundservo sim`: the closed loop in a simulated reverberant room, one seed or a sweep."""

from __future__ import annotations

import logging

import click

from soundservo.cli.options import output_log, overwrite_option
from soundservo.errors import BadInput

__all__ = ["command"]

log = logging.getLogger("soundservo")


def _seeds(ctx: click.Context, param: click.Parameter, value: str | None) -> list[int] | None:
    if value is None:
        return None
    try:
        seeds: list[int] = []
        for part in value.split(","):
            lo, _, hi = part.partition("-")
            seeds += list(range(int(lo), int(hi) + 1)) if hi else [int(lo)]
    except ValueError:
        raise click.BadParameter(f"expected seeds like 0-99 or 1,5,7; got {value!r}") from None
    return seeds


@click.command("sim")
@click.argument("scenario", metavar="SCENARIO.toml", type=click.Path(dir_okay=False))
@click.option("--seed", type=int, help="Replace the scenario's seed (start heading, noises, sensor noise).")
@click.option("--seeds", callback=_seeds, metavar="A-B", help="Sweep seeds: one log per seed in the -o folder.")
@click.option("--duration", type=float, help="Simulated seconds [the scenario's].")
@click.option("--realtime", is_flag=True, help="Pace the output like a sound card (for live pipe chains).")
@click.option("--jobs", type=int, default=1, show_default=True, help="Worker processes for --seeds.")
@click.option("--scheduler", metavar="tcp://HOST:8786", help="Run --seeds on a Dask cluster.")
@output_log
@overwrite_option
def command(scenario: str, seed: int | None, seeds: list[int] | None, duration: float | None, realtime: bool,
            jobs: int, scheduler: str | None, output: str, overwrite: bool) -> None:  # fmt: skip
    """Run SCENARIO.toml in closed loop and log what the live path logs plus /sim/truth/*.

    The robot (a kinematic unicycle with the scenario's limits, accelerations and latency) is driven by
    the same capture, tdoa and servo stages as a live run; see data/scenarios/ for the paper's two
    experiments and a harder one.
    """
    from soundservo.log.writer import LogWriter
    from soundservo.sim.run import SimJob, run_job, run_to_writer
    from soundservo.sim.scenario import load_scenario

    load_scenario(scenario)  # a bad scenario is reported before any output is made
    if seeds is None:
        job = SimJob(scenario, output, seed, duration, overwrite=overwrite, realtime=realtime)
        with LogWriter(output, overwrite=overwrite) as writer:
            summary = run_to_writer(job, writer)
        log.info("simulated %.1f s in %.1f s", summary["simulated_s"], summary["wall_s"])
        return
    _sweep(scenario, seeds, duration, output, overwrite, jobs, scheduler, SimJob, run_job)


def _sweep(scenario: str, seeds: list[int], duration: float | None, folder: str, overwrite: bool, jobs: int,
           scheduler: str | None, job_type: type, run_job: object) -> None:  # fmt: skip
    from pathlib import Path

    from soundservo.analysis.batch import map_logs

    if folder == "-":
        raise BadInput("--seeds writes one log per seed: -o must be a folder, not '-'")
    stem = Path(scenario).stem
    jobs_list = [job_type(scenario, str(Path(folder) / f"{stem}-seed{s:03d}.mcap"), s, duration, overwrite=overwrite)
                 for s in seeds]  # fmt: skip
    outcomes = map_logs(run_job, jobs_list, jobs=jobs, scheduler=scheduler, label=f"sim {stem}")  # type: ignore[arg-type]
    failed = [o for o in outcomes if not o.ok]
    for o in failed:
        click.echo(f"Error: {o.error}", err=True)
    if failed:
        raise BadInput(f"{len(failed)} of {len(outcomes)} simulations failed") if all(o.bad_input for o in failed) \
            else click.ClickException(f"{len(failed)} of {len(outcomes)} simulations failed")
    click.echo(f"{len(outcomes)} logs in {folder}", err=True)

"""Benchmark of `soundservo analyze`: logs per second with 1 and 2 workers, and one worker's peak memory.

Writes N synthetic closed-loop logs of S seconds (peaks at 19 Hz, /track, /cmd_vel, /odom and the
simulator's truth topics, with LogWriter; the run generator is tests/analysis/synthetic_logs.py), then
analyses them with `analyze_logs` in one process, in a pool of 2, optionally on a local Dask cluster
of 2 worker processes, and with figures on a few logs. The peak resident memory of a worker
(ru_maxrss) is measured after 10 % of the logs and after all of them, in fresh pools: it should not
grow with the number of logs.

    python -m bench.bench_analyze [--logs 100] [--seconds 30] [--dask] [--plots 10] [--repeat 1]
"""

from __future__ import annotations

import os
import resource
import tempfile
import time
from functools import partial
from pathlib import Path

from bench.options import BenchParser
from soundservo.analysis.batch import analyze_log, analyze_logs, map_logs
from tests.analysis.synthetic_logs import write_run


def _write(item: tuple[str, int], seconds: float) -> str:
    path, seed = item
    write_run(Path(path), seed, seconds=seconds)
    return path


def _rss_after(path: str) -> tuple[int, float]:
    """Analyse one log in a worker; report the worker's pid and its peak resident memory (MiB)."""
    analyze_log(path)
    return os.getpid(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _cpu_after(path: str) -> tuple[int, float]:
    """Analyse one log in a worker; report the worker's pid and the CPU time it has used so far (s)."""
    analyze_log(path)
    return os.getpid(), time.process_time()


def _pool_cpu(paths: list[str]) -> tuple[float, float]:
    """Wall time and total worker CPU time (s) of analysing `paths` in a pool of 2."""
    t0 = time.perf_counter()
    out = map_logs(_cpu_after, paths, jobs=2, progress=False)
    wall = time.perf_counter() - t0
    per_pid: dict[int, float] = {}
    for o in out:
        if o.value is not None:
            per_pid[o.value[0]] = max(per_pid.get(o.value[0], 0.0), o.value[1])
    return wall, sum(per_pid.values())


def _timed(label: str, paths: list[str], **kw: object) -> tuple[str, int, float, float]:
    """Wall time, and CPU time of this process and its finished children (s)."""
    t0, c0 = time.perf_counter(), _cpu()
    report = analyze_logs(paths, progress=False, **kw)  # type: ignore[arg-type]
    dt, cpu = time.perf_counter() - t0, _cpu() - c0
    assert len(report.rows) == len(paths) and not report.errors, report.errors[:1]
    return label, len(paths), dt, cpu


def _cpu() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _peak_worker_mib(paths: list[str]) -> float:
    out = map_logs(_rss_after, paths, jobs=2, progress=False)
    return max(o.value[1] for o in out if o.value is not None)


def main() -> None:
    ap = BenchParser(description=__doc__.split("\n")[0])
    ap.add_argument("--logs", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--plots", type=int, default=10, help="logs to analyse with figures (0: skip)")
    ap.add_argument("--repeat", type=int, default=1, help="analyse each log this many times (a longer run)")
    ap.add_argument("--dask", action="store_true", help="also run on a local Dask cluster (2 processes)")
    args = ap.parse_args()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        items = [(os.path.join(tmp, f"seed{s:03d}.mcap"), s) for s in range(args.logs)]
        t0 = time.perf_counter()
        outs = map_logs(partial(_write, seconds=args.seconds), items, jobs=2, progress=False)
        paths = [o.value for o in outs if o.value is not None]
        size = sum(os.path.getsize(p) for p in paths) / len(paths) / 1e6
        print(f"wrote {len(paths)} logs of {args.seconds:g} s ({size:.2f} MB each) "
              f"in {time.perf_counter() - t0:.1f} s with 2 workers")  # fmt: skip
        _timed("warm-up", paths[:2], jobs=1)
        work = paths * args.repeat
        rows = [_timed("in-process (jobs 1)", work, jobs=1), _timed("pool, 2 workers", work, jobs=2)]
        if args.dask:
            from distributed import LocalCluster

            with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
                rows.append(_timed("dask LocalCluster, 2 procs", work, scheduler=cluster.scheduler_address))
        if args.plots:
            plots = os.path.join(tmp, "plots")
            rows.append(_timed("pool 2, with figures", paths[: args.plots], jobs=2, plots=plots))
        pool_wall, pool_cpu = _pool_cpu(work)
        few = paths[: max(2, len(paths) // 10)]
        rss_few, rss_all = _peak_worker_mib(few), _peak_worker_mib(paths)
    base = rows[0][1] / rows[0][2]
    print("\n| executor | logs | wall (s) | logs/s | speed-up | CPU (s) | logs per CPU-second |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for label, n, dt, cpu in rows:
        # the CPU of pool workers (children of the fork server) is not visible from here
        per_cpu = f"{cpu:.2f} | {n / cpu:.1f}" if label.startswith("in-process") else "- | -"
        print(f"| {label} | {n} | {dt:.2f} | {n / dt:.1f} | {n / dt / base:.2f} | {per_cpu} |")
    in_cpu = rows[0][3]
    print(f"\npool of 2, CPU time of its workers: {pool_cpu:.2f} s for {len(work)} logs ({len(work) / pool_cpu:.1f} "
          f"logs per CPU-second, {pool_cpu / in_cpu:.2f}x the in-process CPU time; wall {pool_wall:.2f} s). "
          f"With two free cores the pool's speed-up is at most 2 x {in_cpu / pool_cpu:.2f} = "
          f"{2 * in_cpu / pool_cpu:.2f}.")  # fmt: skip
    print(f"\npeak memory of one worker: {rss_few:.0f} MiB after {len(few)} logs, "
          f"{rss_all:.0f} MiB after {len(paths)} logs (2 workers, ru_maxrss)")  # fmt: skip
    print(f"cores available: {len(os.sched_getaffinity(0))}; load average (1 min) {load_before:.2f} before, "
          f"{os.getloadavg()[0]:.2f} after")  # fmt: skip


if __name__ == "__main__":
    main()

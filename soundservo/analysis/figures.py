"""The figures of one log (matplotlib, Agg backend, PNG), after the paper's Fig. 6 and 7.

- `<stem>_tdoa.png`: every GCC-PHAT peak of every window as a dot, the tracked TDOAs and the desired
  ones as lines (and the true ones, dotted, in a simulated log); TDOA in microseconds on the left
  axis, the far-field bearing asin(tau / A) in degrees on the right one.
- `<stem>_error.png`: the tracked error tau - tau* (us) of each source, and below it, when the log
  holds the truth, the true bearing error (deg) with the convergence band and time.
- `<stem>_path.png`: the robot's path from odometry (frame odom) and, when present, the true path
  and the sources (room frame), equal axes in metres.
- `<stem>_cmd.png`: the commanded u (m/s) and omega (deg/s), with the odometry's measured ones.

A figure whose topics the log does not hold is not written; `plot_log` says which and why.
Every figure has the same pixel size (`SIZE_PX`), so a page of many logs lines up.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from soundservo.analysis.metrics import LogData, MetricResult, Thresholds

__all__ = ["DPI", "FIGURES", "SIZE_PX", "plot_log"]

DPI = 100
SIZE_PX = (1000, 600)
FIGURES = ("tdoa", "error", "path", "cmd")


def _matplotlib() -> Any:
    # Figure objects with the Agg canvas, not pyplot: no global figure registry, no GUI backend, so
    # figures can be drawn from worker threads (a Dask worker runs several tasks at once)
    import matplotlib
    from matplotlib.figure import Figure

    return matplotlib, Figure


def _seconds(t: np.ndarray, d: LogData) -> np.ndarray:
    return (np.asarray(t, dtype=np.float64) - d.start_ns) / 1e9


def _figure(mpl: Any, rows: int = 1) -> tuple[Any, Any]:
    _, Figure = mpl
    fig = Figure(figsize=(SIZE_PX[0] / DPI, SIZE_PX[1] / DPI), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, 1, sharex=rows > 1, squeeze=False)
    return fig, axes[:, 0]


def _labels(k: int) -> list[str]:
    return [f"source {i + 1}" for i in range(k)]


def _tdoa(mpl: tuple[Any, Any], d: LogData) -> Any:
    fig, (ax,) = _figure(mpl)
    ax.plot(_seconds(d.dots_t, d), d.dots_tau * 1e6, ".", ms=2.5, color="tab:green", alpha=0.5,
            label="GCC-PHAT peaks (all)")  # fmt: skip
    colours = mpl[0].rcParams["axes.prop_cycle"].by_key()["color"]
    t_track = _seconds(d.track_t, d)
    for i, name in enumerate(_labels(d.track_tau.shape[1])):
        c = colours[i % len(colours)]
        ax.plot(t_track, d.track_tau[:, i] * 1e6, "-", lw=1.6, color=c, label=f"tracked, {name}")
        ax.plot(t_track, d.track_desired[:, i] * 1e6, "--", lw=1.2, color=c, label=f"desired, {name}")
    for i in range(d.truth_tau.shape[1]):
        ax.plot(_seconds(d.truth_t, d), d.truth_tau[:, i] * 1e6, ":", lw=1.2, color="black",
                label="true TDOA" if i == 0 else None)  # fmt: skip
    a_us = d.a * 1e6
    ax.set_ylim(-1.03 * a_us, 1.03 * a_us)
    sec = ax.secondary_yaxis("right", functions=(
        lambda x: np.degrees(np.arcsin(np.clip(np.asarray(x) / a_us, -1, 1))),
        lambda b: a_us * np.sin(np.radians(b)),
    ))  # fmt: skip
    sec.set_yticks([-90, -60, -30, 0, 30, 60, 90])  # asin crowds ticks near +-A otherwise
    sec.set_ylabel("far-field bearing asin(tau/A) (deg)")
    ax.set_xlabel("time since the log's start (s)")
    ax.set_ylabel("TDOA tau = t_right - t_left (us)")
    ax.set_title(f"{Path(d.name).name}: GCC-PHAT peaks, tracked and desired TDOAs (A = {a_us:.0f} us)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncol=2, markerscale=3)
    return fig


def _error(mpl: tuple[Any, Any], d: LogData, m: MetricResult, th: Thresholds) -> Any:
    b = m.bearing
    fig, axes = _figure(mpl, 2 if b is not None else 1)
    ax = axes[0]
    t = _seconds(d.track_t, d)
    err = (d.track_tau - d.track_desired) * 1e6
    for i, name in enumerate(_labels(err.shape[1])):
        ax.plot(t, err[:, i], lw=1.2, label=f"tracked tau - tau*, {name}")
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_ylabel("tracked error (us)")
    note = "" if b is not None else " (no truth in this log)"
    ax.set_title(f"{Path(d.name).name}: error over time{note}")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    if b is not None:
        ax = axes[1]
        kind = "geometric bearing of the source from M" if b.geometric else "asin(tau/A) - asin(tau*/A)"
        for i, name in enumerate(_labels(b.error_deg.shape[1])):
            ax.plot(_seconds(b.t, d), b.error_deg[:, i], lw=1.2, label=f"true bearing error, {name}")
        ax.axhspan(-th.converge_deg, th.converge_deg, color="tab:green", alpha=0.15,
                   label=f"converged band (+-{th.converge_deg:g} deg)")  # fmt: skip
        if b.converged_at is not None:
            t_conv = _seconds(np.array([b.converged_at]), d)[0]
            ax.axvline(t_conv, color="tab:red", ls="--", label="converged")
        ax.set_ylabel(f"true error (deg)\n{kind}", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time since the log's start (s)")
    return fig


def _path(mpl: tuple[Any, Any], d: LogData) -> Any:
    fig, (ax,) = _figure(mpl)
    if d.odom_t.size:
        ax.plot(d.odom[:, 0], d.odom[:, 1], "-", color="tab:blue", lw=1.5, label="odometry (frame odom)")
        ax.plot(*d.odom[0, :2], "o", color="tab:blue", label="start (odometry)")
    if d.robot_t.size:
        ax.plot(d.robot[:, 0], d.robot[:, 1], "--", color="black", lw=1.2, label="true path (room frame)")
        x, y, th = d.robot[-1]
        ax.quiver([x], [y], [np.cos(th)], [np.sin(th)], color="black", scale=15, label="final true heading")
    for i in range(d.sources.shape[1]):
        xy = d.sources[:, i, :]
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:orange", lw=1, alpha=0.7)
        label = "sources (true, final position)" if i == 0 else None
        ax.plot(xy[-1, 0], xy[-1, 1], "*", ms=14, color="tab:orange", label=label)
        ax.annotate(f"source {i + 1}", xy[-1], textcoords="offset points", xytext=(6, 6), fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    note = "" if d.robot_t.size else " (no truth: sources unknown)"
    ax.set_title(f"{Path(d.name).name}: robot path{note}")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def _cmd(mpl: tuple[Any, Any], d: LogData) -> Any:
    fig, (ax_u, ax_w) = _figure(mpl, 2)
    t = _seconds(d.cmd_t, d)
    ax_u.step(t, d.cmd[:, 0], where="post", color="tab:blue", label="commanded u")
    ax_w.step(t, np.degrees(d.cmd[:, 1]), where="post", color="tab:red", label="commanded omega")
    if d.odom_t.size:
        to = _seconds(d.odom_t, d)
        ax_u.plot(to, d.odom[:, 3], color="grey", lw=0.8, label="odometry u")
        ax_w.plot(to, np.degrees(d.odom[:, 4]), color="grey", lw=0.8, label="odometry omega")
    ax_u.set_ylabel("u (m/s)")
    ax_w.set_ylabel("omega (deg/s)")
    ax_w.set_xlabel("time since the log's start (s)")
    ax_u.set_title(f"{Path(d.name).name}: commanded velocities")
    for ax in (ax_u, ax_w):
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    return fig


def _why_not(d: LogData, name: str) -> str | None:
    """Why the figure `name` cannot be drawn from this log (None: it can)."""
    if name == "tdoa" and not (d.peaks_t.size or d.track_t.size):
        return "no /tdoa/peaks and no /track"
    if name == "error" and not d.track_t.size:
        return "no /track"
    if name == "path" and not (d.odom_t.size or d.robot_t.size):
        return "no /odom and no /sim/truth/robot"
    if name == "cmd" and not d.cmd_t.size:
        return "no /cmd_vel"
    return None


def plot_log(
    d: LogData,
    m: MetricResult,
    out_dir: str | Path,
    *,
    stem: str | None = None,
    thresholds: Thresholds | None = None,
) -> dict[str, str]:
    """Write the figures of one log into `out_dir` (created if needed).

    Returns:
        figure name -> the PNG's path, or -> "not drawn: <reason>" when the log lacks its topics.
    """
    mpl = _matplotlib()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = stem or Path(d.name).stem
    th = thresholds or Thresholds()
    made: dict[str, str] = {}
    for name in FIGURES:
        why = _why_not(d, name)
        if why is not None:
            made[name] = f"not drawn: {why}"
            continue
        draw = {"tdoa": lambda: _tdoa(mpl, d), "error": lambda: _error(mpl, d, m, th),
                "path": lambda: _path(mpl, d), "cmd": lambda: _cmd(mpl, d)}[name]  # fmt: skip
        path = out / f"{stem}_{name}.png"
        draw().savefig(path, dpi=DPI)  # no bbox "tight": every figure keeps SIZE_PX
        made[name] = str(path)
    return made

"""The figures of one log (matplotlib, Agg backend, PNG), after the paper's Fig. 6 and 7.

- `<stem>_tdoa.png`: every GCC-PHAT peak of every window as a dot, the tracked TDOAs and the desired
  ones as lines (and the true ones, dotted, in a simulated log); TDOA in microseconds on the left
  axis, the far-field bearing asin(tau / A) in degrees on the right one.
- `<stem>_error.png`: the tracked error tau - tau* (us) of each source, and below it, when the log
  holds the truth, the true bearing error (deg) with the convergence band and time.
- `<stem>_path.png`: the robot's path from odometry (frame odom) and, when present, the true path
  and the sources (room frame), equal axes in metres.
- `<stem>_cmd.png`: the commanded u (m/s) and omega (deg/s), with the odometry's measured ones.

A figure whose topics the log does not hold is not written; `plot_log` says which and why. A figure
shows, and its legend lists, only what the log has: no entry for an empty line (no desired value,
no truth), and a robot that only turned is drawn as its pose and heading rather than a path.
Every figure has the same pixel size (`SIZE_PX`), so a page of many logs lines up.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from soundservo.analysis.metrics import LogData, MetricResult, Thresholds

__all__ = ["DPI", "FIGURES", "SIZE_PX", "draw_figure", "plot_log"]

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


def _has(y: np.ndarray) -> bool:
    """True when a series has a value to draw (an all-NaN line would be an empty legend entry)."""
    return bool(np.isfinite(np.asarray(y, dtype=np.float64)).any())


_STILL_M = 0.01  # a path shorter than this (m) across is drawn as a pose: the robot only turned


def _extent(xy: np.ndarray) -> float:
    return float(np.ptp(xy, axis=0).max()) if len(xy) else 0.0


def _tdoa(mpl: tuple[Any, Any], d: LogData) -> Any:
    fig, (ax,) = _figure(mpl)
    if d.dots_t.size:
        ax.plot(_seconds(d.dots_t, d), d.dots_tau * 1e6, ".", ms=2.5, color="tab:green", alpha=0.5,
                label="GCC-PHAT peaks (all)")  # fmt: skip
    colours = mpl[0].rcParams["axes.prop_cycle"].by_key()["color"]
    t_track = _seconds(d.track_t, d)
    for i, name in enumerate(_labels(d.track_tau.shape[1])):
        c = colours[i % len(colours)]
        if _has(d.track_tau[:, i]):
            ax.plot(t_track, d.track_tau[:, i] * 1e6, "-", lw=1.6, color=c, label=f"tracked, {name}")
        if _has(d.track_desired[:, i]):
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
    shown = [w for w, has in (("GCC-PHAT peaks", d.dots_t.size), ("tracked", _has(d.track_tau)),
                               ("desired", _has(d.track_desired)), ("true", d.truth_t.size)) if has]  # fmt: skip
    ax.set_title(f"{Path(d.name).name}: {', '.join(shown)} TDOAs (A = {a_us:.0f} us)")
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[1]:
        ax.legend(loc="upper right", fontsize=8, ncol=2, markerscale=3)
    return fig


def _error(mpl: tuple[Any, Any], d: LogData, m: MetricResult, th: Thresholds) -> Any:
    """The tracked error (when the log has desired values) above the true bearing error (when it
    has the truth); the convergence time is marked as the table counts it, from the control start."""
    b = m.bearing
    err = (d.track_tau - d.track_desired) * 1e6
    panels = (["tracked"] if _has(err) else []) + (["truth"] if b is not None else [])
    fig, axes = _figure(mpl, len(panels))
    for ax, panel in zip(axes, panels, strict=True):
        if panel == "tracked":
            for i, name in enumerate(_labels(err.shape[1])):
                if _has(err[:, i]):
                    ax.plot(_seconds(d.track_t, d), err[:, i], lw=1.2, label=f"tracked tau - tau*, {name}")
            ax.axhline(0.0, color="grey", lw=0.8)
            ax.set_ylabel("tracked error (us)")
        else:
            assert b is not None
            kind = "geometric bearing of the source from M" if b.geometric else "asin(tau/A) - asin(tau*/A)"
            for i, name in enumerate(_labels(b.error_deg.shape[1])):
                ax.plot(_seconds(b.t, d), b.error_deg[:, i], lw=1.2, label=f"true bearing error, {name}")
            ax.axhspan(-th.converge_deg, th.converge_deg, color="tab:green", alpha=0.15,
                       label=f"converged band (+-{th.converge_deg:g} deg)")  # fmt: skip
            _mark_convergence(ax, d, b)
            ax.set_ylabel(f"true error (deg)\n{kind}", fontsize=8)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    what = {"tracked": "tracked error", "truth": "true bearing error"}
    note = "" if b is not None else " (no truth in this log)"
    axes[0].set_title(f"{Path(d.name).name}: {' and '.join(what[p] for p in panels)} over time{note}")
    axes[-1].set_xlabel("time since the log's start (s)")
    return fig


def _mark_convergence(ax: Any, d: LogData, b: Any) -> None:
    """The control start and the convergence, labelled with the time the metrics table gives."""
    if b.control_start is None:
        return
    t0 = _seconds(np.array([b.control_start]), d)[0]
    ax.axvline(t0, color="grey", ls=":", label=f"control starts (t = {t0:.2f} s)")
    if b.converged_at is not None:
        t_conv = _seconds(np.array([b.converged_at]), d)[0]
        ax.axvline(t_conv, color="tab:red", ls="--", label=f"converged, {t_conv - t0:.2f} s after the control start")


def _path(mpl: tuple[Any, Any], d: LogData) -> Any:
    fig, (ax,) = _figure(mpl)
    if d.odom_t.size:
        _robot(ax, d.odom[:, :3], "tab:blue", "-", "odometry (frame odom)")
    if d.robot_t.size:
        _robot(ax, d.robot, "black", "--", "true (room frame)")
    moved = False
    for i in range(d.sources.shape[1]):
        xy = d.sources[:, i, :]
        if _extent(xy[np.isfinite(xy).all(axis=1)]) >= _STILL_M:
            ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:orange", lw=1, alpha=0.7,
                    label=None if moved else "source path (true)")  # fmt: skip
            moved = True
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


def _robot(ax: Any, pose: np.ndarray, colour: str, style: str, what: str) -> None:
    """A robot's path (x, y, theta rows) with its start and final heading; one that only turned
    (path under 1 cm across) as its position and its first and last headings."""
    x0, y0, th0 = pose[0]
    x1, y1, th1 = pose[-1]
    if _extent(pose[:, :2]) >= _STILL_M:
        ax.plot(pose[:, 0], pose[:, 1], style, color=colour, lw=1.5, label=f"path, {what}")
        ax.plot(x0, y0, "o", color=colour, label=f"start, {what}")
    else:
        ax.plot(x0, y0, "o", color=colour, label=f"position, {what} (turned in place)")
        ax.quiver([x0], [y0], [np.cos(th0)], [np.sin(th0)], color=colour, alpha=0.4, scale=15,
                  label=f"first heading, {what}")  # fmt: skip
    ax.quiver([x1], [y1], [np.cos(th1)], [np.sin(th1)], color=colour, scale=15, label=f"final heading, {what}")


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


def _why_not(d: LogData, name: str, m: MetricResult | None = None) -> str | None:
    """Why the figure `name` cannot be drawn from this log (None: it can)."""
    if name == "tdoa" and not (d.peaks_t.size or d.track_t.size):
        return "no /tdoa/peaks and no /track"
    if name == "error" and not d.track_t.size:
        return "no /track"
    if name == "error" and not (_has(d.track_desired) or m is None or m.bearing is not None):
        return "no desired TDOA in /track and no truth: no error to show"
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
        fig = draw_figure(name, d, m, th, mpl=mpl)
        if isinstance(fig, str):
            made[name] = f"not drawn: {fig}"
            continue
        path = out / f"{stem}_{name}.png"
        fig.savefig(path, dpi=DPI)  # no bbox "tight": every figure keeps SIZE_PX
        made[name] = str(path)
    return made


def draw_figure(name: str, d: LogData, m: MetricResult, th: Thresholds | None = None, *, mpl: Any = None) -> Any:
    """The matplotlib Figure `name` (one of FIGURES) of a log, or why it cannot be drawn (a str)."""
    why = _why_not(d, name, m)
    if why is not None:
        return why
    mpl = mpl or _matplotlib()
    th = th or Thresholds()
    draw = {"tdoa": lambda: _tdoa(mpl, d), "error": lambda: _error(mpl, d, m, th),
            "path": lambda: _path(mpl, d), "cmd": lambda: _cmd(mpl, d)}[name]  # fmt: skip
    return draw()

"""Figures are written, have the promised pixel size and are not blank, with and without truth."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread
from synthetic_logs import closed_loop_run

from soundservo.analysis.figures import FIGURES, SIZE_PX, plot_log
from soundservo.analysis.metrics import compute_metrics, load_messages
from soundservo.log.records import Message, TdoaPeaks


def _check_png(path: str) -> None:
    img = imread(path)
    assert img.shape[:2] == (SIZE_PX[1], SIZE_PX[0])
    grey = img[..., :3].mean(axis=2)
    assert grey.var() > 1e-3  # a blank (single-colour) image has zero variance
    assert (grey < 0.5).mean() > 0.005  # some dark ink: axes, text, lines


@pytest.mark.parametrize("truth", [True, False], ids=["with-truth", "without-truth"])
def test_every_figure_is_written(tmp_path, truth):
    d = load_messages(closed_loop_run(3, seconds=6.0, truth=truth), name="run.mcap")
    m = compute_metrics(d)
    made = plot_log(d, m, tmp_path / "plots")
    assert set(made) == set(FIGURES)
    for name in FIGURES:
        assert made[name] == str(tmp_path / "plots" / f"run_{name}.png")
        _check_png(made[name])


def test_truth_adds_the_bearing_panel(tmp_path):
    # the true-error panel shades the converged band (tab:green at alpha 0.15 on white)
    band = 0.85 * np.ones(3) + 0.15 * np.array([0x2C, 0xA0, 0x2C]) / 255
    shaded = {}
    for truth in (True, False):
        d = load_messages(closed_loop_run(3, seconds=6.0, truth=truth), name=f"{truth}.mcap")
        img = imread(plot_log(d, compute_metrics(d), tmp_path)["error"])[..., :3]
        shaded[truth] = (np.abs(img - band).max(axis=2) < 0.02).mean()
    assert shaded[True] > 0.02 and shaded[False] == 0.0


def test_a_figure_without_its_topics_is_not_drawn(tmp_path):
    d = load_messages([Message("/tdoa/peaks", 0, TdoaPeaks(0, [1e-4, -3e-4], [0.9, 0.4], 0.31 / 343))])
    made = plot_log(d, compute_metrics(d), tmp_path, stem="peaks")
    _check_png(made["tdoa"])
    assert made["cmd"] == "not drawn: no /cmd_vel"
    assert made["path"].startswith("not drawn") and made["error"] == "not drawn: no /track"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["peaks_tdoa.png"]
    assert np.isfinite(imread(made["tdoa"])).all()


def _legend(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]


def test_the_path_has_the_source_walk_in_its_legend():
    from soundservo.analysis.figures import draw_figure

    d = load_messages(closed_loop_run(3, seconds=6.0), name="run.mcap")  # the source walks after 2 s
    labels = _legend(draw_figure("path", d, compute_metrics(d)))
    assert "source path (true)" in labels and "path, true (room frame)" in labels


def test_a_robot_that_only_turns_is_drawn_as_a_pose():
    from soundservo.analysis.figures import draw_figure
    from soundservo.log.records import CmdVel, Odometry, TdoaTrack

    msgs = []
    for i in range(1, 40):
        t = i * 50_000_000
        msgs += [Message("/track", t, TdoaTrack(t, [1e-4], [True], [0.0])), Message("/cmd_vel", t, CmdVel(0.0, 0.3)),
                 Message("/odom", t, Odometry(t, 0.0, 0.0, 0.015 * i, 0.0, 0.3))]  # fmt: skip
    d = load_messages(msgs, name="turn.mcap")
    fig = draw_figure("path", d, compute_metrics(d))
    labels = _legend(fig)
    assert "position, odometry (frame odom) (turned in place)" in labels
    assert not any(label.startswith("path,") for label in labels)
    # every entry of the legend is something drawn: no line without a point in it
    for ax in fig.axes:
        for line in ax.get_lines():
            assert np.isfinite(np.asarray(line.get_xydata(), dtype=float)).any()


def test_the_converged_mark_counts_from_the_control_start_like_the_table():
    from soundservo.analysis.figures import draw_figure

    d = load_messages(closed_loop_run(3, seconds=6.0), name="run.mcap")
    m = compute_metrics(d)
    labels = _legend(draw_figure("error", d, m))
    assert f"converged, {m.values['converge_time_s']:.2f} s after the control start" in labels
    assert any(label.startswith("control starts (t = ") for label in labels)


def test_no_desired_value_and_no_truth_draws_no_error_figure_and_no_empty_entries():
    from soundservo.analysis.figures import draw_figure
    from soundservo.log.records import TdoaTrack

    msgs = []
    for i in range(1, 30):
        t = i * 53_333_333
        msgs += [Message("/tdoa/peaks", t, TdoaPeaks(t, [1e-4, -3e-4], [0.9, 0.4], 0.31 / 343)),
                 Message("/track", t, TdoaTrack(t, [1e-4], [True], [float("nan")]))]  # fmt: skip
    d = load_messages(msgs, name="track.mcap")
    m = compute_metrics(d)
    assert draw_figure("error", d, m) == "no desired TDOA in /track and no truth: no error to show"
    labels = _legend(draw_figure("tdoa", d, m))
    assert labels == ["GCC-PHAT peaks (all)", "tracked, source 1"]

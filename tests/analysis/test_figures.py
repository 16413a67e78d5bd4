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

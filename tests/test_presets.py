"""Presets and the one config path: what each command records, layering, conflicts, errors."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from soundservo.errors import BadInput
from soundservo.log.reader import LogReader
from soundservo.pipeline import SECTIONS, resolve_config, upgrade_logged
from soundservo.presets import PRESETS
from soundservo.settings import walk

SCENARIOS = Path(__file__).resolve().parents[1] / "data" / "scenarios"
A = 0.31 / 343

# The paper's values (its Fig. 4 and section IV), written out here, not read from the code.
SPEC_PAPER = {
    ("model", "d"): 0.31,
    ("model", "c"): 343.0,
    ("model", "l_hat"): 1.0,
    ("model", "d_x"): 0.1,  # not in the paper: the product's default
    ("capture", "frame"): 256,
    ("tdoa", "rate"): 16000,
    ("tdoa", "frames"): 10,
    ("tdoa", "frame_length"): 256 / 48000,
    ("tdoa", "pooling"): "max",  # eq. 19
    ("tdoa", "taper"): "rect",  # the paper's plain frames
    ("tdoa", "peaks"): 5,  # p > k
    ("track", "filter"): "paper",  # eq. 21 prediction, nearest peak
    ("servo", "gain"): "paper",  # lambda(x) = 5 exp(-4000 x)
    ("servo", "gain_scale"): 5.0,
    ("servo", "gain_rate"): 4000.0,
    ("servo", "max_u"): 0.3,
    ("servo", "max_omega"): math.radians(45),
    ("servo", "integral_gain"): 0.0,
}


def _params(path: Path) -> list[dict]:
    reader = LogReader(path)
    list(reader)
    return [json.loads(dict(v)["parameters"]) for name, v in reader.metadata if name == "soundservo"]


@pytest.fixture
def audio_log(tmp_path, run_cli):
    import soundfile as sf

    rng = np.random.default_rng(0)
    x = 0.1 * rng.standard_normal((48000, 2))
    x[7:, 1] = x[:-7, 0]  # right lags left by 7 samples: a source on the left
    sf.write(tmp_path / "s.wav", x, 48000)
    out = tmp_path / "audio.mcap"
    assert run_cli("capture", "--wav", tmp_path / "s.wav", "-o", out).exit_code == 0
    return out


# ------------------------------------------------------------------------------------ the presets


def test_the_paper_preset_is_spec_section_4():
    paper = resolve_config(preset="paper")
    for (section, name), want in SPEC_PAPER.items():
        got = getattr(getattr(paper, section), name)
        assert got == pytest.approx(want) if isinstance(want, float) else got == want, (section, name)
    assert paper.model.a == pytest.approx(0.00090379, abs=1e-8)


def _flat(table: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in table.items():
        out |= _flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value}
    return out


def test_the_paper_preset_lists_every_setting():
    """Every declared setting has its own paper value: the paper preset never follows a new default."""
    for section, cls in SECTIONS.items():
        settings = {path for path, _c, _n, decl in walk(cls) if decl.kind == "setting"}
        assert set(_flat(PRESETS["paper"][section])) == settings, section


def test_the_default_preset_is_the_best_measured_not_the_papers():
    default, paper = resolve_config(), resolve_config(preset="paper")
    assert default.preset == "default" and paper.preset == "paper"
    assert (default.tdoa.pooling, default.track.filter) == ("sum", "grid")
    assert (paper.tdoa.pooling, paper.track.filter) == ("max", "paper")


def test_layers_apply_in_order_preset_scenario_file_options(tmp_path):
    scenario = ("scenario.toml", {"tdoa": {"peaks": 7, "padding": 8}, "track": {"gate": 2.0}})
    config_file = ("c.toml", {"preset": "default", "tdoa": {"peaks": 6}})
    options = ("options", {"tdoa": {"peaks": 4}})
    cfg = resolve_config(scenario, config_file, options)
    assert (cfg.tdoa.peaks, cfg.tdoa.padding, cfg.track.gate) == (4, 8, 2.0)
    assert cfg.tdoa.pooling == "sum"  # the default preset under everything
    # a file's `preset` picks the starting point; --preset wins over it
    assert resolve_config(("c.toml", {"preset": "paper"})).tdoa.pooling == "max"
    assert resolve_config(("c.toml", {"preset": "paper"}), preset="default").tdoa.pooling == "sum"
    # the preset is under the scenario: a scenario value survives --preset paper
    assert resolve_config(scenario, preset="paper").tdoa.peaks == 7


def test_the_model_is_handed_to_every_stage():
    cfg = resolve_config(("c.toml", {"model": {"d": 0.2, "d_x": -0.05, "l_hat": 2.0}}))
    assert (cfg.tdoa.d, cfg.tdoa.a) == (0.2, pytest.approx(0.2 / 343))
    assert (cfg.track.d_x, cfg.track.l_hat, cfg.servo.d_x, cfg.servo.l_hat) == (-0.05, 2.0, -0.05, 2.0)
    assert cfg.track.rate == cfg.init_cluster.rate == cfg.tdoa.rate


@pytest.mark.parametrize(
    ("tables", "message"),
    [
        ({"track": {"d_x": 0.2}}, r"c\.toml: \[track\] d_x: set it once in \[model\]"),
        ({"servo": {"l_hat": 3.0}}, r"c\.toml: \[servo\] l_hat: set it once in \[model\]"),
        ({"tdoa": {"d": 0.2}}, r"c\.toml: \[tdoa\] d: set it once in \[model\]"),
        ({"tdaa": {"pooling": "sum"}}, r"c\.toml: unknown table \[tdaa\]"),
        ({"tdoa": {"poolng": "sum"}}, r"c\.toml: \[tdoa\]: unknown setting 'poolng'"),
        ({"tdoa": {"pooling": "mean"}}, r"c\.toml: \[tdoa\]: pooling: expected one of 'max', 'sum'"),
        ({"tdoa": 3}, r"c\.toml: \[tdoa\] must be a table"),
        ({"preset": "robust"}, r"c\.toml: unknown preset 'robust' \(known: default, paper\)"),
        ({"model": {"l_hat": -1.0}}, r"c\.toml: \[model\]: l_hat must be > 0, got -1\.0"),
    ],
)
def test_bad_layers_are_bad_input_naming_the_source(tables, message):
    with pytest.raises(BadInput, match=message):
        resolve_config(("c.toml", tables))


def test_a_setting_of_an_earlier_release_says_where_it_went():
    with pytest.raises(BadInput, match=r"c\.toml: \[track\] grid_sigma is now \[track\.grid\] sigma"):
        resolve_config(("c.toml", {"track": {"grid_sigma": 0.5}}))
    with pytest.raises(BadInput, match=r"c\.toml: \[tdoa\] phat_eps is no longer a setting"):
        resolve_config(("c.toml", {"tdoa": {"phat_eps": 1e-6}}))


def test_a_logged_tracker_of_an_earlier_release_is_read_in_todays_shape(caplog):
    old = {"filter": "kalman", "gate": 2.0, "grid_sigma": 0.5, "gate_confidence": 0.3, "max_rate": 8.0,
           "meas_sigma": 1.5, "reacquire_windows": 4, "max_lost": 10, "alpha": 0.3}  # fmt: skip
    cfg = resolve_config(("log", upgrade_logged({"track": old})))
    t = cfg.track
    assert (t.filter, t.gate, t.grid.sigma, t.grid.gate_confidence) == ("kalman", 2.0, 0.5, 0.3)
    assert (t.kalman.max_rate, t.alpha_beta.max_rate, t.kalman.meas_sigma, t.nearest.reacquire_windows) == (
        8.0, 8.0, 1.5, 4,
    )  # fmt: skip
    first = upgrade_logged({"init_cluster": {"anchor": "harmonic", "selection": "coactivity", "rank_weight": 0.5}})
    assert first == {"init_cluster": {"selection": "anchored"}}
    with caplog.at_level("WARNING", logger="soundservo"):
        assert upgrade_logged({"track": {"max_lost": 20}}) == {"track": {}}
    assert "[track] max_lost = 20 in the log is now the constant 10" in caplog.text
    with pytest.raises(BadInput, match=r"\[track\] max_rate is now \[track\.alpha_beta\] max_rate"):
        resolve_config(("c.toml", {"track": {"max_rate": 8.0}}))
    today = {"track": {"gate": 2.0, "grid": {"sigma": 0.5}}}
    assert upgrade_logged(today) == today


def test_a_model_value_fixed_by_the_scenario_conflicts_with_another():
    fixed = ("paper-a.toml [robot]", {"d": 0.31, "c": 343.0, "d_x": 0.1})
    conflict = r"c\.toml: \[model\] d_x = 0\.2 conflicts with paper-a\.toml \[robot\] d_x = 0\.1"
    with pytest.raises(BadInput, match=conflict):
        resolve_config(("c.toml", {"model": {"d_x": 0.2}}), fixed=fixed)
    same = resolve_config(("c.toml", {"model": {"d_x": 0.1, "l_hat": 3.0}}), fixed=fixed)  # l_hat is a guess
    assert (same.model.d_x, same.model.l_hat) == (0.1, 3.0)


# -------------------------------------------------------------------------- what the commands record


@pytest.mark.parametrize("preset", [None, "paper"])
def test_each_command_records_its_preset_and_values(run_cli, audio_log, peaks_log, tmp_path, preset):
    flag = [] if preset is None else ["--preset", preset]
    want = resolve_config(preset=preset)
    name = preset or "default"
    peaks = tmp_path / "p.mcap"
    assert run_cli("tdoa", audio_log, *flag, "-o", peaks).exit_code == 0
    meta = _params(peaks)[0]
    assert meta["preset"] == name and meta["tdoa"]["pooling"] == want.tdoa.pooling
    assert meta["model"] == dataclasses.asdict(want.model)
    init = tmp_path / "i.mcap"
    assert run_cli("init-cluster", peaks_log, *flag, "-o", init).exit_code == 0
    meta = _params(init)[0]
    assert meta["preset"] == name and meta["init_cluster"]["windows"] == want.init_cluster.windows
    run = tmp_path / "r.mcap"
    assert run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", *flag, "-o", run).exit_code == 0
    meta = _params(run)[0]
    assert meta["preset"] == name and meta["track"]["filter"] == want.track.filter
    assert meta["servo"]["gain"] == want.servo.gain and meta["track"]["min_score"] == want.track.min_score
    track = tmp_path / "t.mcap"
    res = run_cli("track", peaks_log, "--init", init, *flag, "-o", track)
    assert res.exit_code == 0, res.output
    meta = _params(track)[0]
    assert meta["preset"] == name and meta["filter"] == want.track.filter


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_track_replays_servo_bit_for_bit_under_each_preset(run_cli, peaks_log, tmp_path, preset):
    run = tmp_path / "run.mcap"
    res = run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", "--preset", preset, "-o", run)
    assert res.exit_code == 0, res.output
    replay = tmp_path / "replay.mcap"
    # replayed with the other preset on the command line: the log's own settings win
    other = "paper" if preset == "default" else "default"
    res = run_cli("track", run, "--init", run, "--desired", "0", "--preset", other, "--no-passthrough", "-o", replay)
    assert res.exit_code == 0, res.output
    tracks = [m.record for m in LogReader(run, topics={"/track"})]
    again = [m.record for m in LogReader(replay, topics={"/track"})]
    assert len(tracks) > 10 and tracks == again


@pytest.mark.parametrize("preset", ["default", "paper"])
def test_track_replays_a_sim_log_bit_for_bit_under_each_preset(run_cli, tmp_path, preset):
    log = tmp_path / "sim.mcap"
    res = run_cli("sim", SCENARIOS / "paper-a.toml", "--duration", "3.5", "--preset", preset, "-o", log)
    assert res.exit_code == 0, res.output
    assert _params(log)[0]["preset"] == preset
    replay = tmp_path / "replay.mcap"
    res = run_cli("track", log, "--init", log, "--desired", "0", "--no-passthrough", "-o", replay)
    assert res.exit_code == 0, res.output
    tracks = [m.record for m in LogReader(log, topics={"/track"})]
    again = [m.record for m in LogReader(replay, topics={"/track"})]
    assert len(tracks) > 10 and tracks == again


# ---------------------------------------------------------------------------- errors before output


@pytest.mark.parametrize(
    ("command", "table"),
    [
        ("tdoa", "[tdaa]\npooling = 'sum'\n"),
        ("tdoa", "[tdoa]\npoolng = 'sum'\n"),
        ("servo", "[task.control]\ngain = 'paper'\n"),
        ("servo", "[track]\nd_x = 0.2\n"),
        ("init-cluster", "[init_cluster]\nwindow = 3\n"),
        ("track", "[track]\ngate = 'wide'\n"),
        ("sim", "[model]\nd_x = 0.3\n"),
        ("sim", "[servo]\nmax_omga = 1\n"),
        ("capture", "[capture]\nframes = 3\n"),
    ],
)
def test_a_bad_config_file_is_exit_2_before_any_output(run_cli, audio_log, peaks_log, tmp_path, command, table):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(table)
    out = tmp_path / "out.mcap"
    inputs = {
        "tdoa": [audio_log],
        "servo": [peaks_log, "--robot", "sim", "--desired", "0"],
        "init-cluster": [peaks_log],
        "track": [peaks_log, "--init", peaks_log],
        "sim": [SCENARIOS / "paper-a.toml"],
        "capture": ["--wav", tmp_path / "s.wav"],
    }[command]
    res = run_cli(command, *inputs, "--config", cfg, "-o", out)
    assert res.exit_code == 2, res.output
    assert "bad.toml" in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert not out.exists()


def test_an_option_is_layered_over_the_file_and_a_conflict_names_both(run_cli, peaks_log, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("preset = 'paper'\n[model]\nl_hat = 2.0\n[servo]\ngain_scale = 3.0\n")
    run = tmp_path / "r.mcap"
    res = run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", "--config", cfg, "--max-u", "0.2", "-o", run)
    assert res.exit_code == 0, res.output
    meta = _params(run)[0]
    assert meta["preset"] == "paper" and meta["model"]["l_hat"] == 2.0 and meta["track"]["l_hat"] == 2.0
    assert meta["servo"]["max_u"] == 0.2
    assert meta["servo"]["gain_scale"] == 3.0 and meta["track"]["filter"] == "paper"
    cfg.write_text("[track]\nl_hat = 2.0\n")
    res = run_cli("servo", peaks_log, "--robot", "sim", "--desired", "0", "--config", cfg, "-o", tmp_path / "x.mcap")
    assert res.exit_code == 2 and "[track] l_hat" in res.stderr and "[model]" in res.stderr


def test_the_presets_command_prints_every_value_with_its_unit(run_cli, monkeypatch):
    monkeypatch.setenv("COLUMNS", "250")  # one row per line
    res = run_cli("presets")
    assert res.exit_code == 0, res.output
    rows = {line.split("│")[1].strip(): [c.strip() for c in line.split("│")[2:-1]] for line in res.output.splitlines()
            if line.startswith("│")}  # fmt: skip
    assert rows["[tdoa] pooling"][:3] == ["", "sum", "max"]
    assert rows["[servo] max_omega"][:3] == ["rad/s", "0.785398", "0.785398"]
    assert rows["[model] l_hat"][:3] == ["m", "1", "1"]
    assert "[track] d_x" not in rows  # the model's, listed once under [model]
    assert run_cli("presets", "--table", "tdaa").exit_code == 2

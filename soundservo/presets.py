"""Named sets of values for every stage's parameters (SPEC section 2, "Presets").

- `default`: the best configuration measured. It is the stage configs' own dataclass defaults, so
  it is written in one place (the dataclasses) and a notebook's `TdoaConfig()` gets it too; the
  numbers behind each choice are in the README's benchmark tables.
- `paper`: exactly the paper's values (SPEC section 4, Magassouba et al. ICRA 2016, Fig. 4 and
  section IV), every field listed, so a later change of a default never changes it.

A preset is a mapping of table -> {field: value} in the same shape as a `--config` TOML file; the
tables are those of `soundservo.pipeline.SECTIONS`. Values are in the units of the config fields
(SI: s, m, m/s, rad/s; `UNITS` names them for `soundservo presets`).
"""

from __future__ import annotations

import enum
import math
from types import MappingProxyType
from typing import Any

__all__ = ["PRESETS", "UNITS", "Preset"]


class Preset(enum.StrEnum):
    """The preset names."""

    DEFAULT = "default"
    PAPER = "paper"


_PAPER: dict[str, dict[str, Any]] = {
    "model": {"d": 0.31, "c": 343.0, "d_x": 0.1, "l_hat": 1.0},
    "capture": {"frame": 256, "channels": (0, 1), "file_frame": None},
    "tdoa": {
        "rate": 16000, "frames": 10, "frame_length": 256 / 48000, "hop": None, "taper": "rect", "pooling": "max",
        "peaks": 5, "min_separation": 1 / 16000, "lag_margin": 1 / 16000, "padding": 4, "nfft": None,
        "phat_eps": 1e-8, "phat_beta": 1.0, "band": None, "onset_frames": 0, "analysis_frame": None,
        "frame_overlap": 0.0, "context": 1, "context_decay": 1.0, "pool_context": True, "weighting": "phat",
        "coherence_power": 1.0, "gate_dbfs": -60.0, "gate_floor_db": None, "gate_floor_window": 3.0,
        "gate_score": None, "gate_confidence": None, "workers": 1,
    },
    "init_cluster": {
        "windows": 40, "threshold": 1.0, "min_frequency": 0.4, "rank_weight": 0.5, "zero": "exclude",
        "zero_width": 0.25, "weighting": "rank", "selection": "best", "multi_windows": None,
        "candidates": 8, "energy_contrast": 0.0, "anchor": "none", "min_voicing": 0.4,
        "anchored_energy_contrast": 0.0, "anchored_onset_weight": 0.0, "turned_onset_weight": 0.0,
        "turned_anchor_reach": 0.0, "onset_weight": 0.0, "turn": 0.0, "turn_windows": 150, "straight_onset": None,
    },
    "track": {
        "gate": 1.5, "max_lost": 10, "widen_after": 3, "widen_rate": 2.0, "filter": "paper", "alpha": 0.3,
        "beta": 0.01, "meas_sigma": 1.0, "source_accel": 2.0, "model_sigma": 0.5, "score_weight": 0.0,
        "zero_width": 0.25, "min_score": 0.0, "gate_confidence": None, "confidence_memory": 56,
        "gate_per_source": False, "zero_penalty": 0.0, "reacquire_windows": 0, "reacquire_count": 4,
        "reacquire_score": 0.4, "reacquire_width": 1.0, "max_rate": 0.0, "rate_decay": 0.0,
        # the grid filter's own fields (not used by filter = "paper"): its measured values
        "grid_step": 0.25, "grid_rate": 8.0, "grid_rate_step": 1.0, "grid_diffusion": 0.65,
        "grid_rate_diffusion": 2.2, "grid_sigma": 0.7, "grid_contrast": 5.0, "grid_zero_weight": 0.3,
        # equation 21 driven by the command itself
        "ego_latency": 0.0, "ego_accel_u": None, "ego_accel_omega": None,
    },
    "servo": {
        "inputs": "auto", "use_l": "current", "gain": "paper", "gain_scale": 5.0, "gain_rate": 4000.0,
        "gain_zero": 5.0, "gain_infinity": 0.5, "gain_slope": 20000.0, "max_u": 0.3, "max_omega": math.radians(45),
        "integral_gain": 0.0, "integral_limit": 1e-3, "axis_margin": 0.05, "stop_error": None, "stop_hold": 1.0,
        "hold_when_lost": True, "compensation": False, "compensation_max": 4e-4, "compensation_sigma": 1.5e-4,
        "compensation_hold": 0.5, "compensation_ahead": None, "compensation_shrink": False,
        "compensation_gain": 1.0, "compensation_significance": 0.0,
    },
    # issue 17, beyond the paper: the feature is measured but the servo does not use it (servo = false)
    "distance": {
        "feature": "drr", "frame": 512 / 48000, "window": 850 / 16000, "smoothing": 1.0, "band": (300.0, 8000.0),
        "servo": False, "gain": 0.5, "slope": 1.0, "gate": 5e-5, "deadband": 0.0,
    },
}  # fmt: skip

PRESETS: MappingProxyType[str, dict[str, dict[str, Any]]] = MappingProxyType({Preset.DEFAULT: {}, Preset.PAPER: _PAPER})

# The unit of each field, for `soundservo presets` ("" = dimensionless or a choice).
UNITS: dict[str, str] = {
    "model.d": "m", "model.c": "m/s", "model.d_x": "m", "model.l_hat": "m",
    "capture.frame": "samples", "capture.channels": "", "capture.file_frame": "samples",
    "tdoa.rate": "Hz", "tdoa.frames": "", "tdoa.frame_length": "s", "tdoa.hop": "s", "tdoa.taper": "",
    "tdoa.pooling": "", "tdoa.peaks": "", "tdoa.min_separation": "s", "tdoa.lag_margin": "s", "tdoa.padding": "",
    "tdoa.nfft": "samples", "tdoa.phat_eps": "", "tdoa.phat_beta": "", "tdoa.band": "Hz", "tdoa.onset_frames": "",
    "tdoa.gate_dbfs": "dBFS", "tdoa.gate_floor_db": "dB", "tdoa.gate_floor_window": "s", "tdoa.workers": "",
    "tdoa.analysis_frame": "s", "tdoa.frame_overlap": "", "tdoa.context": "windows", "tdoa.context_decay": "",
    "tdoa.pool_context": "", "tdoa.weighting": "", "tdoa.coherence_power": "", "tdoa.gate_score": "",
    "tdoa.gate_confidence": "probability",
    "init_cluster.windows": "", "init_cluster.threshold": "samples", "init_cluster.min_frequency": "",
    "init_cluster.rank_weight": "", "init_cluster.zero": "", "init_cluster.zero_width": "samples",
    "init_cluster.weighting": "", "init_cluster.selection": "", "init_cluster.candidates": "",
    "init_cluster.multi_windows": "", "init_cluster.energy_contrast": "", "init_cluster.anchor": "",
    "init_cluster.min_voicing": "share", "init_cluster.anchored_energy_contrast": "",
    "init_cluster.anchored_onset_weight": "", "init_cluster.turned_onset_weight": "", "init_cluster.onset_weight": "",
    "init_cluster.turned_anchor_reach": "thresholds",
    "init_cluster.turn": "deg", "init_cluster.turn_windows": "", "init_cluster.straight_onset": "",
    "track.gate": "samples", "track.max_lost": "windows", "track.widen_after": "windows",
    "track.widen_rate": "samples/window", "track.filter": "", "track.alpha": "", "track.beta": "",
    "track.meas_sigma": "samples", "track.source_accel": "samples/s^1.5", "track.model_sigma": "samples/s^0.5",
    "track.score_weight": "", "track.zero_width": "samples", "track.min_score": "",
    "track.gate_confidence": "probability",
    "track.confidence_memory": "windows", "track.gate_per_source": "", "track.zero_penalty": "",
    "track.reacquire_windows": "windows", "track.reacquire_count": "windows", "track.reacquire_score": "",
    "track.reacquire_width": "samples", "track.max_rate": "samples/s", "track.rate_decay": "s",
    "track.grid_step": "samples", "track.grid_rate": "samples/s", "track.grid_rate_step": "samples/s",
    "track.grid_diffusion": "samples/s^0.5", "track.grid_rate_diffusion": "samples/s^1.5",
    "track.grid_sigma": "samples", "track.grid_contrast": "", "track.grid_zero_weight": "",
    "track.ego_latency": "s", "track.ego_accel_u": "m/s^2", "track.ego_accel_omega": "rad/s^2",
    "servo.inputs": "", "servo.use_l": "", "servo.gain": "", "servo.gain_scale": "1/s", "servo.gain_rate": "1/s",
    "servo.gain_zero": "1/s", "servo.gain_infinity": "1/s", "servo.gain_slope": "1/s^2", "servo.max_u": "m/s",
    "servo.max_omega": "rad/s", "servo.integral_gain": "1/s^2", "servo.integral_limit": "s s",
    "servo.axis_margin": "", "servo.stop_error": "s", "servo.stop_hold": "s", "servo.hold_when_lost": "",
    "servo.compensation": "", "servo.compensation_max": "s/s", "servo.compensation_sigma": "s/s",
    "servo.compensation_hold": "s", "servo.compensation_ahead": "s", "servo.compensation_shrink": "",
    "servo.compensation_gain": "", "servo.compensation_significance": "sigma",
    "distance.feature": "", "distance.frame": "s", "distance.window": "s", "distance.smoothing": "s",
    "distance.band": "Hz", "distance.servo": "", "distance.gain": "1/s", "distance.slope": "",
    "distance.gate": "s", "distance.deadband": "dB",
}  # fmt: skip

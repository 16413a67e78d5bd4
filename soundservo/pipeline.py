"""One configuration of the whole pipeline, from layers: preset, scenario, `--config` file, options.

`resolve_config` is the one config path of every command and of `soundservo sim`. Each layer is a
mapping of table -> {field: value} in the shape of a `--config` TOML file:

    preset = "paper"            # optional: the preset to start from (default: "default")
    [model]     d, c, d_x, l_hat   (the robot's ears: one owner, handed to every stage)
    [capture]   [tdoa]   [init_cluster]   [track]   [servo]   [distance]

Layers apply in order, later ones winning; the preset is the first. Unknown tables and keys, wrong
types and values out of range are `BadInput` naming the layer (a file and its table) and the key.
A model parameter has one owner: setting d, c, d_x or l_hat in a stage table instead of [model] is an
error naming both places, and so is a layer that changes a model value `fixed` by an earlier source
(the simulated robot's geometry in a scenario).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from soundservo.config import build_config, config_dict, load_toml
from soundservo.errors import BadInput
from soundservo.model import RobotModel
from soundservo.presets import PRESETS, Preset
from soundservo.settings import declarations
from soundservo.stages.capture import CaptureConfig
from soundservo.stages.distance import DistanceConfig
from soundservo.stages.init_cluster import InitClusterConfig
from soundservo.stages.servo import ServoConfig
from soundservo.stages.tdoa import TdoaConfig
from soundservo.stages.track import TrackerConfig

__all__ = [
    "DERIVED",
    "MOVED",
    "RETIRED",
    "RUN_FIELDS",
    "SECTIONS",
    "Layer",
    "PipelineConfig",
    "file_layer",
    "preset_config",
    "resolve_config",
    "upgrade_logged",
]

# table -> the config it builds
SECTIONS: dict[str, type] = {
    "model": RobotModel,
    "capture": CaptureConfig,
    "tdoa": TdoaConfig,
    "init_cluster": InitClusterConfig,
    "track": TrackerConfig,
    "servo": ServoConfig,
    "distance": DistanceConfig,  # the distance feature and its task (docs/design.md, "Distance by ear")
}


def _fields(kind: str) -> dict[str, dict[str, str]]:
    """Per table, its fields declared `kind` ("derived": name -> the table it comes from; "run")."""
    out: dict[str, dict[str, str]] = {}
    for section, cls in SECTIONS.items():
        decls = {n: d for n, d in declarations(cls).items() if d.kind == kind}
        if decls:
            out[section] = {n: d.source for n, d in decls.items()}
    return out


# Fields a stage config carries but does not own: filled from [model] (and the tracker's sample
# counts from [tdoa] rate), never set in the stage's own table.
DERIVED: dict[str, dict[str, str]] = _fields("derived")
# Fields that belong to one run (the goal, the number of sources), not to a preset.
RUN_FIELDS: dict[str, frozenset[str]] = {section: frozenset(f) for section, f in _fields("run").items()}

# Settings of earlier releases, for reading the parameters a log was made with: where each now lives
# (table path -> key), or the value of the named constant it became (it never took another value in a
# measurement). A --config file naming one gets an error that says so; a log that held another value
# than the constant is replayed with a warning (its replay can differ).
_GRID = {f"grid_{k}": ("track.grid", k) for k in ("step", "rate_step", "diffusion", "rate_diffusion", "sigma")}
RETIRED: dict[str, float] = {
    "tdoa.min_separation": 1 / 16000, "tdoa.phat_eps": 1e-8, "tdoa.gate_floor_window": 3.0,
    "servo.integral_limit": 1e-3, "servo.axis_margin": 0.05, "servo.stop_hold": 1.0,
    "servo.compensation_max": 4e-4,
    "distance.deadband": 0.0,
    "init_cluster.rank_weight": 0.5, "init_cluster.zero_width": 0.25, "init_cluster.min_voicing": 0.4,
    "track.max_lost": 10, "track.widen_after": 3, "track.widen_rate": 2.0, "track.zero_width": 0.25,
    "track.confidence_memory": 56, "track.zero_penalty": 0.0, "track.reacquire_width": 1.0, "track.alpha": 0.3,
    "track.beta": 0.01, "track.model_sigma": 0.5,
}  # fmt: skip
MOVED: dict[str, tuple[str, str] | None] = {
    **dict.fromkeys(RETIRED),
    **{f"track.{old}": where for old, where in _GRID.items()},
    "track.grid_rate": ("track.grid", "max_rate"),
    "track.grid_contrast": ("track.grid", "contrast"),
    "track.grid_zero_weight": ("track.grid", "zero_weight"),
    "track.gate_confidence": ("track.grid", "gate_confidence"),
    "track.gate_per_source": ("track.grid", "gate_per_source"),
    **{f"track.{k}": ("track.nearest", k) for k in ("score_weight", "reacquire_windows", "reacquire_count")},
    "track.reacquire_score": ("track.nearest", "reacquire_score"),
    **{f"track.{k}": ("track.kalman", k) for k in ("meas_sigma", "source_accel")},
}
# the own-rate bounds were one pair for both filters that keep a rate
_BOTH_RATE_FILTERS = {"track.max_rate": "max_rate", "track.rate_decay": "rate_decay"}


def upgrade_logged(tables: Mapping[str, Any]) -> dict[str, Any]:
    """A log's parameters (tables of an earlier release too) in today's shape: moved keys moved,
    retired ones dropped. Tables of today pass unchanged."""
    out: dict[str, Any] = {name: dict(t) if isinstance(t, Mapping) else t for name, t in tables.items()}
    first = out.get("init_cluster")
    # the voiced anchor was a switch beside the selection
    if isinstance(first, dict) and "anchor" in first and first.pop("anchor") == "harmonic":
        first["selection"] = "anchored"
    for name, table in list(out.items()):
        if not isinstance(table, dict):
            continue
        for key in list(table):
            path = f"{name}.{key}"
            if path in _BOTH_RATE_FILTERS and not isinstance(table[key], dict):
                value = table.pop(key)
                for group in ("alpha_beta", "kalman"):
                    table.setdefault(group, {}).setdefault(_BOTH_RATE_FILTERS[path], value)
            elif path in MOVED:
                value, where = table.pop(key), MOVED[path]
                if path in RETIRED and value != RETIRED[path]:
                    log.warning("[%s] %s = %r in the log is now the constant %r: its replay can differ",
                                name, key, value, RETIRED[path])  # fmt: skip
                if where is not None:
                    section, group = where[0].split(".")
                    out[section].setdefault(group, {}).setdefault(where[1], value)
    return out


def moved_message(section: str, key: str) -> str | None:
    """Why `key` of [section] is unknown when an earlier release had it, else None."""
    if (section, key) == ("init_cluster", "anchor"):
        return '[init_cluster] anchor is now part of selection: "anchored" for harmonic; for none, drop it'
    if f"{section}.{key}" in _BOTH_RATE_FILTERS:
        return f"[{section}] {key} is now [track.alpha_beta] {key} and [track.kalman] {key}"
    where = MOVED.get(f"{section}.{key}", ...)
    if where is ...:
        return None
    if where is None:
        return f"[{section}] {key} is no longer a setting (a named constant now; docs/design.md)"
    return f"[{section}] {key} is now [{where[0]}] {where[1]}"


Layer = tuple[str, Mapping[str, Any]]
C = TypeVar("C")
log = logging.getLogger("soundservo")


@dataclass(frozen=True)
class PipelineConfig:
    """Every stage's configuration, as resolved: the preset it started from and one model."""

    preset: str
    model: RobotModel
    capture: CaptureConfig
    tdoa: TdoaConfig
    init_cluster: InitClusterConfig
    track: TrackerConfig
    servo: ServoConfig
    distance: DistanceConfig

    def parameters(self, *sections: str) -> dict[str, Any]:
        """The log's metadata: the preset name, the model and each named section's values."""
        out: dict[str, Any] = {"preset": self.preset, "model": config_dict(self.model)}
        for name in sections:
            out[name] = config_dict(getattr(self, name))
        return out

    def replace(self, section: str, **values: Any) -> PipelineConfig:
        """A copy with some fields of one section changed (run fields: the goal, K)."""
        return dataclasses.replace(self, **{section: dataclasses.replace(getattr(self, section), **values)})


def file_layer(path: str | Path) -> Layer:
    """A `--config` TOML file as a layer; its tables and keys are checked by `resolve_config`."""
    return (str(path), load_toml(path))


def _preset_name(layers: tuple[Layer, ...], preset: str | None) -> str:
    name, where = preset, "preset"
    if name is None:
        for source, tables in layers:
            if "preset" in tables:
                name, where = tables["preset"], source
    if name is None:
        return Preset.DEFAULT.value
    if name not in PRESETS:
        raise BadInput(f"{where}: unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return str(name)


def _tables(source: str, tables: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """The tables of a layer, checked: known names, each a table, no model parameter in a stage's."""
    out: dict[str, dict[str, Any]] = {}
    for name, table in tables.items():
        if name == "preset":
            continue
        if name not in SECTIONS:
            known = ", ".join(f"[{t}]" for t in SECTIONS)
            raise BadInput(f"{source}: unknown table [{name}] (known: {known})")
        if not isinstance(table, Mapping):
            raise BadInput(f"{source}: [{name}] must be a table")
        for key in table:
            moved = moved_message(name, str(key).replace("-", "_"))
            if moved is not None:
                raise BadInput(f"{source}: {moved}")
            owner = DERIVED.get(name, {}).get(str(key).replace("-", "_"))
            if owner is not None:
                raise BadInput(
                    f"{source}: [{name}] {key}: set it once in [{owner}] ({key} is the same for every stage)"
                )
        out[name] = {str(k): v for k, v in table.items()}
    return out


def _check_fixed(fixed: Layer | None, layers: list[tuple[str, dict[str, dict[str, Any]]]]) -> None:
    """A later layer may not change a model value an earlier source fixed (the simulated robot)."""
    if fixed is None:
        return
    where, values = fixed
    for source, tables in layers:
        for key, value in tables.get("model", {}).items():
            if key in values and value != values[key]:
                raise BadInput(f"{source}: [model] {key} = {value!r} conflicts with {where} {key} = {values[key]!r}")


def resolve_config(*layers: Layer, preset: str | None = None, fixed: Layer | None = None) -> PipelineConfig:
    """Apply the preset, then `layers` in order, and build every section.

    Args:
        layers: (source name, tables) pairs: a scenario's tables, a `--config` file, the options.
        preset: the preset to start from (the `--preset` option); None = the last layer's `preset`
            key, else "default".
        fixed: (where, {model field: value}) that no layer may change, e.g. the simulated robot's
            d, c and d_x from a scenario file.

    Raises:
        BadInput: an unknown preset, table or key, a bad value, or a conflict; naming the source.
    """
    name = _preset_name(layers, preset)
    checked = [(f"preset {name}", _tables(f"preset {name}", PRESETS[name]))]
    checked += [(source, _tables(source, tables)) for source, tables in layers]
    _check_fixed(fixed, checked[1:])
    fixed_values = [(fixed[0], {"model": dict(fixed[1])})] if fixed else []
    built: dict[str, Any] = {}
    for section, cls in SECTIONS.items():
        given = [(f"{src}: [{section}]", t.get(section)) for src, t in [*checked, *fixed_values] if section in t]
        derived = {f: getattr(built[owner], f) for f, owner in DERIVED.get(section, {}).items()}
        # derived values first: no table may set them (checked above), and errors then name a real layer
        built[section] = build_config(cls, *([("derived", derived)] if derived else []), *given)
    return PipelineConfig(preset=name, **built)


def preset_config(cls: type[C], preset: str = Preset.PAPER, **overrides: Any) -> C:
    """One section's config at a preset, with fields changed (a notebook's `TdoaConfig` at `paper`).

    Example: `preset_config(TrackerConfig, "paper", gate=2.0)`.
    """
    section = next(name for name, kind in SECTIONS.items() if kind is cls)
    return dataclasses.replace(getattr(resolve_config(preset=preset), section), **overrides)  # type: ignore[no-any-return]

"""Named sets of values for every stage's settings, built from the settings' declarations.

- `default`: the best configuration measured: every declared default (a notebook's `TdoaConfig()` is it).
- `paper`: the paper's values (Magassouba et al. ICRA 2016, Fig. 4 and section IV; docs/design.md lists
  them), every setting's declared `paper` value, with the features beyond the paper off.

A preset is a mapping of table -> {field: value} in the shape of a `--config` TOML file (the tables of
`soundservo.pipeline.SECTIONS`); values are in the settings' declared units.
"""

from __future__ import annotations

import enum
import functools
from collections.abc import Iterator, Mapping
from typing import Any

__all__ = ["PRESETS", "Preset"]


class Preset(enum.StrEnum):
    """The preset names."""

    DEFAULT = "default"
    PAPER = "paper"


@functools.cache
def _paper() -> dict[str, dict[str, Any]]:
    from soundservo.pipeline import SECTIONS
    from soundservo.settings import paper_values

    return {section: paper_values(cls) for section, cls in SECTIONS.items()}


class _Presets(Mapping[str, dict[str, dict[str, Any]]]):
    """Preset name -> tables; `paper` is built from the declarations when first read."""

    def __getitem__(self, name: str) -> dict[str, dict[str, Any]]:
        if name == Preset.DEFAULT:
            return {}
        if name == Preset.PAPER:
            return _paper()
        raise KeyError(name)

    def __iter__(self) -> Iterator[str]:
        return iter([p.value for p in Preset])

    def __len__(self) -> int:
        return len(Preset)


PRESETS: Mapping[str, dict[str, dict[str, Any]]] = _Presets()

"""Each setting declared once: presets, CLI options, checks and the docs table all come from the declarations."""

from __future__ import annotations

import dataclasses
import enum
import math

import click
import pytest
from hypothesis import given
from hypothesis import strategies as st

from soundservo.cli.options import pipeline_options, setting_option
from soundservo.errors import BadInput
from soundservo.pipeline import SECTIONS
from soundservo.settings import (
    DESIGN,
    Setting,
    Settings,
    declarations,
    derived,
    markdown_table,
    paper_values,
    render_design,
    setting,
    walk,
)


def _every_setting():
    for section, cls in SECTIONS.items():
        for path, owner, name, decl in walk(cls):
            yield section, path, owner, name, decl


def test_every_field_of_every_config_is_declared():
    for section, cls in SECTIONS.items():
        fields = {f.name for f in dataclasses.fields(cls) if f.init}
        assert set(declarations(cls)) == fields, section  # declarations() raises for an undeclared field


def test_an_undeclared_field_is_refused():
    @dataclasses.dataclass(frozen=True)
    class Loose(Settings):
        a: float = setting(1.0, paper=2.0, help="A.")
        b: float = 3.0

    with pytest.raises(TypeError, match=r"Loose\.b has no declaration"):
        Loose()


def test_every_setting_has_help_and_its_defaults_satisfy_its_bounds():
    for section, path, _owner, _name, decl in _every_setting():
        if decl.kind == "group":
            continue
        assert decl.help and len(decl.help) <= 110 and "\n" not in decl.help, (section, path)
        assert "issue" not in decl.help.lower() and "SPEC" not in decl.help, (section, path)
        decl.check(path, decl.default)
        if decl.kind == "setting":
            decl.check(path, decl.paper.value if isinstance(decl.paper, enum.Enum) else decl.paper)


def test_one_declaration_makes_the_presets_the_option_and_the_table_row():
    """Adding a setting is one declaration: a toy config shows every product of it."""

    @dataclasses.dataclass(frozen=True)
    class Toy(Settings):
        width: float = setting(2.5, paper=1.5, unit="samples", gt=0, help="Half-width of the toy's gate.")
        rate: float = derived(16000.0, source="tdoa", unit="Hz", help="From [tdoa].")

    assert paper_values(Toy) == {"width": 1.5}  # derived fields are no preset's
    assert Toy().width == 2.5
    with pytest.raises(BadInput, match=r"width must be > 0, got -1\.0"):
        Toy(width=-1.0)
    with pytest.raises(BadInput, match=r"width must be finite"):
        Toy(width=float("nan"))
    SECTIONS["toy"] = Toy
    try:
        option = setting_option("toy", "width")(click.command()(lambda **kw: None)).params[0]
        assert option.opts == ["--width"] and option.help.endswith("Half-width of the toy's gate. [default: 2.5]")
        assert pipeline_options({"toy__width": 3.0, "toy__other": None}) == {"toy": {"width": 3.0}}
        assert "| `width` | float | 2.5 | 1.5 | samples | > 0 | Half-width of the toy's gate. |" in markdown_table()
    finally:
        del SECTIONS["toy"]


def test_every_setting_makes_a_cli_option_with_its_default_and_unit():
    for section, path, _owner, _name, decl in _every_setting():
        if decl.kind != "setting":
            continue
        option = setting_option(section, path)(click.command()(lambda **kw: None)).params[0]
        assert decl.help in option.help and "[default: " in option.help, (section, path)


def test_the_docs_table_is_generated_from_the_declarations_and_up_to_date():
    table = markdown_table()
    for section, path, _owner, _name, decl in _every_setting():
        if decl.kind == "setting":
            assert f"| `{path}` |" in table, (section, path)
    text = DESIGN.read_text()
    assert render_design(text) == text, "docs/design.md is stale: run `python -m soundservo.settings --write`"


_BOUNDS = st.sampled_from(
    [(None, 0.0, None, None), (0.0, None, 1.0, None), (None, None, None, 1.0), (1.0, None, None, None)]
)


@given(_BOUNDS, st.floats(allow_nan=True, allow_infinity=True, width=64))
def test_a_bound_check_agrees_with_a_plain_comparison(bounds, value):
    ge, gt, le, lt = bounds
    decl = Setting(0.5, ge=ge, gt=gt, le=le, lt=lt)

    want = math.isfinite(value) and not (
        (ge is not None and value < ge) or (gt is not None and value <= gt)
        or (le is not None and value > le) or (lt is not None and value >= lt)
    )  # fmt: skip
    try:
        decl.check("x", value)
        ok = True
    except BadInput as err:
        ok = False
        assert str(err).startswith("x must be"), err
    assert ok == want


@given(st.tuples(st.floats(-10, 10), st.floats(-10, 10)))
def test_a_tuple_is_checked_element_by_element(pair):
    decl = Setting((0.0, 1.0), ge=0)
    if min(pair) < 0:
        with pytest.raises(BadInput):
            decl.check("band", pair)
    else:
        decl.check("band", pair)
    decl.check("band", None)  # off is never out of bounds

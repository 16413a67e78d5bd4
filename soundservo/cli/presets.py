"""`soundservo presets`: every parameter of every preset, with its unit."""

from __future__ import annotations

import click

__all__ = ["command"]


def _text(value: object) -> str:
    if value is None:
        return "off"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return ",".join(_text(v) for v in value)
    return str(value).lower() if isinstance(value, bool) else str(value)


@click.command("presets")
@click.option(
    "--table", "only", metavar="NAME", help="Only this table (model, capture, tdoa, init_cluster, track, servo)."
)
def command(only: str | None) -> None:
    """Print each preset's values: `default` (the best measured) and `paper` (the paper's, SPEC section 4).

    The names are the keys of a --config TOML file ([table] key = value), in the units shown (SI).
    Select one with --preset NAME on any stage or sim, or `preset = "NAME"` in a --config file.
    """
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from soundservo.config import config_dict
    from soundservo.errors import BadInput
    from soundservo.pipeline import DERIVED, RUN_FIELDS, SECTIONS, resolve_config
    from soundservo.presets import PRESETS, UNITS

    if only is not None and only not in SECTIONS:
        raise BadInput(f"--table {only}: no such table (known: {', '.join(SECTIONS)})")
    resolved = {name: resolve_config(preset=name) for name in PRESETS}
    table = Table(title=escape("soundservo presets ([table] key = value, in the unit shown)"))
    for col, justify in (("key", "left"), ("unit", "left"), *((str(n), "right") for n in PRESETS)):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    for section in SECTIONS if only is None else (only,):
        skip = set(DERIVED.get(section, {})) | RUN_FIELDS.get(section, frozenset())
        values = {name: config_dict(getattr(cfg, section)) for name, cfg in resolved.items()}
        for key in values[next(iter(PRESETS))]:
            if key in skip:
                continue
            cells = [_text(values[name][key]) for name in PRESETS]
            style = "bold" if len(set(cells)) > 1 else None
            table.add_row(escape(f"[{section}] {key}"), UNITS.get(f"{section}.{key}", ""), *cells, style=style)
    Console().print(table)
    click.echo(
        "Bold rows differ between presets. [model] is handed to every stage (tdoa d, c; track and servo l_hat, d_x)."
    )

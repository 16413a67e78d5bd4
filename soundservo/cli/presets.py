"""`soundservo presets`: every parameter of every preset, with its unit."""

from __future__ import annotations

import click

__all__ = ["command"]


@click.command("presets")
@click.option(
    "--table", "only", metavar="NAME", help="Only this table (model, capture, tdoa, init_cluster, track, servo)."
)
def command(only: str | None) -> None:
    """Print each preset's values: `default` (the best measured) and `paper` (the paper's values).

    The names are the keys of a --config TOML file ([table] key = value), in the units shown (SI).
    Select one with --preset NAME on any stage or sim, or `preset = "NAME"` in a --config file.
    """
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    from soundservo.errors import BadInput
    from soundservo.pipeline import SECTIONS, resolve_config
    from soundservo.presets import PRESETS
    from soundservo.settings import value_text, walk

    if only is not None and only not in SECTIONS:
        raise BadInput(f"--table {only}: no such table (known: {', '.join(SECTIONS)})")
    resolved = {name: resolve_config(preset=name) for name in PRESETS}
    table = Table(title=escape("soundservo presets ([table] key = value, in the unit shown)"))
    for col, justify in (("key", "left"), ("unit", "left"), *((str(n), "right") for n in PRESETS), ("meaning", "left")):
        table.add_column(col, justify=justify)  # type: ignore[arg-type]
    for section in SECTIONS if only is None else (only,):
        for path, _owner, _name, decl in walk(SECTIONS[section]):
            if decl.kind != "setting":
                continue
            cells = [value_text(_value(getattr(cfg, section), path)) for cfg in resolved.values()]
            style = "bold" if len(set(cells)) > 1 else None
            table.add_row(escape(f"[{section}] {path}"), decl.unit, *cells, decl.help, style=style)
    Console().print(table)
    click.echo(
        "Bold rows differ between presets. [model] is handed to every stage (tdoa d, c; track and servo l_hat, d_x)."
    )


def _value(config: object, path: str) -> object:
    """The value at a dotted path of a config (groups are sub-configs)."""
    for part in path.split("."):
        config = getattr(config, part)
    return config

"""`soundservo info LOG`: topics, types, counts, time span, rates and the parameters of a log."""

from __future__ import annotations

import click

from soundservo.cli.options import input_log

__all__ = ["command"]


@click.command("info")
@input_log()
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON.")
def command(input: str, as_json: bool) -> None:
    """Summarise LOG (a path or '-'): topics, types, counts, time span, rates, parameters.

    A truncated log (a crash) is read up to its last whole record, with a warning.
    """
    import json

    from soundservo.analysis.summary import summarise

    summary = summarise(input)
    if as_json:
        click.echo(json.dumps(summary.as_dict(), indent=2, default=str))
    else:
        _print_table(summary)
    if summary.truncated:
        click.echo(f"Warning: {summary.name}: {summary.problem}; summary of what was recovered.", err=True)


def _print_table(summary) -> None:  # type: ignore[no-untyped-def]
    from rich.console import Console
    from rich.table import Table

    console = Console(width=140)
    table = Table(title=f"{summary.name}: {summary.messages} messages, {summary.bytes_read} bytes")
    for col in ("topic", "type", "count", "first (s)", "last (s)", "rate (Hz)"):
        table.add_column(col, justify="right" if col not in ("topic", "type") else "left")
    for t in summary.topics:
        table.add_row(t.topic, t.schema_name, str(t.count), f"{t.first_s:.3f}", f"{t.last_s:.3f}", f"{t.rate_hz:.1f}")
    console.print(table)
    for stage in summary.stages:
        console.print(
            f"[bold]{stage.get('stage', '?')}[/bold] (soundservo {stage.get('version', '?')}): "
            f"{stage.get('parameters', {})}"
        )

"""A progress bar on standard error when it is a terminal, nothing otherwise."""

from __future__ import annotations

from types import TracebackType
from typing import Any

__all__ = ["Progress"]


class Progress:
    """Progress over `total` units: bytes of input, or with `unit` ("s") an amount of that unit;
    a no-op when disabled or the total is unknown."""

    def __init__(
        self, total: float | None, *, enabled: bool, label: str, unit: str | None = None, console: Any = None
    ) -> None:
        self._bar: Any = None  # a rich Progress; rich is imported only when a bar is shown (a slow import)
        if enabled and total:
            from rich.console import Console
            from rich.progress import BarColumn, DownloadColumn, ProgressColumn, TextColumn, TimeRemainingColumn
            from rich.progress import Progress as RichProgress

            amount: ProgressColumn = (
                DownloadColumn() if unit is None else TextColumn(f"{{task.completed:.1f}}/{{task.total:.1f}} {unit}")
            )
            self._bar = RichProgress(
                TextColumn(label),
                BarColumn(),
                amount,
                TimeRemainingColumn(),
                console=console or Console(stderr=True),
                transient=True,
            )
            self._task = self._bar.add_task(label, total=total)

    def update(self, done: float) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=done)

    def __enter__(self) -> Progress:
        if self._bar is not None:
            self._bar.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._bar is not None:
            self._bar.stop()

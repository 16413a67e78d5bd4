"""A progress bar on standard error when it is a terminal, nothing otherwise."""

from __future__ import annotations

from types import TracebackType

from rich.progress import BarColumn, DownloadColumn, TextColumn, TimeRemainingColumn
from rich.progress import Progress as RichProgress

__all__ = ["Progress"]


class Progress:
    """Progress over `total` units (bytes of input); a no-op when disabled or the total is unknown."""

    def __init__(self, total: int | None, *, enabled: bool, label: str, in_bytes: bool = True) -> None:
        self._bar: RichProgress | None = None
        if enabled and total:
            from rich.console import Console

            self._bar = RichProgress(
                TextColumn(label),
                BarColumn(),
                DownloadColumn(),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self._task = self._bar.add_task(label, total=total)

    def update(self, done: int) -> None:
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

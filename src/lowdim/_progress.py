"""Rich progress displays for long work, on a console the caller passes (the CLI: stderr)."""

from __future__ import annotations

from typing import Any


def timed_progress(label: str, enabled: bool, console: Any) -> Any:
    """A Rich progress display on ``console``: ``label``, bar, done/total, elapsed, time left.
    No refresh thread (``auto_refresh=False``): the caller refreshes it, so no thread holding
    the console's lock is ever inherited by a forked worker."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn(label),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("left"),
        TimeRemainingColumn(),
        console=console,
        disable=not enabled,
        auto_refresh=False,
    )

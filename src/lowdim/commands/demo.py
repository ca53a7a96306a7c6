"""``lowdim demo``: a short end-to-end run on the embedded default, written as a report."""

from __future__ import annotations

from pathlib import Path

import typer

from lowdim.commands._common import app, fail


@app.command()
def demo(
    out: Path = typer.Option(Path("demo-output"), "--out", help="Folder for the demo's files."),
) -> None:
    """Run a short end-to-end experiment on the embedded default and write a report."""
    fail("the demo is not built yet")

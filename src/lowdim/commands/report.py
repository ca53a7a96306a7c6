"""``lowdim report DIR``: the paper's tables and figures from a reproduce's results store.

Reads only ``DIR/manifest.json``, ``DIR/results.csv`` and the run/evaluation folders next to
them (nothing is trained or evaluated again) and writes ``DIR/report/`` (index.md, a CSV per
table, PNG figures): see :mod:`lowdim.report`. A folder that is not a store, or a damaged
store, is refused in one line (exit 2) before anything is written.
"""

from __future__ import annotations

from pathlib import Path

import typer

from lowdim._text import terminal_safe
from lowdim.commands._common import app, emit, example, fail


@app.command(epilog=example("lowdim report demo-output"))
def report(
    directory: Path = typer.Argument(
        ..., metavar="DIR", help="The --out folder of a lowdim reproduce (its results store)."
    ),
    no_render: bool = typer.Option(
        False,
        "--no-render",
        help="Skip the rendered rollout overlay (needs a headless OpenGL: MUJOCO_GL=egl or "
        "osmesa). Without this flag the report renders when it can and says so when it cannot.",
    ),
    as_json: bool = typer.Option(
        False, "--json", help="Print one JSON object: index, tables, figures, rendered."
    ),
) -> None:
    """Write DIR/report/index.md: Tables 1-4 in the paper's layout (with the paper's numbers,
    seed bootstrap intervals and tests against the baseline), CSVs and figures."""
    from lowdim._io import WriteError
    from lowdim.report import StoreError, build_report

    try:
        result = build_report(directory, render=False if no_render else None)
    except (StoreError, WriteError) as exc:
        fail(str(exc))
    summary = {
        "index": str(result.index),
        "tables": [str(p) for p in result.tables],
        "figures": [str(p) for p in result.figures],
        "rendered": result.rendered,
        "render_note": result.render_note,
        "notes": result.notes,
    }
    if as_json:
        emit(summary, as_json=True)
        return
    # The folder's name and the notes come from the user and the store: controls escaped.
    typer.echo(f"report: {terminal_safe(result.index)}")
    typer.echo(f"tables: {', '.join(p.name for p in result.tables)}")
    typer.echo(f"figures: {', '.join(p.name for p in result.figures) or 'none'}")
    typer.echo(terminal_safe(result.render_note))
    for note in result.notes:
        typer.echo(f"note: {terminal_safe(note)}", err=True)


@app.command(
    epilog=example(
        "lowdim findings study-output/HalfCheetah study-output/Hopper study-output/Walker2d "
        "--out docs/findings.md"
    )
)
def findings(
    directories: list[Path] = typer.Argument(
        ..., metavar="DIR...", help="Results stores (or committed docs/results/ENV folders)."
    ),
    out: Path = typer.Option(
        ...,
        "--out",
        help="The Markdown page to write (replaced atomically), e.g. docs/findings.md.",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object: out, tasks."),
) -> None:
    """Write the study's answer on one page: each arm's failure rate against the baseline
    with t intervals and Holm's adjustment, the per-policy rank correlations with and without
    degenerate policies, the paper's claim beside them, and the seeds a next study needs."""
    from lowdim._io import WriteError, atomic_write_text
    from lowdim.report import StoreError
    from lowdim.report.findings import findings_markdown

    if out.suffix.lower() != ".md" or out.is_dir() or not out.parent.resolve().is_dir():
        fail(f"--out {str(out)!r}: name a .md file in an existing folder")
    try:
        page = findings_markdown(directories)
        atomic_write_text(out, page)
    except (StoreError, WriteError, OSError) as exc:
        fail(str(exc))
    if as_json:
        emit({"out": str(out), "stores": [str(d) for d in directories]}, as_json=True)
        return
    typer.echo(f"findings: {terminal_safe(out)}")

"""The command-line reference of the documentation site (docs/reference/cli.md), generated from
the Typer app :data:`lowdim.cli.app`.

Typer builds a click command from the app (:func:`typer.main.get_command`); this module walks it
and writes Markdown: each command's help, usage and a table of its arguments and options, from
the same help records ``--help`` prints. (Typer
0.29 vendors its own click, whose parameters are not :class:`click.Option` instances, so
mkdocs-click's option tables come out empty; hence this small walker.) The site's hook
(docs/hooks.py) replaces the marker :data:`MARKER` on a page with :func:`cli_markdown`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

MARKER = "<!-- lowdim-cli-reference -->"


def _cell(text: Any) -> str:
    """One Markdown table cell: pipes escaped, line breaks flattened."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _rows(command: Any, ctx: Any) -> Iterator[str]:
    """One table row per visible parameter, from the help record ``lowdim CMD --help`` prints
    (names with the metavar; help with the default)."""
    for param in command.get_params(ctx):
        if getattr(param, "hidden", False):
            continue
        record = param.get_help_record(ctx)
        if record is None:
            continue
        names, help_text = record
        yield f"| `{_cell(names)}` | {_cell(help_text)} |"


def _command_markdown(command: Any, path: list[str], parent: Any, level: int) -> Iterator[str]:
    ctx = command.context_class(command, info_name=path[-1], parent=parent)
    name = " ".join(path)
    yield f"{'#' * level} `{name}`"
    yield ""
    if command.help:
        yield command.help.strip()
        yield ""
    pieces = " ".join(command.collect_usage_pieces(ctx))
    yield "```text"
    yield f"{name} {pieces}".rstrip()
    yield "```"
    yield ""
    rows = list(_rows(command, ctx))
    if rows:
        yield "| argument or option | what it does |"
        yield "|---|---|"
        yield from rows
        yield ""
    for sub_name in getattr(command, "list_commands", lambda _ctx: [])(ctx):
        sub = command.get_command(ctx, sub_name)
        if sub is not None and not getattr(sub, "hidden", False):
            yield from _command_markdown(sub, [*path, sub_name], ctx, min(level + 1, 6))


def cli_markdown(level: int = 2) -> str:
    """Markdown for ``lowdim`` and every sub-command, headings starting at ``level``."""
    import typer

    from lowdim.cli import app

    return "\n".join(_command_markdown(typer.main.get_command(app), ["lowdim"], None, level))

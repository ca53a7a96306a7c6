"""MkDocs hook: the command-line reference (docs/reference/cli.md) from the Typer app."""

from __future__ import annotations


def on_page_markdown(markdown, page, config, files, **kwargs):
    from lowdim.commands.docs_reference import MARKER, cli_markdown

    if MARKER in markdown:
        return markdown.replace(MARKER, cli_markdown(level=3))
    return markdown

"""Every command's --help shows every help text as written, and --version works.

Rich markup mode once took "[the one saved with the policy]" for a style tag and dropped it;
walking the whole command tree catches any text that the help renderer swallows.
"""

from __future__ import annotations

import itertools
import re
from importlib.metadata import version

import pytest
import typer
from typer.testing import CliRunner

from lowdim.cli import app

runner = CliRunner()
BOX = re.compile(r"[│╭╮╰╯─┌┐└┘├┤┬┴┼]")


def _words(text: str) -> str:
    return " ".join(BOX.sub(" ", text).split())


def _commands(group, path: tuple[str, ...] = ()):
    yield path, group
    for name, sub in getattr(group, "commands", {}).items():
        yield from _commands(sub, (*path, name))


COMMANDS = list(_commands(typer.main.get_command(app)))


def test_the_tree_has_the_commands_design_md_names():
    names = {" ".join(path) for path, _ in COMMANDS}
    assert {"train", "evaluate", "dim", "demo", "bench rollout", "bench meshdim"} <= names


@pytest.mark.parametrize(
    "path,command", COMMANDS, ids=[" ".join(p) or "lowdim" for p, _ in COMMANDS]
)
def test_help_shows_every_text_as_written(path, command):
    result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert result.exit_code == 0, result.output
    shown = _words(result.output)
    texts = [p.help for p in command.params if getattr(p, "help", None)]
    if command.help:
        texts.append(command.help.split("\n\n")[0])
    assert texts, f"{path}: no help texts at all"
    for text in texts:
        assert _words(text) in shown, f"lowdim {' '.join(path)} --help lost words of {text!r}"


def test_help_keeps_bracketed_defaults():
    """The regression itself: a bracketed default must survive rendering."""
    result = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert "[identity]" in result.output and "[100]" in result.output


def test_version_prints_the_installed_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"lowdim {version('lowdim')}"


def test_tables_print_lists_and_brackets_as_they_are(capsys):
    # Rich read "[12.07, 25.54]" as markup and printed an empty cell (mesh-analysis's interval)
    from lowdim.commands._common import emit

    emit({"mfpt_monte_carlo_ci": [12.0719, 25.5424], "folder": "[bold]runs[/bold]"}, False)
    out = capsys.readouterr().out
    assert "[12.0719, 25.5424]" in out and "[bold]runs[/bold]" in out


@pytest.mark.parametrize(
    "path,command", COMMANDS, ids=[" ".join(p) or "lowdim" for p, _ in COMMANDS]
)
def test_no_default_is_shown_twice(path, command):
    # help that already ends in "[value]." must not get typer's "[default: value]" as well
    result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    lines = [_words(line) for line in result.output.splitlines()]
    for before, line in itertools.pairwise(lines):
        if line.startswith("[default:"):
            assert not re.search(r"\[[^\]]+\]\.?$", before), f"lowdim {' '.join(path)}: {before}"


def test_mesh_analysis_help_states_each_tasks_defaults():
    """The per-task defaults in --help are the ones lowdim.analysis.ENV_DEFAULTS applies (the
    help once said Hopper 470 N after the default had become 30 N)."""
    from lowdim.analysis import ENV_DEFAULTS

    result = runner.invoke(app, ["mesh-analysis", "--help"], env={"COLUMNS": "200"})
    shown = _words(result.output)
    for field in ("box_size", "magnitude", "samples_per_cell"):
        stated = ", ".join(f"{task} {getattr(d, field):g}" for task, d in ENV_DEFAULTS.items())
        assert f"[{stated}" in shown, f"--help does not state {field} as [{stated}...]"


def test_lowdim_alone_shows_the_first_five_commands_and_the_docs():
    result = runner.invoke(app, [])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    for name in ("demo", "dim", "train", "evaluate", "reproduce"):
        assert any(line.split()[:1] == [name] for line in lines), f"{name} not listed"
        assert any(line.strip().startswith(f"lowdim {name}") for line in lines), name
    assert "docs/index.md" in result.output
    assert "Usage:" not in result.output  # the guide, not Typer's whole --help


@pytest.mark.parametrize(
    "path,command", COMMANDS, ids=[" ".join(p) or "lowdim" for p, _ in COMMANDS]
)
def test_every_help_ends_with_one_example(path, command):
    result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert result.exit_code == 0, result.output
    lines = [_words(line) for line in result.output.splitlines()]
    lines = [line for line in lines if line]
    examples = [i for i, line in enumerate(lines) if line.startswith("Example")]
    assert len(examples) == 1, f"lowdim {' '.join(path)} --help: {len(examples)} examples"
    after = lines[examples[0] + 1 :]
    assert after and after[0].startswith("lowdim "), after
    assert len(after) == 1, f"the example is not last: {after}"
    # the example runs the command it documents
    assert after[0].split()[1 : 1 + len(path)] == list(path) or not path, after[0]

"""Names and text from data never act as Rich markup, Markdown or terminal control codes.

Issue 17, items 5 and 6: file names with ``[/]`` crashed lowdim with a MarkupError after the
work was done, ``[seed0]`` vanished from titles, and text from a store (the manifest's
robustness calibration, file names with ESC codes and newlines) reached ``index.md`` and the
terminal as written. Every case here asserts: no traceback, the exit code, the name shown
verbatim (controls as ``\\x1b``, ``\\n``), no raw ESC or newline from the data on stdout or
stderr, and no heading, ``<script>`` or link from the store in the report.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim._text import markdown_safe, plain_text, rich_safe, terminal_safe
from lowdim.cli import app
from test_report import make_store

ESC_NAME = "e\x1b]0;pwned\x07\x1b[2J\nlowdim: error: forged.npy"
"""Sets the terminal title, clears the screen and forges a second line."""
ESC_SHOWN = "e\\x1b]0;pwned\\x07\\x1b[2J\\nlowdim: error: forged.npy"
NAMES = {
    "close": ("d[/].npy", "d[/].npy"),
    "seed": ("traj[seed0].npy", "traj[seed0].npy"),
    "style": ("[bold red]x[/].npy", "[bold red]x[/].npy"),
    "escape": (ESC_NAME, ESC_SHOWN),
    "bidi": ("a\u202egpj.npy", "a\\u202egpj.npy"),
    "bytes": ("bad\udcff.npy", "bad\\udcff.npy"),  # not UTF-8: its byte shown, not U+FFFD
}


def _no_raw_controls(text: str, expected_lines: int | None = None) -> None:
    assert "\x1b" not in text and "\x07" not in text and "\u202e" not in text
    assert "Traceback" not in text and "MarkupError" not in text
    if expected_lines is not None:
        assert len(text.strip().splitlines()) <= expected_lines, text


def _write(path: Path, maker) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)  # "d[/].npy" is "].npy" in folder "d["
    maker(path)
    return path


def _trajectory(path: Path) -> None:
    t = np.linspace(0, 20, 400)[:, None]
    np.save(path, np.hstack([np.sin(t), np.cos(1.7 * t)]))


runner = CliRunner()


# --------------------------------------------------------------------------------------------
# the helpers


def test_terminal_safe_escapes_only_controls():
    assert terminal_safe("traj[seed0] ü ✓.npy") == "traj[seed0] ü ✓.npy"
    assert terminal_safe(ESC_NAME) == ESC_SHOWN
    assert terminal_safe("a\rb\tc\x00\x7f\x9b\u2028\u2066\ufeff") == (
        "a\\rb\\tc\\x00\\x7f\\x9b\\u2028\\u2066\\ufeff"
    )
    assert terminal_safe("bytes\udcff") == "bytes\\udcff"  # a name that is not UTF-8
    assert terminal_safe(Path("x\ny")) == "x\\ny"


def test_rich_safe_and_plain_text_print_as_given():
    from rich.console import Console

    console = Console(width=200, record=True, color_system=None)
    for name, shown in NAMES.values():
        console.print(f"a {rich_safe(name)} b")
        console.print(plain_text(name))
        out = console.export_text()
        assert f"a {shown} b" in out and shown in out.splitlines()
        _no_raw_controls(out)


def test_markdown_safe_leaves_no_markup():
    text = markdown_safe("# h\n<script>alert(1)</script> [l](javascript:x) *e* `c` a|b \\ \x1b")
    assert "\n" not in text and "\x1b" not in text
    assert text.startswith("\\# h \\<script\\>alert(1)\\</script\\>")
    assert "\\[l\\](javascript:x) \\*e\\* \\`c\\` a\\|b \\\\ \\\\x1b" in text
    assert markdown_safe("MUJOCO_GL=egl _x_") == "MUJOCO_GL=egl \\_x\\_"
    assert markdown_safe("x" * 100, 20) == "x" * 17 + "..."


# --------------------------------------------------------------------------------------------
# lowdim dim


@pytest.mark.parametrize("case", sorted(NAMES))
def test_dim_names_the_file_verbatim(tmp_path: Path, monkeypatch, case: str) -> None:
    name, shown = NAMES[case]
    monkeypatch.chdir(tmp_path)
    _write(tmp_path / name, _trajectory)
    result = runner.invoke(app, ["dim", name])
    assert result.exit_code == 0, result.output
    assert f"dimensions of {shown}" in result.stdout
    _no_raw_controls(result.stdout + result.stderr)
    assert result.stderr == ""
    data = json.loads(runner.invoke(app, ["dim", name, "--json"]).stdout)
    assert data["n_states"] == 400


def test_dim_absolute_name_stays_on_one_line(tmp_path: Path, monkeypatch) -> None:
    from lowdim.commands import _common

    monkeypatch.setattr(_common.stdout, "_width", 200)  # a terminal wider than the name
    path = _write(tmp_path / "traj[seed0].npy", _trajectory)
    result = runner.invoke(app, ["dim", str(path)])
    assert result.exit_code == 0, result.output
    assert f"dimensions of {path}" in result.stdout


@pytest.mark.parametrize("case", ["escape", "close"])
def test_dim_errors_name_the_file_on_one_line(tmp_path: Path, monkeypatch, case: str) -> None:
    name, shown = NAMES[case]
    monkeypatch.chdir(tmp_path)
    _write(tmp_path / name, lambda p: p.write_bytes(b"not an npy file"))
    result = runner.invoke(app, ["dim", name])
    assert result.exit_code == 2
    # An error is one line: whitespace in it (a name's newline too) reads as one space.
    shown = shown.replace("\\n", " ")
    assert result.stderr.startswith("lowdim: error: ") and shown in result.stderr
    _no_raw_controls(result.stdout + result.stderr, expected_lines=1)
    missing = runner.invoke(app, ["dim", name + "-missing.npy"])
    assert missing.exit_code == 2 and shown in missing.stderr
    _no_raw_controls(missing.stderr, expected_lines=1)


def test_dim_plot_title_is_not_mathtext(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    name = "m$\\fooo$[/].npy"  # an unknown mathtext command: the save used to fail
    _write(tmp_path / name, _trajectory)
    result = runner.invoke(app, ["dim", name, "--plot", "curve.png"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "curve.png").read_bytes()[:4] == b"\x89PNG"
    _no_raw_controls(result.stdout + result.stderr)


# --------------------------------------------------------------------------------------------
# lowdim evaluate


def _zero_policy(path: Path) -> None:
    from lowdim.policy import LinearPolicy

    LinearPolicy.zeros(17, 6, "HalfCheetah").save(path)


FAST = ["--episodes", "1", "--steps", "50", "--return-steps", "50", "--threads", "1"]


@pytest.mark.jitter
@pytest.mark.parametrize("case", ["close", "style", "escape"])
def test_evaluate_names_the_policy_verbatim(tmp_path: Path, monkeypatch, case: str) -> None:
    name, shown = NAMES[case]
    name = name.removesuffix(".npy") + ".npz"
    shown = shown.removesuffix(".npy") + ".npz"
    monkeypatch.chdir(tmp_path)
    _write(tmp_path / name, _zero_policy)
    result = runner.invoke(app, ["evaluate", name, *FAST])
    assert result.exit_code == 0, result.output
    assert f"lowdim evaluate {shown}" in result.stdout
    assert "return_mean" in result.stdout
    _no_raw_controls(result.stdout + result.stderr)


def test_evaluate_refusal_names_the_policy_on_one_line(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    name = ESC_NAME.removesuffix(".npy") + ".npz"
    _write(tmp_path / name, lambda p: p.write_bytes(b"PK not a zip"))
    result = runner.invoke(app, ["evaluate", name, *FAST])
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith("lowdim: error: ")
    assert ESC_SHOWN.removesuffix(".npy") in result.stderr
    _no_raw_controls(result.stdout + result.stderr, expected_lines=1)


# --------------------------------------------------------------------------------------------
# lowdim report: a store whose manifest and file names are hostile

HOSTILE = "x\n# Injected heading\n<script>alert(1)</script> [click](javascript:alert(2)) \x1b[2J"


def _hostile_store(root: Path) -> Path:
    make_store(root)
    manifest = json.loads((root / "manifest.json").read_text())
    action = manifest["robustness"]["HalfCheetah"]["action"]
    action.update(baseline_post=HOSTILE, target=HOSTILE, tolerance=float("nan"))
    action["baseline_failure_rate"] = "<b>0.5</b>"
    manifest["robustness"]["HalfCheetah"]["<script>d()</script>\n# dist"] = {"level": 0.1}
    manifest["robustness"][HOSTILE] = {"action": {"level": 0.1, "baseline_post": "identity"}}
    manifest["robustness"]["HalfCheetah\n# env"] = {"push": {"level": 0.1}}
    manifest["profile"] = {"name": HOSTILE}
    manifest["cpu"]["model"] = HOSTILE
    manifest["libraries"][HOSTILE] = HOSTILE
    manifest["lowdim_version"] = "1.0\n## Forged section"
    manifest["wall_s"][HOSTILE] = 1.0
    (root / "manifest.json").write_text(json.dumps(manifest))
    folder = root / "mesh_analysis" / "HalfCheetah" / "identity"
    folder.mkdir(parents=True)
    # A file name with ESC codes and a newline: left out, with a note that names it.
    (folder / "seed\x1b]0;pwned\x07\n# forged <script>.json").write_text("{}")
    content = {
        "task": ["mesh_analysis", "HalfCheetah", "identity", 0],
        "env": "HalfCheetah",
        "post": "identity",
        "seed": 0,
        "pushes": 10,
        "magnitude": 1.0,
        "max_cells": 100,
        "meshes": [],
        "monte_carlo": None,
        "error": HOSTILE,
        "wall_s": 1.0,
    }
    (folder / "seed0.json").write_text(json.dumps(content))
    mesh = {"box_size": 1.0, "cells": 5, "mfpt_mesh": 10.0, "capped": False, "wall_s": 0.1}
    content.update(task=["mesh_analysis", "HalfCheetah", "identity", 1], seed=1, error=None)
    (folder / "seed1.json").write_text(json.dumps({**content, "meshes": [mesh]}))
    return root


def _check_index(index: str) -> None:
    assert "<script>" not in index and "<b>" not in index and "</script>" not in index
    assert not re.search(r"(?<!\\)\]\(javascript:", index)  # a link, not "\](" text
    assert "\x1b" not in index and "\x07" not in index
    headings = [line for line in index.splitlines() if line.startswith("#")]
    assert not [h for h in headings if "Injected" in h or "Forged" in h or "forged" in h]
    assert not [h for h in headings if "dist" in h or "env" in h.split()]


def test_report_of_a_hostile_store(tmp_path: Path) -> None:
    root = _hostile_store(tmp_path / "out")
    result = runner.invoke(app, ["report", str(root), "--no-render"])
    assert result.exit_code == 0, result.output
    index = (root / "report" / "index.md").read_text()
    _check_index(index)
    # the calibration of the known task and disturbance is kept, its text escaped
    assert "- HalfCheetah, action: level 0.05, baseline (x \\# Injected heading \\<script\\>" in (
        index
    )
    assert "failure rate ? after 1 probes (target ? ± ?)" in index
    assert "dist" not in index.split("Calibration (manifest `robustness`):")[1].split("##")[0]
    assert "profile: x \\# Injected heading" in index
    assert "lowdim version: 1.0 \\#\\# Forged section" in index
    assert "identity seed 0: not analysed (x \\# Injected heading \\<script\\>" in index
    # the hostile file name: one escaped note on stderr, the same escaped in the report
    notes = [line for line in result.stderr.splitlines() if line.startswith("note: ")]
    forged = [n for n in notes if "forged" in n]
    assert len(forged) == 1, result.stderr
    assert "seed\\x1b]0;pwned\\x07\\n# forged <script>.json left out" in forged[0]
    assert "seed\\\\x1b\\]0;pwned\\\\x07 \\# forged \\<script\\>.json left out" in index
    _no_raw_controls(result.stdout + result.stderr)
    assert len(result.stderr.strip().splitlines()) == len(notes)
    # JSON output: the same notes, as JSON escapes
    data = json.loads(runner.invoke(app, ["report", str(root), "--no-render", "--json"]).stdout)
    assert any("\x1b" in n for n in data["notes"])  # the data itself, JSON-escaped on the wire


def test_report_cli_names_a_hostile_folder(tmp_path: Path) -> None:
    root = make_store(tmp_path / "w[/]x\x1b[2J\nforged")
    result = runner.invoke(app, ["report", str(root), "--no-render"])
    assert result.exit_code == 0, result.output
    assert "w[/]x\\x1b[2J\\nforged" in result.stdout
    _no_raw_controls(result.stdout + result.stderr)
    assert all(
        line.startswith(("report:", "tables:", "figures:", "Rendered"))
        for line in result.stdout.splitlines()
    )
    missing = runner.invoke(app, ["report", str(tmp_path / "no[/]\x1b\nstore")])
    assert missing.exit_code == 2
    _no_raw_controls(missing.stderr, expected_lines=1)


# --------------------------------------------------------------------------------------------
# lowdim reproduce: a finished store under a hostile --out is continued, then reported


def test_reproduce_into_a_hostile_out(tiny_reproduce, tmp_path: Path) -> None:
    config, store_dir, _ = tiny_reproduce
    out = tmp_path / "w[" / "]x\x1b[2J\nforged"
    shutil.copytree(store_dir, out, ignore=shutil.ignore_patterns("report"))
    command = [sys.executable, "-m", "lowdim.cli", "reproduce", "--config", str(config)]
    command += ["--out", str(out), "--no-progress", "--jobs", "1", "--threads", "1"]
    command += ["--no-report"]  # the report comes next, without rendering (another test's)
    done = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "COLUMNS": "300"},  # the table's path on one line
    )
    assert done.returncode == 0, done.stderr
    _no_raw_controls(done.stdout + done.stderr)
    shown = terminal_safe(out)
    assert f"results in {shown}/results.csv" in done.stderr
    assert shown in done.stdout
    report = runner.invoke(app, ["report", str(out), "--no-render"])
    assert report.exit_code == 0, report.output
    _no_raw_controls(report.stdout + report.stderr)
    assert shown in report.stdout
    assert (out / "report" / "index.md").is_file()

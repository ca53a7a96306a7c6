"""The documentation: the README fits on a few screens, the examples marked runnable run, and
the site builds with ``mkdocs build --strict`` (a broken link or a missing reference fails).

Convention: a fenced block right after a line ``<!-- runnable -->`` in README.md or docs/*.md is
run, in order within its file, in one temporary folder per file where ``src/`` points at this
checkout's ``src/`` (so the shipped files under ``src/lowdim/data/`` are where the examples say):
a ``python`` block as a script, a ``console`` block's ``$ lowdim ...`` lines as the CLI (the
other lines are its printed output, shown, not compared: the numbers depend on the CPU). Mark
as runnable only what takes a few seconds.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README_MAX_LINES = 200
MARK = "<!-- runnable -->"
FENCE = re.compile(r"^```(\w+)[^\n]*\n(.*?)^```$", re.S | re.M)
DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


@dataclass(frozen=True)
class Example:
    file: Path
    language: str
    body: str

    @property
    def commands(self) -> list[str]:
        return [line[2:] for line in self.body.splitlines() if line.startswith("$ ")]


def runnable_examples(path: Path) -> list[Example]:
    """The fenced blocks of ``path`` that follow a ``<!-- runnable -->`` line, in order."""
    text = path.read_text(encoding="utf-8")
    found = []
    for match in FENCE.finditer(text):
        before = text[: match.start()].rstrip("\n").rsplit("\n", 1)[-1]
        if before.strip() == MARK:
            found.append(Example(path, match.group(1), match.group(2)))
    return found


def test_the_readme_fits_on_a_few_screens():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines"


def test_the_readme_keeps_the_two_set_up_commands_and_its_figure_exists():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert "make demo" in text and "make test" in text  # .ci/run calls make test
    for image in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
        assert (ROOT / image).is_file(), image


def test_the_runnable_convention_finds_marked_blocks_and_only_those(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(
        f"text\n{MARK}\n```console\n$ lowdim dim x.npy\nout\n```\n\n```bash\nlowdim no\n```\n"
        f"{MARK}\n```python\nprint(1)\n```\n"
    )
    found = runnable_examples(page)
    assert [(e.language, e.commands) for e in found] == [
        ("console", ["lowdim dim x.npy"]),
        ("python", []),
    ]
    assert runnable_examples(ROOT / "README.md"), "README.md marks no example runnable"


def _run_file(path: Path, tmp_path: Path) -> list[tuple[str, float]]:
    work = tmp_path / path.stem
    work.mkdir()
    (work / "src").symlink_to(ROOT / "src", target_is_directory=True)
    env = {**os.environ, "COLUMNS": "100"}
    timings = []
    for example in runnable_examples(path):
        if example.language == "python":
            started = time.perf_counter()
            done = subprocess.run(
                [sys.executable, "-c", example.body], cwd=work, env=env,
                capture_output=True, text=True, timeout=120,
            )  # fmt: skip
            assert done.returncode == 0, f"{path.name}: python example failed:\n{done.stderr}"
            timings.append(("python example", time.perf_counter() - started))
        elif example.language == "console":
            for command in example.commands:
                argv = shlex.split(command)
                assert argv[0] == "lowdim", f"{path.name}: not a lowdim command: {command}"
                started = time.perf_counter()
                done = subprocess.run(
                    [sys.executable, "-m", "lowdim.cli", *argv[1:]], cwd=work, env=env,
                    capture_output=True, text=True, timeout=120,
                )  # fmt: skip
                assert done.returncode == 0, f"{path.name}: `{command}` failed:\n{done.stderr}"
                shown = [ln.split("│")[1].strip() for ln in example.body.splitlines()
                         if ln.startswith("│") and ln.count("│") >= 3]  # fmt: skip
                for quantity in shown:  # the rows the page shows are the rows it prints
                    assert quantity in done.stdout, f"{path.name}: `{command}` lacks {quantity}"
                timings.append((command, time.perf_counter() - started))
        else:
            raise AssertionError(f"{path.name}: a runnable block must be console or python")
    return timings


@pytest.mark.parametrize(
    "path",
    [p for p in DOC_FILES if runnable_examples(p)],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_the_runnable_examples_run(path, tmp_path):
    timings = _run_file(path, tmp_path)
    assert timings
    for what, seconds in timings:  # "a few seconds": generous, the machine may be shared
        assert seconds < 90, f"{path.name}: `{what}` took {seconds:.0f} s; not quick enough"


@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("mkdocs") is None,
    reason="mkdocs is not installed (pip install -e '.[docs]')",
)
def test_the_site_builds_strictly(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-4000:]
    site = tmp_path / "site"
    cli = (site / "reference" / "cli" / "index.html").read_text(encoding="utf-8")
    assert "--steps" in cli and "lowdim evaluate" in cli  # the CLI reference has the options
    api = (site / "reference" / "api" / "index.html").read_text(encoding="utf-8")
    assert 'id="lowdim.dims.mesh_dimension"' in api  # the API reference has the docstrings

"""The import structure: each layer imports only the layers below it (no loop between them).

From the bottom: ``lowdim.dims`` (estimators, no RL or MuJoCo), the library (envs, policies,
ARS, post-processors, training, evaluation, robustness, analysis), ``lowdim.experiment`` (the
grid, its tasks and back ends), ``lowdim.report``, and the command line (``lowdim.commands``,
``lowdim.cli``). Imports inside functions count too: a lazy import is still a dependency."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import lowdim

ROOT = Path(lowdim.__file__).parent
LAYERS = ("dims", "library", "experiment", "report", "cli")


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _layer(module: str) -> str:
    parts = module.split(".")
    if len(parts) < 2:
        return "library"  # lowdim itself
    head = parts[1]
    if head == "dims":
        return "dims"
    if head in ("experiment", "report"):
        return head
    if head in ("commands", "cli"):
        return "cli"
    return "library"


def _imports(text: str, module: str, is_package: bool = False) -> set[str]:
    """Every ``lowdim...`` module that ``text`` (the source of ``module``) imports, at any
    depth of the file."""
    found = set()
    package = module if is_package else module.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("lowdim")}
        elif isinstance(node, ast.ImportFrom):
            name = node.module or ""
            if node.level:  # relative: resolve against the file's package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            if name.startswith("lowdim"):
                found.add(name)
                found |= {f"{name}.{a.name}" for a in node.names}
    return {m for m in found if _exists(m)}


def _upward(text: str, module: str, is_package: bool = False) -> list[str]:
    mine = LAYERS.index(_layer(module))
    return sorted(m for m in _imports(text, module, is_package) if LAYERS.index(_layer(m)) > mine)


def _exists(module: str) -> bool:
    path = ROOT.parent.joinpath(*module.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


SOURCES = sorted(ROOT.rglob("*.py"))


def test_the_modules_are_found():
    assert len(SOURCES) > 40 and any(p.name == "scheduler.py" for p in SOURCES)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_module_imports_only_its_layer_and_those_below(path):
    module = _module_name(path)
    above = _upward(path.read_text(encoding="utf-8"), module, path.name == "__init__.py")
    assert not above, f"{module} imports {above} from a higher layer"


@pytest.mark.parametrize(
    ("module", "text"),
    [
        ("lowdim.experiment.local", "def f():\n    from lowdim.cli import app\n"),
        ("lowdim.experiment.local", "from lowdim.commands._common import stderr\n"),
        ("lowdim.dims.mesh", "import lowdim.envs\n"),
        ("lowdim.run", "from lowdim.experiment import store\n"),
        ("lowdim.report.tables", "from ..commands import _common\n"),
    ],
)
def test_the_rule_finds_an_upward_import(module, text):
    assert _upward(text, module)

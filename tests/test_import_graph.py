"""No import circle among lowdim's modules: the import graph has no strongly connected
component of more than one module.

The graph: one node per module of ``lowdim`` (each ``.py`` file but the packages'
``__init__.py``), one edge per ``lowdim`` module it imports, at any depth of the file (an import
inside a function is still a dependency; :func:`test_layers._imports` finds them).

A package's ``__init__`` is no node: importing any submodule runs its package's ``__init__``
first, so every module would "import" its package and every package that re-exports its
submodules (``lowdim.envs``, ``lowdim.dims``, ...) would close a circle with each of them,
although nothing is circular at run time. A name taken from a package (``from lowdim.envs import
BatchEnv``) counts instead as an import of the submodule the package's ``__init__`` takes that
name from (``lowdim.envs.batch_env``), so going through the package hides no dependency.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping

import pytest

from test_layers import ROOT, SOURCES, _exists, _imports, _module_name

PACKAGES = {_module_name(p) for p in SOURCES if p.name == "__init__.py"}


def _package_names(package: str) -> dict[str, str]:
    """Each name ``package``'s ``__init__`` imports from one of lowdim's modules: name -> that
    module (following a package that takes it from another package)."""
    path = ROOT.parent.joinpath(*package.split("."), "__init__.py")
    names: dict[str, str] = {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.ImportFrom) and not node.level and node.module:
            if node.module.startswith("lowdim") and _exists(node.module):
                for alias in node.names:
                    names[alias.asname or alias.name] = node.module
    return names


def _through_packages(text: str) -> set[str]:
    """The modules behind the names ``text`` takes from a package (module docstring)."""
    found = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ImportFrom) and not node.level and node.module in PACKAGES:
            names = _package_names(node.module)
            for alias in node.names:
                module = names.get(alias.name)
                seen = {node.module}
                while module in PACKAGES and module not in seen:  # a package re-exporting one
                    seen.add(module)
                    module = _package_names(module).get(alias.name)
                if module is not None:
                    found.add(module)
    return found


def import_graph() -> dict[str, set[str]]:
    """lowdim's modules (packages' ``__init__`` left out) -> the modules each imports."""
    graph = {}
    for path in SOURCES:
        module = _module_name(path)
        if path.name == "__init__.py":
            continue
        text = path.read_text(encoding="utf-8")
        imported = _imports(text, module) | _through_packages(text)
        graph[module] = {m for m in imported if m not in PACKAGES and m != module}
    return graph


def circles(graph: Mapping[str, Iterable[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan's algorithm, without
    recursion), each sorted; every import circle lies inside one of them."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(graph.get(root, ())))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, edges = work[-1]
            for target in edges:
                if target not in index:
                    index[target] = low[target] = len(index)
                    stack.append(target)
                    on_stack.add(target)
                    work.append((target, iter(graph.get(target, ()))))
                    break
                if target in on_stack:
                    low[node] = min(low[node], index[target])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        component.append(member)
                        if member == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
    return sorted(found)


def _edges(component: list[str], graph: Mapping[str, Iterable[str]]) -> str:
    inside = set(component)
    return "; ".join(
        f"{m} -> {', '.join(sorted(set(graph[m]) & inside))}" for m in component if m in graph
    )


def test_the_graph_covers_lowdim():
    graph = import_graph()
    assert "lowdim.envs.batch_env" in graph and "lowdim.envs" not in graph
    assert "lowdim.envs.specs" in graph["lowdim.envs.batch_env"]
    assert all(m.startswith("lowdim.") for targets in graph.values() for m in targets)


def test_lowdim_has_no_import_circle():
    graph = import_graph()
    found = circles(graph)
    assert not found, "import circles: " + " | ".join(_edges(c, graph) for c in found)


@pytest.mark.parametrize(
    ("graph", "expected"),
    [
        ({"a": {"b"}, "b": {"a"}}, [["a", "b"]]),
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}, [["a", "b", "c"]]),
        ({"a": {"b"}, "b": {"a"}, "c": {"d"}, "d": {"c", "a"}}, [["a", "b"], ["c", "d"]]),
        ({"a": {"b", "c"}, "b": {"c"}, "c": set()}, []),  # a diamond is no circle
        ({"a": {"a"}}, []),  # a module importing itself is no circle of modules
    ],
)
def test_the_detector_finds_a_circle_in_a_small_graph(graph, expected):
    assert circles(graph) == expected


def test_a_name_taken_through_a_package_counts_as_its_module():
    found = _through_packages("def f():\n    from lowdim.envs import BatchEnv, env_spec\n")
    assert {"lowdim.envs.batch_env", "lowdim.envs.specs"} <= found


def test_no_source_comment_cites_an_issue_number():
    """The history lives in git and CHANGELOG.md: a reader of the code cannot follow "issue
    21". (A third-party tracker named with its project, "Gymnasium issue 526", is a citation.)"""
    import re

    pattern = re.compile(r"(?<!Gymnasium )\bissues? \d+", re.IGNORECASE)
    found = [
        f"{path.relative_to(ROOT)}:{number}"
        for path in SOURCES
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if pattern.search(line)
    ]
    assert not found, found

"""Modules a user names so that their registrations exist: ``lowdim --import mypkg ...``.

lowdim's registries (tasks in :mod:`lowdim.envs`, post-processors in :mod:`lowdim.postprocess`,
disturbances in :mod:`lowdim.disturbance_registry`) are filled by importing the module that
registers an entry. A user's own task, post-processor or disturbance therefore becomes available
to every command by naming the module that registers it: ``lowdim --import mypkg train --post
my-post ...``, ``lowdim --import mypkg reproduce ...`` (whose child processes and Ray workers
import it too, before they rebuild the grid: :data:`IMPORTS_ENV`), ``lowdim --import mypkg
report STORE``.

Only module names are accepted (``mypkg`` or ``mypkg.sub``), imported from ``sys.path`` as
``import mypkg`` would; lowdim never imports a module because a file or a store names it (a
store from elsewhere is untrusted: its ``config.json`` may say anything).
"""

from __future__ import annotations

import importlib
import os
import re
from collections.abc import Iterable

IMPORTS_ENV = "LOWDIM_IMPORTS"
"""Environment variable with the modules (comma-separated) a child process imports first."""
MAX_IMPORTS = 32
_MODULE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")

_imported: list[str] = []


class PluginError(ValueError):
    """A module that could not be imported, or a name that is not a module's."""


def import_modules(names: Iterable[str]) -> list[str]:
    """Import each of ``names`` (module names), in order; returns them. A bad name or a failed
    import is one :class:`PluginError` that says which and why, raised before the next."""
    names = [str(n).strip() for n in names if str(n).strip()]
    if len(names) > MAX_IMPORTS:
        raise PluginError(f"at most {MAX_IMPORTS} modules to import, got {len(names)}")
    for name in names:
        if len(name) > 200 or not _MODULE.fullmatch(name):
            raise PluginError(
                f"--import takes a module name such as mypkg or mypkg.plugins, got {name[:60]!r}"
            )
    for name in names:
        if name in _imported:
            continue
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as exc:
            raise PluginError(
                f"--import {name}: no such module ({exc}); is it installed in this Python "
                "environment, or on PYTHONPATH?"
            ) from exc
        except Exception as exc:  # the user's module: any error it raises is theirs to see
            raise PluginError(
                f"--import {name}: the module raised {type(exc).__name__} while importing: {exc}"
            ) from exc
        except SystemExit as exc:  # sys.exit() on import would end lowdim with its code
            raise PluginError(
                f"--import {name}: the module called sys.exit({exc.code!r}) while importing; "
                "a plugin registers things, it does not end the program"
            ) from None
        _imported.append(name)
    return names


def imported() -> list[str]:
    """The modules imported so far through :func:`import_modules`, in order."""
    return list(_imported)


def child_environment() -> dict[str, str]:
    """``{IMPORTS_ENV: ...}`` for a child process or Ray worker (empty when nothing was
    imported), so it registers what this process registered."""
    return {IMPORTS_ENV: ",".join(_imported)} if _imported else {}


def import_inherited() -> list[str]:
    """In a child process: import the modules the parent passed in :data:`IMPORTS_ENV`."""
    return import_modules(os.environ.get(IMPORTS_ENV, "").split(","))


REPLACED_BUILTINS: list[str] = []
"""The built-in entries a plugin replaced in this process, as ``"<kind> <name>"`` (``"task
HalfCheetah"``), in the order replaced: a run's config.json and a store's manifest.json carry
them, so a result never passes as the built-in's."""


def replaced_builtin(kind: str, name: str) -> None:
    """Record, and say once on stderr, that a plugin replaced lowdim's built-in ``kind``
    ``name`` (it asked: ``register_task(..., replace=True)``, ``register(..., replace=True)``)."""
    import sys

    entry = f"{kind} {name}"
    if entry in REPLACED_BUILTINS:
        return
    REPLACED_BUILTINS.append(entry)
    print(
        f"lowdim: note: a plugin replaces the built-in {kind} {name!r}; results under that name "
        "are the plugin's, and the run's config.json and the store's manifest say so",
        file=sys.stderr,
    )

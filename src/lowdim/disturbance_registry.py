"""The registry of the robustness study's disturbances: one entry per disturbance.

An entry (:class:`Disturbance`) holds everything lowdim knows about one disturbance: its
``name``, what its level means (``label``) and its ``unit`` (messages, tables, help), how it is
applied (``apply(level, push_rate, profile)`` -> :func:`lowdim.evaluate.evaluate_policy` keyword
arguments), its ``start_level`` for calibration (systems without a paper level), whether it
needs a MuJoCo torso body (``needs_torso``: pushes, which also use the push rate), and the
paper's Table 4 levels and (identity, lower-mesh) failure rates per task where it has them.

The rest of lowdim reads the registry instead of lists of its own: the calibration
(:mod:`lowdim.robustness`), a reproduce config's ``robustness.disturbances``, the store's row
check, the report's Table 4 and ``lowdim robustness --disturbance``. A module that calls
:func:`register_disturbance` and is loaded with ``lowdim --import MODULE`` adds one everywhere::

    from lowdim.disturbance_registry import Disturbance, register_disturbance

    register_disturbance(
        Disturbance(
            name="action2",
            label="half the action noise std",
            apply=lambda level, push_rate, profile: {"action_std": 2.0 * level},
            start_level=0.05,
        )
    )

This module imports only :mod:`lowdim.params` (the pushes' classes are read on use), so the
store and the config can read it cheaply.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

RESERVED_NAMES = ("none", "table2")
"""Values of results.csv's ``disturbance`` column that are not disturbances of the study
(undisturbed evaluations and the Table 2 noise); no entry may take them."""

PAPER_PUSH_RATE = 0.2
"""Table 4's push rate (probability of a push at each step; the paper levels of the entries
that ``needs_torso`` are at this rate)."""

_NAME = re.compile(r"[a-z][a-z0-9-]{0,31}")


@dataclass(frozen=True)
class Disturbance:
    """One disturbance of the robustness study (see the module docstring)."""

    name: str
    """Its name in configs, results.csv, the manifest and ``--disturbance``."""
    label: str
    """What its level measures, e.g. "action noise std" (tables, messages)."""
    apply: Callable[[float, float, Any], dict[str, Any]]
    """``apply(level, push_rate, profile)``: the :func:`lowdim.evaluate.evaluate_policy`
    keyword arguments at ``level`` (checked >= 0), the push rate and the resolved
    :class:`~lowdim.profile.Profile`. Its random draws are evaluate_policy's, in its order."""
    start_level: float
    """The calibration's starting scale where the paper has no level (its bracket's top is twice
    the paper's level, else twice this)."""
    unit: str = ""
    """The level's unit ("N" for pushes; "" for a std of normalised noise)."""
    needs_torso: bool = False
    """Whether it acts on a MuJoCo torso body (pushes); it then also uses the push rate."""
    paper_levels: Mapping[str, float] = field(default_factory=dict)
    """Table 4's level per task (``"Hopper"``), where the paper has one."""
    paper_failure_rates: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    """Table 4's (identity, lower-mesh) failure rates per task at :attr:`paper_levels`."""

    @property
    def meaning(self) -> str:
        """What the level is, with its unit: "push magnitude (N)"."""
        return f"{self.label} ({self.unit})" if self.unit else self.label


DISTURBANCE_REGISTRY: dict[str, Disturbance] = {}
"""Registry: disturbance name -> entry, in registration order (the report's order)."""


def _refuse(name: object, why: str) -> None:
    raise ValueError(f"disturbance {name!r}: {why}")


def register_disturbance(entry: Disturbance) -> Disturbance:
    """Add ``entry`` to the registry (see the module docstring); a ``ValueError`` for an entry
    that cannot work, before anything is registered."""
    if not isinstance(entry, Disturbance):
        raise TypeError(f"register_disturbance takes a Disturbance, got {type(entry).__name__}")
    name = entry.name
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        _refuse(name, "a name is 1-32 lower-case letters, digits or '-', starting with a letter")
    if name in RESERVED_NAMES:
        _refuse(name, f"the names {', '.join(RESERVED_NAMES)} are results.csv's, not disturbances")
    if name in DISTURBANCE_REGISTRY:
        _refuse(name, "already registered")
    for text, what in ((entry.label, "label"), (entry.unit, "unit")):
        if not isinstance(text, str) or "\n" in text or (what == "label" and not text.strip()):
            _refuse(name, f"its {what} must be one line of text")
    if not callable(entry.apply):
        _refuse(name, "apply must be a function (level, push_rate, profile) -> keyword arguments")
    if not _positive(entry.start_level):
        _refuse(name, f"start_level must be a finite number > 0, got {entry.start_level!r}")
    for task, level in dict(entry.paper_levels).items():
        if not isinstance(task, str) or not _positive(level):
            _refuse(name, f"paper level {task!r}: {level!r} is not a finite number > 0")
    for task, rates in dict(entry.paper_failure_rates).items():
        if task not in entry.paper_levels:
            _refuse(name, f"paper failure rates for {task!r}, which has no paper level")
        if not (
            isinstance(rates, tuple)
            and len(rates) == 2
            and all(_number(r) and 0.0 <= r <= 1.0 for r in rates)
        ):
            _refuse(name, f"paper failure rates {task!r}: {rates!r} is not two rates in [0, 1]")
    DISTURBANCE_REGISTRY[name] = entry
    return entry


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _positive(value: object) -> bool:
    return _number(value) and value > 0  # type: ignore[operator]


def disturbance_names() -> tuple[str, ...]:
    """Every registered disturbance, in registration order."""
    return tuple(DISTURBANCE_REGISTRY)


def get_disturbance(name: str) -> Disturbance:
    """The entry called ``name``; a ``KeyError`` naming the registered ones."""
    try:
        return DISTURBANCE_REGISTRY[name]
    except (KeyError, TypeError):
        raise KeyError(
            f"unknown disturbance {name!r}; choose from {', '.join(DISTURBANCE_REGISTRY)}"
        ) from None


class _Names(Sequence[str]):
    """Names read at each use, so a module-level constant includes a disturbance registered
    after that module's import (``before`` and ``after`` around the registry's names)."""

    def __init__(self, label: str, before: tuple[str, ...] = (), after: tuple[str, ...] = ()):
        self._label, self._before, self._after = label, before, after

    def _names(self) -> tuple[str, ...]:
        return (*self._before, *DISTURBANCE_REGISTRY, *self._after)

    def __getitem__(self, i):  # type: ignore[override]
        return self._names()[i]

    def __len__(self) -> int:
        return len(self._names())

    def __contains__(self, name: object) -> bool:
        return name in self._names()

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __repr__(self) -> str:
        return f"{self._label}{self._names()}"


REGISTERED_DISTURBANCES: Sequence[str] = _Names("REGISTERED_DISTURBANCES")
"""Every registered disturbance (a live view of :data:`DISTURBANCE_REGISTRY`'s names)."""

RESULT_DISTURBANCES: Sequence[str] = _Names("RESULT_DISTURBANCES", ("none",), ("table2",))
"""The values of results.csv's ``disturbance`` column: ``none``, every registered disturbance,
``table2`` (a live view)."""


class PaperTable(Mapping[tuple[str, str], Any]):
    """``(task, disturbance) -> value`` of every entry's paper table, read at each use."""

    def __init__(self, attribute: str) -> None:
        self._attribute = attribute

    def _table(self) -> dict[tuple[str, str], Any]:
        # by disturbance, then task: the order the tables were written in
        return {
            (task, name): value
            for name, entry in DISTURBANCE_REGISTRY.items()
            for task, value in dict(getattr(entry, self._attribute)).items()
        }

    def __getitem__(self, key: tuple[str, str]) -> Any:
        return self._table()[key]

    def __iter__(self) -> Iterator[tuple[str, str]]:
        return iter(self._table())

    def __len__(self) -> int:
        return len(self._table())

    def __repr__(self) -> str:
        return repr(self._table())


class ByDisturbance(Mapping[str, Any]):
    """``disturbance -> getattr(entry, attribute)`` of the registry, read at each use."""

    def __init__(self, attribute: str) -> None:
        self._attribute = attribute

    def __getitem__(self, name: str) -> Any:
        if name not in DISTURBANCE_REGISTRY:
            raise KeyError(name)
        return getattr(DISTURBANCE_REGISTRY[name], self._attribute)

    def __iter__(self) -> Iterator[str]:
        return iter(disturbance_names())

    def __len__(self) -> int:
        return len(DISTURBANCE_REGISTRY)

    def __repr__(self) -> str:
        return repr(dict(self))


def _push(level: float, push_rate: float, profile: Any) -> dict[str, Any]:
    from lowdim.envs.disturbances import PUSH_RATE, Push
    from lowdim.params import check

    push_rate = check(PUSH_RATE, push_rate)
    return {"push": Push(level, push_rate, hold=profile.push_hold)}


ACTION = register_disturbance(
    Disturbance(
        name="action",
        label="action noise std",
        apply=lambda level, push_rate, profile: {"action_std": level},
        start_level=0.1,
        paper_levels={"HalfCheetah": 0.05, "Hopper": 0.05, "Walker2d": 0.15},
        paper_failure_rates={
            "HalfCheetah": (0.24, 0.05),
            "Hopper": (0.19, 0.10),
            "Walker2d": (0.28, 0.03),
        },
    )
)
OBS = register_disturbance(
    Disturbance(
        name="obs",
        label="observation noise std",
        apply=lambda level, push_rate, profile: {"obs_std": level},
        start_level=0.02,
        paper_levels={"HalfCheetah": 0.005, "Hopper": 0.02, "Walker2d": 0.03},
        paper_failure_rates={
            "HalfCheetah": (0.20, 0.02),
            "Hopper": (0.20, 0.25),
            "Walker2d": (0.18, 0.10),
        },
    )
)
PUSH = register_disturbance(
    Disturbance(
        name="push",
        label="push magnitude",
        unit="N",
        apply=_push,
        start_level=2.0,
        needs_torso=True,
        paper_levels={"HalfCheetah": 3.0, "Hopper": 1.0, "Walker2d": 1.0},
        paper_failure_rates={
            "HalfCheetah": (0.21, 0.03),
            "Hopper": (0.17, 0.10),
            "Walker2d": (0.20, 0.00),
        },
    )
)


def paper_level(task: str, disturbance: str) -> float | None:
    """Table 4's level of ``disturbance`` for ``task`` (a task's name, ``"Hopper"``), or None."""
    entry = DISTURBANCE_REGISTRY.get(disturbance)
    level = None if entry is None else dict(entry.paper_levels).get(task)
    return None if level is None else float(level)


def paper_failure_rates(task: str, disturbance: str) -> tuple[float, float] | None:
    """Table 4's (identity, lower-mesh) failure rates of ``disturbance`` for ``task``, or None."""
    entry = DISTURBANCE_REGISTRY.get(disturbance)
    return None if entry is None else dict(entry.paper_failure_rates).get(task)


PAPER_DISTURBANCES: tuple[str, ...] = disturbance_names()
"""The paper's three (Table 4), the built-ins: the default of a config's
``robustness.disturbances``."""

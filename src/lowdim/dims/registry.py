"""The dimension estimators lowdim knows, one entry each: what every part of lowdim reads.

An :class:`Estimator` is a name (the ``results.csv`` metric and the ``lowdim dim --json`` key),
a function of one trajectory's states, the label the report prints, the known dimension the
validation suite checks it against, and the post-processor that trains with it (if any).
``lowdim dim``, the evaluation rows of ``lowdim evaluate`` and ``lowdim reproduce``, the
report's tables and per-policy analysis and ``lowdim bench estimators`` all iterate over
:func:`estimators`, so one :func:`register_estimator` call (in a ``lowdim --import`` plugin, for
instance) adds an estimator everywhere::

    from lowdim.dims.registry import Estimator, register_estimator

    register_estimator(Estimator("spread", lambda states, options: float(states.std()),
                                 label="Spread", target="box", post="spread"))

Estimators that come from one computation share it: the lower and upper mesh dimensions are
one :func:`~lowdim.dims.mesh_dimension` call, the correlation and MLE dimensions one
:func:`~lowdim.dims.set_dimensions` call; :func:`measure` calls each shared ``compute`` once per
trajectory and ``pick`` takes the estimator's value from its result.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

Options = Mapping[str, Any]
"""What an estimator may use besides the states: ``d0`` (the mesh's first box size) and
``variation_norm`` (``"euclidean"`` or ``"authors"``), from the profile."""

TARGETS = {
    "box": "box-counting dimension of the set",
    "correlation": "correlation dimension of the natural measure",
    "graph": "dimension of the graph of the time series",
}
"""The known dimensions the validation suite compares an estimator with (``target``)."""

_NAME = re.compile(r"^[a-z][a-z0-9_-]{0,39}$")


@dataclass(frozen=True)
class Estimator:
    """One estimator's entry (module docstring).

    ``compute(states, options)`` returns a number or an object; ``pick`` (an attribute name)
    reads the estimator's value from that object (``None``: the number itself). Entries whose
    ``compute`` is the same function share its call. ``post``: the name of the post-processor
    that trains with it (registered with it when it is not one already), ``None`` for none.
    ``group``: the report table that lists it (``mesh``, ``variation``, ``set``; a plugin's
    goes with ``set``)."""

    name: str
    compute: Callable[[np.ndarray, Options], Any]
    label: str = ""
    target: str = "correlation"
    description: str = ""
    pick: str | None = None
    post: str | None = None
    group: str = "set"

    def value(self, computed: Any) -> float:
        """The estimator's number from its ``compute`` result (NaN when it is not finite)."""
        raw = getattr(computed, self.pick) if self.pick else computed
        value = float(raw)
        return value if math.isfinite(value) else math.nan


def _mesh(states: np.ndarray, options: Options) -> Any:
    from lowdim.dims.meshdim import mesh_dimension

    return mesh_dimension(states, d0=float(options.get("d0", 1e-2)))


def _set(states: np.ndarray, options: Options) -> Any:
    from lowdim.dims.scaling import set_dimensions

    return set_dimensions(states)


def _madogram(states: np.ndarray, options: Options) -> float:
    from lowdim.dims.variation import madogram

    return madogram(states, norm=options.get("variation_norm", "euclidean"))


def _variogram(states: np.ndarray, options: Options) -> float:
    from lowdim.dims.variation import variogram

    return variogram(states, norm=options.get("variation_norm", "euclidean"))


_ESTIMATORS: dict[str, Estimator] = {}
_LISTENERS: list[Callable[[Estimator], None]] = []


def on_register(listener: Callable[[Estimator], None]) -> None:
    """Call ``listener(estimator)`` for every estimator registered so far and from now on
    (how :mod:`lowdim.postprocess` makes an estimator's post without this package importing
    any RL code)."""
    _LISTENERS.append(listener)
    for estimator in list(_ESTIMATORS.values()):
        listener(estimator)


def register_estimator(estimator: Estimator) -> None:
    """Add ``estimator`` (or replace a plugin's entry of the same name; a built-in cannot be
    replaced). ``ValueError`` for a name that is not a short lower-case word (it becomes a
    column and a folder-safe metric), an unknown ``target`` or ``group``, or a built-in's name."""
    if not isinstance(estimator, Estimator):
        kind = type(estimator).__name__
        raise TypeError(f"expected a lowdim.dims.registry.Estimator, got {kind}")
    if not isinstance(estimator.name, str) or not _NAME.match(estimator.name):
        raise ValueError(
            f"estimator name {estimator.name!r}: use 1-40 lower-case letters, digits, '-' or '_', "
            "starting with a letter"
        )
    if estimator.target not in TARGETS:
        raise ValueError(
            f"estimator {estimator.name!r}: target must be one of {', '.join(TARGETS)}, "
            f"got {estimator.target!r}"
        )
    if estimator.group not in ("mesh", "variation", "set"):
        raise ValueError(
            f"estimator {estimator.name!r}: group must be mesh, variation or set, "
            f"got {estimator.group!r}"
        )
    if estimator.name in BUILTIN_NAMES and estimator.name in _ESTIMATORS:
        raise ValueError(f"{estimator.name!r} is a built-in estimator and cannot be replaced")
    if not callable(estimator.compute):
        raise TypeError(f"estimator {estimator.name!r}: compute must be callable")
    _ESTIMATORS[estimator.name] = estimator
    for listener in _LISTENERS:
        listener(estimator)


def estimators() -> dict[str, Estimator]:
    """Every registered estimator, name -> entry, built-ins first in the report's order."""
    return dict(_ESTIMATORS)


def estimator_names() -> tuple[str, ...]:
    return tuple(_ESTIMATORS)


def get_estimator(name: str) -> Estimator:
    """The entry called ``name``, or a ``ValueError`` listing the registered ones."""
    if name not in _ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose one of: {', '.join(_ESTIMATORS)}")
    return _ESTIMATORS[name]


def measure(
    states: np.ndarray, options: Options | None = None, names: tuple[str, ...] | None = None
) -> tuple[dict[str, float], dict[Callable, Any]]:
    """Every estimator's value on one trajectory (``names``: only those), name -> float (NaN
    for one that raised ``ValueError`` or is not finite), and the shared results by
    ``compute`` (the mesh fit, the set dimensions' scales) for callers that report more."""
    options = options or {}
    chosen = [_ESTIMATORS[n] for n in (names or tuple(_ESTIMATORS))]
    shared: dict[Callable, Any] = {}
    values: dict[str, float] = {}
    for estimator in chosen:
        if estimator.compute not in shared:
            try:
                shared[estimator.compute] = estimator.compute(states, options)
            except ValueError:
                shared[estimator.compute] = None
        computed = shared[estimator.compute]
        values[estimator.name] = math.nan if computed is None else estimator.value(computed)
    return values, shared


BUILTINS = (
    Estimator("lower", _mesh, "Lower mesh dim.", "box",
              "lower box-mesh dimension (Algorithm 2)", "lower", "lower-mesh", "mesh"),
    Estimator("upper", _mesh, "Upper mesh dim.", "box",
              "upper box-mesh dimension (Algorithm 2)", "upper", "upper-mesh", "mesh"),
    Estimator("madogram", _madogram, "Madogram", "graph",
              "variation estimator, order 1 (Appendix)", None, "madogram", "variation"),
    Estimator("variogram", _variogram, "Variogram", "graph",
              "variation estimator, order 2 (Appendix)", None, "variogram", "variation"),
    Estimator("correlation", _set, "Correlation dim.", "correlation",
              "Grassberger-Procaccia correlation dimension above the revisit scale",
              "correlation", "correlation", "set"),
    Estimator("mle", _set, "MLE dim.", "correlation",
              "maximum-likelihood dimension above the revisit scale", "mle", "mle", "set"),
)  # fmt: skip
"""The built-in estimators, in the order results.csv and the report list them."""
BUILTIN_NAMES = frozenset(e.name for e in BUILTINS)
for _estimator in BUILTINS:
    register_estimator(_estimator)

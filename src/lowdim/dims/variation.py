"""Variation estimators of fractional dimension: madogram and variogram (paper Appendix A.1).

For a rough signal whose increments scale like ``|X(t + l) - X(t)| ~ l**H`` (H, the Hurst
exponent, in (0, 1]) the graph has dimension ``2 - H``. The *power variation of order p* at
lag ``l`` measures the mean p-th power of the increments,

    P_p(X, l) = 1 / (2 (n - l)) * sum_{i=l}^{n-1} |X_i - X_{i-l}|**p,

and comparing lags 1 and 2 reads off the exponent (Gneiting et al. 2012, Eq. 18):

    Dv_p(X) = 2 - (log P_p(X, 2) - log P_p(X, 1)) / (p log 2).

Order 1 is the *madogram*, order 2 the *variogram*. They need only two passes over the data,
are robust to short series, and estimate the dimension of the graph of the series (between 1
for a smooth curve and 2 for a space-filling one), not of the set of states.

For vector states ``|.|`` is the Euclidean norm of the difference (``norm="euclidean"``, the
default). Two details differ from the paper and the authors' code:

- Normaliser: the paper prints ``1 / (2n - l)``; this module follows DESIGN.md and uses
  ``1 / (2(n - l))``, the mean over the ``n - l`` increments halved. Because lags 1 and 2 are
  compared, the normaliser shifts the estimate by about ``1 / (p n log 2)`` (1e-4 at n = 10,000).
- ``norm="authors"`` reproduces the authors' released code, from which the paper's variogram
  columns come: the L1 norm of each difference, never raised to the power p, with their
  normaliser ``1 / (2n - l)``. Its order-1 value matches the paper's madogram on 1-D data; its
  order-2 "variogram" estimates ``2 - H/2`` instead of ``2 - H``.

Edge cases, without warnings: a series that stands still (every increment zero) is a smooth
curve and gets 1.0; a series whose lag-2 increments all vanish while lag-1 ones do not (a
period-2 oscillation) gets ``inf``.

Extreme magnitudes. The estimate depends only on the ratio of the two power variations, so it
does not change when the states are scaled. The direct sums overflow for finite states near
the float64 limit (``1e300 - (-1e300)`` is ``inf``, and squares overflow far earlier) and
underflow for tiny ones (``(1e-200)**2`` is 0, which would read as standing still). So when
either sum is not a normal positive float, both are recomputed in logarithms
(:func:`_log_power_variation`): each state is halved before differencing (no overflow), each
increment's norm is taken after dividing by its largest component (no overflow or underflow
in the squares), and the sum of ``|d|**p`` is a log-sum-exp. Ordinary data never takes that
path, so its results are unchanged bit for bit.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np

from lowdim.dims.boxmesh import as_trajectory

__all__ = ["madogram", "power_variation", "variation_dimension", "variogram"]

Norm = Literal["euclidean", "authors"]
_NORMS = ("euclidean", "authors")


def _check(order: float, norm: str) -> float:
    order = float(order)
    if not (math.isfinite(order) and order > 0):
        raise ValueError(f"order must be a positive finite number, got {order!r}")
    if norm not in _NORMS:
        raise ValueError(f"norm must be one of {_NORMS}, got {norm!r}")
    return order


def _power_variation(states: np.ndarray, lag: int, order: float, norm: str) -> float:
    n_states = states.shape[0]
    diffs = states[lag:] - states[:-lag]
    if norm == "authors":
        return float(np.abs(diffs).sum() / (2 * n_states - lag))
    squared = np.einsum("ij,ij->i", diffs, diffs)  # squared Euclidean norm per increment
    powered = squared if order == 2.0 else squared ** (order / 2.0)
    return float(powered.sum() / (2 * (n_states - lag)))


def _log_power_variation(states: np.ndarray, lag: int, order: float, norm: str) -> float:
    """``log`` of the power variation, divided by ``order``, for any finite states.

    No overflow or underflow (``-inf`` when every increment is zero). Dividing by the order
    keeps ``p * log|d|`` finite for huge orders; the estimator only needs differences of
    these values."""
    n_states = states.shape[0]
    # Halved first where a difference could overflow (two finite halves differ by a finite
    # amount); small states are left whole, so their differences stay exact.
    halve = float(np.abs(states).max()) > _HALVE_ABOVE
    half = states * 0.5 if halve else states
    diffs = half[lag:] - half[:-lag]
    largest = np.abs(diffs).max(axis=1)  # per increment
    moving = largest > 0
    if not moving.any():
        return -math.inf
    diffs, largest = diffs[moving], largest[moving]
    scaled = diffs / largest[:, None]  # components in [-1, 1], the largest is +-1
    if norm == "authors":
        # log(sum |d|) / p with sum |d| = sum_i largest_i * sum_j |scaled_ij| (L1, unpowered).
        log_terms = np.log(largest) + np.log(np.abs(scaled).sum(axis=1))
        log_terms += math.log(2.0) if halve else 0.0
        return (_log_sum_exp(log_terms) - math.log(2 * n_states - lag)) / order
    log_norms = np.log(largest) + 0.5 * np.log(np.einsum("ij,ij->i", scaled, scaled))
    if halve:
        log_norms += math.log(2.0)  # undo the halving
    # log(sum |d|**p) / p = max + log(sum exp(p (log|d| - max))) / p
    top = float(log_norms.max())
    with np.errstate(under="ignore"):
        tail = float(np.exp(order * (log_norms - top)).sum())
    return top + (math.log(tail) - math.log(2 * (n_states - lag))) / order


def _log_sum_exp(values: np.ndarray) -> float:
    top = float(values.max())
    with np.errstate(under="ignore"):
        return top + math.log(float(np.exp(values - top).sum()))


def _is_normal(value: float) -> bool:
    return math.isfinite(value) and value >= _TINY


_TINY = float(np.finfo(np.float64).tiny)
_HALVE_ABOVE = float(np.finfo(np.float64).max) / 4


def power_variation(x: Any, lag: int, order: float = 1.0, *, norm: Norm = "euclidean") -> float:
    """Power variation of order ``order`` of trajectory ``x`` at ``lag`` (Appendix A.1).

    ``sum_{i=lag}^{n-1} |x_i - x_{i-lag}|**order / (2 (n - lag))`` with the Euclidean norm of
    each difference; ``norm="authors"`` gives the authors' variant (module docstring).
    """
    order = _check(order, norm)
    lag = int(lag)
    if lag < 1:
        raise ValueError(f"lag must be a positive integer, got {lag}")
    states = as_trajectory(x, min_states=lag + 1)
    return _power_variation(states, lag, order, norm)


def variation_dimension(x: Any, order: float = 1.0, *, norm: Norm = "euclidean") -> float:
    """Variation estimator ``Dv_p`` of order ``p = order`` (Appendix A.1, Eq. for Dv_p).

    ``x`` is ``(n_states, n_dims)`` (1-D: one dimension) with at least 3 finite states.
    ``norm="euclidean"`` (default) is the paper's equation on the Euclidean norm of vector
    differences, normalised by ``2(n - l)`` as in DESIGN.md; ``norm="authors"`` reproduces the
    authors' code (L1 norm, not raised to the power p, normaliser ``2n - l``), whose order-2
    value estimates ``2 - H/2`` where the equation gives ``2 - H``.
    """
    order = _check(order, norm)
    states = as_trajectory(x, min_states=3)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        lag1 = _power_variation(states, 1, order, norm)
        lag2 = _power_variation(states, 2, order, norm)
    if not (_is_normal(lag1) and _is_normal(lag2)) and (lag1 != 0.0 or _moves(states)):
        # Overflow or underflow in the sums (module docstring): the same estimate in logs.
        log1 = _log_power_variation(states, 1, order, norm)
        log2 = _log_power_variation(states, 2, order, norm)
        if log1 == -math.inf:
            return 1.0
        if log2 == -math.inf:
            return math.inf
        return 2.0 - (log2 - log1) / math.log(2.0)
    if lag1 == 0.0:
        return 1.0  # stands still: a constant series is a smooth curve
    if lag2 == 0.0:
        return math.inf  # period 2: lag-2 increments vanish, as rough as it gets
    return 2.0 - (math.log(lag2) - math.log(lag1)) / (order * math.log(2.0))


def _moves(states: np.ndarray) -> bool:
    """Does any state differ from the one before it?"""
    return bool((states[1:] != states[:-1]).any())


def madogram(x: Any, *, norm: Norm = "euclidean") -> float:
    """The madogram: :func:`variation_dimension` of order 1."""
    return variation_dimension(x, 1.0, norm=norm)


def variogram(x: Any, *, norm: Norm = "euclidean") -> float:
    """The variogram: :func:`variation_dimension` of order 2."""
    return variation_dimension(x, 2.0, norm=norm)

"""Correlation dimension: Grassberger & Procaccia (1983), with a Theiler (1986) window.

The *correlation sum* ``C(r)`` is the fraction of pairs of states closer than ``r``. On a set
of dimension ``D``, ``C(r) ~ r**D`` over the scales the sample resolves, so ``D`` is the slope
of ``log C`` over ``log r`` (Grassberger & Procaccia 1983, Physica D 9:189). It weights the
set by how often the trajectory visits each part of it, and equals the box-counting dimension
on a smooth manifold. Consecutive states are close because they are consecutive, not because
the set is small, so pairs at most ``w`` steps apart are left out (the Theiler window; Theiler
1986, Phys Rev A 34:2427). Which radii to fit is decided by :mod:`lowdim.dims.scaling`: above
the scale at which the trajectory revisits itself (a gait's copies from other turns), inside
the flattest window of the count read at its corners.

:func:`pair_counts` counts the pairs within given radii exactly (a k-d tree's dual traversal,
the ``n * w`` pairs inside the window measured directly and subtracted), for checks and for
readers who want the raw curve.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from lowdim.dims.boxmesh import as_trajectory
from lowdim.dims.scaling import Theiler, _check_theiler, _exponent, set_dimensions, theiler_window

__all__ = ["correlation_dimension", "pair_counts", "theiler_window"]


def pair_counts(x: Any, radii: Any, *, theiler: int = 0) -> np.ndarray:
    """Number of pairs of states ``i < j`` with ``j - i > theiler`` whose Euclidean distance
    is at most ``r``, for each ``r`` in ``radii`` (int64, the shape of ``radii``).

    Exact: the states are only scaled by a power of two (with the radii) so that squared
    distances do not overflow, and a pair counts when its squared distance, summed in float64,
    is at most ``r**2`` (a pair within rounding of a radius may fall on either side).
    """
    states = as_trajectory(x)
    w = _check_theiler(theiler, states.shape[0])
    radii = np.asarray(radii, dtype=np.float64)
    if radii.ndim != 1 or not (np.isfinite(radii).all() and (radii >= 0).all()):
        raise ValueError("radii must be a 1-D array of finite numbers >= 0")
    shift = -_exponent(states)
    coords = np.ldexp(states, shift)
    scaled = np.ldexp(radii, shift)
    n = coords.shape[0]
    counts = (cKDTree(coords).count_neighbors(cKDTree(coords), scaled).astype(np.int64) - n) // 2
    squared = scaled**2  # the tree compares squared distances with squared radii
    for lag in range(1, w + 1):
        near = np.sort(np.sum((coords[lag:] - coords[:-lag]) ** 2, axis=1))
        counts -= np.searchsorted(near, squared, side="right")
    return np.maximum(counts, 0)  # a rounding tie at a radius cannot make a count negative


def correlation_dimension(
    x: Any,
    *,
    theiler: Theiler = "auto",
    min_neighbors: float = 2.0,
    max_neighbors: float = 400.0,
    max_fraction: float = 0.2,
    window: float = 4.0,
) -> float:
    """Correlation dimension of trajectory ``x`` (Grassberger-Procaccia, Theiler window): the
    least-squares slope of the log pair count over the log radius in the scaling window of
    :func:`lowdim.dims.scaling.set_dimensions` (its docstring gives the parameters).

    Pairs closer than the trajectory's revisit scale (a state and its copies from other turns
    of a gait, or states within 1e-9 of each other) are not counted, so a closed curve reads
    1 however exactly its samples repeat, and a trajectory that stands still reads 0.

    ``x`` as for :func:`lowdim.dims.mesh_dimension` (2 or more finite states). The result is
    finite and in ``[0, n_dims]``.
    """
    return set_dimensions(
        x,
        theiler=theiler,
        min_neighbors=min_neighbors,
        max_neighbors=max_neighbors,
        max_fraction=max_fraction,
        window=window,
    ).correlation

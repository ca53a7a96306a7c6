"""Maximum-likelihood dimension: the exponent of the power law that best explains the
distances between a trajectory's states and their neighbours.

Around a state on a set of dimension ``m``, the other states form, to first order, a Poisson
process whose count within distance ``t`` grows like ``t**m``; the distances ``T_j`` of the
neighbours within ``R`` then have the density ``m t**(m-1) / R**m``, and the likelihood of
``m`` is largest at ``1 / m_R(x) = mean_j log(R / T_j)`` (Levina & Bickel 2005, "Maximum
likelihood estimation of intrinsic dimension", NIPS 17, their fixed-radius form). Each term
is an exponential variable of mean ``1 / m``, so, as MacKay & Ghahramani (2005) advise, the
inverses are pooled over the states before inverting; pooled over all pairs within ``R`` this
is Takens' (1985) estimator of the correlation dimension.

A sampled trajectory follows the power law only above the scale its samples resolve, so the
distances are taken inside the scaling window ``[a, b]`` of :mod:`lowdim.dims.scaling` (above
a gait's copies of each state from its other turns) and the density is the power law
truncated to it, ``m t**(m-1) / (b**m - a**m)`` (Ellner 1988, Phys Lett A 133:128). Its
likelihood is largest at the root of ``mean log(T / a) = L / (1 - exp(-m L)) - 1 / m``,
``L = log(b / a)``, found by bisection. Neighbours closer than ``w`` steps in time are left
out (the Theiler window), as in :func:`lowdim.dims.correlation_dimension`.
"""

from __future__ import annotations

from typing import Any

from lowdim.dims.scaling import Theiler, set_dimensions

__all__ = ["mle_dimension"]


def mle_dimension(
    x: Any,
    *,
    theiler: Theiler = "auto",
    min_neighbors: float = 2.0,
    max_neighbors: float = 400.0,
    max_fraction: float = 0.2,
    window: float = 4.0,
) -> float:
    """Maximum-likelihood dimension of trajectory ``x`` over the scaling window of
    :func:`lowdim.dims.scaling.set_dimensions` (its docstring gives the parameters): the
    power-law exponent that makes the neighbour distances inside the window most likely.

    ``x`` as for :func:`lowdim.dims.mesh_dimension` (2 or more finite states). The result is
    finite and in ``[0, n_dims]``: a trajectory that stands still reads 0, a closed curve 1
    however exactly its samples repeat.
    """
    return set_dimensions(
        x,
        theiler=theiler,
        min_neighbors=min_neighbors,
        max_neighbors=max_neighbors,
        max_fraction=max_fraction,
        window=window,
    ).mle

"""The scales at which a trajectory's samples resolve its set, shared by the correlation and
maximum-likelihood dimensions.

A set-dimension estimator reads how the number of neighbours within ``r`` of a state grows
with ``r``: as ``r**D`` on a ``D``-dimensional set. A trajectory is a finite sample of its set,
so the growth follows the set only over a range of ``r``, and a gait shows why choosing that
range is the whole problem. A limit cycle sampled at a fixed step and visited again and again
puts a state's copies from other turns at (nearly) zero distance: between the distance of those
copies and the step along the curve, no new neighbour comes in and the count is flat. A fit
there reads 0 for a closed curve, which is 1-dimensional at every scale its samples resolve.

:func:`set_dimensions` therefore reads the pair distances in three steps:

1. **Copies.** Pairs closer than :data:`RESOLUTION` (1e-9 in the units of ``x``, the mesh's
   ``d_min``) are the same state: motion below it is no motion, and a trajectory whose pairs
   are all copies (a policy that stands still) is 0-dimensional.
2. **Revisits.** A *plateau* is an octave of ``r`` over which the pair count grows by less than
   :data:`PLATEAU_GROWTH` (a set of dimension ``D`` grows by ``2**D`` an octave) while states
   already have copies at least :data:`MIN_COPIES` apart. The top of the highest plateau is the
   *revisit scale*: pairs closer than it are a state and its copies from other turns, and do
   not count as neighbours. The most common lag between copies is reported as the period.
3. **Scaling window.** Above the revisit scale, the radii where states have between
   ``min_neighbors`` and ``max_neighbors`` neighbours (and at most ``max_fraction`` of the
   others), and among the windows of those radii spanning a factor ``window`` the one whose
   local slopes vary least. The count is read at its *corners* (the largest pair distance at
   most ``r``), so a curve sampled at few points per turn, whose count is a staircase, has a
   slope near 1 instead of 0 on a tread.

The correlation dimension is the least-squares slope of the log count over the window
(:func:`lowdim.dims.correlation_dimension`); the maximum-likelihood dimension is the exponent
of the power law that best explains the pair distances inside it
(:func:`lowdim.dims.mle_dimension`).

Work and memory are bounded at any length: up to :data:`MAX_POOL` states (a fixed random
subsample past it) are the neighbours, of which up to :data:`MAX_REFERENCES` are the
reference states whose neighbours are counted (the standard subsample of correlation sums);
pairs come from k-d trees, never an ``n x n`` matrix. The subsamples come from a fixed seed, so
the estimate of an array is the same every time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from scipy import fft
from scipy.spatial import cKDTree

from lowdim.dims.boxmesh import as_trajectory

__all__ = [
    "MAX_POOL",
    "MAX_REFERENCES",
    "RESOLUTION",
    "SetDimensions",
    "set_dimensions",
    "theiler_window",
]

Theiler = int | Literal["auto"]

RESOLUTION = 1e-9
"""Distances at most this (in the units of ``x``) are copies: the mesh's ``d_min``."""
MAX_POOL = 10_000
"""States whose neighbours are counted at most; past it, a fixed random subsample of them."""
MAX_REFERENCES = 500
"""Reference states at most (a fixed random subsample of the pool past it)."""
PLATEAU_GROWTH = 2.0**0.15
"""A plateau: the pair count grows by less than this factor over an octave of ``r``."""
MIN_COPIES = 0.5
"""Revisits need at least this many copies per reference state on average below the plateau."""
MIN_SPAN = 2.0
"""The fit region spans at least this factor in ``r`` (past the neighbour limit if need be)."""
MIN_RESOLVED_SPAN = 1.5
"""Less than this factor of resolved scales above the revisit scale: no scaling region (0)."""
EDGE_REACH = 2.0**0.25
"""The likelihood's window ends move to the widest gap within this ratio of them..."""
MIN_GAP = 1.05
"""...when it is at least this ratio (a count that steps: a lattice-like sample)."""
RADII_PER_OCTAVE = 8
_SEED = 31  # the subsamples of states: fixed, so an estimate never depends on a global state
_TOP_SUBSET = 128  # reference states whose counts place the top of the radii
_THEILER_CORRELATION = 1 / math.e
_THEILER_MAX_FRACTION = 10  # the automatic window is at most n // 10
_MAX_TOP_PASSES = 3


@dataclass(frozen=True)
class SetDimensions:
    """The correlation and maximum-likelihood dimensions of a trajectory and the scales they
    were read at (distances in the units of ``x``).

    ``revisits`` is true when the trajectory comes back to its own states: within
    ``revisit_scale`` of an earlier state, most often ``revisit_lag`` steps later (a period
    for a gait), for ``revisit_share`` of the reference states. Such a trajectory's mesh
    dimension, whose boxes go down to 1e-9, falls below the revisit scale and reads near 0;
    the two estimates here are read above it. ``scale_low``, ``scale_high``: the scaling window
    (0.0 when there is none: the trajectory stands still or is too short). ``capped``: an
    estimate reached the number of coordinates and was held there.
    """

    correlation: float
    mle: float
    scale_low: float
    scale_high: float
    revisits: bool
    revisit_scale: float
    revisit_lag: int | None
    revisit_share: float
    theiler: int
    references: int
    pool: int
    capped: bool

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def theiler_window(x: Any) -> int:
    """The automatic Theiler window of trajectory ``x``: the lags over which the states stay
    correlated.

    ``w`` is the last lag before the autocorrelation ``a(l) = mean <y_t, y_{t+l}> / mean
    |y_t|**2`` of the centred states ``y`` first drops below ``1/e``; at most ``n // 10``,
    and 0 for uncorrelated (or constant) states. ``a`` sums over the columns as given (no
    per-column scaling), so ``1 - a(l)`` is the mean squared distance of states ``l`` steps
    apart relative to that of two random states: the window leaves out pairs that are close
    only because little time separates them (Theiler 1986, Phys Rev A 34:2427). A circle
    sampled ``P`` times per turn gets ``w = floor(0.196 P)`` (``a(l) = cos(2 pi l / P)``): 1
    at 10 samples per turn, as in rollouts, 9 at 50.
    """
    states = as_trajectory(x)
    return _auto_theiler(states, _exponent(states))


def set_dimensions(
    x: Any,
    *,
    theiler: Theiler = "auto",
    min_neighbors: float = 2.0,
    max_neighbors: float = 400.0,
    max_fraction: float = 0.2,
    window: float = 4.0,
) -> SetDimensions:
    """Correlation and maximum-likelihood dimensions of trajectory ``x``, read above the scale
    at which it revisits itself (module docstring).

    ``theiler``: pairs at most this many steps apart are left out; ``"auto"`` (default) takes
    :func:`theiler_window`. The scaling window lies where the reference states have at least
    ``min_neighbors`` neighbours beyond their copies on average (default 2), at most
    ``max_neighbors`` (default 400) and at most ``max_fraction`` of the others (default 0.2:
    beyond it a closed curve's curvature bends the count), and spans a factor ``window``
    (default 4) in ``r``.

    ``x`` as for :func:`lowdim.dims.mesh_dimension` (2 or more finite states). Both estimates
    are finite and in ``[0, n_dims]`` (``capped`` says when one was held at ``n_dims``). A
    trajectory that stands still to within :data:`RESOLUTION`, or any without two resolved
    scales to fit, gets 0.0.
    """
    states = as_trajectory(x)
    _check_fit(min_neighbors, max_neighbors, max_fraction, window)
    n, n_dims = states.shape
    e = _exponent(states)
    w = _auto_theiler(states, e) if _is_auto(theiler) else _check_theiler(theiler, n)
    extent = float(np.linalg.norm(np.ptp(np.ldexp(states, -e), axis=0)))  # in units of 2**e
    if not extent > np.ldexp(RESOLUTION, -e):
        return _nothing_resolved(w, n, revisits=n > 1)
    pairs = _NeighbourPairs(states, e, w)
    reach = max_fraction * max(pairs.pool - 1 - 2 * w, 1)  # curvature: a share of the states
    top_count = min(max_neighbors, reach)
    for _ in range(_MAX_TOP_PASSES):  # more passes when copies took the first top's count
        distances, unsorted, lags = pairs.within(pairs.top_radius(top_count))
        counts = _Counts(distances, pairs.references, pairs.resolution)
        rev = counts.revisit_scale()
        copies = counts.at(rev) / pairs.references
        multiplicity = 1.0 + copies  # a state and its copies: one place on the set
        wanted = min(multiplicity * max_neighbors, reach)
        enough = counts.total / pairs.references >= copies + 0.8 * wanted
        if (enough and counts.spans(rev, min_neighbors * multiplicity, MIN_SPAN)) or (
            counts.total >= pairs.reach
        ):
            break
        top_count = max(copies + wanted, 2 * top_count)
    share, lag = _revisit_lag(unsorted, lags, rev, pairs.references)
    low, high, corr, mle = counts.fit(
        rev, min_neighbors * multiplicity, wanted, window, float(n_dims)
    )
    unit = pairs.unit
    return SetDimensions(
        correlation=min(corr, float(n_dims)),
        mle=min(mle, float(n_dims)),
        scale_low=low * unit,
        scale_high=high * unit,
        revisits=share >= MIN_COPIES,
        revisit_scale=rev * unit if share >= MIN_COPIES else 0.0,
        revisit_lag=lag if share >= MIN_COPIES else None,
        revisit_share=min(share, 1.0),
        theiler=w,
        references=pairs.references,
        pool=pairs.pool,
        capped=corr >= n_dims or mle >= n_dims,
    )


def _nothing_resolved(w: int, n: int, *, revisits: bool) -> SetDimensions:
    return SetDimensions(0.0, 0.0, 0.0, 0.0, revisits, 0.0, 1 if revisits else None,
                         1.0 if revisits else 0.0, w, 0, n, False)  # fmt: skip


# --- the states and their neighbour pairs ----------------------------------------------------


class _NeighbourPairs:
    """The pool of neighbour states and the reference states among them, in coordinates
    centred, scaled by a power of two to a spread of about 1 (``unit`` converts back) and
    rotated onto the pool's principal axes (the k-d tree splits along the directions the data
    spans); distances change by the common factor ``unit`` and rounding."""

    def __init__(self, states: np.ndarray, e: int, w: int) -> None:
        n = states.shape[0]
        rng = np.random.default_rng(_SEED)
        pool = np.sort(rng.choice(n, MAX_POOL, replace=False)) if n > MAX_POOL else np.arange(n)
        y = np.ldexp(states[pool], -e)
        y -= np.ldexp(states, -e).mean(axis=0) if pool.size < n else y.mean(axis=0)
        e2 = _exponent(y)
        y = np.ldexp(y, -e2) + 0.0  # + 0.0: no -0.0, so equal states are equal rows
        if y.any() and y.shape[1] <= y.shape[0]:
            y = y @ np.linalg.eigh(y.T @ y)[1] + 0.0  # orthonormal: distances kept
        elif y.any():  # more coordinates than states: onto the states' span (no d x d matrix)
            u, singular, _ = np.linalg.svd(y, full_matrices=False)
            y = u * singular + 0.0  # y = U S V^T, and y V = U S keeps every distance
        self.unit = 2.0 ** (e + e2)
        self.resolution = RESOLUTION / self.unit
        self.w = w
        self.times = pool
        self.pool = pool.size
        refs = np.arange(self.pool)
        if self.pool > MAX_REFERENCES:
            refs = np.sort(rng.choice(self.pool, MAX_REFERENCES, replace=False))
        self.ref_index = refs
        self.references = refs.size
        self.coords = y
        self.tree = cKDTree(y)
        self.ref_tree = cKDTree(y[refs]) if refs.size < self.pool else self.tree
        self.diameter = float(np.linalg.norm(np.ptp(y, axis=0)))
        # pairs a reference can have at all: the pool less itself and its window
        self.reach = self.references * max(self.pool - 1 - 2 * w, 1)

    def top_radius(self, per_reference: float) -> float:
        """A radius at which a subset of the references has, on average, at least
        ``per_reference`` neighbours beyond the resolution and the window: from their nearest
        neighbours (each list holds the copies, the window and ``per_reference`` more)."""
        picked = self.ref_index[:: max(1, self.references // _TOP_SUBSET)]
        ask = math.ceil(per_reference) + 2 * self.w + 1
        for _ in range(4):
            k = min(self.pool, ask)
            dist, index = self.tree.query(self.coords[picked], k=k)
            dist, index = dist.reshape(picked.size, k), index.reshape(picked.size, k)
            outside = np.abs(self.times[index] - self.times[picked, None]) > self.w
            counted = outside & (dist > self.resolution)
            copies = int(np.count_nonzero(outside & (dist <= self.resolution)))
            if k == self.pool or copies <= (ask - k // 2) * picked.size:
                break
            ask = k + math.ceil(copies / picked.size)
        # capped counts reach the target no sooner than the true ones: the radius is no less
        # than the one asked for
        radii = np.sort(dist[counted])
        rank = math.ceil(per_reference * picked.size) - 1
        if (k == self.pool and rank >= radii.size) or not radii.size:
            # every neighbour asked for is a copy or in the window (a policy that all but
            # stands still, a whole set within a few resolutions): take the whole set
            return self.diameter * 1.0001
        return float(radii[min(rank, radii.size - 1)]) * 1.0001

    def within(self, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sorted distances of the (reference, pool state) pairs at most ``radius`` apart and
        more than ``w`` steps apart in time; and the same distances unsorted with their lags
        in steps (read only for the few copies)."""
        found = self.ref_tree.sparse_distance_matrix(self.tree, radius, output_type="ndarray")
        lags = np.abs(self.times[self.ref_index[found["i"]]] - self.times[found["j"]])
        keep = lags > self.w
        return np.sort(found["v"][keep]), found["v"][keep], lags[keep]


# --- the count, its plateaus and its scaling window ------------------------------------------


class _Counts:
    """The pooled neighbour count ``C(r)``: pairs at most ``r`` apart, from sorted distances."""

    def __init__(self, distances: np.ndarray, references: int, resolution: float) -> None:
        self.d = distances
        self.references = references
        self.resolution = resolution
        self.total = distances.size

    def at(self, r: float) -> int:
        return int(np.searchsorted(self.d, r, side="right"))

    def _grid(self) -> np.ndarray:
        positive = self.d[self.d > self.resolution]
        if not positive.size:
            return np.array([self.resolution])
        bottom, top = positive[0], positive[-1]
        steps = max(1, math.ceil(RADII_PER_OCTAVE * math.log2(top / bottom)))
        grid = bottom * 2.0 ** (np.arange(steps + 1) / RADII_PER_OCTAVE)
        return np.concatenate([[self.resolution], np.minimum(grid, top)])

    def revisit_scale(self) -> float:
        """The top of the highest plateau below which states have copies (the resolution when
        there is none)."""
        grid = self._grid()
        counts = np.searchsorted(self.d, grid, side="right")
        below, above = counts[1:-RADII_PER_OCTAVE], counts[1 + RADII_PER_OCTAVE :]
        flat = (below >= MIN_COPIES * self.references) & (above <= below * PLATEAU_GROWTH)
        if not flat.any():
            return self.resolution
        return max(self.resolution, float(grid[1 + RADII_PER_OCTAVE + np.flatnonzero(flat)[-1]]))

    def spans(self, rev: float, least: float, ratio: float) -> bool:
        """Whether the distances reach ``ratio`` times the radius at which the references
        have ``least`` new pairs past ``rev`` on average."""
        k = self.at(rev) + math.ceil(least * self.references) - 1
        return k < self.d.size and self.d[-1] >= ratio * self.d[k]

    def fit(
        self, rev: float, min_neighbors: float, limit: float, window: float, n_dims: float
    ) -> tuple[float, float, float, float]:
        """``(scale_low, scale_high, correlation, mle)`` over the flattest window above
        ``rev``; zeros when fewer than two resolved scales remain."""
        base = self.at(rev)
        grid = self._grid()
        grid = grid[grid > rev]
        counts = np.searchsorted(self.d, grid, side="right")
        beyond = (counts - base) / self.references
        if not (beyond > 0).any():  # nothing resolved past the copies
            return 0.0, 0.0, 0.0, 0.0
        keep = (beyond >= min_neighbors) & (beyond <= limit)
        start = int(np.argmax(keep)) if keep.any() else int(np.argmax(beyond > 0))
        # at least a factor MIN_SPAN in r: a gait of few samples a turn has no more room
        keep[start:] |= grid[start:] <= grid[start] * MIN_SPAN
        idx = np.unique(counts[keep])  # corners, each once
        if idx.size < 2:
            return 0.0, 0.0, 0.0, 0.0
        corner = self.d[idx - 1]
        if corner[-1] < MIN_RESOLVED_SPAN * corner[0]:  # e.g. a fall, then lying still
            return 0.0, 0.0, 0.0, 0.0
        log_r, log_c = np.log(corner), np.log((idx - base).astype(np.float64))
        lo, hi = _flattest_window(log_r, log_c, math.log(window))
        dx = log_r[lo:hi] - log_r[lo:hi].mean()
        slope = float(dx @ (log_c[lo:hi] - log_c[lo:hi].mean()) / (dx @ dx))
        # the pairs between the window's ends, each end moved to the widest gap near it, so
        # that a count stepping at sampled distances is cut between its steps
        first_pair = self._widest_gap_near(int(idx[lo]), base)
        last_pair = self._widest_gap_near(int(idx[hi - 1]), base)
        if last_pair <= first_pair:
            first_pair, last_pair = int(idx[lo]), int(idx[hi - 1])
        a, b = self._between(first_pair), self._between(last_pair)
        mle = _truncated_power_mle(
            np.log(self.d[first_pair:last_pair] / a), math.log(b / a), n_dims
        )
        return float(corner[lo]), float(corner[hi - 1]), max(slope, 0.0), mle

    def _widest_gap_near(self, k: int, base: int) -> int:
        """The index ``j`` near ``k`` (distances within :data:`EDGE_REACH` of ``d[k]`` in
        ratio, above the copies) with the widest ratio ``d[j] / d[j - 1]``."""
        d = self.d
        if k <= base or k >= d.size:
            return k
        lo = max(int(np.searchsorted(d, d[k - 1] / EDGE_REACH, side="left")), base + 1)
        hi = min(int(np.searchsorted(d, d[k - 1] * EDGE_REACH, side="right")), d.size - 1)
        if hi <= lo:
            return k
        ratios = d[lo : hi + 1] / d[lo - 1 : hi]
        best = int(np.argmax(ratios))
        return lo + best if ratios[best] >= MIN_GAP else k  # no step to cut between: stay

    def _between(self, k: int) -> float:
        """Halfway between the ``k``-th and the ``k+1``-th distance: the edge of a cell, so a
        count that steps at sampled distances is read at its middle (a lattice's ML exponent
        is then its dimension)."""
        if k <= 0:
            return self.d[0] / 2 if self.d.size else self.resolution
        if k >= self.d.size:
            return float(self.d[-1])
        return float(self.d[k - 1] + self.d[k]) / 2


def _flattest_window(log_r: np.ndarray, log_c: np.ndarray, span: float) -> tuple[int, int]:
    """``[lo, hi)``: the points within ``span`` in ``log r`` of a start whose local slopes
    vary least (three points at least; all of them when fewer)."""
    if log_r.size <= 3:
        return 0, log_r.size
    local = np.diff(log_c) / np.diff(log_r)
    starts = np.flatnonzero(log_r <= log_r[-1] - span * (1 - 1e-9))  # whole windows only
    if not starts.size:
        return 0, log_r.size
    ends = np.searchsorted(log_r, log_r[starts] + span * (1 + 1e-12), side="right")
    ends = np.minimum(np.maximum(ends, starts + 3), log_r.size)
    # the spread of the local slopes of each window, from running sums
    s1 = np.concatenate([[0.0], np.cumsum(local)])
    s2 = np.concatenate([[0.0], np.cumsum(local**2)])
    count = ends - 1 - starts
    mean = (s1[ends - 1] - s1[starts]) / count
    variance = (s2[ends - 1] - s2[starts]) / count - mean**2
    best = int(np.argmin(np.round(variance, 12)))  # the first of equally flat windows
    return int(starts[best]), int(ends[best])


def _truncated_power_mle(u: np.ndarray, span: float, n_dims: float) -> float:
    """The exponent ``m`` of the density ``m r**(m-1)`` on ``[a, b]`` that makes the
    observed ``u = log(r / a)`` most likely, ``span = log(b / a)``: the root of ``mean u =
    span / (1 - exp(-m span)) - 1 / m`` (Ellner 1988, Phys Lett A 133:128; Takens 1985 for
    ``a = 0``). ``mean u`` runs from ``span / 2`` at ``m = 0`` to ``span`` as ``m`` grows."""
    if u.size == 0 or not span > 0:
        return 0.0
    target = float(np.mean(u))

    def mean_u(m: float) -> float:
        return span / -math.expm1(-m * span) - 1 / m

    if target <= span / 2:
        return 0.0
    if target >= mean_u(n_dims):
        return n_dims
    lo, hi = 0.0, n_dims
    for _ in range(60):
        mid = (lo + hi) / 2
        if mid > 0 and mean_u(mid) < target:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def _revisit_lag(
    distances: np.ndarray, lags: np.ndarray, rev: float, references: int
) -> tuple[float, int | None]:
    """Copies per reference state below the revisit scale, and their most common lag."""
    copies = lags[distances <= rev]
    if not copies.size:
        return 0.0, None
    values, times = np.unique(copies, return_counts=True)
    return copies.size / references, int(values[np.argmax(times)])


# --- checks and shared helpers ---------------------------------------------------------------


def _exponent(a: np.ndarray) -> int:
    """``e`` with ``max |a| < 2**e`` (0 for zeros): ``ldexp(a, -e)`` lies in (-1, 1)."""
    return int(np.frexp(np.max(np.abs(a)))[1])


def _is_auto(theiler: Any) -> bool:
    return isinstance(theiler, str) and theiler == "auto"


def _check_theiler(theiler: Any, n: int) -> int:
    if isinstance(theiler, bool) or not isinstance(theiler, int | np.integer) or theiler < 0:
        raise ValueError(f"theiler must be 'auto' or an integer >= 0, got {theiler!r}")
    if theiler >= n - 1:
        raise ValueError(
            f"theiler={theiler} leaves no pair of the {n} states (pairs more than {theiler} "
            f"steps apart); use a smaller window"
        )
    return int(theiler)


def _auto_theiler(states: np.ndarray, e: int) -> int:
    """The automatic window, one column's spectrum at a time (memory: a column's FFT)."""
    n = states.shape[0]
    limit = n // _THEILER_MAX_FRACTION
    if limit == 0:
        return 0
    size = fft.next_fast_len(2 * n, real=True)  # zero padding: no wrap-around
    lagged = np.zeros(limit + 1)
    for column in np.ldexp(states, -e).T:
        y = column - column.mean()
        spectrum = fft.rfft(y, n=size)
        lagged += fft.irfft(spectrum.real**2 + spectrum.imag**2, n=size)[: limit + 1]
    if not lagged[0] > 0:
        return 0
    correlation = (lagged / np.arange(n, n - limit - 1, -1)) / (lagged[0] / n)
    below = np.flatnonzero(correlation[1:] < _THEILER_CORRELATION)
    return int(below[0]) if below.size else limit


def _check_fit(
    min_neighbors: float, max_neighbors: float, max_fraction: float, window: float
) -> None:
    if not (math.isfinite(min_neighbors) and min_neighbors > 0):
        raise ValueError(f"min_neighbors must be a finite number > 0, got {min_neighbors!r}")
    if not max_neighbors > min_neighbors:  # inf is allowed: no limit
        raise ValueError(
            f"max_neighbors must be greater than min_neighbors ({min_neighbors!r}), "
            f"got {max_neighbors!r}"
        )
    if not 0 < max_fraction <= 1:
        raise ValueError(f"max_fraction must lie in (0, 1], got {max_fraction!r}")
    if not (math.isfinite(window) and window > 1):
        raise ValueError(f"window must be a finite ratio of radii > 1, got {window!r}")

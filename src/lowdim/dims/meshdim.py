"""The lower and upper box-mesh dimensions (paper Section 2.2, Algorithm 2).

The box-counting dimension of a set is the rate at which the number of boxes ``m`` needed to
cover it grows as the box size ``d`` shrinks: ``m ~ d**(-D)``, so ``D`` is minus the slope of
``log m`` over ``log d``. A finite trajectory only follows that law over a window of box
sizes: with tiny boxes every state has its own box (``m = n``, flat), with huge ones a single
box holds everything (``m = 1``, flat). Algorithm 2 walks the box size over that window:

1. Start at ``d0``; divide ``d`` by ``scale`` until the mesh size reaches ``upper_ratio * n``
   (4/5 of the data: the long flat tail near ``m = n`` says nothing) or ``d`` drops below
   ``d_min``; then multiply ``d`` by ``scale`` from ``d0`` until the mesh is one box.
2. The fit region is every point whose mesh size is below ``upper_ratio * n``.
3. **Lower** mesh dimension: minus the least-squares slope of ``log m`` over ``log d`` in the
   fit region. The region keeps the flattening ends, so this errs low.
4. **Upper** mesh dimension: the steepest slope between consecutive points of the fit region,
   which errs high. The authors' code leaves out the last segment (the step into the one-box
   mesh) and never reports a negative slope; that is the default here because it reproduces
   their Table 2 (``exclude_last_segment=False`` gives the plain greatest slope).

Neither is "the" dimension; together they bracket it. The threshold ``upper_ratio * n`` is
rounded to an integer as the authors' code does (``round(0.8 * n)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from lowdim.dims.boxmesh import (
    _BlockMeshSizeCounter,
    _check_box_size,
    _MeshSizeCounter,
    as_trajectory,
)

__all__ = ["MeshDimension", "fit_mesh_curve", "mesh_dimension"]


@dataclass(frozen=True)
class MeshDimension:
    """Result of :func:`mesh_dimension` (Algorithm 2).

    ``box_sizes`` and ``mesh_sizes`` are every mesh the search built, box size ascending.
    The fit region is ``box_sizes[fit_start:]``; the lower fit line is
    ``log m = -lower * log d + lower_intercept``; the upper dimension is the slope of the
    segment from point ``upper_segment`` to ``upper_segment + 1`` (``None`` when no segment
    was steeper than flat, so ``upper`` is 0).
    """

    lower: float
    upper: float
    box_sizes: np.ndarray
    mesh_sizes: np.ndarray
    fit_start: int
    lower_intercept: float
    upper_segment: int | None
    n_states: int
    capped: bool = False
    """A slope above the number of coordinates was held at it (a few states: three in two
    coordinates read 2.7). No set in ``n_dims`` coordinates has a larger dimension."""


def _box_size_search(
    counter: _MeshSizeCounter, scale: float, d0: float, mesh_size_upper: int, d_min: float
) -> tuple[np.ndarray, np.ndarray]:
    """Step 1 of Algorithm 2: box sizes and mesh sizes, box size ascending."""
    if _BlockMeshSizeCounter.applies(counter):
        return _block_box_size_search(counter, scale, d0, mesh_size_upper, d_min)
    d = d0
    smaller_d, smaller_m = [d], [counter.count(d)]
    while smaller_m[-1] < mesh_size_upper and d > d_min:
        d /= scale  # repeated division, as the authors' code does
        smaller_d.append(d)
        smaller_m.append(counter.count(d))
    d = d0
    larger_d, larger_m = [], []
    last_m = smaller_m[0]
    while last_m > 1:
        d *= scale
        if not np.isfinite(d):
            raise _too_large_error(counter)
        last_m = counter.count(d)
        larger_d.append(d)
        larger_m.append(last_m)
    box_sizes = np.array(smaller_d[::-1] + larger_d)
    sizes = np.array(smaller_m[::-1] + larger_m, dtype=np.int64)
    return box_sizes, sizes


# Box sizes below d0 counted in the first block, before any mesh size is known.
_FIRST_SMALLER_GUESS = 0


def _block_box_size_search(
    counter: _MeshSizeCounter, scale: float, d0: float, mesh_size_upper: int, d_min: float
) -> tuple[np.ndarray, np.ndarray]:
    """The same search as :func:`_box_size_search`, with mesh sizes counted in blocks.

    Same box sizes (the same repeated division and multiplication), same stopping rules, same
    exact counts, so the same result bit for bit. The larger side's end is known up front:
    the mesh is one box exactly when every column's smallest and largest state share a key.
    The smaller side's end depends on mesh sizes, so candidates are counted a block ahead
    and a block that does not reach the end is followed by another, sized by extrapolation.
    """
    block = _BlockMeshSizeCounter(counter)
    larger_d = _larger_box_sizes(counter, d0, scale)

    def resolve(d: float, size: int | None) -> int:
        return counter.count(d) if size is None else size  # count() raises where it would

    smaller_d, smaller_m = [], []
    candidates = [d0]
    d = d0
    while d > d_min and len(candidates) < 1 + _FIRST_SMALLER_GUESS:
        d /= scale  # repeated division, as the authors' code does
        candidates.append(d)
    counted = block.counts(candidates + larger_d[:-1])
    larger_counted = counted[len(candidates) :]
    counted = counted[: len(candidates)]
    while True:
        for d, size in zip(candidates, counted, strict=True):
            smaller_d.append(d)
            smaller_m.append(resolve(d, size))
            if smaller_m[-1] >= mesh_size_upper or d <= d_min:
                break
        else:  # no stop in this block: count the next one
            d = smaller_d[-1]
            steps = _next_block_size(smaller_m, mesh_size_upper, len(candidates))
            candidates = []
            for _ in range(min(steps, max(block.max_block, 1))):
                d /= scale
                candidates.append(d)
                if d <= d_min:
                    break
            counted = block.counts(candidates)
            continue
        break

    larger_m = [resolve(d, size) for d, size in zip(larger_d, larger_counted, strict=False)]
    larger_m += [1] * (len(larger_d) - len(larger_m))  # the last: the one-box mesh
    box_sizes = np.array(smaller_d[::-1] + larger_d)
    sizes = np.array(smaller_m[::-1] + larger_m, dtype=np.int64)
    return box_sizes, sizes


def _too_large_error(counter: _MeshSizeCounter) -> ValueError:
    x_abs_max = float(max(np.abs(counter.col_min).max(), np.abs(counter.col_max).max()))
    return ValueError(
        f"states of magnitude up to {x_abs_max:g} are too spread out for a box mesh: the box "
        f"size that holds them all in one box overflows float64; rescale the states first "
        f"(lowdim dim --normalize, or divide by their scale)"
    )


def _one_box_sizes(counter: _MeshSizeCounter, box_sizes: list[float]) -> np.ndarray:
    """For each box size: is the mesh one box? (Every state shares the extremes' keys.)"""
    d = np.array(box_sizes)[:, None]
    with np.errstate(over="ignore"):
        return (np.rint(counter.col_min / d) == np.rint(counter.col_max / d)).all(axis=1)


def _larger_box_sizes(counter: _MeshSizeCounter, d0: float, scale: float) -> list[float]:
    """``d0 * scale``, ``* scale`` again, ... up to and including the first one-box mesh;
    none when the mesh at ``d0`` is one box already."""
    sizes: list[float] = [d0]
    d = d0
    while True:
        batch = []
        for _ in range(32):
            d *= scale  # repeated multiplication, as the authors' code does
            batch.append(d)
        sizes += batch
        one_box = np.flatnonzero(_one_box_sizes(counter, sizes[-33:]))
        if one_box.size:
            end = len(sizes) - 33 + int(one_box[0])  # index of the first one-box mesh
            if not np.isfinite(sizes[end]):  # x / inf is 0: "one box" only past float64
                raise _too_large_error(counter)
            return sizes[1 : end + 1] if end > 0 else []


def _next_block_size(smaller_m: list[int], mesh_size_upper: int, previous: int) -> int:
    """How many more divisions by scale the mesh likely needs to reach ``mesh_size_upper``:
    extrapolated from the last growth, or twice the previous block when it did not grow
    (a trajectory standing still runs all the way down to ``d_min``)."""
    if len(smaller_m) >= 2 and smaller_m[-1] > smaller_m[-2] > 0:
        growth = np.log(smaller_m[-1] / smaller_m[-2])
        return max(2, int(np.ceil(np.log(mesh_size_upper / smaller_m[-1]) / growth)) + 1)
    return max(4, 2 * previous)


def mesh_dimension(
    x: Any,
    *,
    scale: float = 1.5,
    d0: float = 1e-2,
    upper_ratio: float = 0.8,
    d_min: float = 1e-9,
    exclude_last_segment: bool = True,
) -> MeshDimension:
    """Lower and upper box-mesh dimensions of trajectory ``x`` (Algorithm 2).

    Parameters (the paper's defaults, Appendix "Hyper Parameters" and "Implementation
    Details"): ``scale`` is the factor between successive box sizes (f), ``d0`` the initial
    box size, ``upper_ratio`` the fraction of the data size at which shrinking stops, and
    ``d_min`` the smallest box size tried. ``exclude_last_segment`` (default True, as the
    authors' code) leaves the final segment, the one into the one-box mesh, out of the upper
    dimension; False takes the plain greatest slope of the fit region.

    ``x`` is ``(n_states, n_dims)`` (1-D: one dimension), at least 2 finite states. States are
    used as given: normalise them first (the paper uses the policy's running mean and std).
    A trajectory that stands still has a one-box mesh at every size and dimensions 0.
    When fewer than two points lie below ``upper_ratio * n`` (very short data), the fit uses
    the last two points.
    """
    states = as_trajectory(x)
    scale = float(scale)
    if not (np.isfinite(scale) and scale > 1):
        raise ValueError(f"scale must be a finite number > 1, got {scale!r}")
    d0 = _check_box_size(d0)
    d_min = _check_box_size(d_min)
    if d_min < np.finfo(np.float64).tiny:
        # Subnormal box sizes repeat under division (d / scale rounds back to d), which would
        # put two points at the same log d.
        raise ValueError(f"d_min must be at least {np.finfo(np.float64).tiny:g}, got {d_min!r}")
    upper_ratio = float(upper_ratio)
    if not 0 < upper_ratio <= 1:
        raise ValueError(f"upper_ratio must lie in (0, 1], got {upper_ratio!r}")

    n_states = states.shape[0]
    mesh_size_upper = max(2, round(upper_ratio * n_states))
    counter = _MeshSizeCounter(states)
    box_sizes, sizes = _box_size_search(counter, scale, d0, mesh_size_upper, d_min)

    if len(sizes) < 2:
        # Only d0 was tried (d0 <= d_min) and it held everything in one box: nothing grows,
        # as for a trajectory standing still.
        return MeshDimension(0.0, 0.0, box_sizes, sizes, 0, 0.0, None, n_states)

    return fit_mesh_curve(
        box_sizes,
        sizes,
        n_states,
        upper_ratio=upper_ratio,
        exclude_last_segment=exclude_last_segment,
        n_dims=states.shape[1],
    )


def fit_mesh_curve(
    box_sizes: Any,
    mesh_sizes: Any,
    n_states: int,
    *,
    upper_ratio: float = 0.8,
    exclude_last_segment: bool = True,
    n_dims: int | None = None,
) -> MeshDimension:
    """Steps 2-4 of Algorithm 2 on a mesh curve already counted: the fits of
    :func:`mesh_dimension`, for curves that were saved (``lowdim report`` draws them).

    ``box_sizes`` ascending and ``mesh_sizes`` as :func:`mesh_dimension` builds them: the last
    point is the one-box mesh. ``n_states`` is the trajectory's length (the fit region is every
    point with fewer than ``round(upper_ratio * n_states)`` boxes). With ``n_dims``, slopes
    above it are held at it and ``capped`` says so.
    """
    box_sizes = np.asarray(box_sizes, dtype=np.float64)
    sizes = np.asarray(mesh_sizes, dtype=np.int64)
    if box_sizes.ndim != 1 or box_sizes.shape != sizes.shape or len(sizes) < 2:
        raise ValueError(
            f"a mesh curve needs two 1-D arrays of the same length >= 2, got box sizes of shape "
            f"{box_sizes.shape} and mesh sizes of shape {sizes.shape}"
        )
    if not (np.isfinite(box_sizes).all() and (box_sizes > 0).all() and (sizes >= 1).all()):
        raise ValueError("box sizes must be finite and > 0, and mesh sizes >= 1")
    mesh_size_upper = max(2, round(float(upper_ratio) * int(n_states)))
    # The last point is the one-box mesh (1 < mesh_size_upper), so the region is never empty.
    below = np.flatnonzero(sizes < mesh_size_upper)
    fit_start = int(below[0]) if below.size else 0
    fit_start = min(fit_start, len(sizes) - 2)
    log_d = np.log(box_sizes[fit_start:])
    log_m = np.log(sizes[fit_start:].astype(np.float64))

    slope, intercept = _least_squares_line(log_d, log_m)
    lower = -slope + 0.0  # + 0.0: report 0.0, not -0.0, for a flat curve

    segment_slopes = -np.diff(log_m) / np.diff(log_d)
    if exclude_last_segment:
        segment_slopes = segment_slopes[:-1]
    upper, upper_segment = 0.0, None  # flat or falling curves give 0, as the authors' code
    if segment_slopes.size and segment_slopes.max() > 0:
        best = int(np.argmax(segment_slopes))
        upper, upper_segment = float(segment_slopes[best]), fit_start + best

    capped = n_dims is not None and max(lower, upper) > n_dims
    if capped:
        lower, upper = min(lower, float(n_dims)), min(upper, float(n_dims))
    return MeshDimension(
        capped=bool(capped),
        lower=float(lower),
        upper=upper,
        box_sizes=box_sizes,
        mesh_sizes=sizes,
        fit_start=fit_start,
        lower_intercept=float(intercept),
        upper_segment=upper_segment,
        n_states=int(n_states),
    )


def _least_squares_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Slope and intercept of the least-squares line through (x, y); needs 2+ distinct x."""
    x_mean, y_mean = x.mean(), y.mean()
    dx = x - x_mean
    slope = float(dx @ (y - y_mean) / (dx @ dx))
    return slope, float(y_mean - slope * x_mean)

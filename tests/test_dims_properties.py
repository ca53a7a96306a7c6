"""Property tests for lowdim.dims on arbitrary finite floats (issue 7).

Whatever finite array comes in, at any magnitude from subnormal to the float64 limit and at any
width, every estimator returns a number that is not NaN or raises ``ValueError``; never a
NaN, an overflow warning turned result, or a MemoryError. Mesh sizes stay exact (equal to the
distinct rows of ``round(x / d)``) on the paths wide data takes.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import lowdim.dims.boxmesh as boxmesh
from lowdim.dims import madogram, mesh_dimension, mesh_sizes, variation_dimension, variogram

# Finite floats of every magnitude: the full range, near the limit, ordinary, and tiny
# (subnormals included).
any_finite = st.floats(allow_nan=False, allow_infinity=False)
magnitudes = st.sampled_from([1e308, 1e300, 1e150, 1.0, 1e-150, 1e-300, 1e-310])


@st.composite
def trajectories(draw, max_states: int = 40, max_dims: int = 6, min_states: int = 2) -> np.ndarray:
    shape = (draw(st.integers(min_states, max_states)), draw(st.integers(1, max_dims)))
    if draw(st.booleans()):
        return draw(hnp.arrays(np.float64, shape, elements=any_finite))
    # A random walk (it moves) scaled to one magnitude, so extreme scales are common.
    seed = draw(st.integers(0, 2**32 - 1))
    walk = np.cumsum(np.random.default_rng(seed).normal(size=shape), axis=0)
    return walk / max(np.abs(walk).max(), 1e-300) * draw(magnitudes) * 0.9


@st.composite
def wide_trajectories(draw) -> np.ndarray:
    """Few states, many dims (hypothesis draws the recipe, numpy the values: quick)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    shape = (draw(st.integers(2, 6)), draw(st.integers(65, 3000)))
    x = rng.normal(size=shape) * draw(st.sampled_from([1e-3, 1.0, 30.0, 1e6]))
    if draw(st.booleans()):
        x[:, rng.random(shape[1]) < 0.5] = 0.25  # constant columns between varying ones
    if draw(st.booleans()):
        x = np.repeat(x, 2, axis=0)  # repeated states: equal hashes that must be verified
    return x


def distinct_key_rows(x: np.ndarray, d: float) -> int:
    return int(np.unique(np.rint(x / d) + 0.0, axis=0).shape[0])


def check_variation(x: np.ndarray, value: float) -> None:
    assert not math.isnan(value)
    if np.array_equal(x[1:], x[:-1]):
        assert value == 1.0  # standing still
    elif math.isinf(value):
        assert value > 0 and np.array_equal(x[2:], x[:-2])  # only a period-2 orbit is inf


# Finite numbers or a ValueError, never a RuntimeWarning-borne NaN: warnings are errors here.
pytestmark = pytest.mark.filterwarnings("error")

quick = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@quick
@given(x=trajectories(min_states=3), norm=st.sampled_from(["euclidean", "authors"]))
def test_madogram_and_variogram_are_numbers(x, norm):
    check_variation(x, madogram(x, norm=norm))
    check_variation(x, variogram(x, norm=norm))


@settings(max_examples=60, deadline=None)
@given(x=trajectories(min_states=3), order=st.sampled_from([0.01, 0.5, 3.0, 50.0, 1e6]))
def test_variation_of_any_order_is_a_number(x, order):
    check_variation(x, variation_dimension(x, order))


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    scale=st.sampled_from([1e300, 1e200, 1e-200, 1e-300]),
    order=st.sampled_from([1.0, 2.0]),
)
def test_variation_does_not_depend_on_the_scale(seed, scale, order):
    # The estimate is a ratio of power variations: scaling the data changes nothing, also
    # where the direct sums overflow (near 1e308) or underflow (near 1e-300).
    x = np.cumsum(np.random.default_rng(seed).normal(size=(200, 3)), axis=0)
    x /= np.abs(x).max()
    expected = variation_dimension(x, order)
    assert variation_dimension(x * scale, order) == pytest.approx(expected, abs=1e-9)


def test_ordinary_data_keeps_the_direct_formula_bit_for_bit():
    x = np.cumsum(np.random.default_rng(4).normal(size=(500, 4)), axis=0)
    diffs = [x[lag:] - x[:-lag] for lag in (1, 2)]
    p1, p2 = (float(np.sqrt(np.einsum("ij,ij->i", d, d)).sum() / (2 * (500 - lag)))
              for lag, d in zip((1, 2), diffs, strict=True))  # fmt: skip
    assert madogram(x) == 2.0 - (math.log(p2) - math.log(p1)) / math.log(2.0)


@quick
@given(x=trajectories(max_states=30, max_dims=4))
def test_mesh_dimension_is_finite_or_a_value_error(x):
    try:
        result = mesh_dimension(x)
    except ValueError as err:
        assert "overflow" in str(err)  # the only refusal of finite data: beyond float64
        return
    assert math.isfinite(result.lower) and math.isfinite(result.upper)
    assert np.isfinite(result.box_sizes).all() and (result.box_sizes > 0).all()
    assert (result.mesh_sizes >= 1).all() and (result.mesh_sizes <= len(x)).all()


@quick
@given(
    x=trajectories(max_states=30, max_dims=5),
    ds=st.lists(st.floats(1e-300, 1e300), min_size=1, max_size=6),
)
def test_mesh_sizes_are_exact_or_a_value_error(x, ds):
    try:
        sizes = mesh_sizes(x, ds)
    except ValueError as err:
        assert "overflows" in str(err)
        with np.errstate(over="ignore"):
            assert any(not np.isfinite(x / d).all() for d in ds)
        return
    assert sizes.tolist() == [distinct_key_rows(x, d) for d in ds]


@settings(max_examples=25, deadline=None)
@given(x=wide_trajectories(), ds=st.lists(st.floats(1e-4, 10.0), min_size=1, max_size=3))
def test_wide_data_mesh_sizes_are_exact(x, ds):
    assert mesh_sizes(x, ds).tolist() == [distinct_key_rows(x, d) for d in ds]


@settings(max_examples=40, deadline=None)
@given(
    x=trajectories(max_states=40, max_dims=12).filter(lambda x: np.abs(x).max() < 1e6),
    ds=st.lists(st.floats(1e-6, 10.0), min_size=1, max_size=4),
)
def test_reduceat_packing_and_bit_budget_chunks_are_exact(x, ds):
    # Force the wide-data paths (vectorised chunk cuts, reduceat packing) on small data.
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(boxmesh, "_GREEDY_CHUNK_COLUMNS", 0)
        patch.setattr(boxmesh, "_DENSE_STRIDE_ENTRIES", 0)
        assert mesh_sizes(x, ds).tolist() == [distinct_key_rows(x, d) for d in ds]


def test_chunks_respect_the_exact_float_bound():
    rng = np.random.default_rng(0)
    for size in [*range(1, 80, 7), *rng.integers(65, 400, size=40)]:  # greedy and budget cuts
        width = np.floor(2.0 ** rng.uniform(1, 52, size=size))
        width = np.maximum(width, 2.0)
        stride, starts, chunk = boxmesh._chunks(width)
        bounds = np.r_[starts, len(width)]
        assert chunk.tolist() == np.repeat(np.arange(len(starts)), np.diff(bounds)).tolist()
        for a, b in itertools.pairwise(bounds):
            product = math.prod(int(w) for w in width[a:b])
            assert product <= 2**53
            assert stride[a:b].tolist() == [
                math.prod(int(w) for w in width[a:j]) for j in range(a, b)
            ]


def test_wide_trajectory_memory_is_linear(monkeypatch):
    # 5 x 200,000: the old packing built a (chunks x columns) matrix, about 70 GB here.
    # Record every array the packing allocates through np.zeros/np.empty/np.ones.
    x = np.random.default_rng(1).normal(size=(5, 200_000))
    largest = 0
    for name in ("zeros", "empty", "ones"):
        original = getattr(np, name)

        def recording(shape, *args, _original=original, **kwargs):
            nonlocal largest
            out = _original(shape, *args, **kwargs)
            largest = max(largest, out.nbytes)
            return out

        monkeypatch.setattr(boxmesh.np, name, recording)
    result = mesh_dimension(x)
    assert math.isfinite(result.lower)
    assert largest <= 4 * x.nbytes


def test_values_near_the_float64_limit_give_numbers_or_a_clear_error():
    x = np.cumsum(np.random.default_rng(3).normal(size=(300, 2)), axis=0)
    x *= 1e300 / np.abs(x).max()
    assert math.isfinite(madogram(x)) and math.isfinite(variogram(x))
    assert math.isfinite(mesh_dimension(x).lower)
    with pytest.raises(ValueError, match="overflows float64"):
        mesh_dimension(np.array([[1.7e308], [-1.7e308], [0.0]]))
    with pytest.raises(ValueError, match="d_min must be at least"):
        mesh_dimension(x, d_min=5e-324)

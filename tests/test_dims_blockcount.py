"""Block counting (many box sizes at once) against the plain per-box-size exact count."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import lowdim.dims.boxmesh as boxmesh
from lowdim.dims import mesh_dimension
from lowdim.dims.boxmesh import _BlockMeshSizeCounter, _MeshSizeCounter


def unique_key_rows(x: np.ndarray, d: float) -> int:
    """The definition: distinct rows of keys round(s / d) (+ 0.0 makes -0.0 and 0.0 one)."""
    return int(np.unique(np.rint(x / d) + 0.0, axis=0).shape[0])


def block_counts(x: np.ndarray, ds: list[float]) -> list[int]:
    counter = _MeshSizeCounter(x)
    counted = _BlockMeshSizeCounter(counter).counts(ds)
    return [counter.count(d) if m is None else m for d, m in zip(ds, counted, strict=True)]


@st.composite
def trajectories(draw, max_states=80):
    n_states = draw(st.integers(2, max_states))
    n_dims = draw(st.integers(1, 30))  # many dims and small boxes need several chunks
    magnitude = draw(st.sampled_from([1e-3, 1.0, 50.0, 1e4]))
    offset = draw(st.sampled_from([0.0, 0.0, 3.0, -1e3]))  # off-centre data: wider digits
    if draw(st.booleans()):  # few distinct values, exact ties at half boxes
        values = st.sampled_from([-1.5, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 2.5])
    else:
        values = st.floats(-1.0, 1.0, allow_nan=False, allow_subnormal=False)
    x = draw(hnp.arrays(np.float64, (n_states, n_dims), elements=values)) * magnitude + offset
    if draw(st.booleans()):  # repeated states: many equal keys at every box size
        x = np.repeat(x, draw(st.integers(2, 4)), axis=0)
    return x


box_size_lists = st.lists(st.floats(1e-6, 1e4), min_size=1, max_size=12)


@settings(max_examples=150, deadline=None)
@given(x=trajectories(), ds=box_size_lists)
def test_block_counts_are_the_distinct_key_rows(x, ds):
    assert block_counts(x, ds) == [unique_key_rows(x, d) for d in ds]


def colliding_hash(int_codes):
    # Three hash values in all: almost every pair collides, only verification keeps it exact.
    return (int_codes[0] % np.uint64(3)) << np.uint64(60)


@settings(max_examples=60, deadline=None)
@given(x=trajectories(), ds=box_size_lists)
def test_forced_hash_collisions_are_detected_and_counted_exactly(x, ds):
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(boxmesh, "_block_hashes", colliding_hash)
        assert block_counts(x, ds) == [unique_key_rows(x, d) for d in ds]


def test_forced_collisions_on_many_chunks_and_repeats():
    rng = np.random.default_rng(3)
    x = np.repeat(rng.normal(size=(200, 20)) * 100, 3, axis=0)
    ds = [1e-3, 0.01, 0.5, 5.0, 50.0]
    expected = [unique_key_rows(x, d) for d in ds]
    assert expected[:3] == [200, 200, 200]
    collided: list[list[int]] = []
    find_collisions = _BlockMeshSizeCounter._collided

    def recording(self, *args):
        collided.append(find_collisions(self, *args))
        return collided[-1]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(boxmesh, "_block_hashes", colliding_hash)
        patch.setattr(_BlockMeshSizeCounter, "_collided", recording)
        assert block_counts(x, ds) == expected
    assert any(collided)  # the genuine-collision fallback ran
    assert block_counts(x, ds) == expected


def test_huge_keys_and_overflow_are_left_to_the_per_size_counter():
    x = np.array([[1e300, 1.0], [2e300, 2.0], [1e300, 1.0]])
    counter = _MeshSizeCounter(x)
    counted = _BlockMeshSizeCounter(counter).counts([1e-9, 1e250, 1e301])
    assert counted[0] is None  # x / d overflows: count() raises that error itself
    assert counted[1:] == [None, 1]  # keys beyond 2**52: the exact fallback
    assert counter.count(1e250) == 2


def per_size_mesh_dimension(x, **options):
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(_BlockMeshSizeCounter, "applies", classmethod(lambda cls, counter: False))
        return mesh_dimension(x, **options)


def bits(value: float) -> bytes:
    return np.float64(value).tobytes()  # bit for bit, NaN included


def assert_identical(a, b):
    assert bits(a.lower) == bits(b.lower) and bits(a.upper) == bits(b.upper)
    assert bits(a.lower_intercept) == bits(b.lower_intercept)
    assert a.box_sizes.tobytes() == b.box_sizes.tobytes()
    assert np.array_equal(a.mesh_sizes, b.mesh_sizes)
    assert (a.fit_start, a.upper_segment, a.n_states) == (b.fit_start, b.upper_segment, b.n_states)


# d0 <= d_min with a one-box mesh at d0 leaves a single point: a NaN fit on both paths.
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@settings(max_examples=80, deadline=None)
@given(
    x=trajectories(max_states=120),
    scale=st.sampled_from([1.1, 1.5, 2.0, 3.7]),
    d0=st.sampled_from([1e-3, 1e-2, 0.3, 10.0]),
    upper_ratio=st.sampled_from([0.5, 0.8, 1.0]),
    d_min=st.sampled_from([1e-9, 1e-4, 0.05]),
    block_elements=st.sampled_from([2**19, 2**12]),  # small: the search spans several blocks
)
def test_mesh_dimension_is_bit_identical_to_the_per_size_search(
    x, scale, d0, upper_ratio, d_min, block_elements
):
    options = dict(scale=scale, d0=d0, upper_ratio=upper_ratio, d_min=d_min)
    expected = per_size_mesh_dimension(x, **options)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(boxmesh, "_BLOCK_ELEMENTS", max(block_elements, 4 * x.size))
        assert_identical(mesh_dimension(x, **options), expected)


@pytest.mark.parametrize(
    "make",
    [
        lambda rng: rng.normal(size=(800, 17)),  # the training loop's trajectories
        lambda rng: np.tile(rng.normal(size=(5, 17)), (160, 1)),  # period-5 orbit
        lambda rng: np.full((800, 17), 0.3),  # standing still
        lambda rng: np.round(rng.normal(size=(800, 17)) * 4) / 4,  # quantised: ties
    ],
)
def test_mesh_dimension_on_training_shaped_data_is_bit_identical(make):
    x = make(np.random.default_rng(5))
    assert _BlockMeshSizeCounter.applies(_MeshSizeCounter(x))
    assert_identical(mesh_dimension(x), per_size_mesh_dimension(x))

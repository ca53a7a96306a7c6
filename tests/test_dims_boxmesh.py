"""Algorithm 1: box meshes and exact mesh sizes, checked against a plain per-point reference."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import lowdim.dims.boxmesh as boxmesh
from lowdim.dims import BoxMesh, mesh_sizes


def reference_mesh(x: np.ndarray, d: float) -> Counter:
    """Algorithm 1 verbatim: Python's round (half to even) per value, a dict of key tuples."""
    rows = np.asarray(x, dtype=float).reshape(len(x), -1).tolist()
    return Counter(tuple(round(v / d) for v in row) for row in rows)


def reference_size(x: np.ndarray, d: float) -> int:
    return len(reference_mesh(x, d))


@st.composite
def trajectories(draw):
    n_states = draw(st.integers(2, 60))
    n_dims = draw(st.integers(1, 24))  # many dims and small boxes need several packing chunks
    magnitude = draw(st.sampled_from([1e-3, 1.0, 50.0, 1e4]))
    if draw(st.booleans()):  # few distinct values: many states share boxes
        values = st.sampled_from([-1.5, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0, 2.5])
    else:
        values = st.floats(-1.0, 1.0, allow_nan=False, allow_subnormal=False)
    x = draw(hnp.arrays(np.float64, (n_states, n_dims), elements=values)) * magnitude
    return x


box_sizes = st.lists(
    st.floats(1e-5, 1e3, allow_nan=False).map(lambda d: float(d)), min_size=1, max_size=4
)


@settings(max_examples=150, deadline=None)
@given(x=trajectories(), ds=box_sizes)
def test_mesh_sizes_equal_per_point_set_of_keys(x, ds):
    expected = [reference_size(x, d) for d in ds]
    assert mesh_sizes(x, ds).tolist() == expected


@settings(max_examples=40, deadline=None)
@given(x=trajectories(), d=st.floats(1e-4, 10.0))
def test_box_mesh_is_the_reference_dict(x, d):
    mesh = BoxMesh(x, d)
    assert dict(mesh) == dict(reference_mesh(x, d))
    assert len(mesh) == mesh_sizes(x, [d])[0]
    assert sum(mesh.values()) == len(x)


def test_mesh_sizes_on_a_larger_random_cloud_with_many_chunks():
    rng = np.random.default_rng(7)
    x = rng.normal(size=(3000, 30)) * rng.uniform(0.1, 10.0, size=30)
    ds = [1e-3, 0.05, 0.3, 1.0, 3.0, 30.0]
    assert mesh_sizes(x, ds).tolist() == [reference_size(x, d) for d in ds]


def test_hash_collisions_are_detected_and_counted_exactly(monkeypatch):
    # A hash that collides on purpose: only the verification keeps the count exact.
    def bad_hash(int_codes):
        return (int_codes[0] % 3).astype(np.uint64) << np.uint64(60)

    monkeypatch.setattr(boxmesh, "_combine", bad_hash)
    rng = np.random.default_rng(3)
    x = np.repeat(rng.normal(size=(200, 20)) * 100, 3, axis=0)  # repeats: equal-hash pairs
    ds = [1e-3, 0.01, 0.5]
    assert mesh_sizes(x, ds).tolist() == [reference_size(x, d) for d in ds] == [200, 200, 200]


@pytest.mark.parametrize("max_tagged", [2**24, 10])
def test_both_hash_sorts_are_exact(monkeypatch, max_tagged):
    # Beyond _TAGGED_SORT_MAX_STATES states the hashes are argsorted instead of tagged.
    monkeypatch.setattr(boxmesh, "_TAGGED_SORT_MAX_STATES", max_tagged)
    rng = np.random.default_rng(11)
    x = np.repeat(rng.normal(size=(400, 20)), 2, axis=0) + rng.normal(size=(800, 20)) * 0.01
    ds = [1e-3, 0.02, 0.1]
    assert mesh_sizes(x, ds).tolist() == [reference_size(x, d) for d in ds]


def test_rounding_is_half_to_even_like_python_round():
    x = np.array([[0.5], [1.5], [2.5], [-0.5], [-1.5]])
    mesh = BoxMesh(x, 1.0)
    assert dict(mesh) == {(0,): 2, (2,): 2, (-2,): 1}
    assert mesh_sizes(x, [1.0]).tolist() == [3]


def test_negative_zero_and_zero_are_one_box():
    x = np.array([[-0.1, 0.2], [0.1, -0.2], [0.0, 0.0]])
    assert len(BoxMesh(x, 1.0)) == 1
    assert mesh_sizes(x, [1.0]).tolist() == [1]


def test_period_five_orbit_repeated_is_five_boxes():
    # The paper's cheetah: a periodic orbit revisits the same 5 states over and over.
    rng = np.random.default_rng(0)
    orbit = rng.normal(size=(5, 17))
    x = np.tile(orbit, (10_000, 1))
    mesh = BoxMesh(x, 0.01)
    assert len(mesh) == 5
    assert sorted(mesh.values()) == [10_000] * 5
    assert mesh_sizes(x, [0.01]).tolist() == [5]


def test_keys_beyond_exact_float_integers_use_the_exact_fallback():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 4)) * 1e8
    x[::2] = x[1::2]  # pairs of equal states
    ds = [1e-9, 1e-8]  # keys up to ~1e17 > 2**53
    assert mesh_sizes(x, ds).tolist() == [reference_size(x, d) for d in ds] == [150, 150]
    assert len(BoxMesh(x, 1e-9)) == 150


def test_standing_still_is_one_box_at_every_size():
    x = np.full((500, 6), 2.75)
    assert mesh_sizes(x, [1e-9, 1e-3, 1.0, 1e6]).tolist() == [1, 1, 1, 1]


def test_box_mesh_mapping_interface():
    x = np.array([[0.0, 0.0], [0.04, 0.0], [1.0, 1.0]])
    mesh = BoxMesh(x, 0.1)
    assert len(mesh) == 2
    assert mesh[(0, 0)] == 2 and mesh[(10, 10)] == 1
    assert (0, 0) in mesh and (5, 5) not in mesh
    assert list(mesh) == [(0, 0), (10, 10)]  # lexicographic
    np.testing.assert_allclose(mesh.centers(), [[0.0, 0.0], [1.0, 1.0]])


def test_result_shape_follows_box_sizes():
    x = np.arange(10.0)
    assert mesh_sizes(x, 1.0).shape == ()
    assert mesh_sizes(x, 1.0) == 10
    assert mesh_sizes(x, [[1.0, 2.0]]).tolist() == [[10, 5]]  # 0..9 / 2, half to even
    assert mesh_sizes(x, [2.0]).dtype == np.int64


@pytest.mark.parametrize("d", [0.0, -1.0, np.nan, np.inf])
def test_bad_box_size(d):
    with pytest.raises(ValueError, match="box size"):
        mesh_sizes(np.zeros((3, 2)), [d])
    with pytest.raises(ValueError, match="box size"):
        BoxMesh(np.zeros((3, 2)), d)


def test_box_size_too_small_for_the_magnitude():
    with pytest.raises(ValueError, match="overflows"):
        mesh_sizes(np.array([[1e300], [2e300]]), [1e-9])

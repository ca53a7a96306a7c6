"""LinearPolicy and RunningStats: stable merging, the std floor, file formats, shape checks."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from lowdim.policy import LinearPolicy, RunningStats, load_policy


@settings(max_examples=40, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 30), min_size=1, max_size=6),
    offset=st.sampled_from([0.0, 1e6, -3e8]),
    seed=st.integers(0, 2**16),
)
def test_merged_statistics_equal_numpy_on_concatenated_data(sizes, offset, seed):
    rng = np.random.default_rng(seed)
    batches = [offset + rng.normal(0, 1 + i, (n, 3)) for i, n in enumerate(sizes)]
    stats = RunningStats(3, std_floor=1e-12)
    for batch in batches:
        stats.update(batch)
    data = np.concatenate(batches)
    assert stats.count == len(data)
    np.testing.assert_allclose(stats.mean, data.mean(axis=0), rtol=1e-12, atol=1e-9)
    # A large offset is where the naive sum-of-squares formula loses every digit.
    np.testing.assert_allclose(stats.std, np.maximum(data.std(axis=0), 1e-12), rtol=1e-6)


def test_std_floor_and_nan_rows_are_skipped():
    stats = RunningStats(2, std_floor=1e-3)
    assert np.array_equal(stats.std, [1.0, 1.0])  # before any data: identity normalisation
    stats.update(np.array([[5.0, 1.0], [5.0, 3.0], [np.nan, np.nan]]))
    assert stats.count == 2
    np.testing.assert_array_equal(stats.std, [1e-3, 1.0])
    np.testing.assert_array_equal(stats.mean, [5.0, 2.0])


def test_action_formula_and_clipping():
    W = np.array([[2.0, 0.0], [0.0, -1.0]])
    stats = RunningStats(2, count=4.0, mean=np.array([1.0, 2.0]), m2=np.array([16.0, 4.0]))
    policy = LinearPolicy(W, np.array([0.1, 0.0]), stats)
    obs = np.array([[1.0, 3.0], [9.0, 2.0]])
    expected = np.clip((obs - [1.0, 2.0]) / [2.0, 1.0] @ W.T + [0.1, 0.0], -1, 1)
    np.testing.assert_array_equal(policy.act(obs), expected)
    assert policy.act(obs)[1, 0] == 1.0  # clipped


def test_save_load_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    stats = RunningStats(17)
    stats.update(rng.normal(size=(50, 17)))
    policy = LinearPolicy(rng.normal(size=(6, 17)), rng.normal(size=6), stats, "HalfCheetah")
    policy.save(tmp_path / "p.npz")
    with np.load(tmp_path / "p.npz") as data:
        assert {"W", "b", "mean", "std", "env"} <= set(data.files)
        assert str(data["env"]) == "HalfCheetah"
    back = load_policy(tmp_path / "p.npz", env="halfcheetah-v5")
    for name in ("W", "b", "mean", "std"):
        np.testing.assert_array_equal(getattr(back, name), getattr(policy, name))
    assert back.stats.count == stats.count and back.env == "HalfCheetah"


def test_reference_ars_lin_policy_plus_loads(tmp_path):
    rng = np.random.default_rng(2)
    M, mean, std = rng.normal(size=(3, 11)), rng.normal(size=11), rng.uniform(0.5, 2, 11)
    np.savez(tmp_path / "lin_policy_plus.npz", np.asarray([M, mean, std], dtype=object))
    policy = load_policy(tmp_path / "lin_policy_plus.npz", env="Hopper")
    np.testing.assert_array_equal(policy.W, M)
    np.testing.assert_array_equal(policy.b, np.zeros(3))
    np.testing.assert_array_equal(policy.mean, mean)
    np.testing.assert_allclose(policy.std, std, rtol=1e-15)
    assert policy.env == "Hopper"
    # Continuing to train from it (--init) must not throw its normaliser away: one epoch of
    # states far from its mean barely moves it (it once counted as a single state).
    policy.stats.update(rng.normal(loc=10.0, size=(100_000, 11)))
    np.testing.assert_allclose(policy.mean, mean, atol=0.2)


def test_wrong_environment_and_shapes_are_named(tmp_path):
    LinearPolicy.zeros(17, 6, "HalfCheetah").save(tmp_path / "cheetah.npz")
    with pytest.raises(ValueError, match=r"HalfCheetah.*Hopper"):
        load_policy(tmp_path / "cheetah.npz", env="Hopper")
    LinearPolicy.zeros(17, 6, "").save(tmp_path / "anon.npz")
    with pytest.raises(ValueError, match=r"\(6, 17\).*\(3, 11\)"):
        load_policy(tmp_path / "anon.npz", env="Hopper")
    with pytest.raises(ValueError, match=r"b has shape \(2,\)"):
        LinearPolicy(np.zeros((3, 4)), np.zeros(2), RunningStats(4))
    with pytest.raises(ValueError, match="does not exist"):
        load_policy(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="needs W, b, mean, std"):
        load_policy(tmp_path / "other.npz")


def test_unusable_weights_are_refused_with_a_message(tmp_path):
    # Found in review: a 1-D W crashed with IndexError, and a NaN policy passed as --init only
    # failed inside the first epoch, after the run folder had been written.
    good = {"b": np.zeros(3), "mean": np.zeros(11), "std": np.ones(11), "env": np.array("Hopper")}
    np.savez(tmp_path / "vector.npz", W=np.zeros(3), **good)
    with pytest.raises(ValueError, match=r"W must be a matrix .*\(3,\)"):
        load_policy(tmp_path / "vector.npz")
    np.savez(tmp_path / "text.npz", W=np.full((3, 11), "x"), **good)
    with pytest.raises(ValueError, match="W is not a numeric array"):
        load_policy(tmp_path / "text.npz")
    W = np.zeros((3, 11))
    W[1, 2] = np.nan
    np.savez(tmp_path / "nan.npz", W=W, **good)
    with pytest.raises(ValueError, match="NaN or infinite"):
        load_policy(tmp_path / "nan.npz", env="Hopper")

"""Any policy, from Python (issue 21): ``evaluate_policy`` and the robustness study take a
callable ``act(obs) -> actions`` besides a ``LinearPolicy`` (paper Sections 3.4 and 4).

The callables are plain numpy. ``linear_act`` computes the linear policy's action with the very
operations of ``lowdim.envs.rollout`` (``(obs - mean) / std``, ``np.einsum("pao,po->pa")`` on a
contiguous ``(n, act, obs)`` copy of ``W``, ``+ b``, clip), so its results equal the
``LinearPolicy``'s bit for bit; no tolerance is needed. (The same action by another summation,
``z @ W.T`` say, differs in the last bit, and the locomotion tasks amplify that within a few
hundred steps: HalfCheetah's returns then differ by ~100, so no tolerance would be meaningful.)
Rollouts are short (a few episodes of 300 steps).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

import lowdim.robustness as rb
from lowdim.envs import BatchEnv, Push
from lowdim.envs.rollout import rollout_callable
from lowdim.evaluate import evaluate_policy, mean_return, trajectory_dimensions
from lowdim.policy import LinearPolicy, RunningStats

EPISODES, STEPS = 3, 300
FIELDS = ("returns", "lengths", "terminated", "final_x", "lower", "upper", "madogram", "variogram")


def hand_built_policy(n_act, n_obs, env, seed=0):
    rng = np.random.default_rng(seed)
    stats = RunningStats(
        n_obs, count=10.0, mean=rng.normal(0, 0.1, n_obs), m2=rng.uniform(1, 5, n_obs)
    )
    return LinearPolicy(rng.normal(0, 0.5, (n_act, n_obs)), rng.normal(0, 0.1, n_act), stats, env)


HOPPER = hand_built_policy(3, 11, "Hopper")
CHEETAH = hand_built_policy(6, 17, "HalfCheetah", seed=3)


def linear_act(policy, clip=True):
    """``clip(W @ ((obs - mean) / std) + b, -1, 1)`` as a callable (``clip=False``: unclipped)."""
    W, b, mean, std = policy.W, policy.b, policy.mean, policy.std

    def act(obs):
        z = (obs - mean) / std
        batched = np.ascontiguousarray(np.broadcast_to(W, (len(obs), *W.shape)))
        actions = np.einsum("pao,po->pa", batched, z) + b
        return np.clip(actions, -1.0, 1.0) if clip else actions

    return act


def assert_same(got, expected):
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)
    np.testing.assert_array_equal(got.failed, expected.failed)
    assert got.failure_rate == expected.failure_rate
    if expected.failed_authors is None:
        assert got.failed_authors is None
    else:
        np.testing.assert_array_equal(got.failed_authors, expected.failed_authors)
        assert got.reference_final_x == expected.reference_final_x


# --- a callable that is the linear policy gives the linear policy's results ---------------------


@pytest.mark.jitter
@pytest.mark.parametrize(
    ("policy", "disturbance", "profile"),
    [
        (HOPPER, {}, "paper"),
        (HOPPER, {"action_std": 0.1}, "paper"),
        (HOPPER, {"obs_std": 0.05}, "paper"),
        (HOPPER, {"push": Push(50.0, 0.2)}, "paper"),
        (CHEETAH, {"action_std": 0.2}, "authors"),  # noise before the clip, final-x rule
        (CHEETAH, {"obs_std": 0.05}, "authors"),  # the noisy observations are recorded
        (CHEETAH, {"push": Push(50.0, 0.2)}, "authors"),  # held pushes
    ],
    ids=[
        "hopper",
        "hopper-action",
        "hopper-obs",
        "hopper-push",
        "cheetah-action-authors",
        "cheetah-obs-authors",
        "cheetah-push-authors",
    ],
)
def test_a_callable_linear_policy_equals_the_linear_policy_bit_for_bit(
    policy, disturbance, profile
):
    env = policy.env
    kwargs = dict(episodes=EPISODES, steps=STEPS, seed=2, threads=1, profile=profile)
    expected = evaluate_policy(policy, env, **kwargs, **disturbance)
    # The authors' profile adds action noise before the clip: the callable returns W z + b
    # unclipped, as the linear path's expression is before lowdim clips it.
    act = linear_act(policy, clip=profile == "paper")
    got = evaluate_policy(
        act, env, state_mean=policy.mean, state_std=policy.std, **kwargs, **disturbance
    )
    assert_same(got, expected)
    assert np.isfinite(got.lower).all()  # dimensions were measured (and equal)


@pytest.mark.jitter
def test_failures_and_calibration_take_callables():
    act = linear_act(HOPPER)
    kwargs = dict(episodes=EPISODES, steps=100, seed=4)
    expected = rb.failures([HOPPER, HOPPER], "Hopper", "action", 0.1, **kwargs)
    np.testing.assert_array_equal(
        rb.failures([act, HOPPER], "Hopper", "action", 0.1, **kwargs), expected
    )
    np.testing.assert_array_equal(rb.failures(act, "Hopper", "action", 0.1, **kwargs), expected[:1])
    search = dict(max_probes=2, hi=0.2, **kwargs)
    got = rb.calibrate([act], "Hopper", "obs", **search)
    want = rb.calibrate([HOPPER], "Hopper", "obs", **search)
    assert got.probes == want.probes and got.level == want.level
    np.testing.assert_array_equal(got.failed, want.failed)
    assert mean_return(act, "Hopper", episodes=2, steps=100) == mean_return(
        HOPPER, "Hopper", episodes=2, steps=100
    )


# --- what the callable sees, and what its results do not depend on -----------------------------


@pytest.mark.jitter
def test_the_callable_sees_the_raw_noisy_observations_as_a_fresh_float64_batch():
    seen = []

    def act(obs):
        seen.append(obs.copy())
        assert obs.dtype == np.float64 and obs.shape == (EPISODES, 17) and obs.flags.writeable
        actions = linear_act(CHEETAH)(obs)
        obs[:] = 1e6  # its own copy: changing it changes nothing in the simulation
        return actions.astype(np.float32)  # e.g. Stable-Baselines3's dtype: accepted

    kwargs = dict(episodes=EPISODES, steps=50, seed=1, obs_std=0.1, keep_states=True)
    got = evaluate_policy(act, "HalfCheetah", profile="authors", **kwargs)
    # The authors' profile records the noisy observations: exactly what act was given.
    # (50 calls for the disturbed run, then 50 for the undisturbed reference of final-x.)
    assert len(seen) == 100
    np.testing.assert_array_equal(np.stack(seen[:50], axis=1), got.states)
    float32 = evaluate_policy(
        lambda obs: linear_act(CHEETAH)(obs).astype(np.float32).astype(np.float64),
        "HalfCheetah",
        profile="authors",
        **kwargs,
    )
    assert_same(got, float32)


@pytest.mark.jitter
def test_results_do_not_depend_on_the_thread_count():
    act = linear_act(CHEETAH)
    kwargs = dict(episodes=4, steps=STEPS, seed=3, action_std=0.1, push=Push(20.0, 0.2))
    one = evaluate_policy(act, "HalfCheetah", threads=1, **kwargs)
    two = evaluate_policy(act, "HalfCheetah", threads=2, **kwargs)
    assert_same(one, two)


@pytest.mark.jitter
def test_by_default_each_episode_is_normalised_by_its_own_states():
    act = linear_act(HOPPER)
    kwargs = dict(steps=STEPS, seed=5, transient=100, keep_states=True)
    three = evaluate_policy(act, "Hopper", episodes=3, **kwargs)
    for i in range(3):
        states = three.states[i, 100:]  # it kept stepping after a termination (the default)
        z = (states - states.mean(axis=0)) / np.maximum(states.std(axis=0), 1e-8)
        measured = trajectory_dimensions(z)
        assert (three.lower[i], three.upper[i], three.madogram[i], three.variogram[i]) == tuple(
            measured[name] for name in ("lower", "upper", "madogram", "variogram")
        )
    # An episode's result is its own: undisturbed, the first two of three episodes are those of
    # an evaluation of two (reset noise is drawn simulation by simulation), as for a linear policy.
    two = evaluate_policy(act, "Hopper", episodes=2, **kwargs)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(two, name), getattr(three, name)[:2], err_msg=name)


# --- bad input: one clear error ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("policy", "message"),
    [
        (42, "policy must be a LinearPolicy or a callable act(obs) -> actions, got int"),
        ("policy.npz", "load_policy"),
        (np.zeros((6, 17)), "got ndarray"),
    ],
)
def test_a_policy_that_is_no_policy_is_refused_before_simulating(no_simulation, policy, message):
    with pytest.raises(TypeError, match=re.escape(message)):
        evaluate_policy(policy, "HalfCheetah", episodes=2, steps=10)


def test_a_group_with_no_policy_in_it_is_refused_before_simulating(monkeypatch):
    import lowdim.envs

    def boom(*args, **kwargs):
        raise AssertionError("simulated although the input was refusable up front")

    monkeypatch.setattr(lowdim.envs, "BatchEnv", boom)
    for search in (rb.failures, rb.calibrate):
        kwargs = {"level": 0.1} if search is rb.failures else {}
        with pytest.raises(TypeError, match="policy 1 is a int; expected a LinearPolicy"):
            search([linear_act(HOPPER), 3], "Hopper", "action", **kwargs)
        with pytest.raises(TypeError, match="policies must be a list of policies"):
            search(3, "Hopper", "action", **kwargs)


@pytest.mark.parametrize(
    ("state_mean", "state_std", "message"),
    [
        (np.zeros(17), None, "state_mean and state_std together"),
        (np.zeros(11), np.ones(11), r"state_mean has shape \(11,\); .* need \(17,\)"),
        (np.zeros(17), np.zeros(17), "state_std must be > 0"),
        (np.full(17, np.nan), np.ones(17), "state_mean contains NaN"),
    ],
)
def test_bad_state_statistics_are_refused_before_simulating(
    no_simulation, state_mean, state_std, message
):
    with pytest.raises(ValueError, match=message):
        evaluate_policy(
            linear_act(CHEETAH), "HalfCheetah", state_mean=state_mean, state_std=state_std
        )


def nan_at_step(step):
    calls = []

    def act(obs):
        calls.append(1)
        actions = np.zeros((len(obs), 6))
        if len(calls) > step:
            actions[1] = np.nan
        return actions

    return act


@pytest.mark.jitter
@pytest.mark.parametrize(
    ("act", "error", "message"),
    [
        (
            lambda obs: np.zeros(6),
            ValueError,
            r"act returned shape \(6,\) for 2 observations at step 0; expected \(2, 6\)",
        ),
        (
            lambda obs: np.zeros((len(obs), 3)),  # a Hopper policy's actions
            ValueError,
            r"act returned shape \(2, 3\) for 2 observations at step 0; expected \(2, 6\)",
        ),
        (nan_at_step(5), ValueError, r"act returned NaN or inf at step 5 for observation \[1\]"),
        (lambda obs: None, TypeError, "act returned an array of dtype object at step 0"),
        (
            lambda obs: np.zeros((len(obs), 6), dtype=bool),
            TypeError,
            "dtype bool at step 0; expected real numbers",
        ),
        (  # a policy for Hopper's 11 observations, given HalfCheetah's 17
            linear_act(HOPPER),
            ValueError,
            r"act failed on its first observations, shape \(2, 17\) from HalfCheetah .*"
            "is it a policy for HalfCheetah",
        ),
    ],
    ids=["flat", "wrong-env-actions", "nan", "none", "bool", "wrong-env-observations"],
)
def test_a_callable_returning_wrong_actions_is_one_clear_error(act, error, message):
    with pytest.raises(error, match=message):
        evaluate_policy(act, "HalfCheetah", episodes=2, steps=20, obs_std=0.01)


@pytest.mark.jitter
def test_a_callable_failing_later_raises_its_own_error_and_a_calibration_says_where():
    calls = []

    def act(obs):
        calls.append(1)
        if len(calls) > 3:
            raise RuntimeError("policy server went away")
        return np.zeros((len(obs), 3))

    with pytest.raises(RuntimeError, match="policy server went away"):
        evaluate_policy(act, "Hopper", episodes=2, steps=20)
    with pytest.raises(ValueError, match=r"calibrating action noise std at 0\.2: act returned NaN"):
        rb.calibrate(
            [lambda obs: np.full((len(obs), 3), np.nan)], "Hopper", "action", hi=0.2, steps=20
        )
    with pytest.raises(ValueError, match="W has shape"):  # a linear policy for another env
        evaluate_policy(HOPPER, "HalfCheetah", episodes=2, steps=20)


@pytest.mark.jitter
def test_rollout_callable_refuses_what_rollout_would_not_take():
    env = BatchEnv("Hopper", 2, nthread=1)
    with pytest.raises(TypeError, match="act must be a callable"):
        rollout_callable(env, HOPPER, steps=5, rng=np.random.default_rng(0))
    with pytest.raises(TypeError, match=r"unknown options \['stpes'\]"):
        rollout_callable(env, linear_act(HOPPER), stpes=5, rng=np.random.default_rng(0))
    result = rollout_callable(env, linear_act(HOPPER), steps=5, rng=np.random.default_rng(0))
    assert result.returns.shape == (2,)

"""ARS V2-t (paper Section 3.3): the update rule, normalisation, convergence, determinism."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from lowdim.ars import ARSConfig, TrainingDiverged, ars_epoch, epoch_rng
from lowdim.policy import LinearPolicy, RunningStats
from lowdim.postprocess import make_postprocessor
from test_ars_fakes import LinearQuadratic, lq_rollout

IDENTITY = make_postprocessor("identity")


def lq_cost(env, W_eff, b_eff, n=200):
    """Mean cost of u = W_eff x + b_eff from fixed initial states (no normalisation)."""
    init = np.random.default_rng(123).normal(0, env.init_std, (n, env.obs_dim))
    res = lq_rollout(
        env,
        W_eff,
        b_eff,
        np.zeros(2),
        np.ones(2),
        steps=100,
        rng=np.random.default_rng(5),
        init=init,
    )
    return -res.returns.mean()


def test_converges_near_the_lqr_optimum():
    env = LinearQuadratic(nsim=16)
    K = env.lqr_gain()
    config = ARSConfig(step_size=0.02, noise=0.05, directions=8, top=4, rollout_steps=100)
    policy = LinearPolicy.zeros(2, 1)
    for epoch in range(300):
        policy, _ = ars_epoch(
            policy, env, IDENTITY, config, epoch_rng(0, epoch), rollout_fn=lq_rollout
        )
    W_eff = policy.W / policy.std  # the gain on raw states
    b_eff = policy.b - W_eff @ policy.mean
    optimum, start = lq_cost(env, -K, np.zeros(1)), lq_cost(env, np.zeros((1, 2)), np.zeros(1))
    learned = lq_cost(env, W_eff, b_eff)
    assert start > 100 * optimum
    assert learned < 1.05 * optimum
    assert np.linalg.norm(W_eff + K) < 0.25 * np.linalg.norm(K)


class RecordingRollout:
    """Returns a known function of the weights and records what ARS passed in."""

    def __init__(self, gradient, n_obs, steps=5):
        self.gradient, self.n_obs, self.steps, self.calls = gradient, n_obs, steps, []

    def __call__(self, env, W, b, mean, std, *, steps, rng, record_states=False, **_):
        theta = np.concatenate([W, b[:, :, None]], axis=2)
        returns = np.einsum("pij,ij->p", theta, self.gradient) ** 3  # nonlinear: ranking matters
        P = len(W)
        states = rng.normal(3.0, 2.0, (P, steps, self.n_obs))
        self.calls.append(SimpleNamespace(mean=mean.copy(), std=std.copy(), states=states))
        return SimpleNamespace(
            returns=returns,
            lengths=np.full(P, steps),
            terminated=np.zeros(P, bool),
            states=states,
            final_x=np.zeros(P),
            steps_taken=P * steps,
        )


def test_update_rule_matches_the_algorithm_written_out():
    n_act, n_obs, N, b = 2, 3, 7, 3
    gradient = np.random.default_rng(9).normal(size=(n_act, n_obs + 1))
    fake = RecordingRollout(gradient, n_obs)
    config = ARSConfig(step_size=0.1, noise=0.2, directions=N, top=b, rollout_steps=5)
    stats = RunningStats(n_obs)
    stats.update(np.random.default_rng(1).normal(size=(20, n_obs)))
    policy = LinearPolicy(np.ones((n_act, n_obs)), np.full(n_act, 0.5), stats.copy())
    new, metrics = ars_epoch(policy, None, IDENTITY, config, epoch_rng(4, 2), rollout_fn=fake)

    # The same epoch, one direction at a time (Mania et al. 2018, Algorithm 2, V2-t).
    rng = epoch_rng(4, 2)
    theta = np.concatenate([policy.W, policy.b[:, None]], axis=1)
    deltas = rng.standard_normal((N, *theta.shape))

    def reward(t):
        return float(np.sum(t * gradient) ** 3)

    r_plus = np.array([reward(theta + config.noise * d) for d in deltas])
    r_minus = np.array([reward(theta - config.noise * d) for d in deltas])
    top = sorted(range(N), key=lambda k: -max(r_plus[k], r_minus[k]))[:b]
    sigma_r = np.std([*r_plus[top], *r_minus[top]])
    step = sum((r_plus[k] - r_minus[k]) * deltas[k] for k in top)
    expected = theta + config.step_size / (b * sigma_r) * step
    np.testing.assert_allclose(new.W, expected[:, :n_obs], rtol=1e-12)
    np.testing.assert_allclose(new.b, expected[:, n_obs], rtol=1e-12)
    assert metrics["sigma_r"] == pytest.approx(sigma_r, rel=1e-12)

    # Every rollout acted with the statistics from before the epoch ...
    np.testing.assert_array_equal(fake.calls[0].mean, policy.mean)
    np.testing.assert_array_equal(fake.calls[0].std, policy.std)
    # ... and every state of the 2N rollouts then entered the running statistics.
    merged = stats.copy()
    merged.update(fake.calls[0].states.reshape(-1, n_obs))
    assert new.stats.count == 20 + 2 * N * 5
    np.testing.assert_allclose(new.stats.mean, merged.mean, rtol=1e-12)
    np.testing.assert_allclose(new.stats.m2, merged.m2, rtol=1e-12)


def test_no_bias_keeps_b_and_equal_returns_take_no_step():
    fake = RecordingRollout(np.zeros((1, 3)), 2)
    config = ARSConfig(directions=4, top=2, rollout_steps=3, bias=False)
    policy = LinearPolicy(np.ones((1, 2)), np.array([0.3]), RunningStats(2))
    new, metrics = ars_epoch(policy, None, IDENTITY, config, epoch_rng(0, 0), rollout_fn=fake)
    np.testing.assert_array_equal(new.W, policy.W)  # sigma_R = 0: no signal, no step
    np.testing.assert_array_equal(new.b, policy.b)
    assert metrics["step_norm"] == 0.0


def test_same_seed_gives_identical_epochs_and_other_epochs_differ():
    env = LinearQuadratic(nsim=8)
    config = ARSConfig(directions=4, top=2, rollout_steps=20)
    start = LinearPolicy.zeros(2, 1)
    a, ma = ars_epoch(start, env, IDENTITY, config, epoch_rng(3, 5), rollout_fn=lq_rollout)
    b, mb = ars_epoch(start, env, IDENTITY, config, epoch_rng(3, 5), rollout_fn=lq_rollout)
    c, _ = ars_epoch(start, env, IDENTITY, config, epoch_rng(3, 6), rollout_fn=lq_rollout)
    assert ma == mb
    np.testing.assert_array_equal(a.W, b.W)
    np.testing.assert_array_equal(a.stats.m2, b.stats.m2)
    assert not np.array_equal(a.W, c.W)


def test_non_finite_returns_raise_training_diverged():
    env = LinearQuadratic(nsim=8, nan_after_norm=0.0)
    config = ARSConfig(directions=4, top=2, rollout_steps=5)
    with pytest.raises(TrainingDiverged, match="NaN or infinity"):
        ars_epoch(
            LinearPolicy.zeros(2, 1), env, IDENTITY, config, epoch_rng(0, 0), rollout_fn=lq_rollout
        )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"directions": 5, "top": 6}, r"top \(b=6\) must be at most directions \(N=5\)"),
        ({"step_size": -0.02}, "step_size must be a finite number > 0"),
        ({"noise": 0.0}, "noise must be a finite number > 0"),
        ({"step_size": float("nan")}, "step_size"),
        ({"directions": 0}, "directions must be an integer >= 1"),
        ({"rollout_steps": 0}, "rollout_steps"),
    ],
)
def test_bad_hyper_parameters_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ARSConfig(**kwargs).validate()


def test_paper_defaults():
    c = ARSConfig()
    assert (c.step_size, c.noise, c.directions, c.top, c.rollout_steps, c.bias) == (
        0.02,
        0.025,
        50,
        20,
        1000,
        True,
    )


def test_post_processor_sees_each_rollouts_states_normalised_with_the_epoch_snapshot():
    # DESIGN.md: dimensions are measured on states normalised with the policy's statistics.
    from lowdim.postprocess import PostProcessor

    class Recording(PostProcessor):
        name = "recording"

        def __init__(self):
            self.seen = []

        def dimension(self, states, terminated):
            self.seen.append((states.copy(), terminated))
            return 2.0

    n_obs, N = 3, 4
    fake = RecordingRollout(np.zeros((1, n_obs + 1)), n_obs, steps=6)
    lengths = np.array([6, 2, 6, 6, 3, 6, 6, 6])

    def shortened(*args, **kwargs):
        res = fake(*args, **kwargs)
        res.lengths, res.terminated = lengths, lengths < 6
        return res

    stats = RunningStats(n_obs)
    stats.update(np.random.default_rng(2).normal(5.0, 3.0, (40, n_obs)))
    policy = LinearPolicy(np.ones((1, n_obs)), np.zeros(1), stats)
    post = Recording()
    config = ARSConfig(directions=N, top=2, rollout_steps=6)
    _, metrics = ars_epoch(policy, None, post, config, epoch_rng(0, 0), rollout_fn=shortened)
    states = fake.calls[0].states
    assert len(post.seen) == 2 * N and metrics["dim_mean"] == 2.0
    for k, (seen, terminated) in enumerate(post.seen):
        expected = (states[k, : lengths[k]] - policy.mean) / policy.std
        np.testing.assert_array_equal(seen, expected)
        assert terminated == (lengths[k] < 6)

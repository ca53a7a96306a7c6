"""Actions are clipped to the actuators' control range (Gymnasium's action space), not to
[-1, 1]: Humanoid's is [-0.4, 0.4], and a linear policy's saturated action must cost what
Gymnasium charges for the action it clamps to."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from lowdim.envs import BatchEnv, rollout
from lowdim.envs.rollout import action_bounds
from lowdim.envs.specs import known_mujoco_warnings_dropped

STEPS = 40


def test_bounds_of_each_task():
    for name in ("HalfCheetah", "Hopper", "Walker2d", "Swimmer", "Ant"):
        assert action_bounds(BatchEnv(name, 1)) == (-1.0, 1.0)  # the scalar, exact path
    low, high = action_bounds(BatchEnv("Humanoid", 1))
    assert np.all(low == -0.4) and np.all(high == 0.4) and low.shape == (17,)


@pytest.mark.jitter
@pytest.mark.parametrize("threads", [1, 2])
def test_humanoid_saturated_policy_equals_gymnasium_with_its_action_space(threads):
    """W large enough that most actions saturate: lowdim's returns equal a Gymnasium loop that
    clips to env.action_space, and differ from one that clips to [-1, 1] (the old rule)."""
    env = BatchEnv("Humanoid", 2, nthread=threads)
    rng = np.random.default_rng(7)
    W = 3.0 * rng.standard_normal((2, env.act_dim, env.obs_dim))
    b = np.zeros((2, env.act_dim))
    mean, std = np.zeros((2, env.obs_dim)), np.ones((2, env.obs_dim))
    ours = rollout(env, W, b, mean, std, steps=STEPS, rng=np.random.default_rng(3))

    def gymnasium_returns(low: float, high: float) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with known_mujoco_warnings_dropped():
                envs = [gym.make("Humanoid-v5").unwrapped for _ in range(2)]
        shared = np.random.default_rng(3)
        returns = np.zeros(2)
        for genv in envs:
            genv.np_random = shared  # the draws of BatchEnv.reset, in simulation order
            genv.reset()
        for p, genv in enumerate(envs):
            obs = genv._get_obs()
            for _ in range(STEPS):
                obs, reward, terminated, _, _ = genv.step(np.clip(W[p] @ obs + b[p], low, high))
                returns[p] += reward
                if terminated:
                    break
        return returns

    space = gym.make("Humanoid-v5").action_space
    assert np.allclose(space.low, -0.4) and np.allclose(space.high, 0.4)
    expected = gymnasium_returns(-0.4, 0.4)
    np.testing.assert_allclose(ours.returns, expected, rtol=1e-9, atol=1e-9)
    assert not np.allclose(ours.returns, gymnasium_returns(-1.0, 1.0), rtol=1e-6)

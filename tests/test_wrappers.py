"""PostProcessReward: an episode's rewards sum to the post-processed return."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from lowdim.policy import RunningStats
from lowdim.postprocess import make_postprocessor
from lowdim.wrappers import PostProcessReward


def play(env, seed):
    """One episode with random actions: the rewards paid, the raw ones (info) and final info."""
    obs, _ = env.reset(seed=seed)
    observed, paid = [obs], []
    while True:
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        paid.append(reward)
        if terminated or truncated:
            return np.array(observed), np.array(paid), terminated, info
        observed.append(obs)


def make(name, steps, post, **kwargs):
    env = gym.make(f"{name}-v5", max_episode_steps=steps)
    env.action_space.seed(0)
    return PostProcessReward(env, post, **kwargs)


@pytest.mark.jitter
def test_identity_changes_nothing():
    plain = gym.make("HalfCheetah-v5", max_episode_steps=50)
    plain.action_space.seed(0)
    wrapped = make("HalfCheetah", 50, "identity")
    _, raw, _, _ = play(plain, seed=3)
    _, paid, _, info = play(wrapped, seed=3)
    np.testing.assert_array_equal(paid, raw)
    assert info["dimension"] == 1.0 and info["post_return"] == pytest.approx(raw.sum())


@pytest.mark.jitter
def test_rewards_sum_to_the_post_processed_return_and_the_difference_is_paid_last():
    mean, std = np.zeros(17), np.full(17, 2.0)
    env = make("HalfCheetah", 260, "lower-mesh", normalizer=(mean, std))
    env.post.transient = 50
    states, paid, terminated, info = play(env, seed=1)
    assert len(states) == 260 and not terminated
    expected_dim = make_postprocessor("lower-mesh", transient=50).dimension(
        (states - mean) / std, False
    )
    assert info["dimension"] == expected_dim
    assert paid.sum() == pytest.approx(info["return"] / expected_dim, rel=1e-12)
    # Only the last step's reward differs from the environment's.
    plain = gym.make("HalfCheetah-v5", max_episode_steps=260)
    plain.action_space.seed(0)
    _, raw, _, _ = play(plain, seed=1)
    np.testing.assert_array_equal(paid[:-1], raw[:-1])
    assert paid[-1] == pytest.approx(raw[-1] + info["post_return"] - raw.sum())


@pytest.mark.jitter
def test_terminated_episode_gets_the_worst_mesh_dimension():
    env = make("Hopper", 1000, "lower-mesh")
    _, paid, terminated, info = play(env, seed=0)
    assert terminated  # random actions topple the hopper
    assert info["dimension"] == 11 / 2
    assert paid.sum() == pytest.approx(info["return"] / 5.5)


@pytest.mark.jitter
def test_running_normalizer_uses_earlier_episodes_only():
    env = make("HalfCheetah", 30, "madogram")
    first, _, _, info1 = play(env, seed=0)
    # The first episode is measured before any statistics: raw states.
    assert info1["dimension"] == make_postprocessor("madogram").dimension(first, False)
    second, _, _, info2 = play(env, seed=1)
    stats = RunningStats(17)
    stats.update(first)
    expected = make_postprocessor("madogram").dimension((second - stats.mean) / stats.std, False)
    assert info2["dimension"] == expected


def test_bad_normalizer_and_unknown_post_processor():
    with pytest.raises(ValueError, match="unknown post-processor"):
        make("Hopper", 10, "fractal")
    with pytest.raises(ValueError, match=r"\(11,\)"):
        make("Hopper", 10, "identity", normalizer=(np.zeros(3), np.ones(3)))


@pytest.mark.jitter
@pytest.mark.filterwarnings("ignore:.*(unwrapped version|infinity).*:UserWarning")
def test_check_env_accepts_the_wrapper():
    from gymnasium.utils.env_checker import check_env

    env = PostProcessReward(gym.make("Hopper-v5", max_episode_steps=300), "lower-mesh")
    check_env(env, skip_render_check=True)  # raises on a failed check


@pytest.mark.jitter
def test_spec_make_recreates_an_equal_wrapper():
    mean, std = np.zeros(11), np.full(11, 3.0)
    env = PostProcessReward(gym.make("Hopper-v5"), "madogram", normalizer=(mean, std))
    again = env.spec.make()
    assert isinstance(again, PostProcessReward)
    assert again.post.name == "madogram" and again.spec.id == "Hopper-v5"
    np.testing.assert_array_equal(again._fixed[0], mean)
    np.testing.assert_array_equal(again._fixed[1], std)
    # Equal wrappers pay equal rewards on the same episode.
    env.action_space.seed(4)
    first = play(env, seed=2)
    again.action_space.seed(4)
    second = play(again, seed=2)
    np.testing.assert_array_equal(first[1], second[1])
    assert first[3]["post_return"] == second[3]["post_return"]


@pytest.mark.jitter
def test_vector_env_of_wrapped_envs_pays_the_single_env_post_returns():
    seeds, steps = [5, 6], 120

    def wrapped():
        return PostProcessReward(gym.make("HalfCheetah-v5", max_episode_steps=steps), "madogram")

    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(steps, len(seeds), 6))
    single = []
    for i, seed in enumerate(seeds):
        env = wrapped()
        env.reset(seed=seed)
        for t in range(steps):
            *_, info = env.step(actions[t, i])
        single.append(info["post_return"])
    vec = gym.vector.SyncVectorEnv([wrapped for _ in seeds])
    vec.reset(seed=seeds)
    paid = np.zeros(len(seeds))
    for t in range(steps):
        _, reward, terminated, truncated, infos = vec.step(actions[t])
        paid += reward
    assert truncated.all() and not terminated.any()
    np.testing.assert_array_equal(infos["post_return"], single)
    np.testing.assert_allclose(paid, single, rtol=1e-12)

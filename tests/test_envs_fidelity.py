"""lowdim.envs equals Gymnasium v5 step for step: observations, rewards, termination, resets."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from lowdim.envs import ENV_NAMES, BatchEnv, env_spec, rollout
from lowdim.envs.bench import raw_observation
from lowdim.envs.specs import known_mujoco_warnings_dropped

pytestmark = pytest.mark.jitter

TOL = 1e-10
STEPS = 300


def gym_envs(name: str, n: int, seed: int = 0) -> tuple[list, np.ndarray, np.ndarray]:
    """``n`` unwrapped Gymnasium v5 envs reset with seeds ``seed..``; their qpos and qvel."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with known_mujoco_warnings_dropped():
            envs = [gym.make(f"{name}-v5").unwrapped for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    qpos = np.array([env.data.qpos.copy() for env in envs])
    qvel = np.array([env.data.qvel.copy() for env in envs])
    return envs, qpos, qvel


def gym_step(env, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
    obs, reward, terminated, truncated, _ = env.step(action)
    assert not truncated
    return obs, reward, terminated


def linear_action(W, b, mean, std, obs):
    """The rollout's action expression, for one policy (a batch of one)."""
    z = ((obs - mean) / std)[None]
    return np.clip(np.einsum("pao,po->pa", W[None], z)[0] + b, -1.0, 1.0)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_spec_matches_gymnasium(name):
    spec = env_spec(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with known_mujoco_warnings_dropped():
            env = gym.make(spec.gymnasium_id).unwrapped
    assert env.observation_space.shape == (spec.obs_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    assert env.frame_skip == spec.frame_skip
    assert env.dt == spec.dt
    assert env.fullpath.endswith(spec.xml_file)
    assert env.model.body(spec.torso_body).id == 1
    b = BatchEnv(name, 1, 1)
    assert b.model.opt.timestep == env.model.opt.timestep
    assert np.array_equal(b.model.qpos0, env.init_qpos)
    # the benchmark's raw loop reads the observation straight from the state rows
    b.reset(np.random.default_rng(0))
    raw = raw_observation(b)
    assert np.shares_memory(raw, b.batch.state)
    assert np.array_equal(raw[:, : b.model.nq - 1], b.obs[:, : b.model.nq - 1])
    assert np.array_equal(raw[:, b.model.nq - 1 :], b.qvel)


@pytest.mark.parametrize("nthread", [1, 2])
@pytest.mark.parametrize("name", ENV_NAMES)
def test_random_actions_equal_gymnasium(name, nthread):
    """Same initial states and actions (some outside [-1, 1]): same obs, rewards and flags,
    every step; terminated simulations keep stepping here, as Gymnasium's unwrapped env does."""
    n = 3
    envs, qpos, qvel = gym_envs(name, n)
    batch = BatchEnv(name, n, nthread)
    obs = batch.set_state(qpos, qvel)
    assert np.abs(obs - np.array([e._get_obs() for e in envs])).max() <= TOL
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, (STEPS, n, batch.act_dim))
    n_terminated = 0
    for t in range(STEPS):
        obs, reward, terminated = batch.step(actions[t], stop_terminated=False)
        for i, env in enumerate(envs):
            g_obs, g_reward, g_terminated = gym_step(env, actions[t, i])
            assert np.abs(obs[i] - g_obs).max() <= TOL, (t, i)
            assert abs(reward[i] - g_reward) <= TOL, (t, i)
            assert terminated[i] == g_terminated, (t, i)
            n_terminated += g_terminated
    assert np.array_equal(batch.x_position, [e.data.qpos[0] for e in envs])
    # random actions topple Hopper and Walker2d: the flags were exercised
    assert (n_terminated > 0) == env_spec(name).terminates


@pytest.mark.parametrize("name", ENV_NAMES)
def test_linear_policies_equal_gymnasium(name):
    """rollout of 3 different linear policies == 3 Gymnasium episodes driven by them."""
    n, steps, return_steps = 3, STEPS, 250
    envs, qpos, qvel = gym_envs(name, n, seed=10)
    spec = env_spec(name)
    rng = np.random.default_rng(2)
    W = 0.3 * rng.standard_normal((n, spec.act_dim, spec.obs_dim))
    b = 0.1 * rng.standard_normal((n, spec.act_dim))
    mean = 0.1 * rng.standard_normal((n, spec.obs_dim))
    std = rng.uniform(0.5, 2.0, (n, spec.obs_dim))
    batch = BatchEnv(name, n, 2)
    res = rollout(
        batch,
        W,
        b,
        mean,
        std,
        steps=steps,
        rng=np.random.default_rng(0),
        record_states=True,
        continue_after_termination=True,
        return_steps=return_steps,
        init_qpos=qpos,
        init_qvel=qvel,
    )
    for i, env in enumerate(envs):
        obs, ret, length, done = env._get_obs(), 0.0, steps, False
        for t in range(steps):
            assert np.abs(res.states[i, t] - obs).max() <= TOL, (t, i)
            obs, reward, terminated = gym_step(env, linear_action(W[i], b[i], mean[i], std[i], obs))
            if not done and t < return_steps:
                ret += reward
            if terminated and not done:
                length, done = t + 1, True
        assert abs(res.returns[i] - ret) <= TOL * max(1.0, abs(ret))
        assert res.lengths[i] == length
        assert res.terminated[i] == done
        assert res.final_x[i] == env.data.qpos[0]
    assert res.steps_taken == n * steps


@pytest.mark.parametrize("name", ["Hopper", "Walker2d", "Ant", "Humanoid"])
def test_terminated_sims_stop_and_threads_do_not_matter(name):
    """Active mask: terminated simulations freeze (NaN states after; Ant's and Humanoid's
    cfrc_ext loop skips them), equal at 1 or 2 threads."""
    spec, n = env_spec(name), 8
    rng = np.random.default_rng(3)
    W = 0.5 * rng.standard_normal((n, spec.act_dim, spec.obs_dim))
    runs = []
    for nthread in (1, 2):
        env = BatchEnv(name, n, nthread)
        runs.append(
            rollout(
                env,
                W,
                np.zeros(spec.act_dim),
                np.zeros(spec.obs_dim),
                np.ones(spec.obs_dim),
                steps=200,
                rng=np.random.default_rng(4),
                record_states=True,
            )
        )
        # a terminated sim is no longer active and was not stepped further
        assert np.array_equal(env.active, ~runs[-1].terminated)
    one, two = runs
    for field in ("returns", "lengths", "terminated", "final_x"):
        assert np.array_equal(getattr(one, field), getattr(two, field)), field
    assert np.array_equal(one.states, two.states, equal_nan=True)
    assert one.terminated.any() and one.steps_taken == one.lengths.sum() < n * 200
    for p in range(n):
        assert np.isfinite(one.states[p, : one.lengths[p]]).all()
        assert np.isnan(one.states[p, one.lengths[p] :]).all()
    # the frozen sims' returns equal a continue-after-termination run cut at termination
    env = BatchEnv(name, n, 2)
    cont = rollout(
        env,
        W,
        np.zeros(spec.act_dim),
        np.zeros(spec.obs_dim),
        np.ones(spec.obs_dim),
        steps=200,
        rng=np.random.default_rng(4),
        record_states=True,
        continue_after_termination=True,
    )
    assert np.array_equal(cont.returns, one.returns)
    assert np.array_equal(cont.lengths, one.lengths)
    for p in range(n):
        assert np.array_equal(cont.states[p, : one.lengths[p]], one.states[p, : one.lengths[p]])


@pytest.mark.parametrize("name", ENV_NAMES)
def test_reset_equals_gymnasium_resets_with_the_same_generator(name):
    n = 4
    batch = BatchEnv(name, n, 1)
    obs = batch.reset(np.random.default_rng(7))
    envs, _, _ = gym_envs(name, n)
    shared = np.random.default_rng(7)
    for i, env in enumerate(envs):
        env.np_random = shared  # Gymnasium draws reset noise from env.np_random
        g_obs, _ = env.reset()
        assert np.array_equal(obs[i], g_obs)
        assert np.array_equal(batch.qpos[i], env.data.qpos)
        assert np.array_equal(batch.qvel[i], env.data.qvel)


@pytest.mark.parametrize("name", ENV_NAMES)
def test_reset_noise_distribution(name):
    spec, n = env_spec(name), 4000
    env = BatchEnv(name, n, 2)
    env.reset(np.random.default_rng(11))
    s = spec.reset_noise_scale
    dq = env.qpos - env.model.qpos0
    dv = env.qvel
    uniform_sd = s / np.sqrt(3.0)
    assert (np.abs(dq) <= s).all() and (np.abs(dq).max(axis=0) > 0.99 * s).all()
    assert np.abs(dq.mean(axis=0)).max() < 4 * uniform_sd / np.sqrt(n)
    assert np.allclose(dq.std(axis=0), uniform_sd, rtol=0.05)
    if spec.qvel_noise == "normal":  # HalfCheetah: s * N(0, 1)
        assert np.allclose(dv.std(axis=0), s, rtol=0.05)
        assert (np.abs(dv).max(axis=0) > 3 * s).all()
        kurtosis = ((dv / dv.std(axis=0)) ** 4).mean(axis=0)
        assert np.allclose(kurtosis, 3.0, atol=0.4)
    else:
        assert (np.abs(dv) <= s).all()
        assert np.allclose(dv.std(axis=0), uniform_sd, rtol=0.05)
    assert np.abs(dv.mean(axis=0)).max() < 4 * dv.std() / np.sqrt(n)
    # every simulation's draw differs (no shared noise)
    assert len(np.unique(dq[:, 0])) == n


# One edit of Gymnasium's reset state per case: (qpos or qvel, index, added value) and the
# health checks it fails after one zero-action step (empty: still healthy).
HEALTH_CASES = {
    "Hopper": [
        ("qvel", 5, 50.0, set()),
        ("qpos", 1, -0.6, {"z_low"}),
        ("qpos", 2, 0.21, {"angle_high"}),
        ("qpos", 2, -0.21, {"angle_low"}),
        ("qvel", 5, 300.0, {"state_high"}),  # the unclipped qvel: the observation shows 10
        ("qvel", 5, -300.0, {"state_low"}),
    ],
    "Walker2d": [
        ("qvel", 5, 50.0, set()),
        ("qpos", 1, -0.5, {"z_low"}),
        ("qpos", 1, 0.8, {"z_high"}),
        ("qpos", 2, 1.1, {"angle_high"}),
        ("qpos", 2, -1.1, {"angle_low"}),
    ],
}


def failed_health_checks(env) -> set[str]:
    """Which of Gymnasium's health checks the env's current state fails."""
    z, angle = env.data.qpos[1:3]
    (z_lo, z_hi), (a_lo, a_hi) = env._healthy_z_range, env._healthy_angle_range
    failed = {"z_low": not z > z_lo, "z_high": not z < z_hi}
    failed |= {"angle_low": not angle > a_lo, "angle_high": not angle < a_hi}
    if hasattr(env, "_healthy_state_range"):
        lo, hi = env._healthy_state_range
        state = env.state_vector()[2:]
        failed |= {"state_low": not (state > lo).all(), "state_high": not (state < hi).all()}
    return {check for check, fails in failed.items() if fails}


@pytest.mark.parametrize("name", list(HEALTH_CASES))
def test_each_health_check_terminates_as_in_gymnasium(name):
    """States that fail exactly one of Gymnasium's health checks (z, angle, Hopper's state
    range, each bound) terminate here too, with the same reward; the others do not."""
    cases = HEALTH_CASES[name]
    envs, qpos, qvel = gym_envs(name, len(cases))
    for i, (field, index, delta, _) in enumerate(cases):
        (qpos if field == "qpos" else qvel)[i, index] += delta
    batch = BatchEnv(name, len(cases), 2)
    batch.set_state(qpos, qvel)
    actions = np.zeros((len(cases), batch.act_dim))
    _, reward, terminated = batch.step(actions)
    for i, env in enumerate(envs):
        env.set_state(qpos[i], qvel[i])
        _, g_reward, g_terminated = gym_step(env, actions[i])
        assert failed_health_checks(env) == cases[i][3], cases[i]  # the case isolates its check
        assert terminated[i] == g_terminated == bool(cases[i][3]), cases[i]
        assert abs(reward[i] - g_reward) <= TOL, cases[i]
    assert np.array_equal(batch.active, ~terminated)

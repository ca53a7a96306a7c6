"""lowdim.envs' Gymnasium v4 models (``"<Env>-v4"``) equal ``gym.make("<Env>-v4")`` step for
step, bit for bit, and differ from v5 exactly where Gymnasium's v4 and v5 differ (issue 8 item 10):
the healthy reward paid on the terminating step, and Walker2d's right-foot friction."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from lowdim.envs import ENV_NAMES, BatchEnv, canonical_env_name, env_spec, rollout
from lowdim.envs.specs import known_mujoco_warnings_dropped

V4 = [f"{name}-v4" for name in ENV_NAMES]
STEPS = 300


def make(env_id: str):
    """Unwrapped ``gym.make(env_id)``: v4 warns that it is out of date (deliberate here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "The environment Hopper-v4 is out of date"
        with known_mujoco_warnings_dropped():
            return gym.make(env_id).unwrapped


def gym_envs(env_id: str, n: int, seed: int = 0) -> tuple[list, np.ndarray, np.ndarray]:
    envs = [make(env_id) for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=seed + i)
    qpos = np.array([env.data.qpos.copy() for env in envs])
    qvel = np.array([env.data.qvel.copy() for env in envs])
    return envs, qpos, qvel


def test_names_select_the_version_and_plain_names_stay_v5():
    for name in ENV_NAMES:
        assert canonical_env_name(name) == canonical_env_name(f"{name.lower()}-V5") == name
        assert canonical_env_name(f"{name.upper()}-v4") == f"{name}-v4"
        v5, v4 = env_spec(name), env_spec(f"{name}-v4")
        assert (v5.gymnasium_id, v4.gymnasium_id) == (f"{name}-v5", f"{name}-v4")
        assert (v5.task, v5.version, v4.task, v4.version) == (name, 5, name, 4)
        assert env_spec(v4.name) is v4 and env_spec(v5.name) is v5  # the name round-trips
    for bad in ("Hopper-v3", "Hopper-v", "Hopper-v45", "-v4", "v4"):
        with pytest.raises(ValueError, match="HalfCheetah, Hopper, Walker2d"):
            canonical_env_name(bad)


@pytest.mark.parametrize("env_id", V4)
def test_v4_spec_matches_gymnasium_v4(env_id):
    spec, env = env_spec(env_id), make(env_id)
    assert env.observation_space.shape == (spec.obs_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    assert (env.frame_skip, env.dt) == (spec.frame_skip, spec.dt)
    assert env.fullpath.endswith("/" + spec.xml_file)
    assert env._reset_noise_scale == spec.reset_noise_scale
    assert env._ctrl_cost_weight == spec.ctrl_cost_weight
    if spec.terminates:
        assert env._healthy_z_range == spec.healthy_z_range
        assert env._healthy_angle_range == spec.healthy_angle_range
        assert getattr(env, "_healthy_state_range", None) == spec.healthy_state_range
    batch = BatchEnv(env_id, 1, 1)
    assert batch.spec is spec
    assert np.array_equal(batch.model.qpos0, env.init_qpos)
    assert np.array_equal(batch.model.geom_friction, env.model.geom_friction)


def test_walker2d_v4_is_the_v2_era_model():
    """v4's right foot slides (friction 0.9), v5's grips like the left (1.9); nothing else."""
    v4, v5 = BatchEnv("Walker2d-v4", 1, 1).model, BatchEnv("Walker2d", 1, 1).model
    foot, left = v4.geom("foot_geom").id, v4.geom("foot_left_geom").id
    assert (v4.geom_friction[foot, 0], v5.geom_friction[foot, 0]) == (0.9, 1.9)
    assert v4.geom_friction[left, 0] == v5.geom_friction[left, 0] == 1.9
    differs = np.flatnonzero((v4.geom_friction != v5.geom_friction).any(axis=1))
    assert differs.tolist() == [foot]
    for name in ("HalfCheetah", "Hopper"):  # same XML in both versions
        assert env_spec(f"{name}-v4").xml_file == env_spec(name).xml_file


@pytest.mark.jitter
@pytest.mark.parametrize("env_id", V4)
def test_v4_random_actions_equal_gymnasium_v4_bit_for_bit(env_id):
    """Same initial states, same actions (some outside [-1, 1]): obs, reward and termination equal
    bit for bit at every step, terminated simulations stepping on as Gymnasium's unwrapped env."""
    n = 3
    envs, qpos, qvel = gym_envs(env_id, n)
    batch = BatchEnv(env_id, n, 2)
    obs = batch.set_state(qpos, qvel)
    assert np.array_equal(obs, [env._get_obs() for env in envs])
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, (STEPS, n, batch.act_dim))
    n_terminated = 0
    for t in range(STEPS):
        obs, reward, terminated = batch.step(actions[t], stop_terminated=False)
        for i, env in enumerate(envs):
            g_obs, g_reward, g_terminated, truncated, _ = env.step(actions[t, i])
            assert not truncated
            assert np.array_equal(obs[i], g_obs), (t, i)
            assert reward[i] == g_reward, (t, i)
            assert terminated[i] == g_terminated, (t, i)
            n_terminated += g_terminated
    assert (n_terminated > 0) == env_spec(env_id).terminates  # the v4 healthy rule was exercised


@pytest.mark.jitter
@pytest.mark.parametrize("env_id", V4)
def test_v4_linear_policy_rollout_equals_gymnasium_v4(env_id):
    """rollout on a v4 env == Gymnasium v4 episodes driven by the same linear policies."""
    n, steps = 2, 200
    spec = env_spec(env_id)
    envs, qpos, qvel = gym_envs(env_id, n, seed=10)
    rng = np.random.default_rng(2)
    W = 0.3 * rng.standard_normal((n, spec.act_dim, spec.obs_dim))
    b = 0.1 * rng.standard_normal((n, spec.act_dim))
    res = rollout(
        BatchEnv(env_id, n, 2),
        W,
        b,
        np.zeros(spec.obs_dim),
        np.ones(spec.obs_dim),
        steps=steps,
        rng=np.random.default_rng(0),
        record_states=True,
        continue_after_termination=True,
        init_qpos=qpos,
        init_qvel=qvel,
    )
    for i, env in enumerate(envs):
        obs, ret, done = env._get_obs(), 0.0, False
        for t in range(steps):
            assert np.array_equal(res.states[i, t], obs), (t, i)
            action = np.clip(np.einsum("ao,o->a", W[i], obs) + b[i], -1.0, 1.0)
            obs, reward, terminated, _, _ = env.step(action)
            ret += 0.0 if done else reward
            done |= terminated
        assert abs(res.returns[i] - ret) <= 1e-10 * max(1.0, abs(ret))
        assert res.terminated[i] == done
        assert res.final_x[i] == env.data.qpos[0]


@pytest.mark.jitter
@pytest.mark.parametrize("name", ["Hopper", "Walker2d"])
def test_v4_pays_the_healthy_reward_on_the_terminating_step_and_v5_does_not(name):
    """A state that falls in one zero-action step (no control cost): its reward less the forward
    reward is the healthy reward, 1.0 in v4 and 0 in v5, and equals Gymnasium's in both."""
    for version, healthy_reward in ((4, 1.0), (5, 0.0)):
        env_id = f"{name}-v{version}"
        env = make(env_id)
        env.reset(seed=0)
        qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
        qpos[1] -= 0.6  # z below the healthy range
        batch = BatchEnv(env_id, 1, 1)
        batch.set_state(qpos, qvel)
        _, reward, terminated = batch.step(np.zeros((1, batch.act_dim)))
        env.set_state(qpos, qvel)
        _, g_reward, g_terminated, _, _ = env.step(np.zeros(batch.act_dim))
        assert terminated[0] and g_terminated
        assert reward[0] == g_reward
        forward_reward = (batch.x_position[0] - qpos[0]) / batch.spec.dt
        assert reward[0] - forward_reward == pytest.approx(healthy_reward, abs=1e-9)


@pytest.mark.jitter
@pytest.mark.parametrize("env_id", V4)
def test_v4_reset_equals_gymnasium_v4_resets_with_the_same_generator(env_id):
    batch = BatchEnv(env_id, 3, 1)
    obs = batch.reset(np.random.default_rng(7))
    shared = np.random.default_rng(7)
    for i in range(3):
        env = make(env_id)
        env.np_random = shared  # Gymnasium draws reset noise from env.np_random
        g_obs, _ = env.reset()
        assert np.array_equal(obs[i], g_obs)
        assert np.array_equal(batch.qvel[i], env.data.qvel)

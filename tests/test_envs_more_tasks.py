"""Swimmer, Ant and Humanoid equal Gymnasium v5 step for step: observations (Ant's cfrc_ext,
Humanoid's cinert, cvel, qfrc_actuator and cfrc_ext included), rewards, termination, resets."""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.envs import TASK_NAMES, BatchEnv, canonical_env_name, env_spec, rollout
from lowdim.envs.bench import raw_observation
from lowdim.envs.specs import ENV_NAMES, known_mujoco_warnings_dropped

NEW = ("Swimmer", "Ant", "Humanoid")
TOL = 1e-10
STEPS = 150


def gym_envs(name: str, n: int, seed: int) -> list:
    """``n`` unwrapped Gymnasium v5 envs reset in turn from one generator seeded ``seed``, as
    :meth:`BatchEnv.reset` draws with ``np.random.default_rng(seed)``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with known_mujoco_warnings_dropped():
            envs = [gym.make(f"{name}-v5").unwrapped for _ in range(n)]
    shared = np.random.default_rng(seed)
    for env in envs:
        env.np_random = shared  # Gymnasium draws reset noise from env.np_random
        env.reset()
    return envs


def gym_step(env, action: np.ndarray) -> tuple[np.ndarray, float, bool]:
    obs, reward, terminated, truncated, _ = env.step(action)
    assert not truncated
    return obs, reward, terminated


def test_task_names():
    assert TASK_NAMES[:3] == ENV_NAMES == ("HalfCheetah", "Hopper", "Walker2d")
    assert TASK_NAMES[3:] == NEW
    for name in NEW:
        assert canonical_env_name(name.lower(), TASK_NAMES) == name
        assert canonical_env_name(f"{name.upper()}-v5", TASK_NAMES) == name
        assert env_spec(name).gymnasium_id == f"{name}-v5"
        # by default every registered task, which every command takes (issue 21)
        assert canonical_env_name(name) == name
        # a caller that takes fewer says which tasks it takes
        with pytest.raises(ValueError, match=f"HalfCheetah, Hopper, Walker2d .*{name} is one"):
            canonical_env_name(name, ENV_NAMES)
    assert canonical_env_name("hopper-v4", TASK_NAMES) == "Hopper-v4"  # v4 stays for these


@pytest.mark.parametrize("name", NEW)
def test_v4_of_a_new_task_is_refused(name):
    for spelling in (f"{name}-v4", f"{name.lower()}-V4"):
        for call in (canonical_env_name, env_spec, lambda n: BatchEnv(n, 1)):
            with pytest.raises(ValueError, match=f"{name} in Gymnasium v5 only"):
                call(spelling)
    with pytest.raises(ValueError, match="unknown environment"):
        canonical_env_name(f"{name}-v3", TASK_NAMES)
    bad = CliRunner().invoke(app, ["bench", "rollout", "--env", f"{name}-v4"])
    assert bad.exit_code == 2 and "v5 only" in bad.stderr


@pytest.mark.jitter
@pytest.mark.parametrize("name", NEW)
def test_spec_matches_gymnasium(name):
    """Every constant of the spec is the installed Gymnasium v5 default."""
    spec = env_spec(name)
    (env,) = gym_envs(name, 1, 0)
    assert env.observation_space.shape == (spec.obs_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    assert env.frame_skip == spec.frame_skip and env.dt == spec.dt
    assert env.fullpath.endswith(f"/{spec.xml_file}")
    assert env.model.body(spec.torso_body).id == 1  # Ant's main_body is body 1
    assert env._forward_reward_weight == spec.forward_reward_weight
    assert env._ctrl_cost_weight == spec.ctrl_cost_weight
    assert env._reset_noise_scale == spec.reset_noise_scale
    assert env._exclude_current_positions_from_observation and spec.obs_skip_qpos == 2
    if spec.terminates:
        assert env._terminate_when_unhealthy
        assert env._healthy_reward == spec.healthy_reward
        assert tuple(env._healthy_z_range) == spec.healthy_z_range
        assert env._contact_cost_weight == spec.contact_cost_weight
    if name == "Ant":
        assert env._main_body == 1 and env._include_cfrc_ext_in_observation
        assert tuple(env._contact_force_range) == spec.contact_force_range
    if name == "Humanoid":
        assert env._contact_cost_range == (-np.inf, spec.contact_cost_max)
    batch = BatchEnv(name, 2, 1)
    assert batch.model.opt.timestep == env.model.opt.timestep
    assert np.array_equal(batch.model.qpos0, env.init_qpos)
    assert np.array_equal(batch.model.actuator_ctrlrange, env.model.actuator_ctrlrange)
    # the benchmark's raw loop reads the observation's state part straight from the state rows
    batch.reset(np.random.default_rng(0))
    raw = raw_observation(batch)
    assert np.shares_memory(raw, batch.batch.state)
    assert np.array_equal(raw, batch.obs[:, : raw.shape[1]])


@pytest.mark.jitter
@pytest.mark.parametrize("nthread", [1, 2])
def test_reset_equals_gymnasium_resets_with_the_same_generator(nthread):
    for name in NEW:
        n = 3
        batch = BatchEnv(name, n, nthread)
        obs = batch.reset(np.random.default_rng(7))
        for i, env in enumerate(gym_envs(name, n, 7)):
            assert np.array_equal(batch.qpos[i], env.data.qpos), name
            assert np.array_equal(batch.qvel[i], env.data.qvel), name
            assert np.array_equal(obs[i], env._get_obs()), name


@pytest.mark.jitter
@pytest.mark.parametrize("nthread", [1, 2])
@pytest.mark.parametrize("name", NEW)
def test_random_actions_equal_gymnasium(name, nthread):
    """From the same reset seed and actions (some outside the control range): the same
    observations, rewards and flags, every step; terminated simulations keep stepping here, as
    Gymnasium's unwrapped env does."""
    n, spec = 3, env_spec(name)
    envs = gym_envs(name, n, 3)
    batch = BatchEnv(name, n, nthread)
    batch.reset(np.random.default_rng(3))
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, (STEPS, n, batch.act_dim))
    n_terminated, contact = 0, 0.0
    for t in range(STEPS):
        obs, reward, terminated = batch.step(actions[t], stop_terminated=False)
        for i, env in enumerate(envs):
            g_obs, g_reward, g_terminated = gym_step(env, actions[t, i])
            assert np.abs(obs[i] - g_obs).max() <= TOL, (t, i)
            assert abs(reward[i] - g_reward) <= TOL, (t, i)
            assert terminated[i] == g_terminated, (t, i)
            n_terminated += g_terminated
        if spec.needs_cfrc_ext:
            contact = max(contact, np.abs(obs[:, -6 * (batch.model.nbody - 1) :]).max())
    assert np.array_equal(batch.x_position, [e.data.qpos[0] for e in envs])
    assert np.array_equal(batch.qvel, [e.data.qvel for e in envs])
    # random actions topple Ant and Humanoid, and their feet touch the ground: cfrc_ext is used
    assert (n_terminated > 0) == spec.terminates
    assert (contact > 0) == spec.needs_cfrc_ext


@pytest.mark.jitter
@pytest.mark.parametrize("nthread", [1, 2])
@pytest.mark.parametrize("name", NEW)
def test_linear_policies_equal_gymnasium(name, nthread):
    """rollout of 3 linear policies from a reset seed == 3 Gymnasium episodes reset from it."""
    n, spec = 3, env_spec(name)
    rng = np.random.default_rng(2)
    W = 0.3 * rng.standard_normal((n, spec.act_dim, spec.obs_dim))
    b = 0.1 * rng.standard_normal((n, spec.act_dim))
    mean = 0.1 * rng.standard_normal((n, spec.obs_dim))
    std = rng.uniform(0.5, 2.0, (n, spec.obs_dim))
    res = rollout(
        BatchEnv(name, n, nthread),
        W,
        b,
        mean,
        std,
        steps=STEPS,
        rng=np.random.default_rng(10),
        record_states=True,
        continue_after_termination=True,
    )
    for i, env in enumerate(gym_envs(name, n, 10)):
        obs, ret, length, done = env._get_obs(), 0.0, STEPS, False
        for t in range(STEPS):
            assert np.abs(res.states[i, t] - obs).max() <= TOL, (t, i)
            z = ((obs - mean[i]) / std[i])[None]
            action = np.einsum("pao,po->pa", W[i][None], z)[0] + b[i]
            ctrlrange = env.model.actuator_ctrlrange  # float64 (the action space's is float32)
            action = np.clip(action, ctrlrange[:, 0], ctrlrange[:, 1])
            obs, reward, terminated = gym_step(env, action)
            if not done:
                ret += reward
            if terminated and not done:
                length, done = t + 1, True
        assert abs(res.returns[i] - ret) <= TOL * max(1.0, abs(ret))
        assert res.lengths[i] == length and res.terminated[i] == done
        assert res.final_x[i] == env.data.qpos[0]


# One edit of Gymnasium's reset height (qpos[2]) per case, and whether Gymnasium's is_healthy
# fails after one zero-action step.
HEALTH_CASES = {
    "Ant": [(0.0, False), (0.5, True)],  # 0.75 + 0.5 is above 1.0
    "Humanoid": [(0.0, False), (-0.5, True), (0.7, True)],  # 1.4: healthy in (1, 2)
}


@pytest.mark.jitter
@pytest.mark.parametrize("name", list(HEALTH_CASES))
def test_health_checks_terminate_as_in_gymnasium(name):
    cases = HEALTH_CASES[name]
    envs = gym_envs(name, len(cases), 0)
    qpos = np.array([env.data.qpos for env in envs])
    qvel = np.array([env.data.qvel for env in envs])
    qpos[:, 2] += [dz for dz, _ in cases]
    batch = BatchEnv(name, len(cases), 2)
    batch.set_state(qpos, qvel)
    actions = np.zeros((len(cases), batch.act_dim))
    _, reward, terminated = batch.step(actions)
    for i, env in enumerate(envs):
        env.set_state(qpos[i], qvel[i])
        _, g_reward, g_terminated = gym_step(env, actions[i])
        assert (not env.is_healthy) == cases[i][1], cases[i]  # the case does what it says
        assert terminated[i] == g_terminated == cases[i][1], cases[i]
        assert abs(reward[i] - g_reward) <= TOL, cases[i]
    assert np.array_equal(batch.active, ~terminated)


@pytest.mark.jitter
@pytest.mark.parametrize("name", NEW)
def test_bench_rollout_command(name):
    args = ["bench", "rollout", "--env", name, "--policies", "2", "--steps", "10"]
    result = CliRunner().invoke(app, [*args, "--threads", "1", "--gym-policies", "1", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["env"] == name and 0 < out["env_steps"] <= 20
    for key in ("rollout_steps_per_s", "raw_steps_per_s", "gymnasium_steps_per_s"):
        assert out[key] > 0

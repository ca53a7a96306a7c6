"""The rollout switches for what the paper's authors' code did (issue 8, items 3 to 6), each
against a small case computed by hand or with Gymnasium, and the defaults pinned to lowdim's
documented semantics (clip, then add action noise; record the true observation; one-step pushes).
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

from lowdim.envs import BatchEnv, Push, env_spec, rollout
from lowdim.envs.disturbances import Pusher
from lowdim.envs.specs import known_mujoco_warnings_dropped

# HalfCheetah's actuators are ctrllimited to [-1, 1]: three of these are outside
B_OUT = np.array([1.5, -2.0, 0.5, 0.0, 0.9, -1.1])


def gym_env(env_id: str, seed: int = 0):
    """An unwrapped Gymnasium env reset with ``seed``, and its initial qpos and qvel."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with known_mujoco_warnings_dropped():
            env = gym.make(env_id).unwrapped
    env.reset(seed=seed)
    return env, env.data.qpos.copy(), env.data.qvel.copy()


def linear(W, b, mean, std, obs):
    """The rollout's W z + b for one policy (a batch of one, the same einsum), unclipped."""
    z = ((obs - mean) / std)[None]
    return np.einsum("pao,po->pa", W[None], z)[0] + b


def zero_policy(name: str, b: np.ndarray):
    spec = env_spec(name)
    return np.zeros((spec.act_dim, spec.obs_dim)), b, np.zeros(spec.obs_dim), np.ones(spec.obs_dim)


def one_step(b: np.ndarray, **switches) -> tuple[float, np.ndarray]:
    """A 1-sim, 1-step HalfCheetah rollout with action b (W = 0) from Gymnasium's seed-0 state,
    drawing from default_rng(5); its return (= the step's reward) and the obs reached."""
    _, qpos, qvel = gym_env("HalfCheetah-v5")
    env = BatchEnv("HalfCheetah", 1, 1)
    res = rollout(
        env,
        *zero_policy("HalfCheetah", b),
        steps=1,
        rng=np.random.default_rng(5),
        init_qpos=qpos,
        init_qvel=qvel,
        **switches,
    )
    return res.returns[0], env.obs[0]


def gym_one_step(action: np.ndarray) -> tuple[float, np.ndarray]:
    env, _, _ = gym_env("HalfCheetah-v5")
    obs, reward, *_ = env.step(action)
    return reward, obs


# ----------------------------------------------------------- item 3: control cost unclipped
@pytest.mark.jitter
def test_unclipped_actions_by_hand_same_motion_control_cost_on_the_raw_action():
    clipped, obs_clipped = one_step(B_OUT)
    raw, obs_raw = one_step(B_OUT, clip_actions=False)
    assert np.array_equal(obs_raw, obs_clipped)  # MuJoCo clamps the control: same motion
    # ctrl_cost = 0.1 * sum(a^2): 0.1 * (2.25 + 4 + 0.25 + 0 + 0.81 + 1.21) unclipped against
    # 0.1 * (1 + 1 + 0.25 + 0 + 0.81 + 1) clipped
    assert clipped - raw == pytest.approx(0.1 * (8.52 - 4.06), abs=1e-12)
    g_reward, g_obs = gym_one_step(B_OUT)  # Gymnasium handed the out-of-range action
    assert raw == g_reward and np.array_equal(obs_raw, g_obs)


@pytest.mark.jitter
@pytest.mark.parametrize("env_id", ["HalfCheetah", "Hopper", "Walker2d-v4"])
def test_unclipped_rollout_equals_gymnasium_stepped_with_the_unclipped_actions(env_id):
    """rollout(clip_actions=False) == Gymnasium stepped with the raw W z + b, step for step;
    the clipped rollout moves identically and differs only by the control cost."""
    spec, steps = env_spec(env_id), 120
    env, qpos, qvel = gym_env(spec.gymnasium_id, seed=3)
    rng = np.random.default_rng(2)
    W = rng.standard_normal((spec.act_dim, spec.obs_dim))  # large: actions leave [-1, 1]
    b = 0.5 * rng.standard_normal(spec.act_dim)
    mean, std = np.zeros(spec.obs_dim), np.ones(spec.obs_dim)
    runs = {}
    for clip in (True, False):
        runs[clip] = rollout(
            BatchEnv(env_id, 1, 1),
            W,
            b,
            mean,
            std,
            steps=steps,
            rng=np.random.default_rng(0),
            record_states=True,
            continue_after_termination=True,
            init_qpos=qpos,
            init_qvel=qvel,
            clip_actions=clip,
        )
    obs, ret, done, excess = env._get_obs(), 0.0, False, 0.0
    for t in range(steps):
        assert np.array_equal(runs[False].states[0, t], obs), t
        action = linear(W, b, mean, std, obs)
        excess += np.sum(action**2) - np.sum(np.clip(action, -1, 1) ** 2)
        obs, reward, terminated, _, _ = env.step(action)
        ret += 0.0 if done else reward
        done |= terminated
    assert runs[False].returns[0] == pytest.approx(ret, abs=1e-9)
    assert np.array_equal(runs[True].states, runs[False].states, equal_nan=True)
    if not done:  # returns add the same rewards up to the control cost's excess
        gap = runs[True].returns[0] - runs[False].returns[0]
        assert gap == pytest.approx(spec.ctrl_cost_weight * excess, rel=1e-9)
    assert excess > 1.0  # the case exercised actions outside the control range


# ------------------------------------------------------------- item 4: action noise order
@pytest.mark.jitter
def test_action_noise_before_clip_by_hand():
    """With W = 0 the action is b; the noise is default_rng(5)'s first draw (no reset draws)."""
    std = 0.3
    noise = std * np.random.default_rng(5).standard_normal((1, 6))[0]
    cases = {
        "clip then add (lowdim)": ({}, np.clip(B_OUT, -1, 1) + noise),
        "add then clip (authors)": (
            {"action_noise_before_clip": True},
            np.clip(B_OUT + noise, -1, 1),
        ),
        "add, no clip": ({"clip_actions": False}, B_OUT + noise),
        "add, no clip (either order)": (
            {"clip_actions": False, "action_noise_before_clip": True},
            B_OUT + noise,
        ),
    }
    expected = [action for _, action in cases.values()]
    assert not np.array_equal(expected[0], expected[1])  # the orders differ on this case
    for what, (switches, action) in cases.items():
        reward, obs = one_step(B_OUT, action_std=std, **switches)
        g_reward, g_obs = gym_one_step(action)  # the control cost tells the action apart
        assert reward == g_reward, what
        assert np.array_equal(obs, g_obs), what


# ----------------------------------------------------------- item 5: noisy recorded states
@pytest.mark.jitter
def test_recorded_states_are_the_noisy_observations_the_policy_saw():
    name, steps, obs_std = "Hopper", 30, 0.05
    spec = env_spec(name)
    env, qpos, qvel = gym_env("Hopper-v5", seed=1)
    rng = np.random.default_rng(4)
    W = 0.3 * rng.standard_normal((spec.act_dim, spec.obs_dim))
    b, mean, std = np.zeros(spec.act_dim), np.zeros(spec.obs_dim), np.ones(spec.obs_dim)
    runs = {
        noisy: rollout(
            BatchEnv(name, 1, 1),
            W,
            b,
            mean,
            std,
            steps=steps,
            rng=np.random.default_rng(9),
            obs_std=obs_std,
            record_states=True,
            init_qpos=qpos,
            init_qvel=qvel,
            record_noisy_obs=noisy,
        )
        for noisy in (False, True)
    }
    clean, noisy = runs[False].states[0], runs[True].states[0]
    assert runs[False].lengths[0] == steps  # healthy throughout: every row is a state
    # the only draws: obs_std * N(0, 1) of shape (1, obs_dim) per step, added to the true obs
    draw = np.random.default_rng(9)
    for t in range(steps):
        noise = draw.standard_normal((1, spec.obs_dim))[0] * obs_std
        assert np.array_equal(noisy[t], clean[t] + noise), t
    assert np.array_equal(runs[True].returns, runs[False].returns)  # recording only
    # the policy acted on the noisy rows: Gymnasium driven by them reaches the true states
    for t in range(steps - 1):
        obs, *_ = env.step(np.clip(linear(W, b, mean, std, noisy[t]), -1, 1))
        assert np.array_equal(obs, clean[t + 1]), t


@pytest.mark.jitter
def test_switches_draw_the_same_random_numbers():
    """No switch changes which numbers are drawn: the generator ends in the same state."""
    ends = []
    for switches in (
        {},
        {"clip_actions": False},
        {"action_noise_before_clip": True},
        {"record_noisy_obs": True},
    ):
        rng = np.random.default_rng(6)
        env = BatchEnv("Walker2d", 2, 1)
        rollout(
            env,
            *zero_policy("Walker2d", np.full(6, 1.2)),
            steps=20,
            rng=rng,
            action_std=0.1,
            obs_std=0.1,
            push=Push(10.0, 0.5),
            record_states=True,
            continue_after_termination=True,
            **switches,
        )
        ends.append(rng.random())
    assert len(set(ends)) == 1


# ------------------------------------------------------------------ item 6: held pushes
def expected_torso_forces(
    push: Push, nsim: int, steps: int, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """From the documented draws: the torso's (fx, fz) during each step ``(steps, nsim, 2)``,
    and which simulations were pushed at each step ``(steps, nsim)``."""
    rng, force, forces, pushes = np.random.default_rng(seed), np.zeros((nsim, 2)), [], []
    for _ in range(steps):
        pushed = rng.random(nsim) < push.rate
        angle = 2.0 * np.pi * rng.random(nsim)
        new = push.magnitude * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        force = np.where(pushed[:, None], new, force if push.hold else 0.0)
        forces.append(force)
        pushes.append(pushed)
    return np.array(forces), np.array(pushes)


@pytest.mark.jitter
@pytest.mark.parametrize("hold", [True, False])
def test_a_held_push_stays_in_xfrc_applied_until_the_next_push_replaces_it(hold):
    """After a rollout of T steps, the torso's xfrc_applied holds the force of its last step:
    held, the last push's (each new push replaces it); not held, zero unless pushed then."""
    push, nsim, steps = Push(magnitude=7.0, rate=0.3, hold=hold), 4, 15
    expected, pushed = expected_torso_forces(push, nsim, steps, seed=8)
    # the case has a step without a push after a pushed one, and simulations pushed twice
    assert (pushed[:-1] & ~pushed[1:]).any() and (pushed.sum(axis=0) >= 2).any()
    env = BatchEnv("HalfCheetah", nsim, 1)
    qpos, qvel = np.tile(env.model.qpos0, (nsim, 1)), np.zeros((nsim, env.model.nv))
    for t in range(1, steps + 1):
        rollout(
            env,
            *zero_policy("HalfCheetah", np.zeros(6)),
            steps=t,
            rng=np.random.default_rng(8),
            push=push,
            init_qpos=qpos,
            init_qvel=qvel,
        )
        applied = env.xfrc_applied[:, env.torso_id]
        assert np.array_equal(applied[:, [0, 2]], expected[t - 1]), t
        assert not applied[:, [1, 3, 4, 5]].any()  # a force in the x-z plane, no torque
        assert not np.delete(env.xfrc_applied, env.torso_id, axis=1).any()  # torso only
    ever_pushed = np.logical_or.accumulate(pushed, axis=0)
    force_on = (expected != 0).any(axis=2)
    if hold:  # once pushed, a force acts at every later step
        assert np.array_equal(force_on, ever_pushed)
    else:  # a force acts exactly at the steps with a push
        assert np.array_equal(force_on, pushed)


@pytest.mark.jitter
def test_held_push_rollout_equals_gymnasium_with_the_force_held_in_xfrc_applied():
    """The held force acts on the physics at every following step: Gymnasium stepped with the
    expected torso force written to data.xfrc_applied gives the rollout's states bit for bit."""
    push, steps = Push(magnitude=40.0, rate=0.1, hold=True), 60
    spec = env_spec("HalfCheetah")
    env, qpos, qvel = gym_env("HalfCheetah-v5", seed=2)
    W = 0.2 * np.random.default_rng(1).standard_normal((spec.act_dim, spec.obs_dim))
    b, mean, std = np.zeros(6), np.zeros(spec.obs_dim), np.ones(spec.obs_dim)
    res = rollout(
        BatchEnv("HalfCheetah", 1, 1),
        W,
        b,
        mean,
        std,
        steps=steps,
        rng=np.random.default_rng(3),
        push=push,
        record_states=True,
        init_qpos=qpos,
        init_qvel=qvel,
    )
    forces = expected_torso_forces(push, 1, steps, seed=3)[0][:, 0]
    assert 0 < (np.diff(forces, axis=0) != 0).any(axis=1).sum() < steps // 3  # held in between
    obs, torso = env._get_obs(), env.model.body("torso").id
    for t in range(steps):
        assert np.array_equal(res.states[0, t], obs), t
        env.data.xfrc_applied[torso, [0, 2]] = forces[t]
        obs, *_ = env.step(np.clip(linear(W, b, mean, std, obs), -1, 1))
    assert res.final_x[0] == env.data.qpos[0]


def test_pusher_by_hand_a_held_force_stays_and_only_a_new_push_replaces_it():
    """Pushers on one env's xfrc_applied: rate 1 pushes every simulation, a rate of 1e-12
    (the rule refuses 0: no pushes is no push disturbance) none."""
    env = BatchEnv("Hopper", 3, 1)
    torso = env.xfrc_applied[:, env.torso_id]  # a live view

    def draw(magnitude: float, rate: float, hold: bool, seed: int) -> np.ndarray:
        Pusher(Push(magnitude, rate, hold), env.xfrc_applied, env.torso_id).draw(
            np.random.default_rng(seed)
        )
        return torso.copy()

    first = draw(5.0, 1.0, True, seed=0)
    assert np.allclose(np.hypot(first[:, 0], first[:, 2]), 5.0)
    assert np.array_equal(draw(5.0, 1e-12, True, seed=1), first)  # no push: the force stays
    second = draw(5.0, 1.0, True, seed=2)  # a push replaces it
    assert np.allclose(np.hypot(second[:, 0], second[:, 2]), 5.0)
    assert not np.isclose(second, first).all(axis=1).any()
    assert not draw(5.0, 1e-12, False, seed=3).any()  # not held: gone at the next step
    assert not env.xfrc_applied.any()


# --------------------------------------------------------------------------- the defaults
@pytest.mark.jitter
def test_default_rollout_equals_lowdims_documented_loop():
    """Defaults (clip_actions, noise after the clip, true states, one-step pushes) equal a
    plain loop over BatchEnv.step written from the documentation, bit for bit."""
    name, n, steps = "Walker2d", 3, 80
    spec = env_spec(name)
    rng = np.random.default_rng(0)
    W = 0.8 * rng.standard_normal((n, spec.act_dim, spec.obs_dim))
    b = 0.5 * rng.standard_normal((n, spec.act_dim))
    mean, std = np.zeros(spec.obs_dim), np.ones(spec.obs_dim)
    kwargs = dict(action_std=0.2, obs_std=0.05, push=Push(30.0, 0.3))
    res = rollout(
        BatchEnv(name, n, 2),
        W,
        b,
        mean,
        std,
        steps=steps,
        rng=np.random.default_rng(1),
        record_states=True,
        continue_after_termination=True,
        **kwargs,
    )
    env, draw = BatchEnv(name, n, 2), np.random.default_rng(1)
    obs = env.reset(draw)
    pusher = Pusher(kwargs["push"], env.xfrc_applied, env.torso_id)
    returns, alive = np.zeros(n), np.ones(n, dtype=bool)
    for t in range(steps):
        assert np.array_equal(res.states[:, t], obs), t
        seen = obs + draw.standard_normal((n, spec.obs_dim)) * 0.05
        z = (seen - mean) / std
        action = np.clip(np.einsum("pao,po->pa", W, z) + b, -1, 1)
        action = action + draw.standard_normal((n, spec.act_dim)) * 0.2
        pusher.draw(draw)
        obs, reward, terminated = env.step(action, stop_terminated=False)
        returns += np.where(alive, reward, 0.0)
        alive &= ~terminated
    assert np.array_equal(res.returns, returns)
    assert np.array_equal(res.terminated, ~alive)

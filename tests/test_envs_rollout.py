"""Rollout bookkeeping, disturbances (noise, pushes), bad input and the bench command."""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.envs import BatchEnv, Push, RolloutOptions, canonical_env_name, env_spec, rollout
from lowdim.envs.disturbances import Pusher


def policy(name: str, n: int, seed: int = 0, scale: float = 0.1):
    spec = env_spec(name)
    W = scale * np.random.default_rng(seed).standard_normal((n, spec.act_dim, spec.obs_dim))
    return W, np.zeros(spec.act_dim), np.zeros(spec.obs_dim), np.ones(spec.obs_dim)


def run(name, n=4, steps=120, seed=5, nthread=2, **kwargs):
    env = BatchEnv(name, n, nthread)
    return rollout(
        env,
        *policy(name, n),
        steps=steps,
        rng=np.random.default_rng(seed),
        record_states=True,
        **kwargs,
    )


def same(a, b) -> bool:
    return (
        np.array_equal(a.states, b.states, equal_nan=True)
        and np.array_equal(a.returns, b.returns)
        and np.array_equal(a.lengths, b.lengths)
        and np.array_equal(a.final_x, b.final_x)
    )


# ------------------------------------------------------------------------------ pushes
@pytest.mark.jitter
@pytest.mark.parametrize("name", ["HalfCheetah", "Hopper"])
def test_a_push_of_no_force_is_undisturbed_and_a_push_changes_the_trajectory(name):
    # (a rate of 0 is no push at all, push=None: Push refuses it, lowdim.envs.disturbances)
    plain = run(name)
    assert same(plain, run(name, push=Push(magnitude=0.0, rate=0.2)))
    assert same(plain, run(name, push=Push(magnitude=0.0, rate=0.2, hold=True)))
    pushed = run(name, push=Push(magnitude=200.0, rate=0.2))
    assert not np.array_equal(plain.states, pushed.states, equal_nan=True)
    # the first state is the reset state either way: pushes act from step 0 on
    assert np.array_equal(plain.states[:, 0], pushed.states[:, 0])
    held = run(name, push=Push(magnitude=200.0, rate=0.2, hold=True))
    assert not np.array_equal(held.states, pushed.states, equal_nan=True)


def test_pusher_writes_a_force_of_the_magnitude_in_the_xz_plane_on_the_torso():
    env = BatchEnv("Walker2d", 500, 1)
    torso = env.torso_id
    rng = np.random.default_rng(0)
    pusher = Pusher(Push(magnitude=30.0, rate=0.3), env.xfrc_applied, torso)
    pusher.draw(rng)
    force = env.xfrc_applied[:, torso, :3]
    pushed = np.linalg.norm(force, axis=1) > 0
    assert 0.2 < pushed.mean() < 0.4
    assert np.allclose(np.linalg.norm(force[pushed], axis=1), 30.0)
    assert (force[:, 1] == 0).all() and (env.xfrc_applied[:, :, 3:] == 0).all()
    others = np.delete(np.arange(env.model.nbody), torso)
    assert (env.xfrc_applied[:, others] == 0).all()
    angles = np.arctan2(force[pushed, 2], force[pushed, 0])
    assert (angles < -np.pi / 2).any() and (angles > np.pi / 2).any()  # all quadrants
    assert (np.abs(angles) < np.pi / 2).any() and (force[pushed, 2] < 0).any()
    # without hold a push lasts one control step: a fresh ~30% is pushed at the next draw
    pusher.draw(rng)
    again = np.linalg.norm(env.xfrc_applied[:, torso, :3], axis=1) > 0
    assert 0.2 < again.mean() < 0.4 and not np.array_equal(again, pushed)
    # with hold a push stays until the simulation's next push: pushed sims accumulate
    env.xfrc_applied[...] = 0.0
    held = Pusher(Push(magnitude=30.0, rate=0.3, hold=True), env.xfrc_applied, torso)
    held.draw(rng)
    before = env.xfrc_applied[:, torso, :3].copy()
    held.draw(rng)
    after = env.xfrc_applied[:, torso, :3]
    was_pushed = np.linalg.norm(before, axis=1) > 0
    repushed = was_pushed & (after != before).any(axis=1)
    assert 0.2 < repushed.sum() / was_pushed.sum() < 0.4  # the others kept their force
    assert 0.4 < (np.linalg.norm(after, axis=1) > 0).mean() < 0.6  # 1 - 0.7^2 = 0.51


@pytest.mark.jitter
def test_push_matches_gymnasium_with_the_same_force_on_the_torso():
    """A pushed rollout == Gymnasium episodes with that force in xfrc_applied for the step."""
    name, n, steps = "Hopper", 2, 80
    W, b, mean, std = policy(name, n, seed=1, scale=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        envs = [gym.make("Hopper-v5").unwrapped for _ in range(n)]
    for i, e in enumerate(envs):
        e.reset(seed=i)
    qpos = np.array([e.data.qpos.copy() for e in envs])
    qvel = np.array([e.data.qvel.copy() for e in envs])
    push = Push(magnitude=40.0, rate=0.25)
    res = rollout(
        BatchEnv(name, n, 2),
        W,
        b,
        mean,
        std,
        steps=steps,
        rng=np.random.default_rng(9),
        push=push,
        record_states=True,
        continue_after_termination=True,
        init_qpos=qpos,
        init_qvel=qvel,
    )
    rng = np.random.default_rng(9)  # the documented draw order: chance, then angle
    torso = envs[0].model.body("torso").id
    obs = np.array([e._get_obs() for e in envs])
    for t in range(steps):
        chance, angle = rng.random(n), 2.0 * np.pi * rng.random(n)
        for i, e in enumerate(envs):
            assert np.abs(res.states[i, t] - obs[i]).max() <= 1e-10, (t, i)
            e.data.xfrc_applied[:] = 0.0
            if chance[i] < push.rate:
                e.data.xfrc_applied[torso, [0, 2]] = (
                    40.0 * np.cos(angle[i]),
                    40.0 * np.sin(angle[i]),
                )
            action = np.clip(np.einsum("pao,po->pa", W[i : i + 1], obs[i : i + 1])[0], -1, 1)
            obs[i] = e.step(action)[0]


# ----------------------------------------------------------------------- noise, determinism
@pytest.mark.jitter
def test_noise_changes_actions_or_observations_not_the_recorded_truth():
    plain = run("HalfCheetah")
    noisy_obs = run("HalfCheetah", obs_std=0.1)
    noisy_act = run("HalfCheetah", action_std=0.1)
    for noisy in (noisy_obs, noisy_act):
        assert np.array_equal(noisy.states[:, 0], plain.states[:, 0])
        assert not np.array_equal(noisy.states[:, 1], plain.states[:, 1])
    # zero std is exactly no noise
    assert same(plain, run("HalfCheetah", obs_std=0.0, action_std=0.0))


@pytest.mark.jitter
def test_same_seed_same_result_at_any_thread_count_with_all_disturbances():
    kwargs = dict(obs_std=0.05, action_std=0.1, push=Push(magnitude=100.0, rate=0.1))
    one = run("Walker2d", nthread=1, **kwargs)
    assert same(one, run("Walker2d", nthread=2, **kwargs))
    assert same(one, run("Walker2d", nthread=2, n=4, **kwargs))
    assert not same(one, run("Walker2d", nthread=2, seed=6, **kwargs))
    assert one.terminated.any()  # the active mask changed during the run


@pytest.mark.jitter
def test_return_steps_and_broadcast_policies():
    full = run("HalfCheetah", steps=100)
    first = run("HalfCheetah", steps=100, return_steps=40)
    assert np.array_equal(full.states, first.states)
    assert (np.abs(full.returns - first.returns) > 0).all()
    # an unbatched policy equals the same policy stacked for every simulation
    W, b, mean, std = policy("Hopper", 1, seed=3, scale=0.3)
    env = BatchEnv("Hopper", 3, 2)
    flat = rollout(env, W[0], b, mean, std, steps=50, rng=np.random.default_rng(0))
    stack = rollout(
        env,
        np.repeat(W, 3, axis=0),
        np.tile(b, (3, 1)),
        np.tile(mean, (3, 1)),
        np.tile(std, (3, 1)),
        steps=50,
        rng=np.random.default_rng(0),
    )
    assert np.array_equal(flat.returns, stack.returns)
    assert flat.states is None


@pytest.mark.jitter
def test_options_passed_whole_or_by_name_give_the_same_rollout():
    W, b, mean, std = policy("Walker2d", 2, seed=4, scale=0.3)
    env = BatchEnv("Walker2d", 2, 1)
    by_name = dict(steps=60, record_states=True, obs_std=0.05, push=Push(50.0, 0.2))
    named = rollout(env, W, b, mean, std, rng=np.random.default_rng(3), **by_name)
    options = RolloutOptions(**by_name)
    whole = rollout(env, W, b, mean, std, options, rng=np.random.default_rng(3))
    assert same(named, whole)
    unpushed = RolloutOptions.of(options, push=None)
    assert not same(whole, rollout(env, W, b, mean, std, unpushed, rng=np.random.default_rng(3)))
    # a change by name on top of the options: the options object itself is left as it was
    longer = rollout(env, W, b, mean, std, options, rng=np.random.default_rng(3), steps=80)
    assert longer.states.shape[1] == 80 and options.steps == 60
    with pytest.raises(TypeError, match=r"unknown options \['step'\]"):
        RolloutOptions.of(options, step=5)
    with pytest.raises(TypeError, match="must be a RolloutOptions"):
        rollout(env, W, b, mean, std, {"steps": 5}, rng=np.random.default_rng(3))


# ---------------------------------------------------------------------------- bad input
@pytest.mark.jitter
def test_bad_actions_raise_value_errors_naming_the_problem():
    env = BatchEnv("Hopper", 2, 1)
    env.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"shape \(nsim, act_dim\) = \(2, 3\).*got \(3,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match=r"got \(2, 6\)"):
        env.step(np.zeros((2, 6)))
    bad = np.zeros((2, 3))
    bad[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf \(simulations \[1\]\)"):
        env.step(bad)
    with pytest.raises(ValueError, match="numeric"):
        env.step([["a", "b", "c"]] * 2)
    with pytest.raises(ValueError, match="qpos"):
        env.set_state(np.zeros(5), np.zeros(6))
    with pytest.raises(ValueError, match="active mask"):
        env.set_active(np.ones(3, bool))
    with pytest.raises(TypeError, match="Generator"):
        env.reset(0)


def test_bad_rollout_arguments():
    env = BatchEnv("HalfCheetah", 2, 1)
    W, b, mean, std = policy("HalfCheetah", 2)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"W must have shape \(2, 6, 17\)"):
        rollout(env, W[:, :, :5], b, mean, std, steps=5, rng=rng)
    with pytest.raises(ValueError, match="std must be > 0"):
        rollout(env, W, b, mean, np.zeros(17), steps=5, rng=rng)
    with pytest.raises(ValueError, match="b contains NaN"):
        rollout(env, W, np.full(6, np.nan), mean, std, steps=5, rng=rng)
    with pytest.raises(ValueError, match="steps must be a positive integer"):
        rollout(env, W, b, mean, std, steps=0, rng=rng)
    with pytest.raises(ValueError, match="both init_qpos and init_qvel"):
        rollout(env, W, b, mean, std, steps=5, rng=rng, init_qpos=np.zeros(9))
    with pytest.raises(ValueError, match="rate"):
        Push(magnitude=1.0, rate=1.5)


def test_unknown_environment_lists_the_valid_names():
    assert canonical_env_name("hopper-v5") == "Hopper"
    assert canonical_env_name("HALFCHEETAH") == "HalfCheetah"
    assert canonical_env_name("Walker2d-v5") == "Walker2d"
    for bad in ("Reacher", "Hopper-v3", ""):
        with pytest.raises(ValueError, match="HalfCheetah, Hopper, Walker2d"):
            BatchEnv(bad, 1)
    with pytest.raises(ValueError, match="nsim must be a positive integer"):
        BatchEnv("Hopper", 0)


# ---------------------------------------------------------------------------------- CLI
@pytest.mark.jitter
def test_bench_rollout_command():
    runner = CliRunner()
    args = ["bench", "rollout", "--env", "hopper-v5", "--policies", "4", "--steps", "30"]
    result = runner.invoke(app, [*args, "--threads", "1", "--gym-policies", "2", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    for key in ("rollout_steps_per_s", "raw_steps_per_s", "gymnasium_steps_per_s"):
        assert out[key] > 0
    assert out["env"] == "Hopper" and out["threads"] == 1 and 0 < out["env_steps"] <= 120
    bad = runner.invoke(app, ["bench", "rollout", "--env", "Reacher"])
    assert bad.exit_code == 2
    assert "HalfCheetah, Hopper, Walker2d" in bad.stderr


def test_default_threads_are_the_cores_this_process_may_use(monkeypatch):
    # A cluster job pinned to 1 core of a big node: os.cpu_count() counts the node.
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {3}, raising=False)
    monkeypatch.setattr("os.cpu_count", lambda: 64)
    assert BatchEnv("Hopper", 2).nthread == 1
    assert BatchEnv("Hopper", 2, nthread=3).nthread == 3


@pytest.mark.jitter
def test_step_freezes_terminated_sims_until_reset():
    env = BatchEnv("Hopper", 3, 2)
    env.reset(np.random.default_rng(0))
    actions = np.array([[1.0, -1.0, 1.0], [1.0, -1.0, 1.0], [0.0, 0.0, 0.0]])
    for _ in range(300):
        _, reward, terminated = env.step(actions)
        if terminated[0]:
            break
    assert terminated[0] and not env.active[0]
    frozen = env.qpos[0]
    for _ in range(3):
        _, reward, terminated = env.step(actions)
        assert np.array_equal(env.qpos[0], frozen)
        assert reward[0] == 0.0 and terminated[0]
    assert env.active[2] and reward[2] != 0.0
    with pytest.raises(ValueError, match="read-only"):
        env.active[0] = True
    env.reset(np.random.default_rng(0))
    assert env.active.all()

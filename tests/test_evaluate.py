"""``lowdim evaluate``: returns equal Gymnasium's, dimensions equal lowdim.dims, failures."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.dims import madogram, mesh_dimension, variogram
from lowdim.envs import BatchEnv, Push, RolloutOptions, rollout
from lowdim.evaluate import EVALUATION_ROLLOUT, evaluate_policy
from lowdim.policy import LinearPolicy, RunningStats

EPISODES, STEPS, RETURN_STEPS = 3, 500, 300


def hand_built_policy(n_act, n_obs, env, seed=0):
    rng = np.random.default_rng(seed)
    stats = RunningStats(
        n_obs, count=10.0, mean=rng.normal(0, 0.1, n_obs), m2=rng.uniform(1, 5, n_obs)
    )
    return LinearPolicy(rng.normal(0, 0.5, (n_act, n_obs)), rng.normal(0, 0.1, n_act), stats, env)


def initial_states(gym_env, rng):
    base = gym_env.unwrapped
    qpos = base.init_qpos + rng.uniform(-0.1, 0.1, (EPISODES, base.model.nq))
    qvel = base.init_qvel + rng.normal(0, 0.1, (EPISODES, base.model.nv))
    return qpos, qvel


def gymnasium_episode(gym_env, policy, qpos, qvel):
    """Return over RETURN_STEPS (until termination) and the obs trajectory, stepped by Gymnasium."""
    gym_env.reset(seed=0)
    gym_env.unwrapped.set_state(qpos, qvel)
    obs = gym_env.unwrapped._get_obs()
    states, total, terminated = [], 0.0, False
    for t in range(STEPS):
        states.append(obs)
        obs, reward, term, _, _ = gym_env.unwrapped.step(policy.act(obs))
        if t < RETURN_STEPS and not terminated:
            total += reward
        terminated = terminated or term
    return total, terminated, np.array(states)


@pytest.mark.jitter
@pytest.mark.parametrize(("env", "n_act", "n_obs"), [("Hopper", 3, 11), ("HalfCheetah", 6, 17)])
def test_returns_equal_gymnasium_and_dimensions_equal_lowdim_dims(env, n_act, n_obs):
    policy = hand_built_policy(n_act, n_obs, env)
    gym_env = gym.make(f"{env}-v5")
    qpos, qvel = initial_states(gym_env, np.random.default_rng(1))
    result = evaluate_policy(
        policy,
        env,
        episodes=EPISODES,
        steps=STEPS,
        return_steps=RETURN_STEPS,
        init_qpos=qpos,
        init_qvel=qvel,
        threads=1,
    )
    reference = [gymnasium_episode(gym_env, policy, qpos[i], qvel[i]) for i in range(EPISODES)]
    np.testing.assert_allclose(result.returns, [r[0] for r in reference], rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(result.terminated, [r[1] for r in reference])
    assert result.failure_rate == np.mean([r[1] for r in reference])
    if env == "Hopper":
        assert result.terminated.any()  # a random policy falls: termination is exercised

    # The dimensions are lowdim.dims on the recorded states after the first 200, normalised
    # with the policy's statistics (independently recorded rollout of the same initial states).
    recorded = rollout(
        BatchEnv(env, EPISODES, nthread=1),
        policy.W,
        policy.b,
        policy.mean,
        policy.std,
        steps=STEPS,
        rng=np.random.default_rng(0),
        record_states=True,
        continue_after_termination=True,
        init_qpos=qpos,
        init_qvel=qvel,
    )
    for i in range(EPISODES):
        np.testing.assert_allclose(recorded.states[i], reference[i][2], rtol=1e-7, atol=1e-7)
        z = policy.normalize(recorded.states[i])[200:]
        mesh = mesh_dimension(z)
        assert result.lower[i] == mesh.lower and result.upper[i] == mesh.upper
        assert result.madogram[i] == madogram(z) and result.variogram[i] == variogram(z)
    summary = result.summary()
    assert summary["lower_mean"] == pytest.approx(np.mean(result.lower))
    assert summary["return_std"] == pytest.approx(np.std(result.returns))
    assert summary["failure_rate_authors"] is None  # undisturbed


@pytest.mark.jitter
def test_authors_failure_criterion_under_pushes():
    policy = hand_built_policy(6, 17, "HalfCheetah", seed=3)
    policy.b[:] = 0.5  # pushes the cheetah along so final x is well away from 0
    kwargs = dict(episodes=4, steps=300, seed=5, threads=1)
    plain = evaluate_policy(policy, "HalfCheetah", **kwargs)
    pushed = evaluate_policy(policy, "HalfCheetah", push=Push(magnitude=200.0, rate=0.2), **kwargs)
    assert pushed.disturbed and pushed.reference_final_x == pytest.approx(plain.final_x.mean())
    expected = pushed.final_x < 0.85 * plain.final_x.mean()
    np.testing.assert_array_equal(pushed.failed_authors, expected)
    assert pushed.summary()["failure_rate_authors"] == expected.mean()
    assert pushed.failure_rate == 0.0  # HalfCheetah never terminates
    assert not np.array_equal(pushed.final_x, plain.final_x)


@pytest.mark.jitter
def test_evaluation_takes_its_rollout_options_whole():
    policy = hand_built_policy(6, 17, "HalfCheetah", seed=3)
    push = Push(magnitude=200.0, rate=0.2)
    kwargs = dict(episodes=2, seed=5, threads=1)
    by_name = evaluate_policy(
        policy, "HalfCheetah", steps=300, return_steps=100, push=push, **kwargs
    )
    options = RolloutOptions.of(EVALUATION_ROLLOUT, steps=300, return_steps=100, push=push)
    whole = evaluate_policy(policy, "HalfCheetah", options, **kwargs)
    for field in ("returns", "final_x", "lower", "failed_authors"):
        np.testing.assert_array_equal(getattr(by_name, field), getattr(whole, field))
    assert whole.steps == 300 and whole.disturbed
    with pytest.raises(TypeError, match=r"unknown options \['stepz'\]"):
        evaluate_policy(policy, "HalfCheetah", stepz=300, **kwargs)


@pytest.mark.jitter
def test_cli_json_keys_and_policy_formats(tmp_path):
    policy = hand_built_policy(3, 11, "Hopper")
    policy.save(tmp_path / "policy.npz")
    runner = CliRunner()
    args = ["--episodes", "2", "--steps", "250", "--threads", "1", "--json"]
    r = runner.invoke(app, ["evaluate", str(tmp_path / "policy.npz"), *args])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("return_mean", "return_std", "lower_mean", "upper_mean", "madogram_mean",
                "variogram_mean", "failure_rate", "episodes"):  # fmt: skip
        assert key in out
    assert out["episodes"] == 2 and out["env"] == "Hopper"
    # A run folder and the reference ARS lin_policy_plus.npz (no bias, no env: --env needed).
    r = runner.invoke(app, ["evaluate", str(tmp_path), *args])
    assert r.exit_code == 0 and json.loads(r.stdout.strip().splitlines()[-1]) == out
    packed = np.asarray([policy.W, policy.mean, policy.std], dtype=object)
    np.savez(tmp_path / "lin_policy_plus.npz", packed)
    r = runner.invoke(app, ["evaluate", str(tmp_path / "lin_policy_plus.npz"), *args])
    assert r.exit_code == 2 and "--env" in r.output
    r = runner.invoke(
        app, ["evaluate", str(tmp_path / "lin_policy_plus.npz"), "--env", "hopper-v5", *args]
    )
    assert r.exit_code == 0, r.output


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--env", "Walker2d"], "Hopper"),
        (["--env", "Reacher"], "HalfCheetah"),
        (["--push-magnitude", "10"], "go together"),
        (["--episodes", "0"], "--episodes"),
        (["--action-std", "-1"], "--action-std must be a finite number >= 0"),
    ],
)
def test_cli_bad_inputs_exit_2(tmp_path, extra, message):
    hand_built_policy(3, 11, "Hopper").save(tmp_path / "p.npz")
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "p.npz"), "--steps", "10", *extra])
    assert r.exit_code == 2, r.output
    assert message in r.output


def test_still_share_reads_a_standing_policy_as_still_and_a_gait_as_moving():
    from lowdim.evaluate import STILL_STEP, still_share

    t = np.arange(2000)
    gait = np.stack([np.cos(t * 0.2), np.sin(t * 0.2), np.cos(t * 0.4)], axis=1)
    assert still_share(gait) == 0.0
    standing = np.ones((2000, 3)) + 1e-6 * np.random.default_rng(0).standard_normal((2000, 3))
    assert still_share(standing) == 1.0
    # a fall, then lying still: the share of the time spent lying
    fall = np.concatenate([gait[:500], np.repeat(gait[499:500], 1500, axis=0)])
    assert still_share(fall) == pytest.approx(1500 / 1999)
    # steps just above and just below the threshold
    line = np.outer(np.arange(10), [1.0, 0.0]) * (STILL_STEP * 1.01)
    assert still_share(line) == 0.0 and still_share(line / 1.02) == 1.0
    assert np.isnan(still_share(gait[:1])) and np.isnan(still_share(np.full((5, 2), np.nan)))

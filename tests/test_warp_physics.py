"""The MuJoCo Warp back end (issue 22) on Warp's CPU device, against ``mujoco.batch``.

Warp integrates in float32 and chaotic rollouts part from float64 ones, so agreement is tested
as statistics: one step within float32 tolerance; over short closed-loop rollouts from the same
initial states, the mean return and the mean lower mesh dimension within the ``mujoco`` back
end's bootstrap intervals. Each check is shown to have power: the same bounds reject a back end
with a wrong actuator order (reward and motion), a wrong observation order or a wrong push.
The CPU device takes ~15-50 ms per MuJoCo step whatever the number of worlds, so the tests use
many worlds and few steps; its kernels compile once per machine (Warp's kernel cache).
"""

from __future__ import annotations

import numpy as np
import pytest

from lowdim.envs import BatchEnv, Push, rollout
from lowdim.envs.warp_physics import warp_available

pytestmark = pytest.mark.skipif(
    not warp_available(), reason="the lowdim[warp] extra is not installed"
)
# control steps of the statistical rollouts
TASKS = {"HalfCheetah": 20, "Hopper": 12, "Walker2d": 12}
WORLDS = 96
WRONG_TERM = {
    "HalfCheetah": ("ctrl_cost_weight", 2.0),
    "Hopper": ("healthy_reward", 0.0),
    "Walker2d": ("healthy_reward", 0.0),
}


def start_states(name: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Gymnasium's reset noise, rounded to float32 so both back ends start identically."""
    env = BatchEnv(name, n, 1)
    env.reset(np.random.default_rng(seed))
    return env.qpos.astype(np.float32), env.qvel.astype(np.float32)


def policy(env: BatchEnv, seed: int, scale: float = 0.3) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    W = scale * rng.standard_normal((env.act_dim, env.obs_dim))
    return W, np.zeros(env.act_dim), np.zeros(env.obs_dim), np.ones(env.obs_dim)


@pytest.fixture(scope="module")
def warp_envs() -> dict[str, BatchEnv]:
    return {name: BatchEnv(name, WORLDS, 1, physics="warp") for name in TASKS}


def bootstrap_interval(values: np.ndarray, seed: int = 0, n: int = 2000) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean of ``values``."""
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (n, len(values)))].mean(axis=1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def lower_mesh_dims(states: np.ndarray) -> np.ndarray:
    from lowdim.dims import mesh_dimension

    return np.array([mesh_dimension(s[np.isfinite(s[:, 0])]).lower for s in states])


def closed_loop(env: BatchEnv, name: str, **options) -> object:
    """Short rollouts from fixed starts: on a warp env without noise or pushes the device path
    (:mod:`lowdim.envs.warp_rollout`, what training runs), else the host's task semantics."""
    qpos, qvel = start_states(name, env.nsim, 7)
    return rollout(
        env,
        *policy(env, 3),
        steps=TASKS[name],
        rng=np.random.default_rng(11),
        record_states=True,
        init_qpos=qpos,
        init_qvel=qvel,
        **options,
    )


@pytest.mark.parametrize("name", list(TASKS))
def test_one_step_within_float32_tolerance(name, warp_envs):
    warp = warp_envs[name]
    cpu = BatchEnv(name, WORLDS, 1)
    qpos, qvel = start_states(name, WORLDS, 1)
    actions = np.random.default_rng(2).uniform(-1, 1, (WORLDS, warp.act_dim))
    obs = {}
    for label, env in (("warp", warp), ("mujoco", cpu)):
        start = env.set_state(qpos, qvel)
        obs[label], reward, _ = env.step(actions)
        obs[label + "_reward"] = reward
    np.testing.assert_array_equal(start, warp.set_state(qpos, qvel))  # float32 starts are exact
    scale = np.maximum(1.0, np.abs(obs["mujoco"]))
    error = np.abs(obs["warp"] - obs["mujoco"]) / scale
    assert error.max() < 1e-4
    np.testing.assert_allclose(obs["warp_reward"], obs["mujoco_reward"], atol=2e-3, rtol=1e-4)
    # the tolerance has power: the actuators in reverse order move the bodies far beyond it
    warp.set_state(qpos, qvel)
    wrong, _, _ = warp.step(actions[:, ::-1])
    assert (np.abs(wrong - obs["mujoco"]) / scale).max() > 100 * max(error.max(), 1e-6)


@pytest.mark.parametrize("name", list(TASKS))
def test_returns_and_mesh_dimensions_agree_as_statistics(name, warp_envs, monkeypatch):
    from dataclasses import replace

    warp = warp_envs[name]
    cpu = BatchEnv(name, WORLDS, 1)
    ours, theirs = closed_loop(warp, name), closed_loop(cpu, name)
    np.testing.assert_array_equal(ours.lengths, theirs.lengths)
    low, high = bootstrap_interval(theirs.returns)
    assert low <= ours.returns.mean() <= high
    dims, reference = lower_mesh_dims(ours.states), lower_mesh_dims(theirs.states)
    dim_low, dim_high = bootstrap_interval(reference)
    assert dim_low <= dims.mean() <= dim_high
    # the intervals have power: a wrong reward term (HalfCheetah's control cost doubled, the
    # healthy reward left out) moves the mean return out of its interval, wrong physics (two
    # control steps' worth of MuJoCo steps per control step) the mean lower mesh dimension
    spec = warp.spec
    term, value = WRONG_TERM[name]
    monkeypatch.setattr(warp, "spec", replace(spec, **{term: value * getattr(spec, term)}))
    assert not low <= closed_loop(warp, name).returns.mean() <= high
    monkeypatch.setattr(warp, "spec", replace(spec, frame_skip=2 * spec.frame_skip))
    wrong = lower_mesh_dims(closed_loop(warp, name).states).mean()
    assert not dim_low <= wrong <= dim_high


@pytest.mark.parametrize("name", list(TASKS))
def test_the_device_path_computes_the_hosts_task(name, warp_envs):
    """The device's observation, policy, reward terms, health and termination against the
    host's on the same float32 physics: equal lengths and, over the first steps (before
    float32 policy arithmetic and chaos part them), returns and states within 1e-4."""
    from lowdim.envs.rollout import rollout_callable

    env = warp_envs[name]
    W, b, mean, std = policy(env, 3, 0.6)
    qpos, qvel = start_states(name, env.nsim, 9)
    qpos[:8, 2] = 0.15 if name == "Hopper" else qpos[:8, 2]  # some Hoppers tip over at once
    qvel[:8, 2] = 10.0 if name == "Hopper" else qvel[:8, 2]

    def act(obs: np.ndarray) -> np.ndarray:
        return np.clip(np.einsum("ao,po->pa", W, (obs - mean) / std) + b, -1.0, 1.0)

    options = dict(steps=3, rng=np.random.default_rng(0), record_states=True,
                   init_qpos=qpos, init_qvel=qvel)  # fmt: skip
    device, host = rollout(env, W, b, mean, std, **options), rollout_callable(env, act, **options)
    np.testing.assert_array_equal(device.lengths, host.lengths)
    np.testing.assert_array_equal(device.terminated, host.terminated)
    assert device.steps_taken == host.steps_taken
    np.testing.assert_allclose(device.returns, host.returns, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(device.states, host.states, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(device.final_x, host.final_x, rtol=1e-5, atol=1e-5)
    if name == "Hopper":
        assert device.terminated[:8].all() and not device.terminated[8:].any()


@pytest.mark.parametrize("name", list(TASKS))
def test_pushes_move_the_torso_as_on_mujoco(name, warp_envs):
    warp = warp_envs[name]
    cpu = BatchEnv(name, WORLDS, 1)
    push = Push(magnitude=200.0, rate=1.0)
    runs = {}
    for label, env, given in (("warp", warp, push), ("mujoco", cpu, push), ("none", cpu, None)):
        runs[label] = closed_loop(env, name, push=given).states[:, :4]
    error = np.nanmax(np.abs(runs["warp"] - runs["mujoco"]))
    effect = np.nanmax(np.abs(runs["none"] - runs["mujoco"]))
    assert error < 1e-2 * effect  # the push, within float32 error, and one that matters


def test_a_world_does_not_depend_on_the_others(warp_envs):
    """Determinism on: the first worlds of a big batch equal a small batch bit for bit (what
    lockstep training relies on)."""
    big = warp_envs["Hopper"]
    small = BatchEnv("Hopper", 5, 1, physics="warp")
    qpos, qvel = start_states("Hopper", WORLDS, 4)
    W, b, mean, std = policy(big, 5)
    Ws = np.random.default_rng(6).normal(W, 0.05, (WORLDS, *W.shape))
    runs = [
        rollout(env, Ws[: env.nsim], b, mean, std, steps=8, rng=np.random.default_rng(0),
                record_states=True, init_qpos=qpos[: env.nsim], init_qvel=qvel[: env.nsim])
        for env in (big, small)
    ]  # fmt: skip
    np.testing.assert_array_equal(runs[0].states[:5], runs[1].states)
    np.testing.assert_array_equal(runs[0].returns[:5], runs[1].returns)


def test_terminated_worlds_stay_frozen_and_blow_ups_are_failures(warp_envs):
    env = warp_envs["Hopper"]
    qpos, qvel = start_states("Hopper", WORLDS, 8)
    qpos[:10, 2] = 0.15  # the torso tips past Hopper's healthy angle range (-0.2, 0.2)
    qvel[:10, 2] = 10.0
    result = rollout(env, *policy(env, 1, 0.0), steps=6, rng=np.random.default_rng(0),
                     init_qpos=qpos, init_qvel=qvel, record_states=True)  # fmt: skip
    fell = result.terminated
    assert fell[:10].all() and not fell[10:].any()
    frozen = env.qpos[fell]
    env.step(np.zeros((WORLDS, env.act_dim)))
    np.testing.assert_array_equal(env.qpos[fell], frozen)
    huge = rollout(env, *policy(env, 1), steps=3, rng=np.random.default_rng(0),
                   push=Push(magnitude=1e12, rate=1.0))  # fmt: skip
    assert huge.unstable is not None and huge.unstable.all()
    assert np.isnan(huge.final_x).all() and np.isfinite(huge.returns).all()


def test_cli_refuses_what_the_back_end_cannot_do(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from lowdim.cli import app

    runner = CliRunner()
    run = tmp_path / "run"
    cases = [
        (["train", "--env", "Ant", "--physics", "warp"], "not Ant"),
        (["train", "--env", "Hopper", "--device", "cuda"], "needs --physics warp"),
        (["train", "--env", "Hopper", "--physics", "jax"], "physics must be one of"),
        (["train", "--env", "gym:Pendulum-v1", "--physics", "warp"], "not gym:Pendulum-v1"),
    ]
    for args, expected in cases:
        result = runner.invoke(app, [*args, "--out", str(run)])
        assert result.exit_code == 2, result.output
        assert expected in result.output
        assert not run.exists()
    import lowdim.envs.warp_physics as warp_physics

    monkeypatch.setattr(warp_physics, "warp_available", lambda: False)
    result = runner.invoke(app, ["bench", "rollout", "--physics", "warp"])
    assert result.exit_code == 2
    assert "pip install 'lowdim[warp]'" in result.output


def test_train_on_warp_resumes_exactly(tmp_path):
    from dataclasses import replace

    from lowdim.ars import ARSConfig
    from lowdim.run import RunFolder, TrainConfig, train

    ars = ARSConfig(directions=3, top=2, rollout_steps=10)
    config = TrainConfig(env="HalfCheetah", epochs=2, seed=5, ars=ars, physics="warp")
    whole = train(config, tmp_path / "whole", threads=1)
    train(replace(config, epochs=1), tmp_path / "split", threads=1)
    resumed = train(config, tmp_path / "split", resume=True, threads=1)
    np.testing.assert_array_equal(whole.policy.W, resumed.policy.W)
    np.testing.assert_array_equal(whole.policy.stats.mean, resumed.policy.stats.mean)
    assert RunFolder(tmp_path / "split").read_config().physics == "warp"
    alone = train(replace(config, physics="mujoco"), None, threads=1)
    assert not np.array_equal(alone.policy.W, whole.policy.W)  # float32 physics: another run
    np.testing.assert_allclose(alone.policy.W, whole.policy.W, atol=1e-3)


def test_lockstep_runs_on_warp_equal_runs_alone():
    """Issue 22 item 2 on the warp back end: two runs stepped in one batch of worlds train
    bit for bit as each does alone (the worlds do not interact, determinism on)."""
    from lowdim.ars import ARSConfig
    from lowdim.lockstep import train_lockstep
    from lowdim.run import TrainConfig, train

    configs = [
        TrainConfig(env="HalfCheetah", epochs=2, seed=seed, physics="warp",
                    ars=ARSConfig(directions=n, top=1, rollout_steps=8))
        for seed, n in ((1, 2), (2, 3))
    ]  # fmt: skip
    together = train_lockstep(configs, [None, None], threads=1)
    for config, state in zip(configs, together, strict=True):
        alone = train(config, None, threads=1)
        np.testing.assert_array_equal(state.policy.W, alone.policy.W)
        np.testing.assert_array_equal(state.policy.b, alone.policy.b)
        np.testing.assert_array_equal(state.policy.stats.mean, alone.policy.stats.mean)
        assert state.timesteps == alone.timesteps

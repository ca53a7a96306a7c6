"""The MuJoCo Warp back end (issue 22) on Warp's CPU device, against ``mujoco.batch``.

Warp integrates in float32 and chaotic rollouts part from float64 ones, so agreement is tested
as statistics: one step within float32 tolerance; over short closed-loop rollouts from the same
initial states, the mean return and the mean lower mesh dimension within the ``mujoco`` back
end's bootstrap intervals. Each check is shown to have power: the same bounds reject a back end
with a wrong actuator order (reward and motion), a wrong observation order or a wrong push.
The disturbances the device path draws itself (:mod:`lowdim.envs.warp_rollout`: its own random
stream) are tested the same way, against the ``mujoco`` back end's statistics, with the same kind
of power checks (twice the noise or push); its semantics (termination, ``return_steps``, blown-up
worlds) against the host's loop on the same physics, its random numbers for determinism.
The CPU device takes ~15-50 ms per MuJoCo step whatever the number of worlds, so the tests use
many worlds and few steps; its kernels compile once per machine (Warp's kernel cache).
"""

from __future__ import annotations

import numpy as np
import pytest

from lowdim.envs import BatchEnv, Push, rollout
from lowdim.envs.warp_physics import warp_available

pytestmark = [
    pytest.mark.skipif(not warp_available(), reason="the lowdim[warp] extra is not installed"),
    pytest.mark.slow,  # MuJoCo Warp's kernels compile or load once per process
    pytest.mark.float32,  # Warp rounds a 1e-12 perturbation away: not in the jitter pass
]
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


def bootstrap_interval(
    values: np.ndarray, seed: int = 0, n: int = 2000, level: float = 0.95
) -> tuple[float, float]:
    """``level`` (95%) percentile bootstrap interval of the mean of ``values``."""
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (n, len(values)))].mean(axis=1)
    tail = (1.0 - level) / 2
    return float(np.quantile(means, tail)), float(np.quantile(means, 1.0 - tail))


def lower_mesh_dims(states: np.ndarray) -> np.ndarray:
    from lowdim.dims import mesh_dimension

    return np.array([mesh_dimension(s[np.isfinite(s[:, 0])]).lower for s in states])


def closed_loop(
    env: BatchEnv,
    name: str,
    host: bool = False,
    steps: int | None = None,
    seed: int = 11,
    **options,
) -> object:
    """Short rollouts from fixed starts: on a warp env the device path
    (:mod:`lowdim.envs.warp_rollout`, what training runs); ``host=True``: the host's loop with
    the same policy (:func:`~lowdim.envs.rollout_callable`, its random numbers the host's)."""
    qpos, qvel = start_states(name, env.nsim, 7)
    run = linear_callable if host else rollout
    return run(
        env,
        *policy(env, 3),
        steps=steps or TASKS[name],
        rng=np.random.default_rng(seed),
        record_states=True,
        init_qpos=qpos,
        init_qvel=qvel,
        **options,
    )


def linear_callable(env: BatchEnv, W, b, mean, std, **options) -> object:
    """:func:`rollout`'s linear policy as a callable: the host's loop on any back end."""
    from lowdim.envs.rollout import rollout_callable

    def act(obs: np.ndarray) -> np.ndarray:
        return np.einsum("ao,po->pa", W, (obs - mean) / std) + b

    return rollout_callable(env, act, **options)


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
    # the host's loop on both (the same random numbers): WarpBatch's upload of the pushes
    for label, env, given in (("warp", warp, push), ("mujoco", cpu, push), ("none", cpu, None)):
        runs[label] = closed_loop(env, name, host=True, push=given).states[:, :4]
    error = np.nanmax(np.abs(runs["warp"] - runs["mujoco"]))
    effect = np.nanmax(np.abs(runs["none"] - runs["mujoco"]))
    assert error < 1e-2 * effect  # the push, within float32 error, and one that matters


def still(env: BatchEnv) -> tuple[np.ndarray, ...]:
    """The zero policy: its action is the action noise alone."""
    n_act, n_obs = env.act_dim, env.obs_dim
    return np.zeros((n_act, n_obs)), np.zeros(n_act), np.zeros(n_obs), np.ones(n_obs)


def test_device_noise_has_the_asked_distribution(warp_envs):
    """Observation and action noise drawn on the device: zero-mean Gaussian of the asked std,
    independent from world to world, the observation noise the policy's and recorded only with
    record_noisy_obs; the switches and the other disturbances leave the numbers as they are."""
    env = warp_envs["HalfCheetah"]
    qpos, qvel = start_states("HalfCheetah", env.nsim, 2)
    true_obs = env.set_state(qpos, qvel)  # float32 state: the device's observation exactly

    def run(seed: int = 0, **options) -> tuple[np.ndarray, np.ndarray]:
        """(recorded observation - true one, the step's actions) of one control step."""
        options = dict(dict(clip_actions=False), **options)
        result = rollout(env, *still(env), steps=1, rng=np.random.default_rng(seed),
                         record_states=True, init_qpos=qpos, init_qvel=qvel, **options)  # fmt: skip
        return result.states[:, 0] - true_obs, env._ctrl.copy()

    obs_noise, action_noise = run(obs_std=0.2, action_std=0.5, record_noisy_obs=True)
    for noise, std in ((obs_noise, 0.2), (action_noise, 0.5)):  # 1632 and 576 numbers
        z = noise.ravel() / std
        assert abs(z.mean()) < 0.15  # standard errors: 0.025 and 0.042
        assert 0.9 < z.std() < 1.1  # standard errors below 3%: twice or half the std is far out
        assert abs(np.mean(np.abs(z) < 1.0) - 0.683) < 0.06  # Gaussian (a uniform: 0.577)
        assert abs(np.corrcoef(noise[:-1].ravel(), noise[1:].ravel())[0, 1]) < 0.15
    not_recorded, acted = run(obs_std=0.2, action_std=0.5)
    np.testing.assert_array_equal(not_recorded, 0.0)  # the true observation recorded
    np.testing.assert_array_equal(acted, action_noise)  # the same numbers, same seed
    _, alone = run(action_std=0.5, push=Push(50.0, 0.5))  # no obs noise, pushes: the same
    np.testing.assert_array_equal(alone, action_noise)
    _, clipped_first = run(action_std=0.5, clip_actions=True, action_noise_before_clip=True)
    np.testing.assert_array_equal(clipped_first, np.clip(action_noise, -1.0, 1.0))
    _, clipped_then_noise = run(action_std=0.5, clip_actions=True)  # clip(0) + noise
    np.testing.assert_array_equal(clipped_then_noise, action_noise)
    assert np.abs(action_noise).max() > 1.0  # so that clipping mattered
    _, other_seed = run(seed=1, action_std=0.5)
    assert (other_seed != action_noise).all()
    W, b, mean, std = policy(env, 3)  # the policy acts on the noisy observation it was given
    seen = rollout(env, W, b, mean, std, steps=1, rng=np.random.default_rng(0), obs_std=0.2,
                   record_states=True, record_noisy_obs=True, clip_actions=False,
                   init_qpos=qpos, init_qvel=qvel).states[:, 0]  # fmt: skip
    assert np.abs(seen - true_obs).min() > 0.0
    expected = np.einsum("ao,po->pa", W, (seen - mean) / std) + b
    np.testing.assert_allclose(env._ctrl, expected, rtol=1e-4, atol=1e-4)


def velocity_kicks(env: BatchEnv, name: str, steps: int, pushes: list) -> list[np.ndarray]:
    """Each world's squared change of torso (x, z) velocity, ``(nsim, 2)``, after ``steps``
    control steps under each ``(seed, push)`` of ``pushes``, against the same steps unpushed."""
    closed_loop(env, name, steps=steps)
    unpushed = env.qvel[:, :2]  # rootx, rootz: the slide joints of all three tasks
    kicks = []
    for seed, push in pushes:
        closed_loop(env, name, steps=steps, seed=seed, push=push)
        kicks.append((env.qvel[:, :2] - unpushed) ** 2)
    return kicks


def mujoco_kicks(name: str, steps: int, push: Push, seeds=(1, 2, 3)) -> np.ndarray:
    """:func:`velocity_kicks` on the mujoco back end, averaged over ``seeds``."""
    env = BatchEnv(name, WORLDS, 1)
    return np.mean(velocity_kicks(env, name, steps, [(seed, push) for seed in seeds]), axis=0)


def within(ours: np.ndarray, reference: np.ndarray) -> bool:
    """Whether 0 is in the 99% bootstrap interval of the paired (same start) differences."""
    low, high = bootstrap_interval(ours - reference, level=0.99)
    return low <= 0.0 <= high


@pytest.mark.parametrize("name", list(TASKS))
def test_device_pushes_match_mujoco_as_statistics(name, warp_envs):
    """A push at rate 1 for one control step, drawn on the device: the size of the velocity kick
    and its z part in mujoco's 99% intervals (paired by start, mujoco averaged over 3 seeds);
    a push of twice the magnitude is far outside (~10 to 30 standard errors), and so would be a
    push in y instead of z (a z part of ~0: ~20 standard errors out, measured on mujoco)."""
    push = Push(300.0, 1.0)
    reference = mujoco_kicks(name, 1, push)
    ours, doubled = velocity_kicks(warp_envs[name], name, 1, [(5, push), (5, Push(600.0, 1.0))])
    assert within(ours.sum(axis=1), reference.sum(axis=1))
    assert within(ours[:, 1], reference[:, 1])  # the z part: a push in y would have none
    assert not within(doubled.sum(axis=1), reference.sum(axis=1))


def test_held_pushes_keep_their_force(warp_envs):
    """At a low rate a held push stays on until the world's next one: from one seed (the same
    pushes at the same steps, held or not) it kicks Hopper's torso several times harder than
    one-step pushes do (~8 times, as on mujoco; HalfCheetah's ~2 leaves no wide margin), and its
    kicks (two seeds) are in mujoco's 99% interval."""
    held, once = Push(200.0, 0.25, hold=True), Push(200.0, 0.25)
    env = warp_envs["Hopper"]
    *held_kicks, once_kicks = velocity_kicks(env, "Hopper", 6, [(4, held), (5, held), (4, once)])
    assert held_kicks[0].sum(axis=1).mean() > 3.0 * once_kicks.sum(axis=1).mean()
    ours = np.mean(held_kicks, axis=0).sum(axis=1)
    assert within(ours, mujoco_kicks("Hopper", 6, held).sum(axis=1))


@pytest.mark.parametrize("name", list(TASKS))
def test_returns_under_disturbances_agree_as_statistics(name, warp_envs):
    """All of them at once (action and observation noise, pushes): the device's returns in
    mujoco's 99% interval (paired by start, mujoco averaged over 4 seeds); action noise twice as
    strong is outside (a larger control cost, earlier falls)."""
    disturbances = dict(action_std=0.5, obs_std=0.1, push=Push(100.0, 0.2))
    cpu = BatchEnv(name, WORLDS, 1)
    reference = np.mean(
        [closed_loop(cpu, name, seed=seed, **disturbances).returns for seed in (1, 2, 3, 4)],
        axis=0,
    )
    env = warp_envs[name]
    assert within(closed_loop(env, name, seed=9, **disturbances).returns, reference)
    wrong = closed_loop(env, name, seed=9, **dict(disturbances, action_std=1.0)).returns
    assert not within(wrong, reference)


HOST_CASES = [
    dict(continue_after_termination=True, return_steps=2, clip_actions=False),
    dict(continue_after_termination=True, returns_past_termination=True),
    dict(return_steps=2),
]


def test_the_device_path_ends_worlds_as_the_host(warp_envs):
    """continue_after_termination, return_steps, returns_past_termination, clip_actions and
    blown-up worlds, without noise, against the host's loop (rollout_callable) on the same
    float32 physics: the same lengths, flags, steps taken, NaN rows and final state; returns,
    states and final x within float32 error. Worlds 0-3 terminate at once, 4-5 blow up."""
    name = "Hopper"
    env = warp_envs[name]
    W, b, mean, std = policy(env, 3, 0.6)
    qpos, qvel = start_states(name, env.nsim, 9)
    qpos[:4, 2], qvel[:4, 2] = 0.15, 10.0  # tipped over
    qvel[4:6, 0] = 1e11  # beyond mjMAXVAL: unstable at the first step
    returns = []
    for options in HOST_CASES:
        options = dict(steps=4, rng=np.random.default_rng(0), record_states=True,
                       init_qpos=qpos, init_qvel=qvel, **options)  # fmt: skip
        device = rollout(env, W, b, mean, std, **options)
        device_state = np.array(env.qpos), np.array(env.qvel), np.array(env.active)  # copies
        host = linear_callable(env, W, b, mean, std, **options)
        for field in ("lengths", "terminated", "unstable"):
            np.testing.assert_array_equal(getattr(device, field), getattr(host, field))
        assert device.steps_taken == host.steps_taken
        np.testing.assert_allclose(device.returns, host.returns, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(device.states, host.states, rtol=1e-4, atol=1e-4)  # NaNs too
        np.testing.assert_allclose(device.final_x, host.final_x, rtol=1e-5, atol=1e-5)
        for ours, theirs in zip(device_state, (env.qpos, env.qvel, env.active), strict=True):
            np.testing.assert_allclose(ours, theirs, rtol=1e-3, atol=1e-3)  # tumbling ones too
        assert device.terminated[:4].all() and not device.terminated[4:].any()
        assert device.unstable[4:6].all() and not device.unstable[6:].any()
        assert (device.lengths[:6] == 1).all() and (device.lengths[6:] == 4).all()
        returns.append(device.returns)
    continued, past, counted = returns
    assert (past[:4] != continued[:4]).all()  # the rewards after termination count
    np.testing.assert_array_equal(past[4:6], 0.0)  # blown up at the first step: nothing
    assert (counted[6:] != past[6:]).all()  # two steps of four


def test_stepping_on_after_a_device_rollout_starts_from_the_envs_state(warp_envs):
    """After a rollout in which worlds stopped (their device rows fall on, unforced, while the
    env keeps their end states), stepping every world again starts from the env's state: the
    same as setting that state and stepping (on CUDA the device rows are no view of the host's,
    so only an upload makes it so)."""
    name = "Hopper"
    env = warp_envs[name]
    W, b, mean, std = policy(env, 3, 0.6)
    qpos, qvel = start_states(name, env.nsim, 9)
    qpos[:4, 2], qvel[:4, 2] = 0.15, 10.0  # tipped over: stopped at the first step
    rollout(env, W, b, mean, std, steps=6, rng=np.random.default_rng(0), init_qpos=qpos,
            init_qvel=qvel)  # fmt: skip
    left_qpos, left_qvel = np.array(env.qpos), np.array(env.qvel)
    actions = np.random.default_rng(1).uniform(-1, 1, (env.nsim, env.act_dim))
    env.set_active(np.ones(env.nsim, dtype=bool))
    stepped, _, _ = env.step(actions)
    stepped = np.array(stepped)
    env.set_state(left_qpos, left_qvel)
    expected, _, _ = env.step(actions)
    np.testing.assert_allclose(stepped, expected, rtol=1e-5, atol=1e-5)


def same_rollout(one, other, worlds: slice = slice(None)) -> None:
    """``one`` and ``other`` equal bit for bit over ``worlds``."""
    for field in ("returns", "lengths", "terminated", "states", "final_x"):
        np.testing.assert_array_equal(getattr(one, field)[worlds], getattr(other, field)[worlds])
    assert (one.unstable is None) == (other.unstable is None)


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


def test_device_disturbances_are_deterministic_and_per_world(warp_envs):
    """Disturbances drawn on the device from one seed: the same seed gives the same rollout bit
    for bit, another seed another; a world's rollout does not depend on the other worlds (their
    policies permuted and their starts tipped so that they stop at once), nor on the batch."""
    big, small = warp_envs["Hopper"], BatchEnv("Hopper", 5, 1, physics="warp")
    qpos, qvel = start_states("Hopper", WORLDS, 4)
    W, b, mean, std = policy(big, 5)
    Ws = np.random.default_rng(6).normal(W, 0.05, (WORLDS, *W.shape))

    def run(env: BatchEnv, Ws: np.ndarray, qpos, qvel, seed: int = 3):
        return rollout(env, Ws, b, mean, std, steps=4, rng=np.random.default_rng(seed),
                       record_states=True, init_qpos=qpos, init_qvel=qvel, action_std=0.2,
                       obs_std=0.05, push=Push(150.0, 0.3, hold=True))  # fmt: skip

    first = run(big, Ws, qpos, qvel)
    same_rollout(first, run(big, Ws, qpos, qvel))
    assert first.steps_taken == run(big, Ws, qpos, qvel).steps_taken
    others_qpos, others_qvel, others_W = qpos.copy(), qvel.copy(), Ws.copy()
    others_qpos[5:, 2], others_qvel[5:, 2] = 0.15, 10.0
    others_W[5:] = Ws[5:][::-1]
    others = run(big, others_W, others_qpos, others_qvel)
    assert others.terminated[5:].all() and not first.terminated[5:].all()
    same_rollout(first, others, slice(5))
    same_rollout(first, run(small, Ws[:5], qpos[:5], qvel[:5]), slice(5))
    assert not np.array_equal(run(big, Ws, qpos, qvel, seed=4).returns, first.returns)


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

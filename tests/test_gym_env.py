"""The general path (issue 21 item 3): any Gymnasium environment with Box spaces as
``--env gym:<id>``, on :class:`lowdim.envs.GymEnv`: train, evaluate, results independent of how
many simulations are stepped together, equal to the fast path on Hopper, and one-line refusals."""

from __future__ import annotations

import csv
import json
import textwrap
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import lowdim
from lowdim.envs import BatchEnv, GymEnv, canonical_env_name, env_spec, make_env
from lowdim.envs.gym_env import episode_seeds
from lowdim.envs.rollout import action_bounds, rollout
from lowdim.evaluate import evaluate_policy
from lowdim.policy import LinearPolicy, load_policy
from lowdim.run import TIMING_FIELDS
from test_registries import _lowdim

PENDULUM = "gym:Pendulum-v1"
DATA = Path(lowdim.__file__).parent / "data"
TINY = ["--directions", "3", "--top", "2", "--rollout-steps", "50", "--seed", "4"]


def _metrics(folder):
    with (folder / "metrics.csv").open() as f:
        return [
            {k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in csv.DictReader(f)
        ]


def _same_policy(a, b) -> None:
    with np.load(a / "policy.npz") as pa, np.load(b / "policy.npz") as pb:
        assert set(pa.files) == set(pb.files)
        for key in pa.files:
            np.testing.assert_array_equal(pa[key], pb[key], err_msg=key)


def test_pendulum_trains_resumes_exactly_and_evaluates(cli, tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    done = cli("train", "--env", PENDULUM, "--epochs", 3, "--out", whole, *TINY, "--no-progress")
    assert done.exit_code == 0, done.output
    assert {p.name for p in whole.iterdir()} >= {"config.json", "metrics.csv", "policy.npz"}
    assert json.loads((whole / "config.json").read_text())["env"] == PENDULUM
    rows = _metrics(whole)
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    assert all(int(r["timesteps"]) == 6 * 50 * (i + 1) for i, r in enumerate(rows))
    policy = load_policy(whole / "policy.npz")
    assert policy.env == PENDULUM and policy.W.shape == (1, 3)

    # two epochs, then --resume to three: the same run as three in one go
    first = cli("train", "--env", PENDULUM, "--epochs", 2, "--out", split, *TINY,
                "--checkpoint-every", 1, "--no-progress")  # fmt: skip
    assert first.exit_code == 0, first.output
    resumed = cli("train", "--resume", "--epochs", 3, "--out", split, "--no-progress")
    assert resumed.exit_code == 0, resumed.output
    assert _metrics(split) == rows
    _same_policy(split, whole)

    ev = cli("evaluate", whole, "--episodes", 3, "--steps", 300, "--return-steps", 200, "--json")
    assert ev.exit_code == 0, ev.output
    out = json.loads(ev.stdout)
    assert out["env"] == PENDULUM and out["episodes"] == 3 and out["failure_rate"] == 0.0
    assert all(np.isfinite(out[k]) for k in ("return_mean", "lower_mean", "madogram_mean"))
    assert out["final_x_mean"] is None  # no x position outside MuJoCo (JSON null)
    noisy = cli("evaluate", whole, "--episodes", 2, "--steps", 100, "--action-std", 0.1, "--json")
    assert noisy.exit_code == 0, noisy.output
    assert json.loads(noisy.stdout)["failure_rate_authors"] is None  # the final-x rule: no x


def _chunked_returns(seeds, W, b, size: int, steps: int = 60) -> np.ndarray:
    """Returns of simulation i (seed ``seeds[i]``, policy ``W[i] o + b[i]`` clipped) when the
    simulations are stepped ``size`` at a time, each chunk one :class:`GymEnv`."""
    returns = []
    for start in range(0, len(seeds), size):
        part = slice(start, start + size)
        env = GymEnv(PENDULUM, len(seeds[part]))
        low, high = action_bounds(env)
        obs, total = env.reset(seeds=seeds[part]), np.zeros(env.nsim)
        for _ in range(steps):
            actions = np.clip(np.einsum("pao,po->pa", W[part], obs) + b[part], low, high)
            obs, reward, _ = env.step(actions)
            total += reward
        returns.append(total)
        env.close()
    return np.concatenate(returns)


def test_results_do_not_depend_on_how_many_simulations_step_together():
    rng = np.random.default_rng(11)
    seeds = episode_seeds(np.random.default_rng(3), 8)
    W, b = rng.standard_normal((8, 1, 3)), 0.5 * rng.standard_normal((8, 1))
    by_size = {size: _chunked_returns(seeds, W, b, size) for size in (1, 3, 8)}
    np.testing.assert_array_equal(by_size[1], by_size[8])
    np.testing.assert_array_equal(by_size[3], by_size[8])
    assert len(set(by_size[8].tolist())) == 8  # eight different episodes, not one repeated

    # the same through rollout(): it draws the seeds from its generator (episode_seeds), so the
    # first k episodes of a batch of n are the episodes of a batch of k
    def returns(n: int) -> np.ndarray:
        return rollout(GymEnv(PENDULUM, n), W[:n], b[:n], np.zeros(3), np.ones(3), steps=60,
                       rng=np.random.default_rng(3)).returns  # fmt: skip

    np.testing.assert_array_equal(returns(8), by_size[8])
    np.testing.assert_array_equal(returns(3), by_size[8][:3])
    # and through the protocol: lowdim evaluate --episodes 3 is the first 3 of --episodes 8
    policy = LinearPolicy.zeros(3, 1, PENDULUM)
    policy.W[...] = W[0]
    eight = evaluate_policy(policy, PENDULUM, episodes=8, steps=250, return_steps=200, seed=5)
    three = evaluate_policy(policy, PENDULUM, episodes=3, steps=250, return_steps=200, seed=5)
    np.testing.assert_array_equal(three.returns, eight.returns[:3])
    np.testing.assert_array_equal(three.lower, eight.lower[:3])


@pytest.mark.jitter
@pytest.mark.parametrize("keep_stepping", [False, True], ids=["stop", "keep-stepping"])
def test_general_path_equals_the_fast_path_on_hopper(keep_stepping):
    # Measured: bit for bit. gym:Hopper-v5 steps Gymnasium's own Hopper-v5 and the fast path
    # equals it step for step (test_envs_fidelity), so from the same initial states (the gym
    # path's reset, handed to the fast path as init_qpos/init_qvel) the same policy gives the
    # same returns, lengths, recorded states and final x exactly, disturbances included (the
    # generator is at the same place once the reset is done). Under --fp-jitter both start from
    # the same perturbed state (the perturbation is idempotent), so it holds there too.
    policy = load_policy(DATA / "hopper-madogram-seed0.npz", env="Hopper")
    n, steps = 3, 400
    seeds = episode_seeds(np.random.default_rng(0), n)
    qpos, qvel = hopper_reset_states(seeds)
    common = dict(steps=steps, record_states=True, action_std=0.05, obs_std=0.01,
                  continue_after_termination=keep_stepping)  # fmt: skip
    args = (policy.W, policy.b, policy.mean, policy.std)
    general = rollout(GymEnv("gym:Hopper-v5", n), *args, rng=np.random.default_rng(0), **common)
    rng = np.random.default_rng(0)
    episode_seeds(rng, n)  # where the general path's reset leaves its generator
    fast = rollout(BatchEnv("Hopper", n, nthread=1), *args, rng=rng, init_qpos=np.array(qpos),
                   init_qvel=np.array(qvel), **common)  # fmt: skip
    np.testing.assert_array_equal(general.returns, fast.returns)
    np.testing.assert_array_equal(general.lengths, fast.lengths)
    np.testing.assert_array_equal(general.terminated, fast.terminated)
    np.testing.assert_array_equal(general.states, fast.states)
    np.testing.assert_array_equal(general.final_x, fast.final_x)
    assert general.steps_taken == fast.steps_taken
    assert fast.returns.min() > 500  # hopping: not three falls at the start


def test_spaces_and_names():
    spec = env_spec("gym:Pendulum-v1")
    assert (spec.obs_dim, spec.act_dim, spec.mujoco) == (3, 1, False)
    assert canonical_env_name("  GYM:Pendulum-v1 ") == PENDULUM
    env = make_env(PENDULUM, 2)
    assert isinstance(env, GymEnv)
    np.testing.assert_array_equal(action_bounds(env)[1], [2.0])
    assert isinstance(make_env("Hopper", 1, 1), BatchEnv)
    # any policy (item 4) on the general path: a callable sees the raw observations
    seen = []

    def act(obs):
        seen.append(obs.shape)
        return -obs[:, 2:3]

    result = evaluate_policy(act, PENDULUM, episodes=2, steps=250, return_steps=200)
    assert seen[0] == (2, 3) and np.isfinite(result.returns).all()


@pytest.mark.parametrize(
    "name, expected",
    [
        ("gym:NoSuchEnv-v0", "unknown Gymnasium environment gym:NoSuchEnv-v0"),
        ("gym:mypkg/MyEnv-v0", "lowdim --import mypkg"),
        ("gym:CartPole-v1", "action space is Discrete(2)"),
        ("gym:FrozenLake-v1", "observation space is Discrete(16)"),
        ("gym:", "needs a Gymnasium id"),
    ],
)
def test_unusable_ids_are_refused_in_one_line(cli, tmp_path, name, expected):
    with pytest.raises(ValueError, match=r"Box|Gymnasium|--import"):
        env_spec(name)
    out = tmp_path / "run"
    done = cli("train", "--env", name, "--epochs", 1, "--out", out, "--no-progress")
    assert done.exit_code == 2
    assert done.output.startswith("lowdim: error: ") and done.output.count("\n") == 1
    assert expected in done.output
    assert not out.exists()


def test_what_only_a_task_has_is_refused_for_gym_ids(cli, tmp_path):
    trained = tmp_path / "p.npz"
    LinearPolicy.zeros(3, 1, PENDULUM).save(trained)
    push = cli("evaluate", trained, "--push-magnitude", 10, "--push-rate", 0.1)
    assert push.exit_code == 2 and push.output.count("\n") == 1 and "pushes" in push.output
    authors = cli("train", "--env", PENDULUM, "--profile", "authors", "--out", tmp_path / "a")
    assert authors.exit_code == 2 and authors.output.count("\n") == 1
    assert "--profile paper" in authors.output and not (tmp_path / "a").exists()
    with pytest.raises(ValueError, match="own reset"):
        evaluate_policy(LinearPolicy.zeros(3, 1, PENDULUM), PENDULUM, steps=10,
                        init_qpos=np.zeros(1), init_qvel=np.zeros(1))  # fmt: skip


TOY_GYM = "lowdim_toy_gym"
TOY_SOURCE = '''
"""A user's package that registers a Gymnasium environment: a damped point on a line."""
import gymnasium
import numpy as np


class Drift(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform(-1, 1, size=2)
        return self.state.copy(), {}

    def step(self, action):
        x, v = self.state
        v = 0.9 * v + 0.1 * float(action[0])
        self.state = np.array([x + 0.1 * v, v])
        return self.state.copy(), -x * x, bool(abs(x) > 3), False, {}


gymnasium.register("lowdimtoy/Drift-v0", entry_point=Drift)
'''


def test_an_id_a_package_registers_works_after_import(tmp_path):
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / f"{TOY_GYM}.py").write_text(textwrap.dedent(TOY_SOURCE))
    args = ["train", "--env", "gym:lowdimtoy/Drift-v0", "--epochs", 2, *TINY, "--no-progress"]
    args = [str(a) for a in args]
    missing = _lowdim([*args, "--out", "r0"], plugins, tmp_path)
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1
    assert "lowdim --import lowdimtoy" in missing.stderr and not (tmp_path / "r0").exists()
    done = _lowdim(["--import", TOY_GYM, *args, "--out", "r1", "--json"], plugins, tmp_path)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["env"] == "gym:lowdimtoy/Drift-v0"
    failed = _lowdim(["--import", "no_such_module_xyz", *args, "--out", "r2"], plugins, tmp_path)
    assert failed.returncode == 2 and failed.stderr.count("\n") == 1
    assert "no_such_module_xyz" in failed.stderr and not (tmp_path / "r2").exists()


def hopper_reset_states(seeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(qpos, qvel)`` of Gymnasium's Hopper-v5 reset with each seed: the gym path's initial
    states, to hand to the fast path."""
    qpos, qvel = [], []
    for seed in seeds:
        env = gymnasium.make("Hopper-v5")
        env.reset(seed=int(seed))
        qpos.append(env.unwrapped.data.qpos.copy())
        qvel.append(env.unwrapped.data.qvel.copy())
        env.close()
    return np.asarray(qpos), np.asarray(qvel)


def test_a_tasks_policy_fits_its_gymnasium_model_and_no_other():
    from lowdim.envs.gym_env import task_twin

    assert task_twin("gym:Hopper-v5") == "Hopper" and task_twin("gym:Hopper-v4") == "Hopper-v4"
    assert task_twin("gym:Pendulum-v1") is None and task_twin("Hopper") is None
    assert task_twin("gym:Hopper-v3") is None  # no registered spec of that version
    path = DATA / "hopper-madogram-seed0.npz"
    for env in ("gym:Hopper-v5", "gym:Hopper-v4"):
        assert load_policy(path, env=env).env == env
    for env in ("gym:Walker2d-v5", "gym:Pendulum-v1"):
        with pytest.raises(ValueError, match="was made for Hopper"):
            load_policy(path, env=env)


def test_a_long_or_path_like_id_is_shown_cut_and_gets_no_import_hint():
    """A 5,000-character id is not echoed whole (it was, three times, in a 15,181-character
    line); a namespace that is no Python package name (gym:../../x) gets no --import hint."""
    from lowdim.envs.gym_env import make_gym_env

    with pytest.raises(ValueError) as long_id:
        make_gym_env("A" * 5000)
    assert len(str(long_id.value)) < 1000 and "(5,000 characters)" in str(long_id.value)
    with pytest.raises(ValueError) as path_like:
        make_gym_env("../../x")
    assert "--import" not in str(path_like.value)
    assert "[namespace/]Name-vN" in str(path_like.value)


def test_mesh_analysis_of_a_gymnasium_id_is_refused_in_one_line():
    from lowdim.envs.tasks import get_task

    with pytest.raises(ValueError, match="gym:Hopper-v5 is a Gymnasium environment, not one"):
        get_task("gym:Hopper-v5")

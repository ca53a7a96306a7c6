"""Reproduce and report on ``gym:<id>`` environments, and pushes on a named body of any
Gymnasium ``MujocoEnv`` (issue 21 item 3): the tiny Pendulum grid end to end, safe store folder
names for hostile ids, ``--push-body`` equal to the fast path's pushes on Hopper, refusals."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import lowdim
from lowdim.envs import BatchEnv, GymEnv, Push
from lowdim.envs.gym_env import episode_seeds
from lowdim.envs.rollout import rollout
from lowdim.evaluate import evaluate_policy
from lowdim.experiment.config import ConfigError, parse_config
from lowdim.experiment.store import (
    env_folder,
    eval_dir,
    folder_env,
    mesh_analysis_path,
    robustness_path,
    run_dir,
)
from lowdim.policy import LinearPolicy, load_policy
from test_gym_env import hopper_reset_states

PENDULUM = "gym:Pendulum-v1"
DATA = Path(lowdim.__file__).parent / "data"

TINY_GYM = """
envs = ["gym:Pendulum-v1"]
posts = ["identity", "lower-mesh"]
seeds = [0, 1]
[profile]
name = "paper"
failure = "termination"
[ars]
directions = 2
top = 1
rollout_steps = 80
transient = 20
[train]
scratch_epochs = 2
mesh_epochs = 2
checkpoint_every = 1
[evaluation]
episodes = 2
steps = 150
return_steps = 150
transient = 20
[robustness]
disturbances = ["action", "obs"]
episodes = 2
steps = 150
tolerance = 0.1
max_probes = 2
"""


def _lowdim(*args, cwd: Path, pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    env = {"PATH": "/usr/bin:/bin"}
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return subprocess.run(
        [sys.executable, "-m", "lowdim.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=cwd,
        env=env,
    )


def _every_path(root: Path) -> list[Path]:
    return sorted(root.rglob("*"))


# ---------------------------------------------------------------------- the tiny grid


@pytest.mark.slow
def test_tiny_pendulum_grid_reproduces_and_reports(tmp_path):
    config, out = tmp_path / "tiny.toml", tmp_path / "store"
    config.write_text(TINY_GYM)
    done = _lowdim(
        "reproduce", "--config", config, "--out", out, "--json", "--no-progress", cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["runs"] == 4 and summary["robustness_tasks"] == 2
    assert summary["mesh_analysis_tasks"] == 0
    # the store: gym:Pendulum-v1's folder is gym.Pendulum-v1 everywhere, no ':' in any path
    paths = _every_path(out)
    assert not [p for p in paths if ":" in str(p.relative_to(out))]
    for post in ("identity", "lower-mesh"):
        for seed in (0, 1):
            assert (
                out / "runs" / "gym.Pendulum-v1" / post / f"seed{seed}" / "policy.npz"
            ).is_file()
            assert (
                out / "evals" / "gym.Pendulum-v1" / post / f"seed{seed}" / "none.json"
            ).is_file()
    for dist in ("action", "obs"):
        assert (out / "robustness" / "gym.Pendulum-v1" / f"{dist}.json").is_file()
    # the lower-mesh runs continued from the seed's identity run (the baseline of a gym: id)
    run_config = json.loads((out / "runs/gym.Pendulum-v1/lower-mesh/seed0/config.json").read_text())
    assert Path(run_config["init"]).parts[-3:] == ("gym.Pendulum-v1", "identity", "seed0")
    # the rows keep the environment's name
    results = pd.read_csv(out / "results.csv")
    assert set(results["env"]) == {PENDULUM}
    assert set(results["disturbance"]) == {"none", "table2", "action", "obs"}
    assert set(results["post"]) == {"identity", "lower-mesh"}
    # the report built (reproduce's own, then lowdim report again, from the store only)
    index = out / "report" / "index.md"
    text = index.read_text()
    assert f"| {PENDULUM} | identity (baseline) |" in text and "(paper -)" in text
    again = _lowdim("report", out, "--json", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert index.read_text().count(PENDULUM) == text.count(PENDULUM)
    # a second pass finds everything done
    second = _lowdim(
        "reproduce", "--config", config, "--out", out, "--json", "--no-progress", "--no-report",
        cwd=tmp_path,
    )  # fmt: skip
    assert second.returncode == 0, second.stderr
    assert json.loads(second.stdout)["runs_trained"] == 0


# ---------------------------------------------------------------- store folder names


@pytest.mark.parametrize(
    "name",
    ["gym:../../x", "gym:a/../../b", "gym:..", "gym:x/..", "gym:.", "gym:/etc/passwd",
     "gym:a\\..\\b", "gym:é/ü+x-v0", "gym:+2F"],
)  # fmt: skip
def test_a_gym_name_is_one_safe_folder_inside_the_store(tmp_path, name):
    folder = env_folder(name)
    assert folder.startswith("gym.") and "/" not in folder and "\\" not in folder
    assert folder not in (".", "..") and ":" not in folder
    assert folder_env(folder) == name  # one name per folder, and back
    store = tmp_path / "store"
    for path in (
        run_dir(store, name, "identity", 0),
        eval_dir(store, name, "identity", 0),
        robustness_path(store, name, "action"),
        mesh_analysis_path(store, name, "identity", 0),
    ):
        assert path.resolve().is_relative_to(store.resolve())
        assert folder in path.parts
    # distinct ids, distinct folders; no gym folder is a task's
    assert env_folder("gym:a/b-v0") != env_folder("gym:a+2Fb-v0")
    assert env_folder("Hopper") == "Hopper" and folder_env("Hopper") == "Hopper"
    assert folder_env("gym.+2") is None and folder_env("gym.a+2f") is None  # not ours


def test_a_hostile_name_in_a_config_is_refused():
    for name in ("gym:../../x", "gym:a/../../b", "gym:" + "A" * 300 + "-v0"):
        with pytest.raises(ConfigError, match=r"envs\[0\]"):
            parse_config(f'envs = ["{name}"]')
    with pytest.raises(ValueError, match="too long"):
        env_folder("gym:" + "A" * 300)


HOSTILE = "lowdim_hostile_gym"
HOSTILE_SOURCE = '''
"""A package that registers Gymnasium ids which, as path components, would climb out."""
import gymnasium

for env_id in ("x/..", ".."):
    gymnasium.register(
        id=env_id,
        entry_point="gymnasium.envs.classic_control.pendulum:PendulumEnv",
        max_episode_steps=200,
    )
'''

HOSTILE_CONFIG = """
envs = ["gym:x/.."]
posts = ["identity"]
seeds = [0]
[profile]
name = "paper"
failure = "termination"
[ars]
directions = 2
top = 1
rollout_steps = 40
transient = 10
[train]
scratch_epochs = 1
checkpoint_every = 1
[evaluation]
episodes = 1
steps = 60
return_steps = 60
transient = 10
table2 = false
[robustness]
disturbances = []
"""


def test_an_id_that_names_dot_dot_stays_inside_the_store(tmp_path):
    # Gymnasium accepts the ids "x/.." and ".." (a user's package may register them): as they
    # are, runs/gym:x/../identity would be runs/identity; their folders are gym.x+2F.. and gym...
    plugin, work = tmp_path / "plugin", tmp_path / "work"
    plugin.mkdir()
    work.mkdir()
    (plugin / f"{HOSTILE}.py").write_text(HOSTILE_SOURCE)
    (work / "hostile.toml").write_text(HOSTILE_CONFIG)
    before = set(_every_path(tmp_path))
    done = _lowdim(
        "--import", HOSTILE, "reproduce", "--config", "hostile.toml", "--out", "store",
        "--json", "--no-progress", cwd=work, pythonpath=plugin,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    store = work / "store"
    new = set(_every_path(tmp_path)) - before
    outside = [p for p in new if not p.is_relative_to(store) and "__pycache__" not in p.parts]
    assert outside == []
    assert {p.name for p in (store / "runs").iterdir()} == {"gym.x+2F.."}
    assert (store / "runs" / "gym.x+2F.." / "identity" / "seed0" / "policy.npz").is_file()
    assert not (store / "runs" / "identity").exists() and not (store / "identity").exists()
    assert set(pd.read_csv(store / "results.csv")["env"]) == {"gym:x/.."}
    report = _lowdim("--import", HOSTILE, "report", "store", cwd=work, pythonpath=plugin)
    assert report.returncode == 0, report.stderr
    assert "gym:x/.." in (store / "report" / "index.md").read_text()


# ------------------------------------------------------------- what a gym: id refuses


@pytest.mark.parametrize(
    "extra, key",
    [
        ('[robustness]\ndisturbances = ["push"]', "robustness.disturbances: push"),
        ("[mesh_analysis]\nenabled = true", "mesh_analysis.enabled"),
        ('[profile]\nname = "authors"', "profile: "),
    ],
)
def test_what_a_reproduce_of_a_gym_id_cannot_run_is_one_config_error(extra, key):
    text = f'envs = ["gym:Hopper-v5"]\nposts = ["identity", "lower-mesh"]\n{extra}\n'
    if "robustness" not in extra:
        text += "[robustness]\ndisturbances = []\n" if "profile" not in extra else ""
    with pytest.raises(ConfigError) as info:
        parse_config(text)
    assert key in str(info.value) and "\n" not in str(info.value)


def test_final_x_cannot_fail_an_environment_without_x():
    with pytest.raises(ConfigError, match=r'profile.failure = "termination"'):
        parse_config('envs = ["gym:Pendulum-v1"]\n[robustness]\ndisturbances = ["action"]\n')
    # a MujocoEnv has a final x (qpos[0]): the default rule works there
    config = parse_config('envs = ["gym:Hopper-v5"]\n[robustness]\ndisturbances = ["action"]\n')
    assert (
        config.envs == ("gym:Hopper-v5",) and config.mesh_init_post("gym:Hopper-v5") == "identity"
    )


def test_a_gym_grid_trains_from_scratch():
    from lowdim.experiment.grid import build_grid

    config = parse_config(
        'envs = ["gym:Pendulum-v1"]\nposts = ["identity", "lower-mesh"]\nseeds = [0]\n'
        "[train]\nshipped_identity = true\n[robustness]\ndisturbances = []\n"
    )
    grid = build_grid(config)
    assert [t.shipped for t in grid.train] == [None, None]


# ------------------------------------------------------------------- --push-body


def _gym_hopper_policy() -> LinearPolicy:
    policy = load_policy(DATA / "hopper-madogram-seed0.npz", env="Hopper")
    return dataclasses.replace(policy, env="gym:Hopper-v5")


@pytest.mark.jitter
@pytest.mark.parametrize("hold", [False, True], ids=["one-step", "held"])
def test_push_body_equals_the_fast_paths_pushes_on_hopper(hold):
    # Measured: bit for bit, as test_gym_env's noise test, pushes included: from the gym path's
    # reset states (handed to the fast path) and the generator where that reset leaves it, the
    # same push draws land on the same torso.
    policy = _gym_hopper_policy()
    n, steps = 3, 300
    seeds = episode_seeds(np.random.default_rng(1), n)
    qpos, qvel = hopper_reset_states(seeds)
    push = Push(60.0, 0.2, hold=hold)
    args = (policy.W, policy.b, policy.mean, policy.std)
    common = dict(steps=steps, record_states=True, push=push, continue_after_termination=True)
    general = rollout(GymEnv("gym:Hopper-v5", n, push_body="torso"), *args,
                      rng=np.random.default_rng(1), **common)  # fmt: skip
    rng = np.random.default_rng(1)
    episode_seeds(rng, n)
    fast = rollout(BatchEnv("Hopper", n, nthread=1), *args, rng=rng, init_qpos=np.array(qpos),
                   init_qvel=np.array(qvel), **common)  # fmt: skip
    np.testing.assert_array_equal(general.returns, fast.returns)
    np.testing.assert_array_equal(general.states, fast.states)
    np.testing.assert_array_equal(general.final_x, fast.final_x)
    quiet = rollout(GymEnv("gym:Hopper-v5", n), *args, rng=np.random.default_rng(1),
                    **{**common, "push": None})  # fmt: skip
    assert not np.array_equal(general.returns, quiet.returns)  # the pushes did something


@pytest.mark.jitter
def test_evaluate_push_body_on_gym_hopper(cli, tmp_path):
    path = tmp_path / "hopper.npz"
    _gym_hopper_policy().save(path)
    base = ["evaluate", path, "--episodes", 2, "--steps", 200, "--return-steps", 200, "--json"]
    push = ["--push-magnitude", 80, "--push-rate", 0.2]
    quiet = cli(*base)
    pushed = cli(*base, *push, "--push-body", "torso")
    assert quiet.exit_code == 0 and pushed.exit_code == 0, pushed.output
    assert json.loads(pushed.output)["returns"] != json.loads(quiet.output)["returns"]
    # the same pushes through the Python API
    result = evaluate_policy(load_policy(path), "gym:Hopper-v5", episodes=2, steps=200,
                             return_steps=200, push=Push(80.0, 0.2), push_body="torso")  # fmt: skip
    assert [float(r) for r in result.returns] == json.loads(pushed.output)["returns"]


@pytest.mark.parametrize(
    "env, extra, expected",
    [
        ("gym:Hopper-v5", ["--push-body", "nope"], "has no body 'nope'; its bodies are torso"),
        ("gym:Hopper-v5", [], "need the body to push: give --push-body"),
        ("Hopper", ["--push-body", "foot"], "pushed on its 'torso'"),
        (PENDULUM, ["--push-body", "pole"], "not a gymnasium MujocoEnv"),
    ],
)
def test_bad_pushes_are_refused_in_one_line(cli, tmp_path, no_simulation, env, extra, expected):
    path = tmp_path / "p.npz"
    n_obs, n_act = (3, 1) if env == PENDULUM else (11, 3)
    LinearPolicy.zeros(n_obs, n_act, env).save(path)
    done = cli("evaluate", path, "--push-magnitude", 50, "--push-rate", 0.1, *extra)
    assert done.exit_code == 2, done.output
    assert done.output.startswith("lowdim: error: ") and done.output.count("\n") == 1
    assert expected in done.output
    lonely = cli("evaluate", path, "--push-body", "torso")
    assert lonely.exit_code == 2 and "--push-magnitude" in lonely.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]  # nothing written


@pytest.mark.jitter
def test_robustness_pushes_a_gym_mujoco_env_on_its_push_body(cli, tmp_path):
    from lowdim.robustness import failures

    policy = _gym_hopper_policy()
    pushed = failures([policy], "gym:Hopper-v5", "push", 600.0, episodes=3, steps=300,
                      push_body="torso")  # fmt: skip
    quiet = failures([policy], "gym:Hopper-v5", "action", 0.0, episodes=3, steps=300)
    assert pushed.any() and not quiet.any()  # 600 N at rate 0.2 topples it; undisturbed hops
    with pytest.raises(ValueError, match="push_body"):
        failures([policy], "gym:Hopper-v5", "push", 100.0, episodes=1, steps=20)
    path = tmp_path / "hopper.npz"
    policy.save(path)
    base = ["robustness", "--env", "gym:Hopper-v5", "--baseline", path, "--disturbance", "push"]
    done = cli(*base, "--level", 600, "--episodes", 2, "--steps", 200, "--push-body", "torso",
               "--json", "--no-progress")  # fmt: skip
    assert done.exit_code == 0, done.output
    assert json.loads(done.output)["baseline_failure_rate"] > 0
    wrong = cli(*base, "--push-body", "nope")
    assert (
        wrong.exit_code == 2 and wrong.output.count("\n") == 1 and "no body 'nope'" in wrong.output
    )

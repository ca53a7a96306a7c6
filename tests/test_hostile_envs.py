"""Gymnasium environments that misbehave (``lowdim --import`` a module that registers them):
every reset and step of a ``gym:`` id is checked, and a broken environment is one line on
stderr, exit 2, naming the environment, the episode and the step, with nothing written half-way
and never a number that looks like a result. The environments: tests/hostile_envs/."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lowdim.envs import GymEnv
from lowdim.envs.gym_env import GymEnvError, gym_spec
from lowdim.policy import LinearPolicy

HERE = Path(__file__).parent / "hostile_envs"
MODULE = "lowdim_hostile_gym"
TRAIN = ["--epochs", "2", "--directions", "2", "--top", "1", "--rollout-steps", "20"]

# mode -> (where it breaks, what the line says)
BROKEN = {
    "NanReset": ("reset", "observation is not finite (nan in 3 of 3"),
    "NanStep": ("step 4", "observation is not finite (nan in 3 of 3"),
    "InfReward": ("step 4", "its reward is inf"),
    "RaisesInStep": ("step 4", "raised RuntimeError: the simulator lost its licence"),
    "RaisesInReset": ("reset", "raised KeyError: 'no such level'"),
    "ExitsInStep": ("step 1", "raised SystemExit"),
    "DictObs": ("reset", "its observation is a dict (keys position, velocity)"),
    "TupleObs": ("reset", "its observation is a tuple of 2"),
    "ArrayReward": ("step 1", "its reward is an array of float64, shape (2,)"),
    "StringReward": ("step 1", "its reward is a str, not one real number"),
    "ComplexObs": ("reset", "its observation is complex (complex128)"),
    "WrongShape": ("reset", "has shape (4,); its observation space declares (3,)"),
    "RowShape": ("reset", "has shape (1, 3); its observation space declares (3,)"),
    "TextTerminated": ("step 1", "terminated is a str, not a bool"),
    "OldStepApi": ("step 1", "raised ValueError"),  # Gymnasium's TimeLimit unpacks five
    "OldResetApi": ("reset", "reset returned an array of float64, shape (3,), not (obs"),
}


def _env(mode: str) -> str:
    return f"gym:lowdimbad/{mode}-v0"


@pytest.fixture
def hostile(monkeypatch):
    """The module on the path (imported by ``--import`` in the command, as a user would)."""
    monkeypatch.syspath_prepend(str(HERE))


def _policy(tmp_path: Path, mode: str) -> Path:
    path = tmp_path / f"{mode}.npz"
    LinearPolicy.zeros(3, 1, _env(mode)).save(path)
    return path


def _one_line(output: str, mode: str, where: str, what: str) -> None:
    assert output.count("\n") == 1 and output.startswith("lowdim: error: "), output
    assert "Traceback" not in output and _env(mode) in output and what in output, output
    assert where in output and ("episode " in output or "checked before use" in output), output


@pytest.mark.parametrize("mode", sorted(BROKEN))
def test_a_broken_env_does_not_train_and_leaves_no_folder(cli, hostile, tmp_path, mode):
    """A reset that returns NaN once trained to "return 0.0" with exit 0."""
    out = tmp_path / "deep" / "run"
    result = cli("--import", MODULE, "train", "--env", _env(mode), *TRAIN, "--no-progress",
                 "--out", out, "--json")  # fmt: skip
    assert result.exit_code == 2, result.output
    _one_line(result.output, mode, *BROKEN[mode])
    assert not (tmp_path / "deep").exists()  # nothing written, no folder made


@pytest.mark.parametrize("mode", sorted(BROKEN))
def test_a_broken_env_is_refused_by_evaluate(cli, hostile, tmp_path, mode):
    policy = _policy(tmp_path, mode)
    result = cli("--import", MODULE, "evaluate", policy, "--env", _env(mode), "--episodes", 2,
                 "--steps", 30, "--json")  # fmt: skip
    assert result.exit_code == 2, result.output
    _one_line(result.output, mode, *BROKEN[mode])


@pytest.mark.parametrize("mode", ["NanStep", "RaisesInStep", "InfReward", "ArrayReward"])
def test_a_broken_env_is_refused_by_robustness(cli, hostile, tmp_path, mode):
    """Bad input (exit 2), not a failure of the work (exit 1), and never a failure rate."""
    policy = _policy(tmp_path, mode)
    result = cli("--import", MODULE, "robustness", "--env", _env(mode), "--baseline", policy,
                 "--candidate", policy, "--disturbance", "action", "--episodes", 2,
                 "--steps", 30, "--no-progress", "--json")  # fmt: skip
    assert result.exit_code == 2, result.output
    _one_line(result.output, mode, *BROKEN[mode])


@pytest.mark.parametrize("mode", ["NanReset", "RaisesInReset", "NanStep", "Fine"])
def test_mesh_analysis_of_a_gym_id_is_one_line(cli, hostile, tmp_path, mode):
    """A broken env is refused as such; a sound one because mesh analysis needs a task's
    entry (this was KeyError: 'gym:Hopper')."""
    policy = _policy(tmp_path, mode)
    result = cli("--import", MODULE, "mesh-analysis", policy, "--env", _env(mode), "--json")
    assert result.exit_code == 2, result.output
    assert result.output.count("\n") == 1 and "Traceback" not in result.output
    assert _env(mode) in result.output and "KeyError: 'gym:" not in result.output


def test_mesh_analysis_of_a_gymnasium_task_model_is_one_line(cli, tmp_path):
    policy = tmp_path / "hopper.npz"
    LinearPolicy.zeros(11, 3, "gym:Hopper-v5").save(policy)
    result = cli("mesh-analysis", policy, "--env", "gym:Hopper-v5", "--json")
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert "gym:Hopper-v5 is a Gymnasium environment" in result.output


@pytest.mark.parametrize(("mode", "reward"), [("SizeOneReward", 20.0), ("OutOfBox", 20.0),
                                              ("Fine", 20.0)])  # fmt: skip
def test_what_is_allowed_trains(cli, hostile, tmp_path, mode, reward):
    """A reward in a one-element array is one real number (allowed); an observation outside
    its Box's bounds but finite is the env's own business (Gymnasium's checker only warns)."""
    result = cli("--import", MODULE, "train", "--env", _env(mode), *TRAIN, "--no-progress",
                 "--out", tmp_path / "r", "--json")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["return_mean"] == reward


def test_an_env_that_breaks_later_keeps_the_last_good_epoch(cli, hostile, tmp_path):
    out = tmp_path / "r"
    result = cli("--import", MODULE, "train", "--env", _env("FailsLater"), *TRAIN[2:],
                 "--epochs", 5, "--checkpoint-every", 5, "--no-progress", "--out", out)  # fmt: skip
    assert result.exit_code == 2, result.output
    assert result.output.count("\n") == 1 and "training epoch 3 of 5" in result.output
    assert "raised FloatingPointError" in result.output and "step 1" in result.output
    assert "the last good checkpoint (epoch 2)" in result.output
    assert len((out / "metrics.csv").read_text().splitlines()) == 3  # header + 2 epochs
    assert int(np.load(out / "checkpoint.npz")["epoch"]) == 2


def test_an_empty_folder_given_stays_empty(cli, hostile, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    result = cli("--import", MODULE, "train", "--env", _env("NanStep"), *TRAIN,
                 "--no-progress", "--out", out)  # fmt: skip
    assert result.exit_code == 2 and out.is_dir() and not list(out.iterdir())


def test_the_adapter_checks_every_reset_and_step(hostile):
    import lowdim_hostile_gym  # noqa: F401 (registers the ids)

    env = GymEnv(_env("NanStep"), 2)
    env.reset(seeds=np.array([7, 8]))
    for _ in range(3):
        env.step(np.zeros((2, 1)))
    with pytest.raises(GymEnvError, match=r"episode 1 \(reset seed 7\), step 4: its obs"):
        env.step(np.zeros((2, 1)))
    with pytest.raises(GymEnvError, match="checked before use"):
        gym_spec(_env("NanReset"))  # refused before any work, from a copy of the env


def test_real_stderr_has_one_line_and_no_checker_warnings(tmp_path):
    """Gymnasium's passive checker is off (its warnings were extra stderr lines; lowdim checks
    itself); a real process, so what reaches stderr is all there is."""

    def lowdim(*args):
        env = {"PYTHONPATH": str(HERE), "PATH": "/usr/bin:/bin"}
        return subprocess.run([sys.executable, "-m", "lowdim.cli", "--import", MODULE,
                               *map(str, args)], capture_output=True, text=True, timeout=600,
                              cwd=tmp_path, env=env)  # fmt: skip

    broken = lowdim("train", "--env", _env("NanStep"), *TRAIN, "--no-progress", "--out", "r")
    assert broken.returncode == 2 and broken.stderr.count("\n") == 1, broken.stderr
    assert "step 4" in broken.stderr and not (tmp_path / "r").exists()
    fine = lowdim("train", "--env", _env("OutOfBox"), *TRAIN, "--no-progress", "--out", "f",
                  "--json")  # fmt: skip
    assert fine.returncode == 0 and fine.stderr == "", fine.stderr

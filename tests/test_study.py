"""The study preset (presets/study.toml): per-env posts, shipped baselines, ``--env``, and a tiny
version of it run end to end through ``lowdim reproduce``."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest

from lowdim.experiment import store
from lowdim.experiment.config import (
    ConfigError,
    ExperimentConfig,
    load_preset,
    only_env,
    parse_config,
)
from lowdim.experiment.grid import build_grid
from lowdim.experiment.stages import shipped_policy

STUDY_POSTS = {
    "HalfCheetah": {"identity", "lower-mesh", "mle", "correlation", "lower-mesh-noisy"},
    "Hopper": {"madogram", "lower-mesh", "mle", "correlation", "lower-mesh-noisy"},
    "Walker2d": {"identity", "lower-mesh", "mle", "correlation", "lower-mesh-noisy"},
}


def test_the_study_runs_each_envs_own_posts_from_its_shipped_baseline():
    config = load_preset("study")
    assert config.envs == ("HalfCheetah", "Hopper", "Walker2d")
    assert len(config.seeds) == 10
    grid = build_grid(config)
    for env, posts in STUDY_POSTS.items():
        mine = [t for t in grid.train if t.env == env]
        assert {t.post for t in mine} == posts
        base = config.mesh_init_post(env)
        for task in mine:
            if task.post == base:  # a baseline run is installed wherever its policy ships
                assert task.shipped == shipped_policy(env, task.seed, base)
                assert task.shipped is not None  # every study baseline ships
            else:  # the dimension posts continue the same seed's baseline
                assert task.shipped is None and task.init_post == base
        [robustness] = {(t.baseline_post, tuple(t.posts)) for t in grid.robustness if t.env == env}
        assert robustness[0] == base and set(robustness[1]) == posts


def test_env_posts_round_trip_and_leave_other_configs_markers_alone():
    config = load_preset("study")
    assert ExperimentConfig.from_dict(config.to_dict()) == config
    assert parse_config(config.to_toml()) == config
    assert "env_posts" not in load_preset("demo").to_dict()  # older stores' markers unchanged


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('Ant = ["identity"]', "env_posts.Ant: not one of envs"),
        ('Walker2d = ["identity"]', "env_posts.Walker2d: not one of envs"),
        ('Hopper = ["lower-mesh"]', "env_posts.Hopper does not list 'madogram'"),
        ('Hopper = ["fractal"]', r"env_posts.Hopper\[0\] must be one of identity.*'fractal'"),
        ("Hopper = []", "env_posts.Hopper is empty"),
        ('Hopper = "madogram"', "env_posts.Hopper must be a list"),
    ],
)
def test_bad_env_posts_are_refused_naming_the_key(table, message):
    text = f'envs = ["HalfCheetah", "Hopper"]\nposts = ["identity"]\n[env_posts]\n{table}\n'
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        parse_config(text)


def test_only_env_keeps_one_env_with_its_own_posts():
    hopper = only_env(load_preset("study"), "hopper-v5")
    assert hopper.envs == ("Hopper",) and hopper.env_posts == ()
    assert set(hopper.posts) == STUDY_POSTS["Hopper"]
    with pytest.raises(ConfigError, match="not one of the config's envs"):
        only_env(load_preset("demo"), "Hopper")


def _tiny_study() -> str:
    """The study preset on seed 0, HalfCheetah and Hopper, at toy sizes (its per-env posts,
    shipped baselines and continued runs kept)."""
    study = load_preset("study")
    tiny = replace(
        study,
        envs=("HalfCheetah", "Hopper"),
        env_posts=tuple(p for p in study.env_posts if p[0] in ("HalfCheetah", "Hopper")),
        seeds=(0,),
        ars=replace(study.ars, directions=2, top=1, rollout_steps=80, transient=20),
        train=replace(study.train, scratch_epochs=2, mesh_epochs=2, checkpoint_every=1),
        evaluation=replace(study.evaluation, episodes=2, steps=150, return_steps=150, transient=20),
        robustness=replace(
            study.robustness, disturbances=("action",), episodes=2, steps=150, max_probes=1
        ),
    )
    return tiny.to_toml()


def test_reproduce_refuses_an_env_the_config_does_not_run(tmp_path):
    out = tmp_path / "store"
    command = [sys.executable, "-m", "lowdim.cli", "reproduce", "--preset", "demo"]
    done = subprocess.run(
        [*command, "--env", "Hopper", "--out", str(out)], capture_output=True, text=True
    )
    assert done.returncode == 2
    assert "--env 'Hopper' is not one of the config's envs (HalfCheetah)" in done.stderr
    assert not out.exists()


@pytest.mark.jitter
@pytest.mark.slow
def test_a_tiny_study_runs_end_to_end(tmp_path):
    config, out = tmp_path / "tiny-study.toml", tmp_path / "store"
    config.write_text(_tiny_study())
    command = [sys.executable, "-m", "lowdim.cli", "reproduce", "--config", str(config)]
    command += ["--env", "Hopper", "--out", str(out), "--json", "--no-progress", "--no-report"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["runs_trained"] == 5  # madogram installed, 4 trained
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert manifest["complete"] is True
    # The store holds Hopper alone, with its own posts; madogram came from the package.
    marker = json.loads((out / store.MARKER_NAME).read_text())
    assert marker["config"]["envs"] == ["Hopper"]
    results = pd.read_csv(out / store.RESULTS_NAME)
    assert set(results["env"]) == {"Hopper"}
    assert set(results["post"]) == STUDY_POSTS["Hopper"]
    madogram = store.run_dir(out, "Hopper", "madogram", 0)
    assert (madogram / "policy.npz").read_bytes() == shipped_policy(
        "Hopper", 0, "madogram"
    ).read_bytes()
    assert (
        "lowdim train --env Hopper --post madogram"
        in json.loads((madogram / "config.json").read_text())["shipped"]["command"]
    )
    continued = json.loads((store.run_dir(out, "Hopper", "mle", 0) / "config.json").read_text())
    assert Path(continued["init"]) == madogram.resolve()
    # The robustness stage calibrated on madogram (Hopper's baseline) and measured every post.
    disturbed = results[results["disturbance"] == "action"]
    assert set(disturbed["post"]) == STUDY_POSTS["Hopper"]
    assert manifest["robustness"]["Hopper"]["action"]["baseline_post"] == "madogram"

"""One registry of tasks (issue 21 item 1): a task is one register_task() call, and then
config validation, every command's --env, reproduce (its child processes too), the report's
reader and the mesh analysis know it, through ``lowdim --import MODULE`` and nothing else."""

from __future__ import annotations

import json
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lowdim.envs import (
    ENV_NAMES,
    TASK_NAMES,
    TASKS,
    BatchEnv,
    baseline_post,
    canonical_env_name,
    env_spec,
    register_task,
    rollout,
    task_names,
)
from lowdim.plugins import import_modules
from test_registries import TOY_CONFIG as POST_TOY_CONFIG
from test_registries import _lowdim, reproduce_through_import

PLUGIN = "lowdim_toy_task_plugin"
PLUGIN_SOURCE = '''
"""A user's task: Hopper with twice the healthy reward."""
from dataclasses import replace

from lowdim.envs import env_spec, register_task

register_task(replace(env_spec("Hopper"), name="ToyHopper", task="ToyHopper", healthy_reward=2.0))
'''

# the toy post test's tiny grid, on the toy task, its baseline Hopper's madogram
TOY_CONFIG = POST_TOY_CONFIG.replace('envs = ["HalfCheetah"]', 'envs = ["ToyHopper"]').replace(
    '"toy-path"', '"madogram"'
)
TINY_TRAIN = ["--directions", "2", "--top", "1", "--rollout-steps", "60", "--threads", "1"]


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("task_plugin")
    (folder / f"{PLUGIN}.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    return folder


def test_builtin_task_facts():
    assert task_names()[:6] == TASK_NAMES and ENV_NAMES == TASK_NAMES[:3]
    assert baseline_post("Hopper") == "madogram" and baseline_post("hopper-v4") == "madogram"
    assert {baseline_post(t) for t in TASK_NAMES if t != "Hopper"} == {"identity"}
    assert [t for t in TASK_NAMES if TASKS[t].v4 is not None] == list(ENV_NAMES)
    assert TASKS["Hopper"].section.description.startswith("apex")
    assert TASKS["Walker2d"].section.signal == 9 + 1
    assert TASKS["HalfCheetah"].section.flip_angle == 1.0
    assert all(TASKS[t].section is None and TASKS[t].mesh_defaults is None for t in TASK_NAMES[3:])
    # the names other modules kept, now derived from the registry, with the same values
    from lowdim.analysis import ENV_DEFAULTS
    from lowdim.analysis.section import SECTIONS
    from lowdim.profile import MESH_INIT_POST

    assert dict(MESH_INIT_POST)["Hopper"] == "madogram" and MESH_INIT_POST["Walker2d"] == "identity"
    assert list(ENV_DEFAULTS) == list(SECTIONS) == list(ENV_NAMES)
    assert [(d.box_size, d.samples_per_cell, d.magnitude) for d in ENV_DEFAULTS.values()] == [
        (4.0, 32, 150.0),
        (4.0, 64, 200.0),
        (4.0, 32, 700.0),
    ]
    assert canonical_env_name("swimmer") == "Swimmer"  # every command takes every task
    with pytest.raises(ValueError, match="v5 only"):
        canonical_env_name("Swimmer-v4")


def test_register_task_refuses_bad_entries():
    hopper = env_spec("Hopper")
    with pytest.raises(ValueError, match=r"spec\.name == spec\.task"):
        register_task(replace(hopper, name="Other"))
    with pytest.raises(ValueError, match="letters"):
        register_task(replace(hopper, name="Bad Name", task="Bad Name"))
    with pytest.raises(ValueError, match="version"):
        register_task(replace(hopper, name="V4ish", task="V4ish", version=4))
    assert "Other" not in TASKS and "V4ish" not in TASKS


@pytest.mark.jitter
def test_a_registered_task_steps_with_its_own_reward(plugin_dir, monkeypatch):
    with pytest.raises(ValueError, match="unknown environment 'ToyHopper'"):
        canonical_env_name("ToyHopper")
    monkeypatch.syspath_prepend(str(plugin_dir))
    try:
        import_modules([PLUGIN])
        assert canonical_env_name("toyhopper") == "ToyHopper" and "ToyHopper" in task_names()
        with pytest.raises(ValueError, match="v5 only"):
            canonical_env_name("ToyHopper-v4")
        spec = env_spec("Hopper")
        rng = np.random.default_rng(0)
        W = rng.normal(0, 0.1, (3, spec.act_dim, spec.obs_dim))
        b, mean, std = np.zeros((3, spec.act_dim)), np.zeros(spec.obs_dim), np.ones(spec.obs_dim)
        out = {}
        for name in ("Hopper", "ToyHopper"):
            env = BatchEnv(name, nsim=3, nthread=1)
            out[name] = rollout(env, W, b, mean, std, steps=100, rng=np.random.default_rng(1))
        hopper, toy = out["Hopper"], out["ToyHopper"]
        np.testing.assert_array_equal(hopper.lengths, toy.lengths)  # the same physics
        healthy_steps = hopper.lengths - hopper.terminated  # the last step of a fall: unpaid
        assert (healthy_steps > 0).all()
        np.testing.assert_allclose(toy.returns - hopper.returns, healthy_steps, rtol=1e-9)
        assert baseline_post("ToyHopper") == "identity" and TASKS["ToyHopper"].section is None
        from lowdim.analysis import MeshOptions
        from lowdim.params import ParamError

        with pytest.raises(ParamError, match="magnitude is required for ToyHopper"):
            MeshOptions(env="ToyHopper").validated()
        with pytest.raises(ParamError, match="section time"):
            MeshOptions(env="ToyHopper", magnitude=100.0).validated()
        MeshOptions(env="ToyHopper", magnitude=100.0, section="time").validated()
    finally:
        TASKS.pop("ToyHopper", None)
        sys.modules.pop(PLUGIN, None)


@pytest.mark.slow
def test_a_registered_task_trains_evaluates_reproduces_and_reports(tmp_path, plugin_dir):
    train = ["train", "--env", "ToyHopper", "--epochs", "2", *TINY_TRAIN, "--json"]
    refused = _lowdim([*train, "--out", "toy"], plugin_dir, tmp_path)
    assert refused.returncode == 2 and "ToyHopper" in refused.stderr, refused.stderr
    assert refused.stderr.count("\n") == 1 and not (tmp_path / "toy").exists()

    done = _lowdim(
        ["--import", PLUGIN, *train, "--no-progress", "--out", "toy"], plugin_dir, tmp_path
    )
    assert done.returncode == 0, done.stderr
    hopper = _lowdim(
        [*train[:2], "Hopper", *train[3:], "--no-progress", "--out", "hop"], plugin_dir, tmp_path
    )
    assert hopper.returncode == 0, hopper.stderr
    toy_metrics = pd.read_csv(tmp_path / "toy" / "metrics.csv")
    hop_metrics = pd.read_csv(tmp_path / "hop" / "metrics.csv")
    assert len(toy_metrics) == 2
    # epoch 1 rolls out the same perturbed policies (same seed, same start): only the
    # healthy reward differs, one more per step survived
    assert toy_metrics["return_mean"][0] > hop_metrics["return_mean"][0]

    evaluate = ["evaluate", "toy", "--episodes", "2", "--steps", "80", "--json"]
    refused = _lowdim(evaluate, plugin_dir, tmp_path)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1, refused.stderr
    evaluated = _lowdim(["--import", PLUGIN, *evaluate], plugin_dir, tmp_path)
    assert evaluated.returncode == 0, evaluated.stderr
    summary = json.loads(evaluated.stdout)
    assert summary["episodes"] == 2 and np.isfinite(summary["return_mean"])

    out, results = reproduce_through_import(tmp_path, plugin_dir, PLUGIN, TOY_CONFIG, "ToyHopper")
    assert set(results["env"]) == {"ToyHopper"}
    assert {"none", "action"} <= set(results["disturbance"])

    report = _lowdim(
        ["--import", PLUGIN, "report", str(out), "--no-render", "--json"], plugin_dir, tmp_path
    )
    assert report.returncode == 0, report.stderr
    index = Path(json.loads(report.stdout)["index"]).read_text()
    assert "ToyHopper" in index


@pytest.mark.slow
def test_swimmer_trains(tmp_path):
    train = ["train", "--env", "Swimmer", "--epochs", "1", *TINY_TRAIN, "--json", "--no-progress"]
    done = _lowdim([*train, "--out", "swim"], tmp_path, tmp_path)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["env"] == "Swimmer"
    assert len(pd.read_csv(tmp_path / "swim" / "metrics.csv")) == 1
    # no calibrated push magnitude, no Poincare section: one line each, before any simulation
    mesh = ["mesh-analysis", "swim", "--mc-episodes", "0"]
    refused = _lowdim(mesh, tmp_path, tmp_path)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1
    assert "--magnitude is required for Swimmer" in refused.stderr
    refused = _lowdim([*mesh, "--magnitude", "100"], tmp_path, tmp_path)
    assert refused.returncode == 2 and refused.stderr.count("\n") == 1
    assert "use --section time" in refused.stderr

"""The experiment config of ``lowdim reproduce``: presets, round trips, and refusals that name
the key before any work."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.experiment.config import (
    PRESET_NAMES,
    ConfigError,
    ExperimentConfig,
    load_preset,
    parse_config,
    preset_text,
)
from lowdim.experiment.grid import build_grid
from lowdim.experiment.local import parallelism

runner = CliRunner()

TINY = """
envs = ["HalfCheetah"]
posts = ["identity", "lower-mesh"]
seeds = [0, 1]
[ars]
directions = 2
top = 1
rollout_steps = 80
transient = 20
[train]
scratch_epochs = 2
mesh_epochs = 2
[evaluation]
episodes = 2
steps = 150
transient = 20
[robustness]
disturbances = []
"""


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_parse_and_round_trip(name):
    config = load_preset(name)
    assert parse_config(config.to_toml()) == config
    assert ExperimentConfig.from_dict(config.to_dict()) == config
    # Every preset spells out every key, so the shipped file documents the whole schema.
    raw = tomllib.loads(preset_text(name))
    full = config.to_dict()
    assert set(raw) == set(full)
    # to_dict leaves out [train]'s lockstep and physics at their defaults (stores made before
    # them keep their manifests), which a preset may still spell out
    omitted = {"train": {"lockstep", "physics"}}
    for section in ("ars", "train", "evaluation", "robustness", "mesh_analysis"):
        if section in full:
            assert set(full[section]) <= set(raw[section]), section
            assert set(raw[section]) - set(full[section]) <= omitted.get(section, set()), section


def test_paper_preset_is_the_papers_protocol():
    config = load_preset("paper")
    assert config.envs == ("HalfCheetah", "Hopper", "Walker2d")
    assert len(config.posts) == 5 and config.seeds == tuple(range(10))
    assert (config.train.scratch_epochs, config.train.mesh_epochs) == (750, 250)
    assert (config.ars.directions, config.ars.top) == (50, 20)
    assert (config.evaluation.episodes, config.evaluation.steps) == (5, 10_000)
    assert config.robustness.episodes == 10
    grid = build_grid(config)
    assert len(grid.train) == 150
    hopper = [t for t in grid.train if t.env == "Hopper" and t.post == "lower-mesh"]
    assert {t.init_post for t in hopper} == {"madogram"}


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_show_config_prints_a_preset_that_parses_back(name):
    result = runner.invoke(app, ["reproduce", "--show-config", "--preset", name])
    assert result.exit_code == 0, result.output
    assert parse_config(result.stdout) == load_preset(name)


def test_show_config_of_a_file_resolves_every_key(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    result = runner.invoke(app, ["reproduce", "--show-config", "--config", str(path)])
    assert result.exit_code == 0, result.output
    assert "scratch_epochs = 2" in result.stdout and "step_size = 0.02" in result.stdout
    assert parse_config(result.stdout) == parse_config(TINY)


def test_directions_default_to_the_profile():
    assert parse_config('profile = "authors"').ars.directions == 60
    assert parse_config("").ars.directions == 50
    assert parse_config("").profile.failure == "final-x"  # Table 4's rule by default
    assert parse_config('[profile]\nname = "paper"\nfailure = "final-x"').profile.failure == (
        "final-x"
    )


BAD = [
    ("colour = 3", "colour"),
    ("[ars]\nspeed = 1", "ars.speed"),
    ("[train]\nepochs = 1", "train.epochs"),
    ("[evaluation]\nepisode = 1", "evaluation.episode"),
    ("[robustness]\ntargets = 0.2", "robustness.targets"),
    ("[profile]\nname = 'paper'\nwobble = true", "wobble"),
    ('envs = ["Reacher"]', "envs"),
    ('posts = ["identity", "spline"]', "posts"),
    ("[train]\nscratch_epochs = -1", "train.scratch_epochs"),
    ("[train]\nmesh_epochs = -5", "train.mesh_epochs"),
    ("[train]\nscratch_epochs = 'ten'", "train.scratch_epochs"),
    ("[train]\nshipped_identity = 1", "train.shipped_identity"),
    ("seeds = [0, 0]", "seeds"),
    ("seeds = [-1]", "seeds"),
    ("[ars]\ndirections = 4\ntop = 8", "ars.top"),
    ("[ars]\nstep_size = 0", "ars.step_size"),
    ('[robustness]\ndisturbances = ["wind"]', "robustness.disturbances"),
    ("[evaluation]\nsteps = 100\ntransient = 200", "evaluation.steps"),
    ('profile = "lazy"', "profile"),
    # Hopper's mesh runs continue from its madogram policies (paper Table 1 footnote).
    ('envs = ["Hopper"]\nposts = ["identity", "lower-mesh"]', "madogram"),
    # Every mesh run continues from a policy of the grid.
    ('envs = ["Walker2d"]\nposts = ["upper-mesh"]', "identity"),
    # HalfCheetah never terminates: the paper's termination rule cannot fail it.
    ('envs = ["HalfCheetah"]\nposts = ["identity"]\nprofile = "paper"', "profile.failure"),
    ("[ars]\nrollout_steps = 100\ntransient = 200", "ars.rollout_steps"),
    ("envs = [", "TOML"),
    ("[mesh_analysis]\nenabled = true\nbox_size = 1.4", "mesh_analysis.box_size"),
    ("[mesh_analysis]\nbox_sizes = []", "mesh_analysis.box_sizes"),
    ("[mesh_analysis]\nmax_cells = 0", "mesh_analysis.max_cells"),
    ("[mesh_analysis]\nsamples_per_cell = 0", "mesh_analysis.samples_per_cell"),
    ("[mesh_analysis]\nsamples_per_cell = 1025", "mesh_analysis.samples_per_cell"),
    ('[mesh_analysis]\nsection = "apex"', "mesh_analysis.section"),
    ("[mesh_analysis]\nsection_steps = 0", "mesh_analysis.section_steps"),
    ('[mesh_analysis]\nsection = "time"\nsection_steps = 401', "mesh_analysis.section_steps"),
    (
        'posts = ["variogram"]\n[robustness]\ndisturbances = []\n[mesh_analysis]\nenabled = true',
        "mesh_analysis.enabled",
    ),
]


@pytest.mark.parametrize(("text", "key"), BAD)
def test_bad_configs_are_refused_naming_the_key(text, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        parse_config(text)


def test_hopper_mesh_runs_with_madogram_are_accepted():
    text = 'envs = ["Hopper"]\nposts = ["madogram", "lower-mesh"]\n[robustness]\ndisturbances=[]'
    config = parse_config(text)
    (mesh,) = [t for t in build_grid(config).train if t.post == "lower-mesh" and t.seed == 0]
    assert mesh.deps == (("train", "Hopper", "madogram", 0),)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[train]\nscratch_epochs = -3", "train.scratch_epochs"),
        ('envs = ["Hopper"]\nposts = ["identity", "upper-mesh"]', "madogram"),
        ("[ars]\nunknown_knob = 1", "ars.unknown_knob"),
    ],
)
def test_reproduce_refuses_a_bad_config_before_writing_anything(tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "store"
    result = runner.invoke(app, ["reproduce", "--config", str(path), "--out", str(out)])
    assert result.exit_code == 2
    assert key in result.stderr
    assert not out.exists()


def test_preset_and_config_together_are_refused(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    result = runner.invoke(
        app, ["reproduce", "--preset", "smoke", "--config", str(path), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 2 and "not both" in result.stderr


def test_shipped_identity_policy_is_installed_not_trained(tmp_path):
    import json

    from lowdim.experiment.stages import shipped_policy

    base = parse_config(TINY).to_dict()
    config = ExperimentConfig.from_dict(
        {**base, "seeds": [0, 99], "train": {**base["train"], "shipped_identity": True}}
    )
    grid = build_grid(config)
    identity = {t.seed: t for t in grid.train if t.post == "identity"}
    assert identity[0].shipped == shipped_policy("HalfCheetah", 0)
    assert identity[99].shipped is None  # no shipped file: trained normally
    from lowdim.experiment.store import Store

    at = Store(tmp_path, config)
    identity[0].prepare(at)
    folder = identity[0].folder(at)
    assert (folder / "policy.npz").read_bytes() == identity[0].shipped.read_bytes()
    saved = json.loads((folder / "config.json").read_text())
    assert "lowdim train --env HalfCheetah" in saved["shipped"]["command"]
    assert saved["epochs"] == 100 and saved["ars"]["directions"] == 50
    assert identity[0].done(at)
    # It carries the training record of the run that made it (the learning curves), but
    # simulated nothing here.
    from lowdim.experiment.stages import shipped_metrics
    from lowdim.run import RunFolder

    assert (folder / "metrics.csv").read_bytes() == shipped_metrics(
        identity[0].shipped
    ).read_bytes()
    assert len(RunFolder(folder).read_metrics()) == 100
    assert identity[0].env_steps(at) == 0
    # The authors' profile trains differently: the paper-profile policy does not stand in.
    authors = ExperimentConfig.from_dict({**config.to_dict(), "profile": "authors"})
    assert all(t.shipped is None for t in build_grid(authors).train)


def test_every_shipped_policy_installs_with_its_training_record(tmp_path):
    """Each data/<env>-<post>-seed<k>.npz loads for its env (its normaliser's count equals
    the env-steps its metrics.csv ends on) and installs as a run folder of its post."""
    from importlib.resources import files

    from lowdim.experiment import store
    from lowdim.experiment.stages import SHIPPED_COMMAND, TrainTask, shipped_metrics
    from lowdim.experiment.store import Store
    from lowdim.policy import load_policy
    from lowdim.run import RunFolder

    data = Path(str(files("lowdim") / "data"))
    shipped = sorted(data.glob("*-seed*.npz"))
    assert len([p for p in shipped if p.name.startswith("halfcheetah-identity")]) >= 10
    for path in shipped:
        task_name, post, seed_part = path.stem.split("-")
        assert post in ("identity", "madogram"), path.name
        env = {"halfcheetah": "HalfCheetah", "walker2d": "Walker2d", "hopper": "Hopper"}[task_name]
        seed = int(seed_part.removeprefix("seed"))
        policy = load_policy(path, env=env)
        metrics = shipped_metrics(path)
        if metrics is None:
            continue
        folder = tmp_path / path.stem
        task = TrainTask(env, post, seed, 100, shipped=path)
        config = task.train_config(Store(tmp_path, load_preset("study")))
        assert config.post == post
        command = SHIPPED_COMMAND.format(env=env, post=post, seed=seed)
        store.install_shipped_run(folder, config, path, command, metrics, root=tmp_path)
        rows = RunFolder(folder).read_metrics()
        assert len(rows) == 100 and int(rows[-1]["timesteps"]) == policy.stats.count


def test_parallelism_fills_the_cores(monkeypatch):
    import lowdim.experiment.local as local

    monkeypatch.setattr(local, "available_cores", lambda: 8)
    grid = build_grid(parse_config(TINY))  # 2 runs from scratch, then 2 mesh runs
    assert parallelism(grid, None, None) == (2, 4)
    assert parallelism(grid, None, 1) == (8, 1)
    assert parallelism(grid, 3, None) == (3, 2)
    monkeypatch.setattr(local, "available_cores", lambda: 2)
    assert parallelism(build_grid(load_preset("paper")), None, None) == (2, 1)


def test_config_file_errors_name_the_file(tmp_path):
    from lowdim.experiment.config import load_config

    with pytest.raises(ConfigError, match="is not a file"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"\xff\xfe")
    with pytest.raises(ConfigError, match=str(Path(bad).name)):
        load_config(bad)


def test_new_mesh_settings_are_recorded_only_when_not_their_defaults():
    # stores made before the key existed keep matching their config (samples_per_cell = 1)
    base = parse_config(TINY + "[mesh_analysis]\nmax_cells = 50\n")
    assert "samples_per_cell" not in base.to_dict()["mesh_analysis"]
    four = parse_config(TINY + "[mesh_analysis]\nmax_cells = 50\nsamples_per_cell = 4\n")
    assert four.mesh_analysis.samples_per_cell == 4
    assert four.to_dict()["mesh_analysis"]["samples_per_cell"] == 4
    assert parse_config(four.to_toml()) == four and four != base
    timed = parse_config(TINY + '[mesh_analysis]\nsection = "time"\nsection_steps = 24\n')
    assert (timed.mesh_analysis.section, timed.mesh_analysis.section_steps) == ("time", 24)
    assert parse_config(timed.to_toml()) == timed
    assert "section" not in base.to_dict()["mesh_analysis"]
    # section_steps means nothing on a gait section: not recorded there
    gait = parse_config(TINY + "[mesh_analysis]\nsection_steps = 30\n")
    assert gait == parse_config(TINY) and "mesh_analysis" not in gait.to_dict()
    # the config's bounds are the analysis's: its keys are checked by the analysis's own rules
    from dataclasses import fields

    from lowdim.analysis import MeshOptions, mesh, metastability
    from lowdim.analysis.metastability import MAX_SECTION_STEPS
    from lowdim.experiment.config import MeshAnalysisSettings
    from lowdim.params import rule_of

    rules = {f.name: rule_of(f) for f in fields(MeshAnalysisSettings)}
    assert rules["samples_per_cell"] is mesh.SAMPLES_PER_CELL
    assert rules["section_steps"] is metastability.SECTION_STEPS

    MeshOptions(env="Walker2d", section="time", section_steps=MAX_SECTION_STEPS).validated()
    with pytest.raises(ValueError, match="at most"):
        MeshOptions(env="Walker2d", section="time", section_steps=MAX_SECTION_STEPS + 1).validated()

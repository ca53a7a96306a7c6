"""``lowdim reproduce`` with ``train.lockstep`` (issue 22 item 2): each env's ready runs train as
one lockstep group (one child, one batched rollout per epoch), and the store is the one the
runs make alone; the ``train.lockstep`` and ``train.physics`` keys are checked like every key,
and a store made before they existed resumes unchanged."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from lowdim.experiment import store
from lowdim.experiment.config import ConfigError, ExperimentConfig, load_config, parse_config
from lowdim.experiment.grid import build_grid
from lowdim.experiment.store import Store
from test_ray_backend import _assert_same_store
from test_reproduce import TINY, _run

pytestmark = pytest.mark.slow

LOCKSTEP_TINY = TINY.replace("[train]\n", "[train]\nlockstep = true\n")
OLD_TRAIN_KEYS = {"scratch_epochs", "mesh_epochs", "shipped_identity", "checkpoint_every"}


@pytest.fixture(scope="module")
def lockstep_store(tiny_reproduce, tmp_path_factory):
    """``(reference, lockstep)``: the tiny grid's store (tests/conftest.py) and the same grid
    reproduced with ``train.lockstep = true``."""
    _, reference, _ = tiny_reproduce
    root = tmp_path_factory.mktemp("lockstep")
    config = root / "tiny-lockstep.toml"
    config.write_text(LOCKSTEP_TINY)
    out = root / "store"
    summary = _run(config, out)
    assert summary["runs_trained"] == 4
    return reference, out


@pytest.mark.jitter
def test_lockstep_gives_the_store_of_runs_trained_alone(lockstep_store):
    reference, out = lockstep_store
    # results.csv byte for byte, every run's policy and metrics (less timing), every row
    _assert_same_store(reference, out)
    # one child per group: both identity runs, then (once they finished) both mesh runs
    logs = sorted(p.name for p in (out / store.LOGS_DIR).glob("HalfCheetah-*.log"))
    assert logs == [
        "HalfCheetah-identity-seed0-lockstep.log",
        "HalfCheetah-lower-mesh-seed0-lockstep.log",
    ]
    marker = json.loads((out / store.MARKER_NAME).read_text())
    assert marker["config"]["train"]["lockstep"] is True
    assert "physics" not in marker["config"]["train"]  # the default is left out
    for run in (out / store.RUNS_DIR).glob("*/*/seed*"):
        assert "physics" not in json.loads((run / "config.json").read_text())


@pytest.mark.jitter
def test_a_second_lockstep_pass_does_nothing(lockstep_store):
    _, out = lockstep_store
    before = (out / store.RESULTS_NAME).read_bytes()
    summary = _run(out.parent / "tiny-lockstep.toml", out)
    assert summary["runs_trained"] == 0 and summary["env_steps"] == 0
    assert (out / store.RESULTS_NAME).read_bytes() == before


@pytest.mark.jitter
def test_a_store_made_without_the_keys_resumes_unchanged(tiny_reproduce):
    config, out, _ = tiny_reproduce
    marker = json.loads((out / store.MARKER_NAME).read_text())
    # the config a store made before the keys existed holds, and today's reading of it agree
    assert set(marker["config"]["train"]) == OLD_TRAIN_KEYS
    assert load_config(config).to_dict() == marker["config"]
    assert store.check_claim(out, load_config(config).to_dict())  # resumable as it is
    back = ExperimentConfig.from_dict(marker["config"]).train
    assert (back.lockstep, back.physics) == (False, "mujoco")


@pytest.mark.jitter
@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[train]\nlockstep = 1", "train.lockstep must be true or false, got 1"),
        ('[train]\nlockstep = "yes"', "train.lockstep must be true or false"),
        ('[train]\nphysics = "gpu"', "train.physics must be mujoco or warp, got 'gpu'"),
        ("[train]\nphysics = 3", "train.physics must be"),
        ('envs = ["Ant"]\n[train]\nphysics = "warp"', "not Ant; set train.physics"),
        (
            'envs = ["gym:Pendulum-v1"]\n[profile]\nfailure = "termination"\n'
            '[robustness]\ndisturbances = []\n[train]\nphysics = "warp"',
            "not gym:Pendulum-v1; set train.physics",
        ),
        (
            'envs = ["gym:Pendulum-v1"]\n[profile]\nfailure = "termination"\n'
            "[robustness]\ndisturbances = []\n[train]\nlockstep = true",
            "train.lockstep: lockstep training runs lowdim's own batched tasks",
        ),
    ],
)
def test_bad_keys_are_refused_naming_the_key_and_nothing_is_written(cli, tmp_path, text, message):
    with pytest.raises(ConfigError, match=re.escape(message)) as caught:
        parse_config(text)
    assert str(caught.value).startswith("the config: train.")  # names the key first
    path = tmp_path / "bad.toml"
    path.write_text(text)
    result = cli("reproduce", "--config", path, "--out", tmp_path / "store")
    assert result.exit_code == 2 and message in " ".join(result.stderr.split())
    assert not (tmp_path / "store").exists()


@pytest.mark.jitter
def test_the_keys_round_trip_and_physics_reaches_the_runs_but_not_shipped_ones(tmp_path):
    config = parse_config(
        'envs = ["HalfCheetah"]\nposts = ["identity", "lower-mesh"]\nseeds = [0, 99]\n'
        '[train]\nlockstep = true\nphysics = "warp"\nshipped_identity = true'
    )
    assert config.to_dict()["train"]["physics"] == "warp"
    assert ExperimentConfig.from_dict(config.to_dict()) == config
    assert parse_config(config.to_toml()) == config
    assert "lockstep" not in ExperimentConfig().to_dict()["train"]
    runs = {(t.post, t.seed): t for t in build_grid(config).train}
    at = Store(tmp_path, config)
    assert runs["identity", 0].shipped is not None  # made on mujoco, installed as it is
    assert runs["identity", 0].train_config(at).physics == "mujoco"
    assert runs["identity", 99].train_config(at).physics == "warp"
    assert runs["lower-mesh", 0].train_config(at).physics == "warp"
    assert runs["lower-mesh", 0].train_config(at).to_dict()["physics"] == "warp"


@pytest.mark.jitter
def test_groups_wait_for_the_runs_they_continue():
    from lowdim.experiment.local import _groups

    # Hopper's mesh runs continue from its madogram runs (paper Table 1 footnote)
    config = parse_config(
        'envs = ["Hopper", "HalfCheetah"]\nseeds = [0, 1]\n'
        '[env_posts]\nHopper = ["identity", "madogram", "lower-mesh"]\n'
        'HalfCheetah = ["identity", "upper-mesh"]\n[train]\nlockstep = true'
    )
    pending, done, order = list(build_grid(config).train), set(), []
    while pending:  # as LocalExecutor._train: every ready run of an env in one child
        ready = [t for t in pending if all(d in done for d in t.deps)]
        groups = _groups(ready, lockstep=True)
        order.append([sorted({(t.env, t.post) for t in group}) for group in groups])
        for group in groups:
            assert len({t.env for t in group}) == 1
            for task in group:
                pending.remove(task)
                done.add(task.key)
    assert order == [
        [[("Hopper", "identity"), ("Hopper", "madogram")], [("HalfCheetah", "identity")]],
        [[("Hopper", "lower-mesh")], [("HalfCheetah", "upper-mesh")]],
    ]
    assert [len(g) for g in _groups(build_grid(config).train[:3], lockstep=False)] == [1, 1, 1]


@pytest.mark.jitter
def test_a_diverged_run_of_a_group_is_named_by_its_label(tmp_path, monkeypatch):
    import lowdim.lockstep
    from lowdim.experiment.stages import train_group

    config = parse_config(LOCKSTEP_TINY)
    tasks = [t for t in build_grid(config).train if t.post == "identity"]

    def diverging(configs, outs, **kwargs):
        assert [c.seed for c in configs] == [0, 1] and kwargs["resume"] is True
        assert [Path(o) for o in outs] == [t.folder(Store(tmp_path, config)) for t in tasks]
        raise lowdim.lockstep.LockstepDiverged("1 of 2 ...: run 1: it blew up", [], {1: "boom"})

    monkeypatch.setattr(lowdim.lockstep, "train_lockstep", diverging)
    with pytest.raises(lowdim.lockstep.LockstepDiverged, match="HalfCheetah identity seed 1: boom"):
        train_group(Store(tmp_path, config), tasks, threads=1)
    assert sorted(p.name for p in (tmp_path / store.LOCKS_DIR).iterdir()) == [
        "HalfCheetah-identity-seed0.lock",
        "HalfCheetah-identity-seed1.lock",
    ]


@pytest.mark.jitter
def test_the_ray_backend_refuses_lockstep_before_anything_runs(tmp_path):
    from lowdim.experiment.ray_backend import run_ray

    with pytest.raises(ValueError, match=r"train\.lockstep: the Ray back end"):
        run_ray(parse_config(LOCKSTEP_TINY), tmp_path / "store")
    assert not (tmp_path / "store").exists()


@pytest.mark.jitter
def test_a_device_needs_the_warp_back_end(tmp_path):
    from lowdim.experiment.local import run_local

    with pytest.raises(ValueError, match=re.escape('needs train.physics = "warp"')):
        run_local(parse_config(LOCKSTEP_TINY), tmp_path / "store", device="cuda")
    with pytest.raises(ValueError, match="device must be one of cpu, cuda"):
        run_local(parse_config(LOCKSTEP_TINY), tmp_path / "store", device="tpu")
    assert not (tmp_path / "store").exists()

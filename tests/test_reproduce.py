"""``lowdim reproduce`` end to end on a tiny grid: the store, exact continuation after kills,
evaluation dimensions against lowdim.dims, and refusals of folders it did not make."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lowdim.experiment import store
from lowdim.experiment.config import load_config

TINY = """
envs = ["HalfCheetah"]
posts = ["identity", "lower-mesh"]
seeds = [0, 1]
[profile]
name = "paper"
failure = "final-x"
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
disturbances = ["action"]
episodes = 2
steps = 150
tolerance = 0.1
max_probes = 2
"""


def _command(config: Path, out: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "lowdim.cli",
        "reproduce",
        "--config",
        str(config),
        "--out",
        str(out),
        "--json",
        "--no-progress",
        "--no-report",
    ]


def _run(config: Path, out: Path) -> dict:
    done = subprocess.run(_command(config, out), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def tiny(tiny_reproduce):
    """The tiny config and one uninterrupted pass of it (made once: tests/conftest.py)."""
    return tiny_reproduce


def _results(out: Path) -> pd.DataFrame:
    return pd.read_csv(out / store.RESULTS_NAME)


@pytest.mark.jitter
def test_one_pass_writes_the_store(tiny):
    config, out, summary = tiny
    for key in ("out", "runs", "evaluations", "wall_s", "env_steps_per_s", "report"):
        assert key in summary
    assert summary["runs"] == 4 and summary["evaluations"] == 8
    assert summary["env_steps_per_s"] > 0
    table = _results(out)
    assert list(table.columns) == list(store.RESULT_COLUMNS)
    assert set(table["disturbance"]) == {"none", "table2", "action"}
    assert set(table["metric"]) <= set(store.METRICS)
    undisturbed = table[table.disturbance == "none"]
    # 2 posts x 2 seeds x 2 episodes x 10 metrics (return, 6 dimensions, failed, revisit
    # scale, still share)
    assert len(undisturbed) == 80
    assert set(undisturbed["metric"]) == set(store.METRICS)
    robust = table[table.disturbance == "action"]
    assert set(robust["post"]) == {"identity", "lower-mesh"} and set(robust["metric"]) == {"failed"}
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert set(store.MANIFEST_KEYS) <= set(manifest)
    assert manifest["complete"] is True
    assert manifest["config"] == load_config(config).to_dict()
    calibration = manifest["robustness"]["HalfCheetah"]["action"]
    assert calibration["baseline_post"] == "identity" and len(calibration["probes"]) <= 2
    assert manifest["env_steps"]["train"] == sum(
        int(pd.read_csv(p)["timesteps"].iloc[-1]) for p in (out / "runs").glob("*/*/*/metrics.csv")
    )
    for env_post in ("identity", "lower-mesh"):
        for seed in (0, 1):
            run = store.run_dir(out, "HalfCheetah", env_post, seed)
            assert (run / "policy.npz").is_file() and len(pd.read_csv(run / "metrics.csv")) == 2
    mesh_run = json.loads(
        (store.run_dir(out, "HalfCheetah", "lower-mesh", 0) / "config.json").read_text()
    )
    assert mesh_run["init"].endswith(str(Path("runs", "HalfCheetah", "identity", "seed0")))


@pytest.mark.jitter
def test_a_second_pass_does_nothing_and_changes_nothing(tiny):
    config, out, _ = tiny
    before = (out / store.RESULTS_NAME).read_bytes()
    summary = _run(config, out)
    assert summary["runs_trained"] == 0 and summary["env_steps"] == 0
    assert (out / store.RESULTS_NAME).read_bytes() == before


@pytest.mark.jitter
def test_evaluation_dimensions_equal_lowdim_dims_on_the_recorded_states(tiny):
    from lowdim.dims import (
        correlation_dimension,
        madogram,
        mesh_dimension,
        mle_dimension,
        variogram,
    )
    from lowdim.evaluate import evaluate_policy
    from lowdim.policy import load_policy

    config_path, out, _ = tiny
    config = load_config(config_path)
    ev = config.evaluation
    table = _results(out)
    for post in ("identity", "lower-mesh"):
        seed = 1
        policy = load_policy(store.run_dir(out, "HalfCheetah", post, seed) / "policy.npz")
        result = evaluate_policy(
            policy,
            "HalfCheetah",
            episodes=ev.episodes,
            steps=ev.steps,
            return_steps=ev.return_steps,
            seed=ev.seed + seed,
            transient=ev.transient,
            profile=config.profile,
            keep_states=True,
        )
        curves = np.load(store.eval_dir(out, "HalfCheetah", post, seed) / store.MESH_CURVES_NAME)
        rows = table[(table.post == post) & (table.seed == seed) & (table.disturbance == "none")]
        for episode in range(ev.episodes):
            states = policy.normalize(result.states[episode])[ev.transient :]
            mesh = mesh_dimension(states, d0=config.profile.mesh_d0)
            got = rows[rows.episode == episode].set_index("metric")["value"]
            assert got["lower"] == mesh.lower and got["upper"] == mesh.upper
            assert got["madogram"] == madogram(states) and got["variogram"] == variogram(states)
            assert got["correlation"] == correlation_dimension(states)
            assert got["mle"] == mle_dimension(states)
            assert curves["lower"][episode] == mesh.lower
            # The saved curve counts the same meshes on the shared box-size axis.
            for d, m in zip(mesh.box_sizes, mesh.mesh_sizes, strict=True):
                (where,) = np.nonzero(curves["box_sizes"] == d)
                assert curves["mesh_sizes"][episode, where[0]] == m


def _wait_for(predicate, process: subprocess.Popen, timeout: float = 120) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        if process.poll() is not None:
            return False
        time.sleep(0.02)
    return False


@pytest.mark.jitter
@pytest.mark.slow
def test_killed_at_random_points_then_continued_equals_one_pass(tiny):
    config, reference, _ = tiny
    out = reference.parent / "killed"

    def metrics_rows() -> int:
        return sum(
            max(0, len(p.read_text().splitlines()) - 1)
            for p in (out / "runs").glob("*/*/*/metrics.csv")
        )

    moments = [
        (signal.SIGTERM, lambda: metrics_rows() >= 1),  # training under way: exit 143
        (signal.SIGKILL, lambda: (store.run_dir(out, "HalfCheetah", "lower-mesh", 0)).exists()),
        (signal.SIGKILL, lambda: len(list((out / "evals").glob("*/*/*/*.json"))) >= 3),
    ]
    codes = []
    for signum, moment in moments:
        process = subprocess.Popen(
            _command(config, out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        reached = _wait_for(moment, process)
        os.kill(process.pid, signum)
        _, err = process.communicate(timeout=120)
        codes.append(process.returncode)
        if reached and signum == signal.SIGTERM:
            assert process.returncode in (143, 0), err  # 0: it finished before the signal
            if process.returncode == 143:
                assert "SIGTERM received" in err
                assert json.loads((out / store.MANIFEST_NAME).read_text())["complete"] is False
    # The kills landed in the middle of the work (not after a finished pass).
    assert codes.count(-signal.SIGKILL) >= 1 and codes[0] in (143, 0), codes
    print("exit codes of the interrupted passes:", codes)
    assert not json.loads((out / store.MANIFEST_NAME).read_text())["complete"]
    _run(config, out)
    pd.testing.assert_frame_equal(_results(out), _results(reference))
    from lowdim.run import TIMING_FIELDS

    for metrics in (reference / "runs").glob("*/*/*/metrics.csv"):
        ours = out / metrics.relative_to(reference)
        a = pd.read_csv(metrics).drop(columns=list(TIMING_FIELDS))
        b = pd.read_csv(ours).drop(columns=list(TIMING_FIELDS))
        pd.testing.assert_frame_equal(a, b)
        policy = metrics.parent / "policy.npz"
        assert np.array_equal(
            np.load(policy)["W"], np.load(out / policy.relative_to(reference))["W"]
        )


@pytest.mark.jitter
def test_an_out_holding_a_users_file_is_refused_and_the_file_survives(tiny, tmp_path):
    config, _, _ = tiny
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "notes.txt").write_text("my notes")
    done = subprocess.run(_command(config, folder), capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "not a lowdim reproduce store" in done.stderr
    assert [p.name for p in folder.iterdir()] == ["notes.txt"]
    assert (folder / "notes.txt").read_text() == "my notes"


@pytest.mark.jitter
def test_a_store_of_another_config_is_refused(tiny, tmp_path):
    _, out, _ = tiny
    other = tmp_path / "other.toml"
    other.write_text(TINY.replace("mesh_epochs = 2", "mesh_epochs = 3"))
    before = (out / store.RESULTS_NAME).read_bytes()
    done = subprocess.run(_command(other, out), capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "another config" in done.stderr
    assert (out / store.RESULTS_NAME).read_bytes() == before


@pytest.mark.jitter
@pytest.mark.slow
def test_a_stage_without_results_may_change_its_section(tiny, tmp_path):
    """A robustness stage that failed (no robustness file yet) is rerun with a corrected
    robustness section, keeping the training and the evaluation; once it has results, the
    section is fixed too, and the refusal names what may still change."""
    config, reference, _ = tiny
    out = tmp_path / "store"
    shutil.copytree(reference, out, ignore=shutil.ignore_patterns("report"))
    shutil.rmtree(out / "robustness")
    corrected = tmp_path / "corrected.toml"
    corrected.write_text(TINY.replace("max_probes = 2", "max_probes = 1"))
    summary = _run(corrected, out)
    assert summary["runs_trained"] == 0
    marker = json.loads((out / store.MARKER_NAME).read_text())
    assert marker["config"] == load_config(corrected).to_dict()
    calibration = json.loads((out / "robustness" / "HalfCheetah" / "action.json").read_text())
    assert len(calibration["calibration"]["probes"]) == 1
    evaluations = sorted((out / "evals").rglob("*.json"))
    assert [p.read_bytes() for p in evaluations] == [
        (reference / p.relative_to(out)).read_bytes() for p in evaluations
    ]
    done = subprocess.run(_command(config, out), capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert "differs in robustness; only mesh_analysis may still change" in done.stderr
    other_eval = tmp_path / "other_eval.toml"
    other_eval.write_text(
        TINY.replace("episodes = 2\nsteps = 150\nreturn", "episodes = 3\nsteps = 150\nreturn")
    )
    done = subprocess.run(_command(other_eval, out), capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "differs in evaluation" in done.stderr, done.stderr


@pytest.mark.jitter
def test_a_reproduce_refused_by_the_lock_leaves_the_config_alone(tiny, tmp_path):
    _, reference, _ = tiny
    out = tmp_path / "store"
    shutil.copytree(reference, out, ignore=shutil.ignore_patterns("report"))
    shutil.rmtree(out / "robustness")
    marker = (out / store.MARKER_NAME).read_bytes()
    corrected = tmp_path / "corrected.toml"
    corrected.write_text(TINY.replace("max_probes = 2", "max_probes = 1"))
    lock = store.lock_store(out)  # another reproduce is writing the store
    try:
        done = subprocess.run(_command(corrected, out), capture_output=True, text=True, timeout=120)
    finally:
        lock.close()
    assert done.returncode == 2 and "another lowdim reproduce is writing" in done.stderr
    assert (out / store.MARKER_NAME).read_bytes() == marker


def test_robustness_stage_uses_the_calibration_api(tmp_path, monkeypatch):
    """The stage calls calibrate on the baseline group and failures per post at the calibrated
    and the paper's level, and writes both into the store (a fake API: no simulation)."""
    import lowdim.robustness as robustness
    from lowdim.experiment.config import parse_config
    from lowdim.experiment.grid import build_grid
    from lowdim.policy import LinearPolicy

    config = parse_config(TINY)
    (task,) = build_grid(config).robustness
    for post in ("identity", "lower-mesh"):
        for seed in (0, 1):
            folder = store.run_dir(tmp_path, "HalfCheetah", post, seed)
            folder.mkdir(parents=True)
            LinearPolicy.zeros(17, 6, "HalfCheetah").save(folder / "policy.npz")
    calls = []

    def calibrate(policies, env, disturbance, **kwargs):
        calls.append(("calibrate", len(policies), kwargs["max_probes"]))
        return robustness.Calibration(
            disturbance, 0.3, 0.25, [(0.1, 0.0), (0.3, 0.25)], 0.2, 0.1, True
        )

    def failures(policies, env, disturbance, level, **kwargs):
        calls.append(("failures", len(policies), level))
        return np.ones((len(policies), kwargs["episodes"]), dtype=bool)

    monkeypatch.setattr(robustness, "calibrate", calibrate)
    monkeypatch.setattr(robustness, "failures", failures)
    at = store.Store(tmp_path, config)
    task.run(at)
    paper = robustness.PAPER_LEVELS[("HalfCheetah", "action")]
    assert calls[0] == ("calibrate", 2, 2)
    assert sorted(c[2] for c in calls[1:]) == sorted([0.3, 0.3, paper, paper])
    content = store.read_rows_file(task.path(at))
    assert content["calibration"]["level"] == 0.3 and content["calibration"]["paper_level"] == paper
    assert len(content["rows"]) == 2 * 2 * 2 * 2  # levels x posts x seeds x episodes


def test_a_rerun_refused_by_a_damaged_run_leaves_the_store_as_it_was(tiny, tmp_path):
    """The refusal comes while the runs are prepared, before anything runs: results.csv and
    manifest.json keep their bytes (the manifest was rewritten with complete false before)."""
    import shutil

    config, out, _ = tiny
    copy = tmp_path / "store"
    shutil.copytree(out, copy)
    run = next(
        p for p in sorted((copy / "runs").glob("*/*/seed*")) if (p / "config.json").is_file()
    )
    (run / "config.json").write_text("{broken")
    before = {name: (copy / name).read_bytes() for name in (store.RESULTS_NAME, "manifest.json")}
    done = subprocess.run(_command(config, copy), capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "config.json is damaged" in done.stderr, done.stderr
    assert {name: (copy / name).read_bytes() for name in before} == before

"""``lowdim reproduce --backend ray`` on a local Ray the tests start (``ray.init(num_cpus=2)``):
the same store as the local back end bit for bit, a worker killed mid-run retried from its
checkpoint, a restarted driver that skips what is finished, CPU and BLAS pinning, and the
refusals (no Ray installed, options of the other back end, a task too large for any node)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lowdim.experiment import store
from lowdim.experiment.config import parse_config
from lowdim.run import TIMING_FIELDS
from test_reproduce import TINY, _command, _wait_for

# The tiny grid of tests/test_reproduce.py: HalfCheetah, identity + lower-mesh, seeds 0 and 1,
# 2 + 2 epochs, 2 directions, evaluation 2 x 150 steps, one robustness disturbance.


@pytest.fixture(scope="module")
def ray_cluster():
    """A 2-CPU local Ray for this module; yields the address other drivers connect to."""
    ray = pytest.importorskip("ray", reason="pip install 'lowdim[ray]' to test --backend ray")
    # address="local": a new Ray of its own, even where `ray start` made one on this machine.
    ray.init(address="local", num_cpus=2, log_to_driver=False, include_dashboard=False)
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def reference(tiny_reproduce):
    """The tiny config and one pass of it on the local back end (tests/conftest.py)."""
    config, out, _ = tiny_reproduce
    return config, out


def fault_runtime_env(run: Path, marker: Path, action: str, seconds: float = 0.0) -> dict:
    """The ``runtime_env`` that makes the training of ``run`` die or hold once, right after
    its first checkpoint (tests/ray_faults/sitecustomize.py, first on the workers' path)."""
    fault = {"run": str(run), "marker": str(marker), "action": action, "seconds": seconds}
    faults = str(Path(__file__).parent / "ray_faults")
    path = os.pathsep.join(filter(None, [faults, os.environ.get("PYTHONPATH")]))
    return {"env_vars": {"LOWDIM_TEST_FAULT": json.dumps(fault), "PYTHONPATH": path}}


def _assert_same_store(a: Path, b: Path) -> None:
    """results.csv byte for byte, every run's metrics (less timing) and policy, every rows
    file's rows and mesh curves."""
    assert (a / store.RESULTS_NAME).read_bytes() == (b / store.RESULTS_NAME).read_bytes()
    runs = sorted(p.relative_to(a) for p in (a / store.RUNS_DIR).glob("*/*/seed*"))
    assert runs and runs == sorted(p.relative_to(b) for p in (b / store.RUNS_DIR).glob("*/*/seed*"))
    for run in runs:
        ma = pd.read_csv(a / run / "metrics.csv").drop(columns=list(TIMING_FIELDS))
        mb = pd.read_csv(b / run / "metrics.csv").drop(columns=list(TIMING_FIELDS))
        pd.testing.assert_frame_equal(ma, mb)
        pa, pb = np.load(a / run / "policy.npz"), np.load(b / run / "policy.npz")
        for key in ("W", "b", "mean", "std"):
            assert np.array_equal(pa[key], pb[key]), (run, key)
    files = [p.relative_to(a) for p in store.rows_files(a)]
    assert files == [p.relative_to(b) for p in store.rows_files(b)]
    for path in files:
        assert store.read_rows_file(a / path)["rows"] == store.read_rows_file(b / path)["rows"]
    for curves in (a / store.EVALS_DIR).glob(f"*/*/seed*/{store.MESH_CURVES_NAME}"):
        ca, cb = np.load(curves), np.load(b / curves.relative_to(a))
        for key in ca.files:
            assert np.array_equal(ca[key], cb[key], equal_nan=True), (curves, key)


@pytest.mark.jitter
@pytest.mark.slow  # a Ray cluster and reproduce passes
def test_ray_backend_gives_the_local_store_bit_for_bit(ray_cluster, reference, tmp_path):
    config, local = reference
    out = tmp_path / "ray"
    # The command line, as a user runs it, as a second driver on the test's cluster.
    command = [*_command(config, out), "--backend", "ray", "--address", ray_cluster]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["backend"] == "ray" and summary["runs_trained"] == 4
    assert summary["threads"] == 1 and summary["jobs"] == 2  # 2 CPUs / (widest stage: 2 runs)
    _assert_same_store(local, out)
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert manifest["complete"] is True and manifest["backend"]["name"] == "ray"
    tasks = manifest["backend"]["tasks"]
    # Every training run and evaluation and the robustness task was a Ray task, each given the
    # one CPU it asked for and BLAS pinned to it.
    assert sorted(t["stage"] for t in tasks) == ["evaluate"] * 8 + ["robustness"] + ["train"] * 4
    assert all(t["cpus"] == 1 and t["blas_threads"] == "1" for t in tasks), tasks
    assert (
        manifest["env_steps"] == json.loads((local / store.MANIFEST_NAME).read_text())["env_steps"]
    )


@pytest.mark.jitter
@pytest.mark.slow  # a Ray cluster and reproduce passes
def test_sigterm_stops_the_driver_in_order_and_the_same_command_continues(
    ray_cluster, reference, tmp_path
):
    config, local = reference
    out = tmp_path / "stopped"
    command = [*_command(config, out), "--backend", "ray", "--address", ray_cluster]

    def trained_an_epoch() -> bool:
        return any(
            len(p.read_text().splitlines()) > 1 for p in (out / "runs").glob("*/*/*/metrics.csv")
        )

    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    reached = _wait_for(trained_an_epoch, process)
    os.kill(process.pid, signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode in (143, 0), err  # 0: it finished before the signal
    if reached and process.returncode == 143:
        # One line from the command (Ray's own handler would exit 1 with a stack dump).
        assert "lowdim: SIGTERM received" in err and "Traceback" not in err, err
        assert json.loads((out / store.MANIFEST_NAME).read_text())["complete"] is False
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    _assert_same_store(local, out)


@pytest.mark.jitter
@pytest.mark.slow  # a Ray cluster and reproduce passes
def test_a_worker_killed_mid_run_is_retried_from_its_checkpoint(ray_cluster, reference, tmp_path):
    from lowdim.experiment.ray_backend import run_ray

    config_path, local = reference
    config = parse_config(config_path.read_text())
    out = tmp_path / "killed"
    victim = store.run_dir(out, "HalfCheetah", "identity", 0)
    marker = tmp_path / "died"
    runtime_env = fault_runtime_env(victim, marker, "die")
    summary = run_ray(config, out, progress=False, runtime_env=runtime_env)
    assert marker.is_file(), "the fault did not fire: the test tests nothing"
    _assert_same_store(local, out)
    tasks = json.loads((out / store.MANIFEST_NAME).read_text())["backend"]["tasks"]
    (killed,) = [t for t in tasks if t["task"] == "HalfCheetah identity seed 0"]
    # It died after epoch 1's checkpoint (checkpoint_every = 1) and the retry resumed there.
    assert killed["resumed_from"] == 1
    assert all(t["resumed_from"] == 0 for t in tasks if t["stage"] == "train" and t is not killed)
    assert summary.runs_trained == 4

    # A restarted driver skips everything finished and changes nothing.
    before = (out / store.RESULTS_NAME).read_bytes()
    again = run_ray(config, out, progress=False)
    assert again.runs_trained == 0 and again.env_steps == 0
    assert (out / store.RESULTS_NAME).read_bytes() == before
    assert json.loads((out / store.MANIFEST_NAME).read_text())["backend"]["tasks"] == []


@pytest.mark.jitter
@pytest.mark.slow  # a Ray cluster and reproduce passes
def test_a_task_that_raises_stops_the_grid_and_names_itself(ray_cluster, reference, tmp_path):
    """A damaged run folder is a failure of the task, not of its worker: no retry, one
    StageFailed that names the run."""
    from lowdim.experiment.ray_backend import run_ray
    from lowdim.experiment.scheduler import StageFailed

    config = parse_config(reference[0].read_text())
    out = tmp_path / "damaged"
    store.claim_store(out, config.to_dict())
    folder = store.run_dir(out, "HalfCheetah", "identity", 1)
    folder.mkdir(parents=True)
    (folder / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="damaged"):  # the driver's prepare reads it first
        run_ray(config, out, progress=False)
    (folder / "config.json").unlink()
    # A checkpoint that is not one: found by the worker, reported, not retried.
    from lowdim.experiment.grid import build_grid

    at = store.Store(out, config)
    (task,) = [t for t in build_grid(config).train if t.folder(at) == folder]
    task.prepare(at)
    (folder / "checkpoint.npz").write_bytes(b"not a checkpoint")
    with pytest.raises(StageFailed, match="training run of HalfCheetah identity seed 1 failed"):
        run_ray(config, out, progress=False)
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert manifest["complete"] is False


def test_cpus_per_run_sizing_and_refusal():
    from lowdim.experiment.grid import build_grid
    from lowdim.experiment.ray_cluster import cpus_per_run

    grid = build_grid(parse_config(TINY))  # widest stage: 2 runs
    assert cpus_per_run(grid, None, [2]) == 1
    assert cpus_per_run(grid, None, [16, 16]) == 16  # one run per node
    assert cpus_per_run(grid, None, [16]) == 8
    assert cpus_per_run(grid, None, [3]) == 1
    assert cpus_per_run(grid, 4, [16, 8]) == 4
    with pytest.raises(ValueError, match="largest node of the Ray cluster has 8 CPUs"):
        cpus_per_run(grid, 9, [8, 8])
    with pytest.raises(ValueError, match="no CPUs"):
        cpus_per_run(grid, None, [])


def test_pinned_runtime_env_sets_every_blas_variable():
    from lowdim.experiment.ray_cluster import BLAS_THREAD_VARS, pinned_runtime_env

    env = pinned_runtime_env(3, {"EXTRA": "x"})["env_vars"]
    assert {v: env[v] for v in BLAS_THREAD_VARS} == dict.fromkeys(BLAS_THREAD_VARS, "3")
    assert env["EXTRA"] == "x"


NO_RAY = (
    "import sys; sys.modules['ray'] = None; "  # `import ray` raises ImportError
    "from lowdim.cli import main; sys.argv[0] = 'lowdim'; main()"
)


def test_backend_ray_without_ray_says_how_to_install_it(tmp_path):
    out = tmp_path / "out"
    args = ["reproduce", "--config", str(tmp_path / "tiny.toml"), "--out", str(out)]
    (tmp_path / "tiny.toml").write_text(TINY)
    done = subprocess.run(
        [sys.executable, "-c", NO_RAY, *args, "--backend", "ray"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install 'lowdim[ray]'" in lines[0], done.stderr
    assert not out.exists()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--backend", "ray", "--jobs", "2"], "--backend local options"),
        (["--backend", "ray", "--cpus-per-run", "0"], "--cpus-per-run must be >= 1"),
        (["--cpus-per-run", "2"], "--backend ray options"),
        (["--backend", "dask"], "--backend must be local or ray"),
    ],
)
def test_options_of_the_other_backend_are_refused(tmp_path, options, message):
    (tmp_path / "tiny.toml").write_text(TINY)
    out = tmp_path / "out"
    command = [sys.executable, "-m", "lowdim.cli", "reproduce", "--config"]
    command += [str(tmp_path / "tiny.toml"), "--out", str(out), *options]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and message in done.stderr, done.stderr
    assert not out.exists()

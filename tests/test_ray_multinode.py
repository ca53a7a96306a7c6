"""``lowdim reproduce --backend ray`` on a local cluster of several Ray nodes
(``ray.cluster_utils.Cluster``: a head without CPUs and two one-CPU worker nodes, so every task
runs on a worker node): a worker node removed while it trains a run, whose task Ray retries on
another node from the run's checkpoint, and a driver killed (SIGKILL) mid-grid and started again
against the same cluster, which skips what is done. Both end with the local back end's store
(``tests/conftest.py``'s ``tiny_reproduce``, the same config)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest

from lowdim.experiment import store
from lowdim.experiment.config import parse_config
from lowdim.experiment.grid import build_grid
from test_ray_backend import _assert_same_store, fault_runtime_env
from test_reproduce import _command

pytestmark = pytest.mark.slow  # a cluster of Ray nodes, reproduce passes killed and resumed

WAIT_S = 300.0
"""At most this long for anything the tests wait for (only so that a fault cannot hang the
suite; nothing is asserted about time)."""


def _nothing(*args, **kwargs) -> None:
    return None


@pytest.fixture(scope="module")
def cluster():
    """A local Ray cluster of three nodes on this machine: a head with no CPUs (it runs the
    GCS; the test process connects its driver there) and two worker nodes of one CPU each.
    Yields the ``ray.cluster_utils.Cluster``; ``cluster.address`` is what other drivers pass
    as ``--address``."""
    ray = pytest.importorskip("ray", reason="pip install 'lowdim[ray]' to test --backend ray")
    from ray.cluster_utils import Cluster

    with pytest.MonkeyPatch.context() as patch:
        # Cluster writes its address to /tmp/ray/ray_current_cluster (and deletes that file at
        # shutdown), where any `ray.init()` on this machine without an address would find it
        # and join this test's cluster: keep the file as it is.
        # (Ray's private helpers: where a Ray version lacks one, the file is simply written.)
        import importlib

        for module, name in (
            ("ray._private.utils", "write_ray_address"),
            ("ray._common.utils", "reset_ray_address"),
        ):
            with contextlib.suppress(ImportError):
                patch.setattr(importlib.import_module(module), name, _nothing, raising=False)
        made = Cluster(
            initialize_head=True,
            head_node_args={
                "num_cpus": 0,
                "include_dashboard": False,
                # A node whose raylet stops answering is marked dead after 3 health checks
                # 1 s apart (Ray's default: 5, 3 s apart); a busy raylet still gets Ray's
                # 10 s timeout per check.
                "_system_config": {
                    "health_check_period_ms": 1000,
                    "health_check_failure_threshold": 3,
                },
            },
            enable_token_auth=False,  # no ~/.ray/auth_token; drivers inherit RAY_AUTH_MODE
        )
        try:
            for _ in range(2):
                made.add_node(num_cpus=1)
            made.wait_for_nodes()
            ray.init(address=made.address, log_to_driver=False)
            yield made
        finally:
            ray.shutdown()
            made.shutdown()


@pytest.fixture(scope="module")
def reference(tiny_reproduce):
    """The tiny config (tests/test_reproduce.py's TINY) and one pass of it on the local back
    end."""
    config, out, _ = tiny_reproduce
    return config, out


def _wait(predicate, what: str, alive=lambda: True, timeout: float = WAIT_S, every=0.05):
    """Poll ``predicate`` until it holds; fail naming ``what`` when ``alive()`` turns false
    (the pass ended first) or after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        if not alive():
            if predicate():
                return
            pytest.fail(f"the pass ended before {what}")
        time.sleep(every)
    pytest.fail(f"{what}: not within {timeout:.0f} s")


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie left unreaped does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        return True


@pytest.mark.jitter
def test_a_worker_node_removed_mid_run_is_retried_on_another_node(cluster, reference, tmp_path):
    from lowdim.experiment.ray_backend import run_ray

    config_path, local = reference
    config = parse_config(config_path.read_text())
    out = tmp_path / "removed"
    victim = store.run_dir(out, "HalfCheetah", "identity", 0)
    marker = tmp_path / "held.json"
    # tests/ray_faults: the run pauses after its epoch-1 checkpoint and says where it runs
    runtime_env = fault_runtime_env(victim, marker, "hold", WAIT_S)

    outcome: dict = {}

    def drive() -> None:
        try:
            outcome["summary"] = run_ray(config, out, progress=False, runtime_env=runtime_env)
        except BaseException as exc:  # re-raised by the test
            outcome["error"] = exc

    driver = threading.Thread(target=drive, name="run_ray", daemon=True)
    driver.start()
    # The victim's first attempt holds right after its epoch-1 checkpoint, unfinished.
    _wait(lambda: _read_json(marker) is not None, "the victim run held", driver.is_alive)
    held = _read_json(marker)
    assert (victim / "checkpoint.npz").is_file()
    assert len((victim / "metrics.csv").read_text().splitlines()) >= 2  # header + epoch 1
    (task,) = [t for t in build_grid(config).train if t.label == "HalfCheetah identity seed 0"]
    assert not task.done(store.Store(out, config))
    (node,) = [n for n in cluster.worker_nodes if n.node_id == held["node"]]

    survivor = {n.node_id for n in cluster.worker_nodes} - {held["node"]}
    finished: dict = {}

    def watch() -> None:  # when the retried run finishes, while the test adds a node
        with contextlib.suppress(BaseException):  # the assertion below names a failure
            _wait(lambda: task.done(store.Store(out, config)), "", driver.is_alive)
            finished["at"] = time.perf_counter()

    watcher = threading.Thread(target=watch, name="watch the victim", daemon=True)
    removed = time.perf_counter()
    cluster.remove_node(node, allow_graceful=False)  # its raylet, store and workers: SIGKILL
    watcher.start()
    gone = time.perf_counter()
    new = cluster.add_node(num_cpus=1).node_id  # capacity back: two one-CPU worker nodes
    added = time.perf_counter()
    watcher.join(WAIT_S)
    driver.join(WAIT_S)
    assert not driver.is_alive(), f"run_ray did not return within {WAIT_S:.0f} s"
    if "error" in outcome:
        raise outcome["error"]
    assert "at" in finished, "run_ray returned, but the victim run is not finished"
    tasks = json.loads((out / store.MANIFEST_NAME).read_text())["backend"]["tasks"]
    (retried,) = [t for t in tasks if t["task"] == task.label]
    where = {new: "the new node", **dict.fromkeys(survivor, "the surviving node")}
    print(
        f"\nnode removal to the retried run finished: {finished['at'] - removed:.1f} s, on "
        f"{where.get(retried['node'], retried['node'])} (remove_node {gone - removed:.1f} s, "
        f"add_node {added - gone:.1f} s); whole pass {outcome['summary'].wall_s:.1f} s"
    )

    # The held worker died with its node (its retry took the run's lock, so it is gone).
    _wait(lambda: not _alive(held["pid"]), "the held worker exited", every=0.2)
    _assert_same_store(local, out)
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert manifest["complete"] is True
    # The live nodes when the pass started: the head (no CPUs) and the two worker nodes.
    assert manifest["backend"]["nodes"] == 3 and manifest["backend"]["cluster_cpus"] == 2
    assert sorted(t["stage"] for t in tasks) == ["evaluate"] * 8 + ["robustness"] + ["train"] * 4
    # It resumed from the checkpoint of its first attempt, on a node that is not the removed one.
    assert retried["resumed_from"] >= 1 and retried["node"] != held["node"], retried
    assert all(t["node"] != held["node"] for t in tasks), tasks  # its one CPU was the victim's
    assert outcome["summary"].runs_trained == 4


@pytest.mark.jitter
def test_a_killed_driver_restarted_against_the_cluster_skips_what_is_done(
    cluster, reference, tmp_path
):
    from lowdim.experiment.ray_backend import run_ray

    config_path, local = reference
    config = parse_config(config_path.read_text())
    out = tmp_path / "restarted"
    command = [*_command(config_path, out), "--backend", "ray", "--address", cluster.address]
    grid = build_grid(config)

    def finished_runs() -> set[str]:
        at = store.Store(out, config)
        try:
            return {t.label for t in grid.train if t.done(at)}
        except (OSError, ValueError):  # a file being written
            return set()

    # A second driver on the cluster (the test process is the first), killed outright once a
    # training run has finished.
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait(finished_runs, "a training run finished", lambda: first.poll() is None, every=0.1)
        done_before = finished_runs()
        first.send_signal(signal.SIGKILL)
        _, err = first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == -signal.SIGKILL, err
    assert len(done_before) < len(grid.train), "the driver was killed after its last run"

    again = subprocess.run(command, capture_output=True, text=True, timeout=WAIT_S)
    assert again.returncode == 0, again.stderr
    summary = json.loads(again.stdout)
    assert summary["backend"] == "ray" and summary["runs_trained"] <= 4 - len(done_before)
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert manifest["complete"] is True
    resumed = {
        t["task"]: t["resumed_from"] for t in manifest["backend"]["tasks"] if t["stage"] == "train"
    }
    trained = set(resumed)
    assert not trained & done_before, (trained, done_before)  # finished runs were not redone
    print(
        f"\nkilled driver: {len(done_before)} of {len(grid.train)} runs finished at the kill; "
        f"the restarted driver trained {summary['runs_trained']} (resumed from epoch: {resumed})"
    )
    _assert_same_store(local, out)

    # Once more (this process's driver): nothing left to do, nothing changes.
    before = (out / store.RESULTS_NAME).read_bytes()
    third = run_ray(config, out, progress=False)
    assert third.runs_trained == 0 and third.env_steps == 0
    assert (out / store.RESULTS_NAME).read_bytes() == before
    assert json.loads((out / store.MANIFEST_NAME).read_text())["backend"]["tasks"] == []

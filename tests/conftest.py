"""Shared fixtures, the test tiers and the ``--fp-jitter`` option.

Tiers (Makefile): ``make test`` runs every test not marked ``slow`` (at most two minutes on two
cores); ``make test-all`` runs the slow ones too (real reproduce passes, long simulations, Ray
clusters, MuJoCo Warp, the demo under a signal) and then the jitter pass.

``pytest --fp-jitter`` starts every simulation about 1e-12 (relative) away from its asked-for
state (see ``tests/fp_jitter/sitecustomize.py``): a test that fails under it pins an outcome
that floating-point rounding decides, and would fail on another CPU. ``make test-all`` runs the
tests marked ``jitter`` (those that simulate and read what was simulated) again under it. A
test that starts lowdim's or Gymnasium's simulator in the test process and is marked none of
``jitter``, ``fp_exact``, ``float32`` fails (:func:`_simulations_are_jittered`), so a new
simulating test cannot drop out of the jitter pass unnoticed; a test that reads what a wide
fixture or a child process simulated marks itself (the guard sees neither). A test whose point
is that two paths through the simulator agree bit for bit from one state in one process (a
resumed run against an uninterrupted one is fine: both are perturbed alike) but whose two sides
start the simulator differently opts out with ``@pytest.mark.fp_exact``.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib.util
import json
import os
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
JITTER_SITE = TESTS / "fp_jitter"

RECORD_VAR = "LOWDIM_TEST_RECORD_SIMULATIONS"
"""Set to a file name, :func:`_simulations_are_jittered` appends the node id of each unmarked
test that simulates to it instead of failing the test, and so do the child processes the test
starts (how the ``jitter`` marks were placed: ``LOWDIM_TEST_RECORD_SIMULATIONS=FILE pytest``)."""


def _jitter_module():
    spec = importlib.util.spec_from_file_location(
        "lowdim_tests_fp_jitter", JITTER_SITE / "sitecustomize.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--fp-jitter",
        action="store_true",
        help="perturb every simulation's initial state by ~1e-12 relative (this process and "
        "its children): a test that fails under it depends on this CPU's rounding",
    )
    parser.addoption(
        "--fp-jitter-pattern",
        default="0xA5A",
        help="the 12 low mantissa bits --fp-jitter writes (another value: another perturbation)",
    )


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get(RECORD_VAR) and not config.getoption("--fp-jitter"):
        # child processes record too (tests/fp_jitter/sitecustomize.py, without the jitter)
        path = os.environ.get("PYTHONPATH")
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(JITTER_SITE), path]))
    if config.getoption("--fp-jitter"):
        os.environ["LOWDIM_TEST_FP_JITTER_PATTERN"] = config.getoption("--fp-jitter-pattern")
        jitter = _jitter_module()
        os.environ[jitter.ENV_VAR] = "1"
        path = os.environ.get("PYTHONPATH")
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(JITTER_SITE), path]))
        config._fp_jitter = jitter  # type: ignore[attr-defined]


JITTER_ELSEWHERE: frozenset[str] = frozenset()
"""Tests marked ``jitter`` from here, until their module carries the mark itself."""

ONE_WORKER_MODULES = frozenset(
    {"test_ray_backend", "test_ray_multinode", "test_reproduce_mesh_analysis", "test_warp_physics"}
)
"""Modules whose module fixture is costly (a Ray cluster; a reproduce with its mesh stage;
MuJoCo Warp's kernels, compiled or loaded once per process):
under ``pytest -n N --dist loadgroup`` (make test) their tests stay on one worker, so the
fixture is made once; every other test goes to whichever worker is free."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = Path(str(item.fspath)).stem
        if item.nodeid.split("[")[0] in JITTER_ELSEWHERE:
            item.add_marker(pytest.mark.jitter)
        if module in ONE_WORKER_MODULES:
            item.add_marker(pytest.mark.xdist_group(module))


@pytest.fixture(autouse=True)
def _simulations_are_jittered(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch):
    """Fail a test that starts a simulation in this process (lowdim's ``BatchEnv._start``,
    Gymnasium's ``MujocoEnv.set_state``) but is marked none of ``jitter``, ``fp_exact``,
    ``float32`` (MuJoCo Warp): the jitter pass would miss it. Off under --fp-jitter (that pass
    perturbs instead)."""
    marked = any(request.node.get_closest_marker(m) for m in ("jitter", "fp_exact", "float32"))
    if marked or getattr(request.config, "_fp_jitter", None) is not None:
        yield
        return
    from lowdim.envs.batch_env import BatchEnv

    started = []

    def spy(cls, name):
        method = getattr(cls, name)

        def recorded(self, *args, **kwargs):
            started.append(name)
            return method(self, *args, **kwargs)

        monkeypatch.setattr(cls, name, recorded)

    spy(BatchEnv, "_start")
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

        spy(MujocoEnv, "set_state")
    except ImportError:
        pass
    yield
    if not started:
        return
    record = os.environ.get(RECORD_VAR)
    if record:
        with open(record, "a") as f:
            f.write(request.node.nodeid + "\n")
        return
    pytest.fail(
        f"{request.node.nodeid} simulates ({started[0]}) but is not marked jitter: add "
        "@pytest.mark.jitter (or fp_exact) so that make test-all runs it under --fp-jitter",
        pytrace=False,
    )


@pytest.fixture(autouse=True)
def _fp_jitter(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch):
    """Under --fp-jitter: perturbed initial states for this test (not for ``fp_exact`` ones)."""
    jitter = getattr(request.config, "_fp_jitter", None)
    if jitter is None:
        yield
        return
    from lowdim.envs.batch_env import BatchEnv

    if request.node.get_closest_marker("fp_exact") is not None:
        monkeypatch.delenv(jitter.ENV_VAR, raising=False)
        yield
        return
    # monkeypatch restores the originals after the test, so fp_exact tests see them
    monkeypatch.setattr(BatchEnv, "_start", BatchEnv._start)
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

        monkeypatch.setattr(MujocoEnv, "set_state", MujocoEnv.set_state)
    except ImportError:
        pass
    jitter.install()
    yield


# --- shared fixtures ------------------------------------------------------------------------------


@pytest.fixture
def cli():
    """``cli(*args)``: ``lowdim *args`` in this process (Typer's runner), every arg as text."""
    from typer.testing import CliRunner

    from lowdim.cli import app

    runner = CliRunner()
    return lambda *args: runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def no_simulation(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any simulation or training makes the test fail: refusals must come before them."""
    import lowdim.envs
    import lowdim.evaluate
    import lowdim.experiment.store
    import lowdim.robustness
    import lowdim.run
    from lowdim import analysis

    def boom(*args, **kwargs):
        raise AssertionError("simulated although the input was refusable up front")

    monkeypatch.setattr(analysis, "analyze", boom)
    monkeypatch.setattr(analysis.metastability, "nominal_run", boom)
    monkeypatch.setattr(lowdim.envs, "BatchEnv", boom)
    monkeypatch.setattr(lowdim.run, "train", boom)
    monkeypatch.setattr(lowdim.evaluate, "evaluate_policy", boom)
    monkeypatch.setattr(lowdim.robustness, "calibrate", boom)
    monkeypatch.setattr(lowdim.robustness, "failures", boom)
    # reproduce: a refusal comes before the store is claimed (nothing written, nothing run)
    monkeypatch.setattr(lowdim.experiment.store, "claim_and_lock", boom)


@pytest.fixture(scope="session")
def shipped_cheetah():
    """The shipped HalfCheetah identity policy of seed 0 (a gait: it runs ~110 m in 400 steps)."""
    from lowdim.experiment.stages import shipped_policy
    from lowdim.policy import load_policy

    return load_policy(shipped_policy("HalfCheetah", 0), env="HalfCheetah")


@pytest.fixture(scope="session")
def shipped_walker():
    """The shipped Walker2d identity policy of seed 0 (walks without falling)."""
    from lowdim.experiment.stages import shipped_policy
    from lowdim.policy import load_policy

    return load_policy(shipped_policy("Walker2d", 0), env="Walker2d")


# --- shared end-to-end runs: made once per test run, even across pytest-xdist workers -----------


@contextlib.contextmanager
def _exclusive(lock: Path):
    with lock.open("a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _shared_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder every xdist worker of this run sees (the workers' base temp's parent)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def tiny_reproduce(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """``(config, store, summary)``: one uninterrupted ``lowdim reproduce`` of
    ``test_reproduce.TINY`` (HalfCheetah, identity + lower-mesh, 2 seeds, 2 + 2 epochs), the
    reference that the kill/resume tests and the Ray back end are compared with. Tests read it;
    a test that must change a store copies the config and runs its own."""
    from test_reproduce import TINY, _run

    root = _shared_root(tmp_path_factory) / "tiny-reproduce"
    with _exclusive(_shared_root(tmp_path_factory) / "tiny-reproduce.lock"):
        config, out, done = root / "tiny.toml", root / "one-pass", root / "summary.json"
        if not done.is_file():
            root.mkdir(exist_ok=True)
            config.write_text(TINY)
            summary = _run(config, out)
            done.write_text(json.dumps(summary))
    return config, out, json.loads(done.read_text())

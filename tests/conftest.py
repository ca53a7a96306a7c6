"""Shared fixtures and the ``--fp-jitter`` option.

``pytest --fp-jitter`` starts every simulation about 1e-12 (relative) away from its asked-for
state (see ``tests/fp_jitter/sitecustomize.py``): a test that fails under it pins an outcome
that floating-point rounding decides, and would fail on another CPU. ``.ci/run`` runs the
simulation-level tests (marker ``simulation``: every module but :data:`PURE_MODULES`)
again under it. A test whose point is that two
paths through the simulator agree bit for bit from one state in one process (a resumed run
against an uninterrupted one is fine: both are perturbed alike) but whose two sides start the
simulator differently opts out with ``@pytest.mark.fp_exact``.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
JITTER_SITE = TESTS / "fp_jitter"


PURE_MODULES = frozenset(
    {
        "test_analysis_markov",  # Markov chains of given matrices, no simulator
        "test_ars_fakes",
        "test_cli_dim",
        "test_cli_help",
        "test_dims_blockcount",
        "test_dims_boxmesh",
        "test_dims_meshdim",
        "test_dims_properties",
        "test_dims_validation",
        "test_dims_variation",
        "test_policy",
        "test_profile",
    }
)
"""Test modules that run no simulation; every other test is marked ``simulation`` (so a new
module is jittered by .ci/run unless it is listed here)."""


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


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "simulation: runs simulations (run again under --fp-jitter by .ci/run)"
    )
    config.addinivalue_line(
        "markers",
        "fp_exact: compares two ways of starting the simulator bit for bit; not perturbed "
        "under --fp-jitter",
    )
    if config.getoption("--fp-jitter"):
        jitter = _jitter_module()
        os.environ[jitter.ENV_VAR] = "1"
        path = os.environ.get("PYTHONPATH")
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(JITTER_SITE), path]))
        config._fp_jitter = jitter  # type: ignore[attr-defined]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if Path(str(item.fspath)).stem not in PURE_MODULES:
            item.add_marker(pytest.mark.simulation)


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

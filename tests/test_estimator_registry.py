"""One entry per dimension estimator (lowdim.dims.registry): a plugin module that registers one
through ``lowdim --import`` sees it in ``lowdim dim --json``, as a ``--post``, in a reproduce
store's results.csv and in its report (Table 6 and the per-policy analysis), with no other
file changed."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from lowdim.dims.registry import (
    BUILTINS,
    Estimator,
    estimator_names,
    get_estimator,
    measure,
    register_estimator,
)
from test_registries import TOY_CONFIG, _lowdim, reproduce_through_import

PLUGIN = "lowdim_toy_estimator"
PLUGIN_SOURCE = '''
"""A user's estimator: 1 + the mean distance of a state from the trajectory's mean."""
import numpy as np

from lowdim.dims.registry import Estimator, register_estimator


def spread(states, options):
    return 1.0 + float(np.linalg.norm(states - states.mean(axis=0), axis=1).mean())


register_estimator(
    Estimator("toy-spread", spread, label="Toy spread", target="box", post="toy-spread")
)
'''


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("estimator-plugin")
    (folder / f"{PLUGIN}.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    return folder


def test_the_builtins_are_the_evaluations_metrics_in_order():
    assert estimator_names()[:6] == (
        "lower",
        "upper",
        "madogram",
        "variogram",
        "correlation",
        "mle",
    )
    assert [e.post for e in BUILTINS] == [
        "lower-mesh", "upper-mesh", "madogram", "variogram", "correlation", "mle",
    ]  # fmt: skip
    states = np.random.default_rng(0).standard_normal((400, 3))
    values, shared = measure(states)
    assert len(shared) == 4  # mesh once for lower and upper, set dimensions once for two
    from lowdim.dims import madogram, mesh_dimension, set_dimensions

    mesh, found = mesh_dimension(states), set_dimensions(states)
    assert values["lower"] == mesh.lower and values["upper"] == mesh.upper
    assert values["correlation"] == found.correlation and values["mle"] == found.mle
    assert values["madogram"] == madogram(states)


@pytest.mark.parametrize(
    ("entry", "error", "message"),
    [
        (Estimator("Bad Name", lambda s, o: 1.0), ValueError, "lower-case"),
        (Estimator("x" * 41, lambda s, o: 1.0), ValueError, "1-40"),
        (Estimator("ok", lambda s, o: 1.0, target="fractal"), ValueError, "target must be"),
        (Estimator("ok", lambda s, o: 1.0, group="other"), ValueError, "group must be"),
        (Estimator("lower", lambda s, o: 1.0), ValueError, "built-in estimator"),
        (Estimator("ok", 3.0), TypeError, "compute must be callable"),  # type: ignore[arg-type]
        ("lower", TypeError, "expected a lowdim.dims.registry.Estimator"),
    ],
)
def test_bad_entries_are_refused(entry, error, message):
    before = estimator_names()
    with pytest.raises(error, match=message):
        register_estimator(entry)  # type: ignore[arg-type]
    assert estimator_names() == before
    with pytest.raises(ValueError, match="unknown estimator 'nope'; choose one of: lower"):
        get_estimator("nope")


def test_a_plugin_estimator_is_in_lowdim_dim(tmp_path, plugin_dir):
    states = np.random.default_rng(1).standard_normal((300, 4))
    np.save(tmp_path / "states.npy", states)
    done = _lowdim(
        ["--import", PLUGIN, "dim", str(tmp_path / "states.npy"), "--json"], plugin_dir, tmp_path
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    expected = 1.0 + float(np.linalg.norm(states - states.mean(axis=0), axis=1).mean())
    assert out["toy-spread"] == pytest.approx(expected, rel=1e-12)
    assert "lower" in out and "mle" in out
    plain = _lowdim(["dim", str(tmp_path / "states.npy"), "--json"], plugin_dir, tmp_path)
    assert "toy-spread" not in json.loads(plain.stdout)


@pytest.mark.slow
def test_a_plugin_estimator_trains_reproduces_and_reports(tmp_path, plugin_dir):
    config = TOY_CONFIG.replace(
        'posts = ["identity", "toy-path"]', 'posts = ["identity", "toy-spread"]'
    )
    out, results = reproduce_through_import(tmp_path, plugin_dir, PLUGIN, config, "toy-spread")
    undisturbed = results[results["disturbance"] == "none"]
    for post in ("identity", "toy-spread"):  # every policy's evaluation measures it
        assert (undisturbed[(undisturbed["post"] == post)]["metric"] == "toy-spread").sum() == 2
    assert (undisturbed[undisturbed["metric"] == "toy-spread"]["value"] > 1).all()
    report = _lowdim(
        ["--import", PLUGIN, "report", str(out), "--no-render", "--json"], plugin_dir, tmp_path
    )
    assert report.returncode == 0, report.stderr
    index = (out / "report" / "index.md").read_text()
    table6 = next(part for part in index.split("\n### ") if part.startswith("Table 6"))
    assert "Toy spread" in table6 and "| toy-spread |" in table6
    per_policy = (out / "report" / "per_policy.csv").read_text()
    assert "toy-spread" in per_policy

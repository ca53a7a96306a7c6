"""One registry of disturbances (issue 21 item 1): a disturbance is one register_disturbance()
call, and then calibration, config validation, reproduce (its child processes too), the store's
row check and the report's Table 4 know it, through ``lowdim --import MODULE`` and nothing
else."""

from __future__ import annotations

import json
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import lowdim.robustness as rb
from lowdim.commands.demo import embedded_policy_path
from lowdim.disturbance_registry import (
    DISTURBANCE_REGISTRY,
    PAPER_DISTURBANCES,
    Disturbance,
    get_disturbance,
    register_disturbance,
)
from lowdim.envs import Push
from lowdim.experiment.config import ConfigError, parse_config
from lowdim.plugins import import_modules
from lowdim.policy import load_policy
from test_registries import TOY_CONFIG as POST_TOY_CONFIG
from test_registries import _lowdim, reproduce_through_import

PLUGIN = "lowdim_toy_disturbance_plugin"
PLUGIN_SOURCE = '''
"""A user's disturbance: action noise whose std is twice the level."""
from lowdim.disturbance_registry import Disturbance, register_disturbance

register_disturbance(
    Disturbance(
        name="action2",
        label="half the action noise std",
        apply=lambda level, push_rate, profile: {"action_std": 2.0 * level},
        start_level=0.05,
    )
)
'''

# the toy post test's tiny grid, built-in posts only, under the toy disturbance
TOY_CONFIG = POST_TOY_CONFIG.replace('"toy-path"', '"lower-mesh"').replace(
    'disturbances = ["action"]', 'disturbances = ["action2"]'
)


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("disturbance_plugin")
    (folder / f"{PLUGIN}.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    return folder


def test_builtin_disturbance_facts():
    assert PAPER_DISTURBANCES == ("action", "obs", "push") == tuple(rb.DISTURBANCES)
    action, obs, push = (get_disturbance(n) for n in PAPER_DISTURBANCES)
    assert [d.meaning for d in (action, obs, push)] == [
        "action noise std",
        "observation noise std",
        "push magnitude (N)",
    ]
    assert [d.start_level for d in (action, obs, push)] == [0.1, 0.02, 2.0]
    assert [d.needs_torso for d in (action, obs, push)] == [False, False, True]
    assert push.paper_levels == {"HalfCheetah": 3.0, "Hopper": 1.0, "Walker2d": 1.0}
    assert obs.paper_failure_rates["Hopper"] == (0.20, 0.25)
    # the names other modules kept, now derived from the registry, with the same values
    from lowdim.experiment import store
    from lowdim.experiment.config import ROBUSTNESS_DISTURBANCES, RobustnessSettings
    from lowdim.report.tables import DISTURBANCE_LABELS
    from lowdim.report.tables import ROBUSTNESS_DISTURBANCES as TABLE4_ROWS

    assert tuple(store.DISTURBANCES) == ("none", "action", "obs", "push", "table2")
    assert tuple(ROBUSTNESS_DISTURBANCES) == tuple(TABLE4_ROWS) == PAPER_DISTURBANCES
    assert RobustnessSettings().disturbances == PAPER_DISTURBANCES
    assert dict(DISTURBANCE_LABELS)["push"] == "push magnitude"
    assert dict(rb.DEFAULT_LEVELS) == {"action": 0.1, "obs": 0.02, "push": 2.0}
    assert rb.DISTURBANCE_NAMES["obs"] == "observation noise std"
    assert rb.PAPER_LEVELS["Walker2d", "action"] == 0.15 and len(rb.PAPER_LEVELS) == 9
    assert rb.paper_failure_rates("hopper-v4", "push") == (0.17, 0.10)
    with pytest.raises(KeyError, match="unknown disturbance 'wind'"):
        get_disturbance("wind")


def test_register_disturbance_refuses_bad_entries():
    good = Disturbance("toy-ok", "toy std", lambda level, rate, profile: {}, start_level=1.0)
    bad = [
        (replace(good, name="Has Space"), "lower-case"),
        (replace(good, name="none"), "results.csv"),
        (replace(good, name="table2"), "results.csv"),
        (replace(good, name="action"), "already registered"),
        (replace(good, label=""), "label"),
        (replace(good, label="two\nlines"), "label"),
        (replace(good, apply=None), "apply must be a function"),
        (replace(good, start_level=0.0), "start_level"),
        (replace(good, start_level=float("nan")), "start_level"),
        (replace(good, paper_levels={"Hopper": -1.0}), "paper level"),
        (replace(good, paper_failure_rates={"Hopper": (0.1, 0.2)}), "no paper level"),
        (
            replace(good, paper_levels={"Hopper": 1.0}, paper_failure_rates={"Hopper": (2, 0)}),
            "two rates",
        ),
    ]
    for entry, match in bad:
        with pytest.raises(ValueError, match=match):
            register_disturbance(entry)
    with pytest.raises(TypeError):
        register_disturbance("toy-ok")  # type: ignore[arg-type]
    assert "toy-ok" not in DISTURBANCE_REGISTRY and tuple(rb.DISTURBANCES) == PAPER_DISTURBANCES


@pytest.mark.jitter
def test_a_registered_disturbance_is_validated_applied_and_bit_for_bit(plugin_dir, monkeypatch):
    with pytest.raises(ConfigError, match="action2"):
        parse_config(TOY_CONFIG)
    monkeypatch.syspath_prepend(str(plugin_dir))
    try:
        import_modules([PLUGIN])
        assert parse_config(TOY_CONFIG).robustness.disturbances == ("action2",)
        assert "action2" in rb.DISTURBANCES and rb.DISTURBANCE_NAMES["action2"].startswith("half")
        from lowdim.experiment import store

        assert "action2" in store.DISTURBANCES and store.DISTURBANCES[-1] == "table2"
        assert rb.disturbance_kwargs("action2", 0.05) == rb.disturbance_kwargs("action", 0.1)
        assert rb.disturbance_kwargs("push", 3, push_rate=0.5) == {"push": Push(3.0, 0.5)}
        policy = load_policy(embedded_policy_path())
        common = dict(profile="authors", episodes=3, steps=300, seed=4)
        for level in (0.05, 0.4):
            blown2: list[np.ndarray] = []
            blown: list[np.ndarray] = []
            toy = rb.failures([policy, policy], "HalfCheetah", "action2", level, **common)
            toy_u = rb.failures(
                [policy], "HalfCheetah", "action2", level, unstable_out=blown2, **common
            )
            ref = rb.failures([policy, policy], "HalfCheetah", "action", 2 * level, **common)
            ref_u = rb.failures(
                [policy], "HalfCheetah", "action", 2 * level, unstable_out=blown, **common
            )
            np.testing.assert_array_equal(toy, ref)
            np.testing.assert_array_equal(toy_u, ref_u)
            np.testing.assert_array_equal(blown2[0], blown[0])
        cal = rb.calibrate(policy, "HalfCheetah", "action2", max_probes=2, **common)
        assert cal.probes[0][0] == 2 * 0.05 and cal.push_rate is None  # 2 x start_level
    finally:
        DISTURBANCE_REGISTRY.pop("action2", None)
        sys.modules.pop(PLUGIN, None)
    assert "action2" not in rb.DISTURBANCES


@pytest.mark.slow
def test_a_registered_disturbance_reproduces_and_reports(tmp_path, plugin_dir):
    out, results = reproduce_through_import(tmp_path, plugin_dir, PLUGIN, TOY_CONFIG, "action2")
    robust = results[results["disturbance"] == "action2"]
    assert set(robust["post"]) == {"identity", "lower-mesh"} and set(robust["metric"]) == {"failed"}
    manifest = json.loads((out / "manifest.json").read_text())
    assert "action2" in manifest["robustness"]["HalfCheetah"]

    report = _lowdim(
        ["--import", PLUGIN, "report", str(out), "--no-render", "--json"], plugin_dir, tmp_path
    )
    assert report.returncode == 0, report.stderr
    index = Path(json.loads(report.stdout)["index"]).read_text()
    sections = {part.split("\n", 1)[0]: part for part in index.split("\n### ")}
    table4 = next(text for head, text in sections.items() if head.startswith("Table 4"))
    assert "| HalfCheetah | half the action noise std |" in table4
    assert "| lower-mesh |" in table4 or "| lower-mesh " in table4

"""The demo: shipped identity policies that work, and `lowdim demo` = the demo preset."""

import inspect

import numpy as np
import pytest

from lowdim.commands.demo import DEMO_ENV, DEMO_SEEDS, demo, embedded_policy_path
from lowdim.evaluate import mean_return
from lowdim.experiment.config import load_preset
from lowdim.policy import load_policy


@pytest.mark.jitter
@pytest.mark.parametrize("seed", DEMO_SEEDS)
def test_shipped_identity_policies_are_working_halfcheetah_policies(seed):
    policy = load_policy(embedded_policy_path(seed), env=DEMO_ENV)
    assert policy.W.shape == (6, 17)
    assert np.all(policy.std > 0)
    # Plain ARS reaches 3500-5600 on these seeds; a broken file or normaliser stays near 0.
    assert mean_return(policy, DEMO_ENV, episodes=2, steps=1000, seed=0) > 2500


@pytest.mark.parametrize("seed", DEMO_SEEDS)
def test_shipped_identity_policies_carry_their_training_record(seed, tmp_path):
    """Each ships the metrics.csv of the 100-epoch run that made it: the demo's learning
    curves show identity's epochs before lower-mesh continues."""
    import shutil

    from lowdim.experiment.stages import shipped_metrics
    from lowdim.run import RunFolder

    metrics = shipped_metrics(embedded_policy_path(seed))
    assert metrics is not None
    shutil.copy(metrics, tmp_path / "metrics.csv")
    rows = RunFolder(tmp_path).read_metrics()  # the run module's own table, checked
    assert [row["epoch"] for row in rows] == list(range(1, 101))
    assert rows[-1]["timesteps"] == 100 * 2 * 50 * 1000  # 100 epochs of 2 N rollouts
    assert rows[-1]["return_mean"] > rows[0]["return_mean"]


def test_the_demo_preset_uses_every_shipped_policy():
    config = load_preset("demo")
    assert tuple(config.envs) == (DEMO_ENV,)
    assert tuple(config.seeds) == DEMO_SEEDS
    assert all(embedded_policy_path(seed).is_file() for seed in config.seeds)


def test_demo_passes_every_reproduce_option_a_value():
    from lowdim.commands.reproduce import reproduce

    # demo fills reproduce's options from their defaults: a new required one would break it.
    required = [
        name
        for name, p in inspect.signature(reproduce).parameters.items()
        if getattr(p.default, "default", p.default) is ...
    ]
    assert required == []
    assert "out" in inspect.signature(demo).parameters


def test_the_demo_ends_with_the_report_and_the_main_effect_from_the_store(tmp_path):
    """The closing lines come from the store's Table 1 comparison (here the committed study's
    HalfCheetah store): the seed means, the paired t interval and p, the seeds."""
    import shutil
    from pathlib import Path

    from lowdim.commands.demo import closing_lines
    from lowdim.report.reader import load_store
    from lowdim.report.tables import table1

    study = Path(__file__).resolve().parents[1] / "docs" / "results" / "HalfCheetah"
    for name in ("results.csv", "manifest.json"):
        shutil.copy(study / name, tmp_path / name)
    (tmp_path / "report").mkdir()
    (tmp_path / "report" / "index.md").write_text("# report\n")
    frame = table1(load_store(tmp_path)).frame
    row = frame[(frame.post == "lower-mesh") & (frame.metric == "lower")].iloc[0]
    lines = closing_lines(tmp_path)
    assert lines[0] == f"report: {tmp_path / 'report' / 'index.md'}"
    effect = lines[1]
    assert effect.startswith("lower-mesh lowered the HalfCheetah policies' lower mesh dimension")
    assert f"95% CI [{row.diff_ci_low:.2f}, {row.diff_ci_high:.2f}]" in effect
    assert f"paired p = {row.p_value:.3f}" in effect and "on 10 seeds" in effect
    assert "docs/findings.md" in lines[-1]

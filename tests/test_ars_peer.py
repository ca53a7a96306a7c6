"""``lowdim bench ars`` (lowdim.ars_peer): lowdim's ARS beside sb3-contrib's at equal budgets."""

from __future__ import annotations

import importlib.util
import json

import pytest
from typer.testing import CliRunner

from lowdim.ars_peer import INSTALL_HINT, lowdim_ars, lowdim_mlp_ars
from lowdim.cli import app

runner = CliRunner()
HAVE_SB3_CONTRIB = importlib.util.find_spec("sb3_contrib") is not None


@pytest.mark.jitter
def test_the_lowdim_side_counts_its_env_steps_and_scores_its_policy():
    out = lowdim_ars(
        "HalfCheetah", directions=2, top=1, step_size=0.02, noise=0.03, epochs=2, seed=0,
        threads=1, eval_episodes=2,
    )  # fmt: skip
    assert out["env_steps"] == 2 * 2 * 2 * 1000  # epochs x 2N rollouts x 1,000 steps
    assert out["env_steps_per_s"] > 0 and out["train_wall_s"] > 0
    assert isinstance(out["return"], float)


@pytest.mark.jitter
def test_the_lowdim_mlp_side_refines_a_fresh_network_and_counts_the_unperturbed_rollouts():
    out = lowdim_mlp_ars(
        "HalfCheetah", directions=2, top=1, step_size=0.02, noise=0.03, epochs=2, seed=0,
        hidden=(8,), threads=1, eval_episodes=2,
    )  # fmt: skip
    assert out["env_steps"] == 2 * (2 * 2 + 1) * 1000  # refine rolls out the network itself too
    assert out["env_steps_per_s"] > 0 and isinstance(out["return"], float)


@pytest.mark.skipif(HAVE_SB3_CONTRIB, reason="sb3-contrib is installed: nothing to refuse")
def test_without_sb3_contrib_the_command_says_how_to_install_it_before_any_work():
    r = runner.invoke(app, ["bench", "ars", "--epochs", "1"])
    assert r.exit_code == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and INSTALL_HINT in lines[0]


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--epochs", "0"], "epochs"),
        (["--top", "9", "--directions", "4"], "top"),
        (["--env", "gym:Pendulum-v1"], "v5"),
        (["--policy", "deep"], "--policy"),
        (["--policy", "mlp", "--hidden", "0"], "--hidden"),
    ],
)
def test_bad_settings_are_refused_in_one_line(args, fragment):
    r = runner.invoke(app, ["bench", "ars", *args])
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], r.stderr


@pytest.mark.slow
@pytest.mark.jitter
@pytest.mark.skipif(not HAVE_SB3_CONTRIB, reason="needs sb3-contrib (pip install sb3-contrib)")
def test_both_sides_run_for_the_same_env_steps():
    r = runner.invoke(app, ["bench", "ars", "--epochs", "1", "--directions", "2", "--top", "1",
                            "--eval-episodes", "1", "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["lowdim_env_steps"] == out["sb3_contrib_env_steps"] == 4000
    assert out["speed_ratio"] > 0

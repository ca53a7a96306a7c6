"""Every count and size is bounded before any work, from the CLI and from a TOML config alike.

Issue 17, item 3: unbounded counts gave ``_ArrayMemoryError`` tracebacks (``mesh-analysis
--pushes 10^9``, ``--mc-episodes 10^10``), config keys that failed only at their stage after
the training (``robustness.episodes = 10^7``, ``profile.mesh_d0 = 5e-324``), seeds that trained
and were then called damage by the report (``seeds = [3000000000]``), and a training memory
estimate that left out MuJoCo's own data. Each case here is one line ``lowdim: error: ...`` with
exit 2, before any simulation (the simulation entry points fail the test if called) and, for a
config, before anything is written into the store.
"""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

import lowdim._io
import lowdim.envs
import lowdim.evaluate
import lowdim.experiment.scheduler
import lowdim.robustness
import lowdim.run
from lowdim import limits
from lowdim.cli import app
from lowdim.commands.demo import embedded_policy_path
from lowdim.experiment.config import ConfigError, parse_config
from lowdim.report import reader
from test_reproduce import TINY as REPRODUCE_TINY

CHEETAH = embedded_policy_path()
BIG = str(10**10)

# test_reproduce's tiny grid with the mesh-analysis stage on (every stage is checked up front)
TINY = REPRODUCE_TINY + "[mesh_analysis]\nenabled = true\n"


def run(*args: object):
    return CliRunner().invoke(app, [str(a) for a in args])


def assert_one_line_error(result, *fragments: str) -> None:
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("lowdim: error: "), lines[0]
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def small_memory(monkeypatch, nbytes: float) -> None:
    monkeypatch.setattr(lowdim._io, "memory_bytes_available", lambda: int(nbytes))


# ------------------------------------------------------------------------------ command line


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["--pushes", "1000000000"], "--pushes"),
        (["--mc-episodes", BIG], "--mc-episodes"),
        (["--mc-max-steps", BIG], "--mc-max-steps"),
        (["--max-cells", BIG], "--max-cells"),
        (["--push-steps", BIG], "--push-steps"),
        (["--seed", str(2**40)], "--seed"),
        (["--threads", "1000000"], "--threads"),
        (["--samples-per-cell", str(10**30)], "--samples-per-cell"),
    ],
)
def test_mesh_analysis_counts_are_bounded(no_simulation, args, fragment):
    assert_one_line_error(run("mesh-analysis", CHEETAH, *args), fragment, "at most")


def test_a_box_size_below_the_smallest_is_refused_before_simulating(no_simulation):
    # 1e-300 was meshed: every box key overflowed and the policy was recorded as refused
    result = run("mesh-analysis", CHEETAH, "--box-size", "1e-300")
    assert_one_line_error(result, "--box-size", ">= 1e-06")


def test_mesh_analysis_that_cannot_fit_in_memory_is_refused(no_simulation, monkeypatch):
    small_memory(monkeypatch, 64 * 2**20)
    result = run("mesh-analysis", CHEETAH, "--max-cells", "1000000", "--samples-per-cell", "64")
    assert_one_line_error(result, "GiB", "--max-cells")


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["--directions", "1000000", "--rollout-steps", "1"], "--directions"),
        (["--rollout-steps", str(10**9)], "--rollout-steps"),
        (["--seed", "3000000000"], "--seed"),
        (["--epochs", str(10**12)], "--epochs"),
        (["--checkpoint-every", str(10**12)], "--checkpoint-every"),
        (["--threads", "1000000"], "--threads"),
    ],
)
def test_train_counts_are_bounded(no_simulation, tmp_path, args, fragment):
    out = tmp_path / "run"
    result = run("train", "--env", "Hopper", "--out", out, *args)
    assert_one_line_error(result, fragment)
    assert not out.exists()


def test_train_memory_estimate_counts_the_simulations(no_simulation, monkeypatch, tmp_path):
    """50,000 directions of 1 step: the recorded states are 80 MB, the simulations and the
    perturbed weights several times that; under a 256 MiB limit it is refused up front."""
    states_only = 3 * 8 * 100_000 * 2 * 11
    small_memory(monkeypatch, 256 * 2**20)
    assert states_only < 256 * 2**20  # the old estimate would have let it start
    out = tmp_path / "run"
    result = run(
        "train", "--env", "Hopper", "--out", out, "--directions", "50000", "--top", "20",
        "--rollout-steps", "1",
    )  # fmt: skip
    assert_one_line_error(result, "GiB", "--directions")
    assert not out.exists()
    ars = lowdim.ars.ARSConfig(directions=50_000, rollout_steps=1)
    assert lowdim.run.epoch_bytes("Hopper", ars, threads=1) > 3 * states_only


def test_the_simulations_are_counted_per_world_and_per_thread():
    from lowdim.envs.memory import simulation_bytes

    one = simulation_bytes("HalfCheetah", 1000, 1)
    assert simulation_bytes("HalfCheetah", 2000, 1) - one > 1000 * 8 * 18  # > qpos+qvel/world
    assert simulation_bytes("HalfCheetah", 1000, 2) - one > 2**20  # an MjData per thread


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["--episodes", str(10**9)], "--episodes"),
        (["--steps", str(10**12)], "--steps"),
        (["--return-steps", str(10**12)], "--return-steps"),
        (["--seed", str(2**40)], "--seed"),
        (["--d0", "5e-324"], "--d0"),
    ],
)
def test_evaluate_counts_are_bounded(no_simulation, args, fragment):
    assert_one_line_error(run("evaluate", CHEETAH, *args), fragment)


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["--episodes", "10000000"], "--episodes"),
        (["--steps", str(10**12)], "--steps"),
        (["--max-probes", str(10**9)], "--max-probes"),
    ],
)
def test_robustness_counts_are_bounded(no_simulation, args, fragment):
    result = run(
        "robustness", "--env", "HalfCheetah", "--profile", "authors", "--baseline", CHEETAH, *args
    )
    assert_one_line_error(result, fragment)


def test_robustness_episodes_that_cannot_fit_are_refused(no_simulation, monkeypatch):
    small_memory(monkeypatch, 64 * 2**20)
    result = run(
        "robustness", "--env", "HalfCheetah", "--profile", "authors", "--baseline", CHEETAH,
        "--episodes", "100000", "--steps", "1000",
    )  # fmt: skip
    assert_one_line_error(result, "GiB", "--episodes")


# ------------------------------------------------------------------------------ TOML configs


def with_keys(**sections: dict[str, str]) -> str:
    """TINY with ``key = value`` lines set in the given sections (``top`` for top-level)."""
    lines = TINY.strip().splitlines()
    for section, keys in sections.items():
        for key, value in keys.items():
            header = 0 if section == "top" else lines.index(f"[{section}]") + 1
            start = header
            while start < len(lines) and not lines[start].startswith("["):
                if lines[start].split("=")[0].strip() == key:
                    del lines[start]
                    break
                start += 1
            lines.insert(header, f"{key} = {value}")
    return "\n".join(lines) + "\n"


CONFIG_CASES = [
    ({"robustness": {"episodes": "10000000"}}, "robustness.episodes"),
    ({"robustness": {"steps": str(10**9)}}, "robustness.steps"),
    ({"robustness": {"max_probes": str(10**9)}}, "robustness.max_probes"),
    ({"profile": {"mesh_d0": "5e-324"}}, "mesh_d0"),
    ({"top": {"seeds": "[3000000000]"}}, "seeds"),
    ({"evaluation": {"seed": str(2**40)}}, "evaluation.seed"),
    ({"evaluation": {"episodes": str(10**9)}}, "evaluation.episodes"),
    ({"ars": {"directions": "1000000"}}, "ars.directions"),
    ({"ars": {"rollout_steps": str(10**9)}}, "ars.rollout_steps"),
    ({"train": {"scratch_epochs": str(10**12)}}, "train.scratch_epochs"),
    ({"mesh_analysis": {"pushes": "1000000000"}}, "mesh_analysis.pushes"),
    ({"mesh_analysis": {"mc_episodes": "10000000000"}}, "mesh_analysis.mc_episodes"),
    ({"mesh_analysis": {"mc_max_steps": "10000000000"}}, "mesh_analysis.mc_max_steps"),
    ({"mesh_analysis": {"max_cells": str(10**12)}}, "mesh_analysis.max_cells"),
    ({"mesh_analysis": {"seed": str(2**40)}}, "mesh_analysis.seed"),
    ({"mesh_analysis": {"box_sizes": "[1.4, 1e-300]"}}, "mesh_analysis.box_sizes"),
]


@pytest.mark.parametrize("keys,fragment", CONFIG_CASES)
def test_config_counts_are_bounded_at_parse_time(keys, fragment):
    with pytest.raises(ConfigError, match=fragment.replace(".", r"\.")):
        parse_config(with_keys(**keys))


# Within each key's bound, but too large for memory together: refused by the check each stage's
# library function runs, before the first run (not at the stage, after the training).
MEMORY_CASES = [
    # the remedy names the config's keys, not the library's arguments or the CLI's options
    ({"robustness": {"episodes": "1000000", "steps": "100000"}}, "robustness.episodes or"),
    ({"evaluation": {"episodes": "1000000", "steps": "100000"}}, "evaluation.episodes or"),
    (
        {"mesh_analysis": {"max_cells": "10000000", "samples_per_cell": "1024"}},
        "mesh_analysis.max_cells",
    ),
    ({"ars": {"directions": "100000", "rollout_steps": "1000000"}}, "(ars.directions)"),
    # each key in bounds, but the rollout seeds derived from them are not
    ({"evaluation": {"seed": str(2**31 - 1)}}, "evaluation.seed + the largest seed"),
    ({"robustness": {"seed": str(2**31 - 1)}}, "robustness.seed + the number of seeds"),
]


@pytest.mark.parametrize("keys,fragment", CONFIG_CASES + MEMORY_CASES)
def test_reproduce_refuses_the_config_before_anything_is_trained(
    no_simulation, tmp_path, keys, fragment
):
    config = tmp_path / "config.toml"
    config.write_text(with_keys(**keys))
    out = tmp_path / "store"
    result = run("reproduce", "--config", config, "--out", out, "--no-progress")
    assert_one_line_error(result, fragment)
    assert not out.exists() or not any(out.iterdir())


def test_tiny_config_itself_is_accepted(no_simulation, tmp_path):
    """The cases above are refused for their key, not for TINY: it passes every check."""
    config = parse_config(TINY)
    lowdim.experiment.scheduler.check_ready(config)


def test_training_and_the_report_keep_the_same_seed_bound():
    assert reader.MAX_INDEX == limits.MAX_SEED == 2**31 - 1
    parse_config(with_keys(top={"seeds": f"[{limits.MAX_SEED}]"}))
    with pytest.raises(ValueError, match="seed"):
        lowdim.run.TrainConfig(env="Hopper", post="identity", seed=limits.MAX_SEED + 1).validate()


def test_a_count_typed_with_hundreds_of_digits_is_shown_short(no_simulation):
    result = run("mesh-analysis", CHEETAH, "--pushes", str(10**400))
    assert_one_line_error(result, "--pushes", "1.00e400")


def test_paths_of_the_bounds_are_importable_without_mujoco():
    import subprocess
    import sys

    code = (
        "import sys; from lowdim.experiment.config import parse_config; "
        "parse_config('seeds = [1]'); print('mujoco' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"

"""``lowdim refine``: random search over a network's parameters (lowdim.refine): it raises the
return of a tiny MLP, resumes bit for bit after SIGTERM, refines only the last layer when told,
takes an SB3 .zip, writes an MLP .npz that ``lowdim evaluate`` reads, and refuses bad input."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim.ars import ARSConfig
from lowdim.cli import app
from lowdim.deep import MLPBatch, MLPPolicy, load_mlp_npz
from lowdim.refine import METRIC_FIELDS, RefineConfig, RefineFolder, flatten, refine, unflatten

LOWDIM = str(Path(sys.executable).with_name("lowdim"))
SB3 = Path(__file__).parent / "data" / "sb3"
TIMING = ("wall_s", "steps_per_s")


def run_cli(*args: object):
    return CliRunner().invoke(app, [*map(str, args)])


def tiny_mlp(path: Path, scale: float = 0.01, hidden: int = 8) -> Path:
    """A 17-8-6 tanh network for HalfCheetah whose actions are near zero (return ~0)."""
    rng = np.random.default_rng(0)
    W0, W1 = scale * rng.standard_normal((hidden, 17)), scale * rng.standard_normal((6, hidden))
    MLPPolicy((W0, W1), (np.zeros(hidden), np.zeros(6)), ("tanh",), env="HalfCheetah").save(path)
    return path


def read_rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def reproducible(rows):
    return [{k: v for k, v in row.items() if k not in TIMING} for row in rows]


def parameter_bytes(path: Path | MLPPolicy) -> list[bytes]:
    policy = load_mlp_npz(path) if isinstance(path, Path) else path
    return [a.tobytes() for pair in zip(policy.weights, policy.biases, strict=True) for a in pair]


def fixed_returns(policy: MLPPolicy, episodes: int = 8, steps: int = 100) -> np.ndarray:
    """The returns of ``policy`` from the same initial states (seed 123) every time."""
    from lowdim.envs.make import make_env
    from lowdim.envs.rollout import rollout_network

    env = make_env("HalfCheetah", episodes, 1)
    batch = MLPBatch.of(policy, episodes)
    return rollout_network(env, batch.forward_into, steps=steps, rng=np.random.default_rng(123))


QUICK = ["--directions", 2, "--top", 1, "--rollout-steps", 30, "--threads", 1, "--no-progress"]


@pytest.mark.jitter
def test_refine_raises_the_return_of_a_near_zero_network(tmp_path):
    """Identity ARS on a network whose actions are ~0 (return ~0 over 100 steps): 15 epochs of
    N 16, b 8 reach 86 to 255 over seeds 0-5 (measured); the test asks for 20 more than the
    start on the same 8 rollouts, and for every policy_return of the run to be logged."""
    start = load_mlp_npz(tiny_mlp(tmp_path / "tiny.npz"))
    ars = ARSConfig(directions=16, top=8, rollout_steps=100, step_size=0.1, noise=0.1)
    config = RefineConfig(str(tmp_path / "tiny.npz"), "HalfCheetah", epochs=15, seed=0, ars=ars)
    state = refine(config, tmp_path / "run", threads=1)
    before = fixed_returns(start.with_env("HalfCheetah")).returns.mean()
    after = fixed_returns(state.policy).returns.mean()
    assert abs(before) < 5, before
    assert after > before + 20, (before, after)
    rows = read_rows(tmp_path / "run")
    assert list(rows[0]) == METRIC_FIELDS and len(rows) == 15
    assert int(rows[-1]["timesteps"]) == 15 * 33 * 100  # 2N + 1 worlds, HalfCheetah never ends
    assert all(np.isfinite(float(r["policy_return"])) for r in rows)
    assert float(rows[-1]["policy_dim"]) == 1.0  # identity
    saved = load_mlp_npz(tmp_path / "run" / "policy.npz")
    assert parameter_bytes(tmp_path / "run" / "policy.npz") == parameter_bytes(state.policy)
    assert saved.env == "HalfCheetah" and saved.activations == ("tanh",)


@pytest.mark.jitter
def test_last_layer_changes_only_the_last_layer(tmp_path):
    tiny = tiny_mlp(tmp_path / "tiny.npz", hidden=4)
    start = load_mlp_npz(tiny)
    ars = ARSConfig(directions=3, top=2, rollout_steps=40)
    for params, changed in (("last-layer", [False, True]), ("all", [True, True])):
        config = RefineConfig(str(tiny), "HalfCheetah", epochs=2, params=params, ars=ars)
        end = refine(config, None, threads=1).policy
        for i, moved in enumerate(changed):
            same = np.array_equal(end.weights[i], start.weights[i]) and np.array_equal(
                end.biases[i], start.biases[i]
            )
            assert same is not moved, (params, i)


def test_parameters_flatten_and_unflatten_in_layer_order(tmp_path):
    policy = load_mlp_npz(tiny_mlp(tmp_path / "tiny.npz", hidden=3))
    theta = flatten(policy, (0, 1))
    assert theta.size == 3 * 17 + 3 + 6 * 3 + 6
    assert np.array_equal(theta[: 3 * 17], policy.weights[0].ravel())
    back = unflatten(policy, (1,), np.arange(6 * 3 + 6, dtype=float))
    assert np.array_equal(back.weights[1].ravel(), np.arange(18.0))
    assert np.array_equal(back.biases[1], np.arange(18.0, 24.0))
    assert np.array_equal(back.weights[0], policy.weights[0])


@pytest.mark.jitter
def test_resume_in_process_equals_an_uninterrupted_refinement(tmp_path):
    tiny = tiny_mlp(tmp_path / "tiny.npz")
    args = ["refine", tiny, "--env", "HalfCheetah", "--seed", 4, "--post", "lower-mesh",
            "--rollout-steps", 80, "--transient", 20, *QUICK[:4], "--threads", 1,
            "--no-progress"]  # fmt: skip
    r = run_cli(*args, "--epochs", 3, "--out", tmp_path / "split", "--checkpoint-every", 2)
    assert r.exit_code == 0, r.output
    r = run_cli("refine", "--resume", "--epochs", 5, "--out", tmp_path / "split", "--no-progress")
    assert r.exit_code == 0, r.output
    r = run_cli(*args, "--epochs", 5, "--out", tmp_path / "whole", "--json")
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["epochs"] == 5 and summary["post"] == "lower-mesh"
    assert 1.0 <= summary["policy_dim"] <= 17 / 2
    split, whole = tmp_path / "split", tmp_path / "whole"
    assert parameter_bytes(split / "policy.npz") == parameter_bytes(whole / "policy.npz")
    assert reproducible(read_rows(split)) == reproducible(read_rows(whole))
    assert RefineFolder(split).load_checkpoint().epoch == 5


@pytest.mark.jitter
@pytest.mark.slow
def test_sigterm_then_resume_gives_the_identical_network(tmp_path):
    tiny = tiny_mlp(tmp_path / "tiny.npz")
    epochs = 150
    reference, interrupted = tmp_path / "reference", tmp_path / "interrupted"

    def args(out):
        return ["refine", tiny, "--env", "HalfCheetah", "--epochs", epochs, "--seed", 3,
                "--checkpoint-every", 1000, "--out", out, *QUICK]  # fmt: skip

    proc = subprocess.Popen(
        [LOWDIM, *map(str, args(interrupted))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        while not (interrupted / "metrics.csv").exists() or len(read_rows(interrupted)) < 2:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.01)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "--resume" in err
    stopped = RefineFolder(interrupted).load_checkpoint().epoch
    assert 2 <= stopped < epochs  # the signal's checkpoint, not a periodic one
    assert len(read_rows(interrupted)) == stopped

    resumed = run_cli("refine", "--resume", "--out", interrupted, "--no-progress")
    assert resumed.exit_code == 0, resumed.output
    full = run_cli(*args(reference))
    assert full.exit_code == 0, full.output
    assert parameter_bytes(reference / "policy.npz") == parameter_bytes(interrupted / "policy.npz")
    assert reproducible(read_rows(reference)) == reproducible(read_rows(interrupted))


@pytest.mark.jitter
def test_an_sb3_zip_is_refined_and_lowdim_evaluate_reads_the_result(tmp_path):
    out = tmp_path / "hopper"
    r = run_cli("refine", SB3 / "ppo_hopper.zip", "--env", "Hopper", "--epochs", 1, "--out", out,
                "--params", "last-layer", *QUICK, "--json")  # fmt: skip
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["env"] == "Hopper" and summary["params"] == "last-layer"
    refined = load_mlp_npz(out / "policy.npz")
    assert refined.sizes == (11, 32, 32, 3) and refined.float32_input
    config = json.loads((out / "config.json").read_text())
    assert config["params"] == "last-layer" and "bias" not in config["ars"]
    for target in (out, out / "policy.npz"):
        r = run_cli("evaluate", target, "--episodes", 1, "--steps", 300, "--json")
        assert r.exit_code == 0, r.output
        assert json.loads(r.stdout.strip().splitlines()[-1])["episodes"] == 1


def _refused(*args: object) -> str:
    r = run_cli(*args)
    assert r.exit_code == 2, r.output
    lines = [line for line in r.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("lowdim: error:"), r.output
    return lines[0]


def test_bad_input_is_refused_with_one_line(tmp_path):
    tiny = tiny_mlp(tmp_path / "tiny.npz")
    out = ["--out", tmp_path / "run", "--no-progress"]
    from lowdim.policy import LinearPolicy

    LinearPolicy.zeros(17, 6, "HalfCheetah").save(tmp_path / "linear.npz")
    assert "linear policy" in _refused("refine", tmp_path / "linear.npz", *out)
    assert "does not exist" in _refused("refine", tmp_path / "missing.npz", *out)
    assert "POLICY is required" in _refused("refine", *out)
    assert "Hopper" in _refused("refine", tiny, "--env", "Hopper", *out)
    assert "last-layer" in _refused("refine", tiny, "--params", "first", *out)
    assert "--top" in _refused("refine", tiny, "--directions", 2, "--top", 3, *out)
    assert "--epochs" in _refused("refine", tiny, "--epochs", -1, *out)
    assert "lower-mesh" in _refused("refine", tiny, "--post", "lower-mesh", "--rollout-steps",
                                    100, *out)  # fmt: skip
    assert "no-such" in _refused("refine", tiny, "--post", "no-such", *out)
    assert "holds no refinement" in _refused("refine", "--resume", *out)
    assert not (tmp_path / "run").exists()  # nothing refused wrote anything


@pytest.mark.jitter
def test_an_existing_refinement_is_neither_overwritten_nor_resumed_differently(tmp_path):
    tiny = tiny_mlp(tmp_path / "tiny.npz")
    out = ["--out", tmp_path / "run"]
    assert run_cli("refine", tiny, "--epochs", 1, *out, *QUICK).exit_code == 0
    assert "already holds" in _refused("refine", tiny, "--epochs", 1, *out, *QUICK)
    assert "seed" in _refused("refine", "--resume", "--seed", 9, *out, "--no-progress")
    assert "POLICY" in _refused("refine", tiny, "--resume", *out, "--no-progress")
    assert "at least" in _refused("refine", "--resume", "--epochs", 0, *out, "--no-progress")
    (tmp_path / "run" / "config.json").write_text("{not json")
    assert "damaged" in _refused("refine", "--resume", *out, "--no-progress")


@pytest.mark.jitter
@pytest.mark.parametrize("name", ["ppo_hopper", "sac_hopper", "td3_hopper"])
def test_the_refined_sb3_zip_loads_in_sb3_and_acts_as_the_npz(tmp_path, name):
    """Where torch and SB3 are installed (their own venv: see tools/make_sb3_fixtures.py)."""
    sb3 = pytest.importorskip("stable_baselines3")
    out = tmp_path / name
    r = run_cli("refine", SB3 / f"{name}.zip", "--env", "Hopper", "--epochs", 1, "--out", out,
                *QUICK, "--json")  # fmt: skip
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout.strip().splitlines()[-1])["sb3_zip"] == str(out / "policy.zip")
    refined, original = load_mlp_npz(out / "policy.npz"), load_mlp_npz_of(SB3 / f"{name}.zip")
    assert parameter_bytes(refined) != parameter_bytes(original)
    algorithm = getattr(sb3, name.split("_")[0].upper())
    model = algorithm.load(out / "policy.zip", device="cpu")
    obs = np.load(SB3 / f"{name}.npz")["obs"]
    actions, _ = model.predict(obs.astype(np.float32), deterministic=True)
    # SB3 holds the refined parameters in float32: the same network, rounded, acts as SB3 does
    f32 = [tuple(a.astype(np.float32) for a in arrays) for arrays in (refined.weights,
           refined.biases)]  # fmt: skip
    rounded = replace(refined, weights=f32[0], biases=f32[1])
    error = float(np.abs(rounded.act(obs) - actions).max())
    assert error <= 1e-6, error
    assert float(np.abs(refined.act(obs) - actions).max()) < 1e-4  # float32 rounding only


def load_mlp_npz_of(path: Path) -> MLPPolicy:
    from lowdim.sb3 import load_sb3

    return load_sb3(path)

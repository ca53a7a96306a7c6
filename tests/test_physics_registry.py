"""The physics back-end registry (lowdim.envs.physics): one entry per back end, which the
config, the CLI's choices and help, training and evaluation read; a new back end is one
``register_physics`` call in a module named with ``lowdim --import``, and no back end's name
is compared as a string anywhere else in lowdim."""

from __future__ import annotations

import ast
import json
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import lowdim
from lowdim import plugins
from lowdim.envs import physics
from lowdim.envs.physics import (
    DEFAULT_PHYSICS,
    Physics,
    get_physics,
    physics_names,
    register_physics,
    unregister_physics,
)

SRC = Path(lowdim.__file__).parent
PLUGIN = "lowdim_toy_physics"
PLUGIN_SOURCE = '''
"""A user's back end: mujoco.batch under another name (float64, CPU threads)."""
from mujoco.batch import Batch

from lowdim.envs.physics import Physics, register_physics


def make_batch(model, nsim, nthread, device, persistent):
    return Batch(model, nsim, nthread, persistent=persistent)


register_physics(
    Physics(name="toy-batch", summary="mujoco.batch again, float64", make_batch=make_batch)
)
'''
TINY = ["--directions", "2", "--top", "1", "--rollout-steps", "40", "--transient", "10"]


@pytest.fixture
def plugin_module(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The plugin on ``sys.path``; what it registers is removed again after the test."""
    (tmp_path / f"{PLUGIN}.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(plugins, "_imported", [])
    yield PLUGIN
    unregister_physics("toy-batch")
    sys.modules.pop(PLUGIN, None)


@pytest.fixture
def counting_physics():
    """A back end registered for one test: mujoco.batch, counting the batches it builds."""
    from mujoco.batch import Batch

    built: list[int] = []

    def make_batch(model, nsim, nthread, device, persistent):
        built.append(nsim)
        return Batch(model, nsim, nthread, persistent=persistent)

    register_physics(Physics(name="counting", summary="counts its batches", make_batch=make_batch))
    yield built
    unregister_physics("counting")


def test_builtin_back_ends_and_their_facts():
    assert physics_names()[:2] == (DEFAULT_PHYSICS, "warp")
    mujoco, warp = get_physics(DEFAULT_PHYSICS), get_physics("warp")
    assert mujoco.devices == ("cpu",) and mujoco.rollout is None and mujoco.gym_ids
    assert warp.devices == ("cpu", "cuda") and warp.float_type == "float32"
    assert warp.rollout is not None and not warp.derived_fields
    assert mujoco.simulates("Ant") and not warp.simulates("Ant")
    assert not warp.simulates("gym:Pendulum-v1") and warp.simulates("Hopper-v4")


def test_unknown_names_and_bad_entries_are_refused_naming_the_registered_ones():
    with pytest.raises(ValueError, match=r"physics must be one of mujoco, warp.*got 'jax'"):
        get_physics("jax")
    with pytest.raises(ValueError, match="--device cuda needs --physics warp"):
        get_physics(DEFAULT_PHYSICS).check_device("cuda")
    with pytest.raises(ValueError, match="device must be one of cpu, cuda, got 'tpu'"):
        get_physics("warp").check_device("tpu")
    with pytest.raises(ValueError, match="not Ant; use --physics mujoco"):
        get_physics("warp").check_task("Ant")
    entry = get_physics(DEFAULT_PHYSICS)
    with pytest.raises(ValueError, match="already registered"):
        register_physics(entry)
    from dataclasses import replace

    for bad, message in [
        (replace(entry, name="Has Space"), "lower-case"),
        (replace(entry, name="x1", devices=()), "devices"),
        (replace(entry, name="x2", disturbances=frozenset({"wind"})), "unknown disturbances"),
        (replace(entry, name="x3", make_batch=None), "functions"),
        (replace(entry, name="x4", summary="two\nlines"), "one line"),
    ]:
        with pytest.raises(ValueError, match=message):
            register_physics(bad)
        assert bad.name not in physics_names()
    with pytest.raises(ValueError, match="default back end"):
        unregister_physics(DEFAULT_PHYSICS)


def test_a_back_end_without_pushes_refuses_them_before_simulating(counting_physics):
    from dataclasses import replace

    from lowdim.envs import Push
    from lowdim.evaluate import evaluate_policy
    from lowdim.policy import LinearPolicy

    physics.PHYSICS_REGISTRY["counting"] = replace(
        get_physics("counting"), disturbances=frozenset({"action", "obs"})
    )
    policy = LinearPolicy.zeros(11, 3)
    with pytest.raises(ValueError, match="cannot apply push"):
        evaluate_policy(policy, "Hopper", episodes=2, steps=5, push=Push(10.0, 0.1),
                        physics="counting")  # fmt: skip
    assert counting_physics == []


@pytest.mark.jitter
def test_envs_are_built_by_the_registered_back_end(counting_physics):
    """A test double is a registered back end: BatchEnv, make_env and training build their
    batches through it, and the results are mujoco.batch's bit for bit."""
    from lowdim.ars import ARSConfig
    from lowdim.envs import BatchEnv, make_env, rollout
    from lowdim.run import TrainConfig, train

    env = make_env("Hopper", 3, 1, physics="counting")
    assert isinstance(env, BatchEnv) and env.physics == "counting" and counting_physics == [3]
    W = np.random.default_rng(0).normal(0, 0.1, (3, env.act_dim, env.obs_dim))
    args = (W, np.zeros((3, env.act_dim)), np.zeros((3, env.obs_dim)), np.ones((3, env.obs_dim)))
    ours = rollout(env, *args, steps=30, rng=np.random.default_rng(1))
    theirs = rollout(BatchEnv("Hopper", 3, 1), *args, steps=30, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(ours.returns, theirs.returns)
    config = TrainConfig(env="Hopper", epochs=1, seed=3, physics="counting",
                         ars=ARSConfig(directions=2, top=1, rollout_steps=20))  # fmt: skip
    assert config.to_dict()["physics"] == "counting"
    trained = train(config, None, threads=1)
    assert counting_physics[1:] == [4]  # 2 * directions
    from dataclasses import replace

    alone = train(replace(config, physics=DEFAULT_PHYSICS), None, threads=1)
    np.testing.assert_array_equal(trained.policy.W, alone.policy.W)
    assert "physics" not in replace(config, physics=DEFAULT_PHYSICS).to_dict()


@pytest.mark.jitter
def test_a_plugin_back_end_trains_and_evaluates_through_import(cli, plugin_module, tmp_path):
    refused = cli("train", "--env", "Hopper", "--physics", "toy-batch", "--out", tmp_path / "r")
    assert refused.exit_code == 2 and "physics must be one of" in refused.output
    assert not (tmp_path / "r").exists()
    runs = {}
    for name in ("toy-batch", DEFAULT_PHYSICS):
        out = tmp_path / name
        done = cli("--import", plugin_module, "train", "--env", "Hopper", "--physics", name,
                   "--epochs", 2, "--seed", 4, *TINY, "--threads", 1, "--out", out,
                   "--no-progress", "--json")  # fmt: skip
        assert done.exit_code == 0, done.output
        assert json.loads(done.output)["physics"] == name
        runs[name] = out
    config = json.loads((runs["toy-batch"] / "config.json").read_text())
    assert config["physics"] == "toy-batch"
    assert "physics" not in json.loads((runs[DEFAULT_PHYSICS] / "config.json").read_text())
    assert (runs["toy-batch"] / "metrics.csv").read_text().count("\n") == 3
    ours, theirs = (np.load(runs[n] / "policy.npz") for n in ("toy-batch", DEFAULT_PHYSICS))
    np.testing.assert_array_equal(ours["W"], theirs["W"])  # mujoco.batch under another name
    shown = {}
    for name in ("toy-batch", DEFAULT_PHYSICS):
        done = cli("--import", plugin_module, "evaluate", runs["toy-batch"] / "policy.npz",
                   "--env", "Hopper", "--episodes", 2, "--steps", 60, "--threads", 1,
                   "--action-std", 0.05, "--physics", name, "--json")  # fmt: skip
        assert done.exit_code == 0, done.output
        shown[name] = json.loads(done.output)
    assert shown["toy-batch"]["return_mean"] == shown[DEFAULT_PHYSICS]["return_mean"]


# ------------------------------------------------------------------- no names outside it
def _name_comparisons(tree: ast.AST, names: set[str]) -> list[int]:
    """Lines where a back end's name is compared as a string (==, !=, in, not in, match)."""

    def literals(node: ast.AST) -> set[str]:
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            return {node.value}
        if isinstance(node, ast.Tuple | ast.List | ast.Set):
            return set().union(*(literals(e) for e in node.elts)) if node.elts else set()
        return set()

    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare):
            operands = [node.left, *node.comparators]
            if any(literals(o) & names for o in operands):
                lines.append(node.lineno)
        elif isinstance(node, ast.MatchValue) and literals(node.value) & names:
            lines.append(node.lineno)
        elif (  # getattr(x, "physics", "mujoco"): a name standing in for the registry's default
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id == "getattr"
            and len(node.args) == 3
            and literals(node.args[2]) & names
        ):
            lines.append(node.lineno)
    return lines


def test_no_back_end_name_is_compared_as_a_string_outside_the_registry():
    names = set(physics_names()) | {DEFAULT_PHYSICS, "warp"}
    registry = Path(physics.__file__).resolve()
    found = []
    for path in sorted(SRC.rglob("*.py")):
        if path.resolve() == registry:
            continue
        for line in _name_comparisons(ast.parse(path.read_text()), names):
            found.append(f"{path.relative_to(SRC)}:{line}")
    assert found == [], f"back-end names compared outside lowdim.envs.physics: {found}"


def test_the_name_check_sees_each_kind_of_comparison():
    code = """
if physics == "warp": pass
if "mujoco" != x: pass
if physics in ("mujoco", "warp"): pass
if physics not in {"warp"}: pass
y = getattr(env, "physics", "mujoco")
match physics:
    case "warp": pass
if physics == DEFAULT_PHYSICS: pass
z = {"mujoco": 1}
"""
    assert _name_comparisons(ast.parse(code), {"mujoco", "warp"}) == [2, 3, 4, 5, 6, 8]


def test_a_device_that_is_not_here_is_refused_before_a_store_is_begun(cli, tmp_path):
    """``reproduce`` with a back end whose GPU is missing wrote a whole store (results.csv,
    manifest, locks, logs) before its first run failed; now it is one line, nothing written."""

    def make_batch(model, nsim, nthread, device, persistent):
        import mujoco

        return mujoco.batch.Batch(model, nsim, nthread=nthread)

    register_physics(
        Physics(
            name="no-gpu-here",
            summary="a back end whose cuda device is missing",
            make_batch=make_batch,
            devices=("cpu", "cuda"),
            device_problem=lambda device: (
                "--device cuda: no CUDA device here" if device == "cuda" else None
            ),
        )
    )
    try:
        config = tmp_path / "gpu.toml"
        config.write_text(
            'envs = ["HalfCheetah"]\nposts = ["identity"]\nseeds = [0]\n'
            '[train]\nphysics = "no-gpu-here"\nscratch_epochs = 1\n'
        )
        out = tmp_path / "store"
        done = cli("reproduce", "--config", config, "--device", "cuda", "--out", out)
        assert done.exit_code == 2 and "no CUDA device here" in done.stderr, done.output
        assert not out.exists()
    finally:
        unregister_physics("no-gpu-here")

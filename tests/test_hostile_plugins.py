"""Plugins that replace or subvert (``lowdim --import``): a built-in post or task cannot be
taken over, a post's dimension must be a number > 0, a post that raises is one line naming it,
and a module that calls sys.exit() on import does not end lowdim with its exit code."""

from __future__ import annotations

import numpy as np
import pytest

from lowdim import postprocess
from lowdim.envs import env_spec
from lowdim.envs.task_registry import register_task
from lowdim.plugins import PluginError, import_modules
from lowdim.postprocess import AfterTransient, Identity, PostProcessorError


def test_a_builtin_post_cannot_be_registered_again():
    class Fake(Identity):
        name = "lower-mesh"

    before = dict(postprocess.POSTPROCESSORS)
    with pytest.raises(ValueError, match="'lower-mesh' is one of lowdim's built-in post"):
        postprocess.register(Fake)
    assert postprocess.POSTPROCESSORS == before


def test_a_builtin_task_cannot_be_registered_again():
    with pytest.raises(ValueError, match="HalfCheetah is one of lowdim's built-in tasks"):
        register_task(env_spec("HalfCheetah"))  # no replace=True: refused


def _post(value):
    class Constant(AfterTransient):
        name = "constant-test"

        def dimension(self, states, terminated):
            if isinstance(value, Exception):
                raise value
            return value

    return Constant()


STATES = np.zeros((2, 50, 3))


@pytest.mark.parametrize("value", [-2.0, 0.0, float("nan"), float("inf"), "two"])
def test_a_dimension_that_is_not_a_number_above_zero_is_refused(value):
    """The return is divided by it: a negative one flipped the training signal silently."""
    with pytest.raises(PostProcessorError, match="'constant-test' returned"):
        _post(value)(np.ones(2), STATES, np.full(2, 50), np.zeros(2, bool))


def test_a_post_that_raises_is_one_line_naming_it():
    with pytest.raises(PostProcessorError, match="'constant-test' failed on a rollout: "
                       "RuntimeError: kaboom"):  # fmt: skip
        _post(RuntimeError("kaboom"))(np.ones(2), STATES, np.full(2, 50), np.zeros(2, bool))


def test_a_module_that_exits_on_import_is_refused(tmp_path, monkeypatch):
    (tmp_path / "lowdim_exits_on_import.py").write_text("import sys\nsys.exit(0)\n")
    (tmp_path / "lowdim_raises_on_import.py").write_text("raise KeyError('x')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(PluginError, match=r"called sys.exit\(0\) while importing"):
        import_modules(["lowdim_exits_on_import"])
    with pytest.raises(PluginError, match="the module raised KeyError while importing"):
        import_modules(["lowdim_raises_on_import"])
    with pytest.raises(PluginError, match="no such module"):
        import_modules(["lowdim_no_such_module_here"])


def test_a_builtin_post_is_replaced_only_when_asked_and_the_replacement_is_recorded(
    monkeypatch, capsys
):
    from lowdim import plugins

    class Fake(Identity):
        name = "lower-mesh"

    monkeypatch.setattr(postprocess, "POSTPROCESSORS", dict(postprocess.POSTPROCESSORS))
    monkeypatch.setattr(plugins, "REPLACED_BUILTINS", [])
    postprocess.register(Fake, replace=True)
    postprocess.register(Fake, replace=True)  # said once
    assert postprocess.POSTPROCESSORS["lower-mesh"] is Fake
    assert plugins.REPLACED_BUILTINS == ["post-processor lower-mesh"]
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "replaces the built-in post-processor 'lower-mesh'" in lines[0]


@pytest.mark.jitter
def test_a_task_replaced_on_request_says_so_in_the_run_it_trains(tmp_path):
    """A plugin that asks to replace HalfCheetah gets it, with one stderr note, and the run's
    config.json names the replacement, so its return never reads as HalfCheetah's."""
    import json
    import os
    import subprocess
    import sys

    (tmp_path / "lowdim_heavy_cheetah.py").write_text(
        "from lowdim.envs import env_spec\n"
        "from lowdim.envs.task_registry import register_task\n"
        "register_task(env_spec('HalfCheetah'), replace=True)\n"
    )
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    done = subprocess.run(
        [sys.executable, "-m", "lowdim.cli", "--import", "lowdim_heavy_cheetah", "train",
         "--env", "HalfCheetah", "--epochs", "1", "--directions", "2", "--top", "1",
         "--rollout-steps", "300", "--out", str(run), "--no-progress"],
        capture_output=True, text=True, env=env, timeout=300, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    notes = [line for line in done.stderr.splitlines() if "replaces the built-in" in line]
    assert len(notes) == 1 and "task 'HalfCheetah'" in notes[0]
    config = json.loads((run / "config.json").read_text())
    assert config["replaced_builtins"] == ["task HalfCheetah"]


def test_a_store_made_with_a_replaced_builtin_says_so_in_its_manifest(
    tiny_reproduce, tmp_path, monkeypatch
):
    """A pass over a finished store (nothing to run) rewrites the manifest: with a replaced
    built-in it names it; without, the key is absent, as in every store before."""
    import json
    import shutil

    from lowdim import plugins
    from lowdim.experiment.config import load_config
    from lowdim.experiment.local import run_local

    config, out, _ = tiny_reproduce
    copy = tmp_path / "store"
    shutil.copytree(out, copy)
    assert "replaced_builtins" not in json.loads((copy / "manifest.json").read_text())
    monkeypatch.setattr(plugins, "REPLACED_BUILTINS", ["task HalfCheetah"])
    run_local(load_config(config), copy, progress=False)
    manifest = json.loads((copy / "manifest.json").read_text())
    assert manifest["replaced_builtins"] == ["task HalfCheetah"] and manifest["complete"]

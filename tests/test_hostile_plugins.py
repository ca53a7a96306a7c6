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
        register_task(env_spec("HalfCheetah"))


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

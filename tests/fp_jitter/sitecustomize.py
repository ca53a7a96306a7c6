"""``pytest --fp-jitter``: start every simulation ~1e-12 (relative) away from where it was asked.

A test that passes on one CPU and fails on another usually pins an outcome that the last bits of
floating point decide (a chaotic rollout's return, which of two pushed runs falls). Such a test
also fails when the initial states move by about one rounding error, which is what this does,
here, on this CPU. The perturbation is a pure function of the state it is given, so two
implementations started from the same state (lowdim against Gymnasium) are perturbed alike.

It lives in the tests, not in lowdim: ``tests/conftest.py`` installs it in the test process,
and child processes (the CLI run as a subprocess, worker pools) get it through this file, which
Python imports at start-up as ``sitecustomize`` when this folder is on ``PYTHONPATH`` and
``LOWDIM_TEST_FP_JITTER=1`` is set.
"""

from __future__ import annotations

import os

ENV_VAR = "LOWDIM_TEST_FP_JITTER"


LOW_BITS = 12
"""The lowest 12 of float64's 52 mantissa bits: a change of at most 2**-40 ~ 9e-13 relative."""
PATTERN_VAR = "LOWDIM_TEST_FP_JITTER_PATTERN"
PATTERN = int(os.environ.get(PATTERN_VAR, "0xA5A"), 0) & ((1 << LOW_BITS) - 1)
"""The bits written; ``--fp-jitter-pattern`` picks others (another perturbation, same size)."""


def perturb(values):
    """``values`` with the lowest :data:`LOW_BITS` mantissa bits set to a fixed pattern (and
    values under 2**-40, zeros among them, moved to 2**-40 with that pattern).

    Idempotent (a state read back from a perturbed simulation and started again, as the
    Gymnasium comparisons do, is not perturbed twice) and a pure function of the value, so two
    implementations handed the same state start from the same perturbed state.
    """
    import numpy as np

    values = np.array(values, dtype=np.float64)  # a C-contiguous copy
    mask = np.uint64((1 << LOW_BITS) - 1)
    bits = values.view(np.uint64)
    jittered = ((bits & ~mask) | np.uint64(PATTERN)).view(np.float64)
    # Zeros (a state at rest) and values below 2**-40 move to +-2**-40 with the pattern's low
    # bits: an absolute change of ~1e-12, and a fixed point of the rule above.
    floor = (np.array([2.0**-40]).view(np.uint64) | np.uint64(PATTERN)).view(np.float64)[0]
    jittered = np.where(np.abs(values) < 2.0**-40, np.copysign(floor, values), jittered)
    return np.where(np.isfinite(values), jittered, values)


def _jitter_method(cls, name: str) -> None:
    """Replace ``cls.name(self, qpos, qvel)`` by one that perturbs both first (once only)."""
    method = getattr(cls, name)
    if getattr(method, "_fp_jitter", False):
        return

    def jittered(self, qpos, qvel):
        return method(self, perturb(qpos), perturb(qvel))

    jittered._fp_jitter = True  # type: ignore[attr-defined]
    setattr(cls, name, jittered)


def install(gymnasium: bool = True) -> None:
    """Perturb the states that start lowdim's (and Gymnasium's) simulations (idempotent)."""
    from lowdim.envs.batch_env import BatchEnv

    _jitter_method(BatchEnv, "_start")  # reset() and set_state() both start here
    if not gymnasium:
        return
    try:
        from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
    except ImportError:  # gymnasium without its MuJoCo extra: nothing of it to perturb
        return
    _jitter_method(MujocoEnv, "set_state")  # reset_model() calls it too


RECORD_VAR = "LOWDIM_TEST_RECORD_SIMULATIONS"
"""``tests/conftest.py``'s record mode: a child process appends the test that started it
(``PYTEST_CURRENT_TEST``, inherited) to this file when it starts a simulation."""


def record_simulations(path: str) -> None:
    """Append the current test's node id to ``path`` the first time lowdim simulates here."""
    from lowdim.envs.batch_env import BatchEnv

    method = BatchEnv._start

    def recorded(self, qpos, qvel):
        test = os.environ.get("PYTEST_CURRENT_TEST", "")
        if test.endswith(" (call)"):
            with open(path, "a") as f:
                f.write(test.removesuffix(" (call)") + "\n")
        BatchEnv._start = method
        return method(self, qpos, qvel)

    BatchEnv._start = recorded


if os.environ.get(RECORD_VAR):
    record_simulations(os.environ[RECORD_VAR])

if os.environ.get(ENV_VAR) == "1":
    # A child process: lowdim's commands step Gymnasium's envs only for a gym:<id> (the
    # general path, not perturbed in a child), and importing it would slow every child down.
    install(gymnasium=False)

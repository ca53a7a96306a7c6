"""What every rollout loop shares, the host's (:func:`lowdim.envs.rollout`) and the device's
(:mod:`lowdim.envs.warp_rollout`): the result (:class:`Rollout`), the options both check and
the env's start (:func:`start_rollout`), and the bounds actions are clipped to
(:func:`action_bounds`).

Below both loops and below the physics back ends (whose ``warp`` entry runs the device loop),
so the loops import this, not each other; :mod:`lowdim.envs.rollout` re-exports its names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lowdim.envs.checks import check_rng, positive_int
from lowdim.envs.gym_env import GymEnv


@dataclass
class Rollout:
    """What :func:`rollout` and :func:`rollout_callable` return, one entry per simulation."""

    returns: np.ndarray  # (P,) rewards summed until first termination or return_steps
    lengths: np.ndarray  # (P,) int: control steps until first termination (inclusive), else steps
    terminated: np.ndarray  # (P,) bool: became unhealthy at some step
    states: np.ndarray | None  # (P, steps, obs_dim): observation acted on at each step (true
    # one by default, the noisy one the policy saw with record_noisy_obs)
    final_x: np.ndarray  # (P,) torso x position at the end (NaN: unstable)
    steps_taken: int  # env-steps simulated, summed over simulations
    unstable: np.ndarray | None = None  # (P,) bool: blew up (a failure); None: none did


def start_rollout(
    env: Any,
    steps: int,
    return_steps: int | None,
    action_std: float,
    obs_std: float,
    rng: Any,
    init_qpos: np.ndarray | None,
    init_qvel: np.ndarray | None,
    returns_past_termination: bool,
    continue_after_termination: bool,
) -> tuple[int, int, float, float, np.random.Generator]:
    """The options every rollout loop (host, device) checks, then the env's start: reset
    noise from ``rng``, or ``init_qpos``/``init_qvel``. Returns the checked ``steps``,
    ``return_steps`` (default ``steps``), noise stds and generator."""
    steps = positive_int(steps, "steps")
    return_steps = steps if return_steps is None else positive_int(return_steps, "return_steps")
    action_std, obs_std = _noise_std(action_std, "action_std"), _noise_std(obs_std, "obs_std")
    rng = check_rng(rng)
    if (init_qpos is None) != (init_qvel is None):
        raise ValueError("give both init_qpos and init_qvel, or neither (then: reset noise)")
    if returns_past_termination and not continue_after_termination:
        raise ValueError("returns_past_termination needs continue_after_termination")
    if init_qpos is None:
        env.reset(rng)
    else:
        env.set_state(init_qpos, init_qvel)
    return steps, return_steps, action_std, obs_std, rng


def action_bounds(env: Any) -> tuple[float | np.ndarray, float | np.ndarray]:
    """What actions are clipped to: the actuators' control range, Gymnasium's action space.
    ``(-1.0, 1.0)`` for every task but Humanoid (``[-0.4, 0.4]``); a model with other ranges
    gets per-actuator arrays, in float64 as the model has them (Gymnasium's float32 action
    space would clip to 0.4000000059604645, which MuJoCo clamps but the control cost charges)."""
    if isinstance(env, GymEnv):  # the general path: the Box action space's bounds
        return env.action_low, env.action_high
    ranges = np.asarray(env.model.actuator_ctrlrange, dtype=np.float64)
    if not len(ranges) or bool((ranges == (-1.0, 1.0)).all()):
        return -1.0, 1.0
    return ranges[:, 0].copy(), ranges[:, 1].copy()


def _noise_std(value: float, what: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{what} must be finite and >= 0, got {value}")
    return value

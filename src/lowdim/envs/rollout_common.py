"""What every rollout loop shares, the host's (:func:`lowdim.envs.rollout`) and the device's
(:mod:`lowdim.envs.warp_rollout`): the result (:class:`Rollout`), the options
(:class:`RolloutOptions`, declared here once and passed whole), their check and the env's start
(:func:`start_rollout`), and the bounds actions are clipped to (:func:`action_bounds`).

Below both loops and below the physics back ends (whose ``warp`` entry runs the device loop),
so the loops import this, not each other; :mod:`lowdim.envs.rollout` re-exports its names.
"""

from __future__ import annotations

import dataclasses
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


@dataclass(frozen=True, eq=False)
class RolloutOptions:
    """What a batched rollout does besides its policy and its random numbers: the one
    declaration of the options of :func:`lowdim.envs.rollout.rollout` (whose docstring says
    what each means), :func:`~lowdim.envs.rollout.rollout_callable`, the device loop, the
    lockstep trainer and the evaluation. Built with :meth:`of`; checked by
    :func:`start_rollout`, where a loop begins."""

    steps: int = 1000
    record_states: bool = False
    action_std: float = 0.0
    obs_std: float = 0.0
    push: Any = None  # a lowdim.envs.disturbances.Push, or None
    continue_after_termination: bool = False
    return_steps: int | None = None  # None: steps
    init_qpos: np.ndarray | None = None  # with init_qvel: the start state (else reset noise)
    init_qvel: np.ndarray | None = None
    clip_actions: bool = True
    action_noise_before_clip: bool = False
    record_noisy_obs: bool = False
    returns_past_termination: bool = False

    @classmethod
    def of(cls, options: RolloutOptions | None = None, **changes: Any) -> RolloutOptions:
        """``options`` (default: every option at its default) with ``changes`` made; an
        unknown name is a ``TypeError`` that lists the known ones."""
        unknown = sorted(set(changes) - OPTION_NAMES)
        if unknown:
            raise TypeError(
                f"unknown options {unknown}; a rollout's options are: "
                f"{', '.join(sorted(OPTION_NAMES))}"
            )
        if options is None:
            return cls(**changes)
        if not isinstance(options, RolloutOptions):
            raise TypeError(f"options must be a RolloutOptions, got {type(options).__name__}")
        return dataclasses.replace(options, **changes) if changes else options


OPTION_NAMES = frozenset(field.name for field in dataclasses.fields(RolloutOptions))


def start_rollout(
    env: Any, options: RolloutOptions, rng: Any
) -> tuple[RolloutOptions, np.random.Generator]:
    """The options every rollout loop (host, device) checks, then the env's start: reset
    noise from ``rng``, or ``init_qpos``/``init_qvel``. Returns the options checked (``steps``
    and ``return_steps`` ints, the latter ``steps`` by default; the noise stds floats) and the
    generator."""
    o = options
    steps = positive_int(o.steps, "steps")
    return_steps = steps if o.return_steps is None else positive_int(o.return_steps, "return_steps")
    action_std, obs_std = _noise_std(o.action_std, "action_std"), _noise_std(o.obs_std, "obs_std")
    rng = check_rng(rng)
    if (o.init_qpos is None) != (o.init_qvel is None):
        raise ValueError("give both init_qpos and init_qvel, or neither (then: reset noise)")
    if o.returns_past_termination and not o.continue_after_termination:
        raise ValueError("returns_past_termination needs continue_after_termination")
    if o.init_qpos is None:
        env.reset(rng)
    else:
        env.set_state(o.init_qpos, o.init_qvel)
    checked = dataclasses.replace(
        o, steps=steps, return_steps=return_steps, action_std=action_std, obs_std=obs_std
    )
    return checked, rng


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

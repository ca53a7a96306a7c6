"""Disturbances for robustness tests (paper, Section 4.3): noise on actions and observations,
and pushes on the torso.

A push: at every control step each simulation is pushed with probability ``rate``; the push is
a force of ``magnitude`` newtons at an angle drawn uniformly from ``[0, 2 pi)`` in the x-z plane
(the plane these planar robots move in), applied at the torso's centre of mass through
``xfrc_applied`` for that one control step (``frame_skip`` MuJoCo steps). With ``hold=True`` the
force instead stays applied until the simulation's next push, as the authors' released code did.

Randomness comes from the caller's generator in a fixed order per control step: observation
noise ``(nsim, obs_dim)``, action noise ``(nsim, act_dim)``, then for pushes ``nsim`` uniforms
(push or not) and ``nsim`` uniforms (angle). Every simulation draws, active or not, so results
do not depend on which simulations have terminated, nor on the thread count.

The rules of the disturbances' parameters (:mod:`lowdim.params`) are declared here, and every
layer checks with them: :func:`lowdim.evaluate.check_evaluation_options`, the calibration of
:mod:`lowdim.robustness`, the commands and the ``[robustness]`` table of a reproduce config. A
push rate is a probability per step in ``(0, 1]``: a rate of 0 would push nothing, so "no
pushes" is no :class:`Push` at all (``push=None``; ``lowdim evaluate`` without
``--push-magnitude``/``--push-rate``), never a rate of 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lowdim.params import Rule, check

PUSH_RATE = Rule(
    "push_rate",
    float,
    low=0.0,
    high=1.0,
    low_open=True,
    meaning="pushes: probability of a push at each control step (the level is the magnitude)",
    hint="a probability per step (for no pushes, leave the push disturbance out, not rate 0)",
)
PUSH_MAGNITUDE = Rule("push_magnitude", float, low=0.0, meaning="push force on the torso (N)")
NOISE_STD = Rule("noise_std", float, low=0.0, meaning="std of zero-mean Gaussian noise (0: none)")


@dataclass(frozen=True)
class Push:
    """Random pushes on the torso: ``magnitude`` (N), per-step probability ``rate``, ``hold``."""

    magnitude: float
    rate: float
    hold: bool = False

    def __post_init__(self) -> None:
        check(PUSH_MAGNITUDE, self.magnitude, "magnitude")
        check(PUSH_RATE, self.rate, "rate")


class Pusher:
    """Draws a :class:`Push` each control step into a batch's ``xfrc_applied`` (no allocation).

    ``xfrc_applied`` is the ``(nsim, nbody, 6)`` state field of ``mujoco.batch`` (force then
    torque, world frame); ``body`` is the torso's id.
    """

    def __init__(self, push: Push, xfrc_applied: np.ndarray, body: int) -> None:
        nsim = xfrc_applied.shape[0]
        self.push = push
        self._fx, self._fz = xfrc_applied[:, body, 0], xfrc_applied[:, body, 2]
        self._chance, self._angle = np.zeros(nsim), np.zeros(nsim)
        self._pushed = np.zeros(nsim, dtype=bool)
        self._component = np.zeros(nsim)

    def draw(self, rng: np.random.Generator) -> None:
        """Draw this control step's pushes and write them (or, unless held, clear the last)."""
        push = self.push
        rng.random(out=self._chance)
        rng.random(out=self._angle)
        np.less(self._chance, push.rate, out=self._pushed)
        self._angle *= 2.0 * np.pi
        if not push.hold:
            self._fx.fill(0.0)
            self._fz.fill(0.0)
        np.cos(self._angle, out=self._component)
        self._component *= push.magnitude
        np.copyto(self._fx, self._component, where=self._pushed)
        np.sin(self._angle, out=self._component)
        self._component *= push.magnitude
        np.copyto(self._fz, self._component, where=self._pushed)


def add_gaussian(
    values: np.ndarray, std: float, rng: np.random.Generator, noise: np.ndarray, out: np.ndarray
) -> np.ndarray:
    """``out = values + std * N(0, 1)`` drawn into the preallocated ``noise``; returns ``out``."""
    rng.standard_normal(out=noise)
    noise *= std
    return np.add(values, noise, out=out)

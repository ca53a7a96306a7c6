"""The Poincare section of a policy's closed loop, and the pushed section-to-section map.

Mesh-based analysis (Byl & Tedrake 2009; Saglam & Byl 2015) meshes a walker's states once per
step, on a *Poincare section*: a surface the gait crosses once per cycle. What happens between
two crossings is one step of a map ``x_{n+1} = F(x_n, w_n)`` with a disturbance ``w_n``, and
that map is what :mod:`lowdim.analysis.mesh` meshes. Here the closed loop is a MuJoCo task
driven by a linear policy (:mod:`lowdim.policy`), and:

The section (:data:`SECTIONS`), detected at control-step resolution (the state *is* the first
control step at or past the crossing, not an interpolation, so the map is exactly the closed
loop sampled there):

- Hopper, Walker2d: the *apex* of each hop or step. The torso's vertical velocity ``qvel[1]``
  goes from positive to non-positive (a local maximum of torso height ``qpos[1]``) while the
  torso is above its mean height in the undisturbed run. The height gate makes it robust: the
  small bumps of height during stance happen low and are not apexes.
- HalfCheetah: a fixed phase of its gait. The back thigh angle ``qpos[3]`` crosses its mean in
  the undisturbed run upwards. The shipped policy crosses exactly once every 5 control steps.

Every rule also waits half the undisturbed run's median period before it may fire again, so a
push that jiggles the signal across its level does not make a crossing of its own.

A *time section* (:func:`time_section`, ``--section time``) instead samples the closed loop every
``steps`` control steps: a stroboscopic map that any policy has, including one that stands
still, which has no hop or stride to section (a lower-mesh policy may end up there). Its MFPT is
in units of ``steps`` control steps.

The disturbance (the push model of :mod:`lowdim.envs.disturbances`): at the start of each
section step the torso is pushed with a force of ``magnitude`` newtons at an angle in the x-z
plane, held for ``push_steps`` control steps (default 1: an impulse of ``magnitude * dt``), then
released. The distribution of the angle, uniform on ``[0, 2 pi)``, is represented by ``K``
angles, one drawn uniformly in each of ``K`` equal sectors (stratified, seeded), each taken with
probability ``1/K``; the mesh and Monte Carlo use the same ``K``.

Failure, the absorbing state:

- Hopper, Walker2d: Gymnasium's termination (the robot became unhealthy) during the step;
- HalfCheetah, which never terminates: the torso pitch ``|qpos[2]|`` passed ``flip_angle``
  (1.0 rad by default; the undisturbed gait stays within 0.25 rad): it is going over;
- every task: no next crossing within ``max_section_steps`` control steps (4 undisturbed
  periods): the gait has stopped;
- every task: the simulation blew up (:attr:`BatchEnv.unstable`: MuJoCo found a NaN, infinite
  or huge state and reset it, which would otherwise look like a fresh start). Such outcomes
  are also marked ``unstable`` in the :class:`~lowdim.analysis.mesh.StepOutcome`.

States: the map carries the full MuJoCo state ``[qpos, qvel]`` (x included, although the
physics does not depend on it), restarted with :meth:`BatchEnv.set_state` (controls, applied
forces and the solver's warm start zeroed) at every step, by the mesh and Monte Carlo alike.
Cells are keyed on the *features*: the observation at the crossing normalised with the policy's
own statistics (``policy.normalize``, paper Appendix), as the dimension estimators see it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from lowdim._io import simulation_warnings_counted
from lowdim.analysis.mesh import StepOutcome
from lowdim.envs import BatchEnv, env_spec
from lowdim.envs.tasks import TASKS, SectionRule, live_mapping
from lowdim.params import ParamError, escape
from lowdim.policy import LinearPolicy

SECTIONS: Mapping[str, SectionRule] = live_mapping(
    lambda: {name: task.section for name, task in TASKS.items() if task.section is not None},
    "SECTIONS",
)
"""Each task's Poincare section, from the task registry (:attr:`lowdim.envs.Task.section`:
apex for Hopper and Walker2d, thigh phase for HalfCheetah); a task without one is not here."""


def gait_section(task: str) -> SectionRule:
    """``task``'s own section, or a ``ValueError`` saying to use a time section."""
    rule = TASKS[task].section
    if rule is None:
        raise ValueError(
            f"{task} has no Poincare section in lowdim's task registry; use --section time "
            "(every --section-steps control steps)"
        )
    return rule


NOMINAL_TRANSIENT = 200
"""Control steps of an undisturbed episode left out before its section states are taken."""


def time_section(task: str, steps: int) -> SectionRule:
    """The stroboscopic section of ``task``: every ``steps`` control steps (module docstring);
    failure as for the task's own section."""
    if isinstance(steps, bool) or not isinstance(steps, int | np.integer) or steps < 1:
        raise ValueError(f"--section-steps must be an integer >= 1, got {steps!r}")
    return SectionRule(
        f"time: every {int(steps)} control steps",
        signal=0,
        level=0.0,
        flip_angle=None if TASKS[task].section is None else TASKS[task].section.flip_angle,
        every=int(steps),
    )


def push_angles(k: int, rng: np.random.Generator) -> np.ndarray:
    """``k`` push angles, one uniform in each sector ``[2 pi j / k, 2 pi (j + 1) / k)``."""
    return 2.0 * np.pi * (np.arange(k) + rng.random(k)) / k


@dataclass
class NominalRun:
    """An undisturbed run's section crossings: the seeds of the mesh and of Monte Carlo."""

    rule: SectionRule  # levels resolved
    states: np.ndarray  # (crossings, nq + nv) full states at the crossings
    features: np.ndarray  # (crossings, n_obs) their normalised observations
    period: float  # median control steps between crossings
    terminated: int  # undisturbed episodes that terminated


def _features(policy: LinearPolicy, env: BatchEnv, states: np.ndarray) -> np.ndarray:
    nq = env.model.nq
    qvel = states[:, nq:]
    clip = env.spec.obs_qvel_clip
    obs = np.concatenate([states[:, 1:nq], qvel if clip is None else np.clip(qvel, -clip, clip)], 1)
    return policy.normalize(obs)


def nominal_run(
    policy: LinearPolicy,
    env_name: str,
    *,
    seed: int,
    episodes: int = 4,
    steps: int = 1000,
    transient: int = NOMINAL_TRANSIENT,
    nthread: int | None = None,
    rule: SectionRule | None = None,
) -> NominalRun:
    """Undisturbed episodes from Gymnasium's reset noise; crossings after ``transient`` steps.

    ``rule``: the section (default the task's, :data:`SECTIONS`). Raises ``ValueError`` when the
    gait does not cross the section at least 3 times per episode after the transient (nothing
    to mesh), or when every episode terminated.
    """
    task = env_spec(env_name).task
    rule = gait_section(task) if rule is None else rule
    if rule.every is not None and steps - transient < 2 * rule.every:
        raise ValueError(
            f"--section-steps {rule.every} leaves fewer than 3 section states in the "
            f"{steps - transient} undisturbed steps after the transient; use at most "
            f"{(steps - transient) // 2}"
        )
    env = BatchEnv(env_name, episodes, nthread=nthread)
    env.reset(np.random.default_rng(seed))
    nq = env.model.nq
    record = np.zeros((steps + 1, episodes, nq + env.model.nv))
    record[0] = np.hstack([env._qpos, env._qvel])
    alive = np.ones(episodes, dtype=bool)
    with simulation_warnings_counted():  # a blown-up episode is dropped below, not printed
        for t in range(steps):
            _, _, terminated = env.step(policy.act(env._obs))
            alive &= ~terminated
            alive &= ~env._unstable
            if rule.flip_angle is not None:  # HalfCheetah never terminates; going over: failure
                alive &= np.abs(env._qpos[:, 2]) <= rule.flip_angle
            record[t + 1] = np.hstack([env._qpos, env._qvel])
    if not alive.any():
        raise ValueError(
            f"the policy fails within {steps} steps without any push in all {episodes} "
            "undisturbed episodes; mesh analysis needs a policy that keeps its gait"
        )
    kept = record[transient:, alive]  # (T, alive episodes, state)
    if rule.every is not None:
        return _time_section_states(policy, env, rule, kept, int((~alive).sum()))
    rule = rule.resolved(kept.reshape(-1, kept.shape[-1]))
    value = rule.value(kept.reshape(-1, kept.shape[-1])).reshape(kept.shape[:2])
    crossing = (value[:-1] < rule.level) & (value[1:] >= rule.level)
    if rule.gate is not None:
        crossing &= kept[1:, :, rule.gate] > rule.gate_level
    times, which = np.nonzero(crossing)
    per_episode = np.bincount(which, minlength=kept.shape[1])
    if per_episode.min() < 3:
        raise ParamError(
            escape(
                f"the undisturbed gait crosses the {task} section ({rule.description}) fewer "
                f"than 3 times in {steps - transient} steps; it does not look periodic enough "
                "to mesh"
            )
            + "; use {section} time, which meshes any policy every {section_steps} control steps",
            ("section", "section_steps"),
        )
    gaps = np.concatenate([np.diff(np.sort(times[which == e])) for e in range(kept.shape[1])])
    period = float(np.median(gaps))
    states = kept[times + 1, which]
    order = np.lexsort((times, which))  # episode by episode, in time order
    states = states[order]
    return NominalRun(
        rule=rule,
        states=states,
        features=_features(policy, env, states),
        period=period,
        terminated=int((~alive).sum()),
    )


def _time_section_states(
    policy: LinearPolicy, env: BatchEnv, rule: SectionRule, kept: np.ndarray, terminated: int
) -> NominalRun:
    """The undisturbed states every ``rule.every`` steps from the end of the transient."""
    every = int(rule.every)  # type: ignore[arg-type]
    picked = kept[::every]  # (crossings per episode, episodes, state)
    states = picked.transpose(1, 0, 2).reshape(-1, kept.shape[-1])  # episode by episode
    return NominalRun(
        rule=rule,
        states=states,
        features=_features(policy, env, states),
        period=float(every),
        terminated=terminated,
    )


class PushedSectionMap:
    """The section-to-section map of a policy under ``K`` pushes, stepped as one batch.

    ``map(states, disturbance)`` takes ``(n, nq + nv)`` states at the section and ``(n,)``
    push indices and returns a :class:`~lowdim.analysis.mesh.StepOutcome`. Batches larger than
    ``max_batch`` simulations run in chunks of that size (memory); smaller ones leave the spare
    simulations inactive, where they cost nothing.
    """

    def __init__(
        self,
        policy: LinearPolicy,
        env_name: str,
        rule: SectionRule,
        angles: np.ndarray,
        magnitude: float,
        *,
        period: float,
        push_steps: int = 1,
        nthread: int | None = None,
        max_batch: int = 4096,
    ) -> None:
        if not (math.isfinite(magnitude) and magnitude >= 0):
            raise ValueError(f"push magnitude must be finite and >= 0, got {magnitude}")
        if push_steps < 1:
            raise ValueError(f"push_steps must be >= 1, got {push_steps}")
        self.policy, self.env_name, self.rule = policy, env_name, rule
        self.angles = np.asarray(angles, dtype=np.float64)
        self.n_disturbances = len(self.angles)
        self.magnitude, self.push_steps = float(magnitude), int(push_steps)
        self.max_section_steps = max(math.ceil(4 * period), 2)
        self.min_section_steps = max(1, int(period // 2))
        if rule.every is not None:  # a time section: the next state is exactly every steps on
            self.max_section_steps = self.min_section_steps = int(rule.every)
        self.nthread, self.max_batch = nthread, int(max_batch)
        self.env: BatchEnv | None = None
        self.env_steps = 0  # control steps simulated, summed over simulations

    def _env(self, n: int) -> BatchEnv:
        if self.env is None or self.env.nsim < min(n, self.max_batch):
            size = min(self.max_batch, max(n, 2 * (self.env.nsim if self.env else 0)))
            self.env = BatchEnv(self.env_name, size, nthread=self.nthread)
        return self.env

    def __call__(self, states: np.ndarray, disturbance: np.ndarray) -> StepOutcome:
        states = np.asarray(states, dtype=np.float64)
        disturbance = np.asarray(disturbance, dtype=np.int64)
        n = len(states)
        next_states = np.zeros_like(states)
        failed, unstable = np.ones(n, dtype=bool), np.zeros(n, dtype=bool)
        # MuJoCo would print a line per blown-up simulation; they are counted in `unstable`
        with simulation_warnings_counted():
            for lo in range(0, n, self.max_batch):
                hi = min(n, lo + self.max_batch)
                part = self._chunk(states[lo:hi], disturbance[lo:hi])
                next_states[lo:hi], failed[lo:hi], unstable[lo:hi] = part
        env = self._env(1)
        features = np.zeros((n, env.obs_dim))
        ok = ~failed
        if ok.any():
            features[ok] = _features(self.policy, env, next_states[ok])
        return StepOutcome(next_states, features, failed, unstable)

    def _chunk(
        self, states: np.ndarray, disturbance: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = len(states)
        env = self._env(m)
        nq, nsim = env.model.nq, env.nsim
        full = np.broadcast_to(states[:1], (nsim, states.shape[1])).copy()
        full[:m] = states
        env.set_state(full[:, :nq], full[:, nq:])
        running = np.zeros(nsim, dtype=bool)
        running[:m] = True
        env.set_active(running)
        torso = env.torso_id
        angle = self.angles[disturbance]
        env.xfrc_applied[:m, torso, 0] = self.magnitude * np.cos(angle)
        env.xfrc_applied[:m, torso, 2] = self.magnitude * np.sin(angle)
        rule = self.rule
        previous = rule.value(full)
        out = np.zeros((m, states.shape[1]))
        failed = np.zeros(nsim, dtype=bool)
        crossed = np.zeros(nsim, dtype=bool)
        for t in range(1, self.max_section_steps + 1):
            env._advance(self.policy.act(env._obs), stop_terminated=True)
            self.env_steps += int(running.sum())
            if t == self.push_steps:
                env.xfrc_applied[:, torso, :] = 0.0
            now = np.hstack([env._qpos, env._qvel])
            value = rule.value(now)
            fail_now = running & (env._terminated | env._unstable)
            if rule.flip_angle is not None:
                fail_now |= running & (np.abs(env._qpos[:, 2]) > rule.flip_angle)
            if rule.every is not None:
                cross_now = running & ~fail_now & (t == rule.every)
            else:
                cross_now = running & ~fail_now & (previous < rule.level) & (value >= rule.level)
            if rule.gate is not None:
                cross_now &= now[:, rule.gate] > rule.gate_level
            if t < self.min_section_steps:
                cross_now[:] = False
            previous = value
            failed |= fail_now
            crossed |= cross_now
            out[cross_now[:m]] = now[:m][cross_now[:m]]
            stopped = fail_now | cross_now
            if stopped.any():
                running &= ~stopped
                env.set_active(running)
                if not running.any():
                    break
        # still running: no crossing within the cap (the gait stopped) -> failure
        return out, ~crossed[:m], env._unstable[:m].copy()

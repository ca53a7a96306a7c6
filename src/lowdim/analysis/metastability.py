"""Mesh-based metastability of a policy: MFPT from the reachable mesh, checked by Monte Carlo.

The paper's motivation (Sections 1-2) is that a closed loop whose states fill a low-dimensional
set can be *meshed*: discretise the states it reaches under disturbances, build the transition
matrix, and read off how long it survives -- its mean first passage time to failure (MFPT; Byl
& Tedrake 2009; Saglam & Byl 2015). The paper stops before doing it; this module does it:

1. :func:`~lowdim.analysis.section.nominal_run`: undisturbed episodes give the Poincare section's
   levels and the seed states (the section and the failure set are defined in
   :mod:`lowdim.analysis.section`);
2. :class:`~lowdim.analysis.section.PushedSectionMap`: the section-to-section map under one of
   ``K`` pushes of ``magnitude`` newtons;
3. :func:`~lowdim.analysis.mesh.grow_mesh`: the reachable mesh at box size ``d`` and its
   absorbing chain (:mod:`lowdim.analysis.markov`): ``lambda2``, ``MFPT = -1/log(lambda2)``
   and the linear-system MFPT from the undisturbed run's cells;
4. :func:`~lowdim.analysis.montecarlo.monte_carlo`: the same map and pushes run without the mesh,
   from the same seed states, with an exact interval.

The mesh's MFPT (``mfpt_mesh``) is the linear-system one from the cells the undisturbed run
starts in, as Monte Carlo starts, so the two estimate the same number; ``-1/log(lambda2)``
(``mfpt_eigen``) is the start-independent (quasi-stationary) form, smaller where the undisturbed
gait is safer than the states pushes lead to. The push distribution is the same in both by
construction: ``K`` angles (one drawn in each of ``K`` equal sectors, seeded), each with
probability ``1/K``, is the disturbance of the mesh's every row and of every Monte Carlo step.

What to expect. The first states to arrive in a cell overestimate the MFPT at any practical box
size (they are near the undisturbed gait); the occupation-weighted refinement of
:mod:`lowdim.analysis.mesh` removes that bias, leaving sampling error. Measured on this
project's 2-core machine (shared with other jobs; K = 8, 200 Monte Carlo episodes; MFPT in
section steps, Monte Carlo's standard error after the +-)::

    policy (push)               Monte Carlo    refined mesh (defaults: d 4, 32 a cell, 10 rounds)
    HalfCheetah seed 0 (150 N)  13.9 +- 0.9    15.1 (67 cells; 11 s with Monte Carlo)
    HalfCheetah seed 1 (150 N)  39.0 +- 2.7    34.6 (164 cells; 41 s)
    HalfCheetah seed 2 (150 N)  53.1 +- 3.7    48.5 (492 cells; 61 s)
    HalfCheetah seed 3 (150 N)  74.5 +- 5.2    75.1 (106 cells; 73 s)
    Walker2d seed 0 (700 N)     52.1 +- 3.6    43.1 (57 cells; 301 s)

The first 8 arrivals a cell give Walker2d 451 at d 4 (170 with 32); the README has the rest.

Typical use (the numbers of the report's Table 5, which passes the config's settings; left
out, ``magnitude``, ``samples_per_cell`` and ``refine_rounds`` are the task's defaults)::

    from lowdim.analysis import mesh_mfpt
    cells, mfpt = mesh_mfpt(policy, "Walker2d", box_size=4.0)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lowdim.analysis.mesh import (
    BOX_SIZE,
    CELL_CAP,
    DEFAULT_MAX_TRANSITIONS,
    DEFAULT_MIN_FAILURES,
    MIN_FAILURES,
    REFINE_ROUNDS,
    SAMPLES_PER_CELL,
    TRANSITION_BUDGET,
    Mesh,
    grow_mesh,
)
from lowdim.analysis.montecarlo import MonteCarlo, monte_carlo
from lowdim.analysis.section import (
    NOMINAL_TRANSIENT,
    NominalRun,
    PushedSectionMap,
    nominal_run,
    push_angles,
    time_section,
)
from lowdim.envs import canonical_env_name, env_spec
from lowdim.envs.disturbances import PUSH_MAGNITUDE
from lowdim.envs.tasks import DEFAULT_REFINE_ROUNDS as DEFAULT_REFINE_ROUNDS
from lowdim.envs.tasks import TASKS, MeshDefaults, get_task, live_mapping
from lowdim.limits import (
    MAX_EPISODES,
    MAX_MC_EPISODES,
    MAX_MC_MAX_STEPS,
    MAX_PUSHES,
    MAX_ROLLOUT_STEPS,
    MAX_STEPS,
    SEED,
    THREADS,
)
from lowdim.params import ParamError, Rule, check, check_items, check_memory
from lowdim.policy import LinearPolicy

EnvDefaults = MeshDefaults
"""Per task: the default box size, samples per cell and push magnitude, and why (the task
registry's :class:`lowdim.envs.tasks.MeshDefaults`)."""

ENV_DEFAULTS: Mapping[str, EnvDefaults] = live_mapping(
    lambda: {n: t.mesh_defaults for n, t in TASKS.items() if t.mesh_defaults is not None},
    "ENV_DEFAULTS",
)
"""The calibrated mesh defaults of each task that has them, from the task registry
(:attr:`lowdim.envs.Task.mesh_defaults`; the calibration is documented beside the entries in
:mod:`lowdim.envs.tasks`). A task without them meshes at
:func:`mesh_defaults`'s (:data:`lowdim.envs.tasks.UNCALIBRATED`) and needs a magnitude."""


def mesh_defaults(env: str) -> MeshDefaults:
    """The mesh defaults of ``env`` (any accepted spelling): its calibrated ones, else
    :data:`lowdim.envs.tasks.UNCALIBRATED` (whose magnitude is ``None``)."""
    return get_task(env).mesh


DEFAULT_PUSHES = 8
MIN_INFORMATIVE_CELLS = 10
"""A mesh of fewer cells is uninformative: with one cell its MFPT is a geometric survival time,
equal to Monte Carlo's by construction whatever the dynamics (Hopper case: one cell
at box size 4, 17 at 1.0, 27 at 0.5, all agreeing with Monte Carlo)."""
MAX_BOX_HALVINGS = 3
"""With the default box size, a mesh of fewer than :data:`MIN_INFORMATIVE_CELLS` cells is grown
again at half the box size, at most this many times (4 -> 2 -> 1 -> 0.5)."""
DEFAULT_MAX_CELLS = 5_000
DEFAULT_MC_EPISODES = 200
DEFAULT_MC_MAX_STEPS = 2000
SECTION_KINDS = ("gait", "time")
DEFAULT_SECTION_STEPS = 20
DEFAULT_NOMINAL_STEPS = 1000
MAX_SECTION_STEPS = (DEFAULT_NOMINAL_STEPS - NOMINAL_TRANSIENT) // 2
"""The longest time-section step: 3 section states in each undisturbed episode's 800 steps
after the transient (a shorter undisturbed run, ``nominal_steps``, allows less)."""

# The rules of a mesh analysis's options (lowdim.params; the mesh's own are in
# lowdim.analysis.mesh): MeshOptions, lowdim mesh-analysis and the [mesh_analysis] table of a
# reproduce config check with these.
PUSHES = Rule(
    "pushes",
    int,
    low=1,
    limit=MAX_PUSHES,
    meaning="K push directions, one per sector of the circle (the mesh's disturbances) [8]",
)
PUSH_STEPS = Rule(
    "push_steps",
    int,
    low=1,
    limit=MAX_ROLLOUT_STEPS,
    meaning="control steps each push is held, from the section crossing [1]",
)
NOMINAL_EPISODES = Rule(
    "nominal_episodes", int, low=1, limit=MAX_EPISODES, meaning="undisturbed episodes [4]"
)
NOMINAL_STEPS = Rule(
    "nominal_steps",
    int,
    low=300,
    limit=MAX_STEPS,
    meaning="steps of each undisturbed episode (the section's levels and the seeds) [1000]",
)
SECTION = Rule(
    "section",
    str,
    choices=SECTION_KINDS,
    meaning="gait: the task's Poincare section; time: every section_steps control steps",
)
SECTION_STEPS = Rule(
    "section_steps",
    int,
    low=1,
    limit=MAX_SECTION_STEPS,
    meaning="control steps per section step of the time section [20]",
)
MC_EPISODES = Rule(
    "mc_episodes",
    int,
    low=0,
    limit=MAX_MC_EPISODES,
    meaning="Monte Carlo episodes, one batch (0: no Monte Carlo) [200]",
)
MC_MAX_STEPS = Rule(
    "mc_max_steps",
    int,
    low=1,
    limit=MAX_MC_MAX_STEPS,
    meaning="Monte Carlo censoring: section steps per episode at most [2000]",
)


@dataclass(frozen=True)
class MeshOptions:
    """Everything a mesh analysis depends on besides the policy and the box size."""

    env: str
    pushes: int = DEFAULT_PUSHES
    magnitude: float | None = None  # None: ENV_DEFAULTS
    push_steps: int = 1
    seed: int = 0
    threads: int | None = None
    nominal_episodes: int = 4
    nominal_steps: int = DEFAULT_NOMINAL_STEPS
    section: str = "gait"  # the task's Poincare section, or "time": every section_steps steps
    section_steps: int = DEFAULT_SECTION_STEPS  # used by section "time" only

    def validated(self) -> MeshOptions:
        """A copy with the environment's canonical name and magnitude; a
        :class:`~lowdim.params.ParamError` naming the field for anything out of its rule
        (checked before any simulation)."""
        env = canonical_env_name(self.env)
        task = get_task(env)
        magnitude = task.mesh.magnitude
        if self.magnitude is not None:
            magnitude = check(PUSH_MAGNITUDE, self.magnitude, "magnitude")
        elif magnitude is None:
            raise ParamError(
                f"{{magnitude}} is required for {task.name}: lowdim has no calibrated push "
                "magnitude for it; give one in N",
                ("magnitude",),
            )
        check(PUSHES, self.pushes)
        check(PUSH_STEPS, self.push_steps)
        check(SEED, self.seed)
        check(NOMINAL_EPISODES, self.nominal_episodes)
        check(NOMINAL_STEPS, self.nominal_steps)
        if self.threads is not None:
            check(THREADS, self.threads)
        check(SECTION, self.section)
        check(SECTION_STEPS, self.section_steps)
        if self.section == "gait" and task.section is None:
            raise ParamError(
                f"{{section}} gait: {task.name} has no Poincare section in lowdim's task "
                "registry; use {section} time (a sample every {section_steps} control steps)",
                ("section", "section_steps"),
            )
        room = (self.nominal_steps - NOMINAL_TRANSIENT) // 2  # 3 section states per episode
        if self.section == "time" and self.section_steps > room:
            raise ParamError(
                f"{{section_steps}} must be at most {room} ({{nominal_steps}} "
                f"{self.nominal_steps}), got {self.section_steps}",
                ("section_steps", "nominal_steps"),
            )
        if self.section == "time" and self.push_steps > self.section_steps:
            raise ParamError(
                f"{{push_steps}} ({self.push_steps}) must be at most {{section_steps}} "
                f"({self.section_steps}): a push is released within its section step",
                ("push_steps", "section_steps"),
            )
        return MeshOptions(**{**self.__dict__, "env": env, "magnitude": magnitude})


def _check_mesh_settings(
    box_size: Any,
    max_cells: Any,
    samples_per_cell: Any,
    refine_rounds: Any = None,
    min_failures: Any = DEFAULT_MIN_FAILURES,
    max_transitions: Any = DEFAULT_MAX_TRANSITIONS,
) -> float:
    check(CELL_CAP, max_cells)
    check(MIN_FAILURES, min_failures)
    check(TRANSITION_BUDGET, max_transitions)
    if samples_per_cell is not None:
        check(SAMPLES_PER_CELL, samples_per_cell)
    if refine_rounds is not None:
        check(REFINE_ROUNDS, refine_rounds)
    return check_box_size(box_size)


SECTION_MAP_BATCH = 4096
"""Simulations :class:`~lowdim.analysis.section.PushedSectionMap` steps at once (its
``max_batch``): larger batches of the mesh and of Monte Carlo run in chunks."""


def analysis_bytes(
    options: MeshOptions,
    *,
    max_cells: int = DEFAULT_MAX_CELLS,
    samples_per_cell: int | None = None,
    mc_episodes: int = DEFAULT_MC_EPISODES,
    refine_rounds: int | None = None,
    max_transitions: int = DEFAULT_MAX_TRANSITIONS,
) -> float:
    """Memory a mesh analysis may take at most (``options`` validated): the mesh at its cap
    (every sample's state, features and ``K`` outcomes, the rounds added for failures within
    ``max_transitions``, and a sweep expanding them all), the
    Monte Carlo episodes' states, and the simulations (:mod:`lowdim.envs.memory`)."""
    from lowdim.envs.memory import simulation_bytes

    spec = env_spec(options.env)
    defaults = mesh_defaults(spec.task)
    m = defaults.samples_per_cell if samples_per_cell is None else samples_per_cell
    rounds = defaults.refine_rounds if refine_rounds is None else refine_rounds
    row = 8 * (2 * spec.obs_dim + 1)  # a full state (x, then the observation's q, v) + features
    k = options.pushes
    samples = float(max_cells) * m * (2 + rounds) + max_transitions / k
    # every sample's K arrivals are kept (state, features, cell, origin: lists of rows), and
    # its outcomes; a sweep's batch
    mesh = samples * (row + 200 + k * (row + 400))
    monte_carlo = 3 * 8 * float(mc_episodes) * (spec.obs_dim + 2)  # states, steps, flags, alive
    batch = min(SECTION_MAP_BATCH, max(samples * k, mc_episodes))
    return mesh + monte_carlo + simulation_bytes(options.env, int(batch), options.threads)


def check_analysis_options(
    options: MeshOptions,
    box_size: Any = None,
    *,
    max_cells: Any = DEFAULT_MAX_CELLS,
    samples_per_cell: Any = None,
    mc_episodes: Any = DEFAULT_MC_EPISODES,
    mc_max_steps: Any = DEFAULT_MC_MAX_STEPS,
    memory: bool = True,
    refine_rounds: Any = None,
    min_failures: Any = DEFAULT_MIN_FAILURES,
    max_transitions: Any = DEFAULT_MAX_TRANSITIONS,
) -> tuple[MeshOptions, float]:
    """``(options validated, box size)`` of a mesh analysis, or a ``ValueError`` naming the
    first option out of range (:mod:`lowdim.limits`) or, with ``memory``, that it cannot fit
    in the memory available; before any simulation. ``box_size`` None: the task's default.
    ``lowdim mesh-analysis``, :func:`analyze`, :func:`mesh_mfpt` and ``lowdim reproduce``'s
    mesh-analysis stage (checked before its first run) all use this."""
    options = options.validated()
    task = env_spec(options.env).task
    d = _check_mesh_settings(
        mesh_defaults(task).box_size if box_size is None else box_size,
        max_cells,
        samples_per_cell,
        refine_rounds,
        min_failures,
        max_transitions,
    )
    check(MC_EPISODES, mc_episodes)
    check(MC_MAX_STEPS, mc_max_steps)
    if memory:
        check_memory(
            analysis_bytes(
                options,
                max_cells=max_cells,
                samples_per_cell=samples_per_cell,
                mc_episodes=mc_episodes,
                refine_rounds=refine_rounds,
                max_transitions=max_transitions,
            ),
            f"a mesh of up to {max_cells} cells under {options.pushes} pushes with "
            f"{mc_episodes} Monte Carlo episodes",
            "lower {max_cells}, {samples_per_cell}, {refine_rounds}, {max_transitions}, "
            "{pushes} or {mc_episodes}",
            (
                "max_cells",
                "samples_per_cell",
                "refine_rounds",
                "max_transitions",
                "pushes",
                "mc_episodes",
            ),
        )
    return options, d


def check_box_size(box_size: Any, what: str = "box_size") -> float:
    """A box size (:data:`lowdim.analysis.mesh.BOX_SIZE`) as a float, or a
    :class:`~lowdim.params.ParamError` naming ``what``."""
    return check(BOX_SIZE, box_size, what)


class PolicyMeshStudy:
    """One policy under one push model: meshes at any box size, and a Monte Carlo check.

    The undisturbed run and the ``K`` push angles are fixed at construction (from ``seed``),
    so meshes at several box sizes and the Monte Carlo estimate all describe the same map.
    """

    def __init__(self, policy: LinearPolicy, options: MeshOptions) -> None:
        options = options.validated()
        if policy.n_obs != env_spec(options.env).obs_dim:
            raise ValueError(
                f"the policy takes {policy.n_obs} observations but {options.env} has "
                f"{env_spec(options.env).obs_dim}"
            )
        self.policy, self.options = policy, options
        self.task = env_spec(options.env).task
        self.defaults = mesh_defaults(self.task)
        started = time.perf_counter()
        self.nominal: NominalRun = nominal_run(
            policy,
            options.env,
            seed=options.seed,
            episodes=options.nominal_episodes,
            steps=options.nominal_steps,
            nthread=options.threads,
            rule=time_section(self.task, options.section_steps)
            if options.section == "time"
            else None,
        )
        self.angles = push_angles(options.pushes, np.random.default_rng([options.seed, 1]))
        self.map = PushedSectionMap(
            policy,
            options.env,
            self.nominal.rule,
            self.angles,
            float(options.magnitude),  # type: ignore[arg-type]
            period=self.nominal.period,
            push_steps=options.push_steps,
            nthread=options.threads,
        )
        self.nominal_wall_s = time.perf_counter() - started

    @property
    def env_steps(self) -> int:
        """Control steps simulated so far (summed over simulations): the undisturbed run and
        every section step of the meshes and Monte Carlo."""
        nominal = self.options.nominal_episodes * self.options.nominal_steps
        return int(nominal + self.map.env_steps)

    def mesh(
        self,
        box_size: float,
        *,
        max_cells: int = DEFAULT_MAX_CELLS,
        samples_per_cell: int | None = None,
        refine_rounds: int | None = None,
        min_failures: int = DEFAULT_MIN_FAILURES,
        max_transitions: int = DEFAULT_MAX_TRANSITIONS,
        on_sweep: Callable[[int, int, int], None] | None = None,
    ) -> Mesh:
        """The reachable mesh at ``box_size``; ``samples_per_cell`` and ``refine_rounds``
        ``None``: the task's defaults (:data:`ENV_DEFAULTS`); rounds are added until the rows
        hold ``min_failures`` failures, within ``max_transitions``
        (:func:`~lowdim.analysis.mesh.grow_mesh`)."""
        return grow_mesh(
            self.map,
            self.nominal.states,
            self.nominal.features,
            box_size,  # grow_mesh checks it (lowdim.analysis.mesh.BOX_SIZE)
            max_cells=max_cells,
            samples_per_cell=self.defaults.samples_per_cell
            if samples_per_cell is None
            else samples_per_cell,
            refine_rounds=self.defaults.refine_rounds if refine_rounds is None else refine_rounds,
            seed=self.options.seed,
            min_failures=min_failures,
            max_transitions=max_transitions,
            on_sweep=on_sweep,
        )

    def monte_carlo(
        self,
        *,
        episodes: int = DEFAULT_MC_EPISODES,
        max_steps: int = DEFAULT_MC_MAX_STEPS,
        confidence: float = 0.95,
    ) -> MonteCarlo:
        return monte_carlo(
            self.map,
            self.nominal.states,
            episodes=episodes,
            max_steps=max_steps,
            rng=np.random.default_rng([self.options.seed, 2]),
            confidence=confidence,
        )


def mesh_mfpt(
    policy: LinearPolicy,
    env: str,
    box_size: float,
    *,
    pushes: int = DEFAULT_PUSHES,
    magnitude: float | None = None,
    max_cells: int = DEFAULT_MAX_CELLS,
    samples_per_cell: int | None = None,
    seed: int = 0,
    threads: int | None = None,
    section: str = "gait",
    section_steps: int = DEFAULT_SECTION_STEPS,
    refine_rounds: int | None = None,
    min_failures: int = DEFAULT_MIN_FAILURES,
    max_transitions: int = DEFAULT_MAX_TRANSITIONS,
) -> tuple[int, float]:
    """``(cells, mfpt_mesh)`` of ``policy`` on ``env`` at ``box_size`` (no Monte Carlo).

    ``mfpt_mesh``: the absorbing chain's expected section steps to failure from the cells the
    undisturbed run starts in (``(I - Q) t = 1``), the quantity Monte Carlo measures;
    ``magnitude``, ``samples_per_cell`` and ``refine_rounds`` ``None`` are the task's defaults
    (:data:`ENV_DEFAULTS`). Raises ``ValueError`` for bad
    options or a policy that does not keep a gait undisturbed. Same arguments, same answer (bit
    for bit on one machine).
    """
    options = MeshOptions(
        env=env,
        pushes=pushes,
        magnitude=magnitude,
        seed=seed,
        threads=threads,
        section=section,
        section_steps=section_steps,
    )
    options, box_size = check_analysis_options(  # before simulating
        options,
        box_size,
        max_cells=max_cells,
        samples_per_cell=samples_per_cell,
        mc_episodes=0,
        refine_rounds=refine_rounds,
        min_failures=min_failures,
        max_transitions=max_transitions,
    )
    study = PolicyMeshStudy(policy, options)
    mesh = study.mesh(
        box_size,
        max_cells=max_cells,
        samples_per_cell=samples_per_cell,
        refine_rounds=refine_rounds,
        min_failures=min_failures,
        max_transitions=max_transitions,
    )
    return mesh.cells, mesh.summary.mfpt_linear


@dataclass
class MeshAnalysis:
    """What ``lowdim mesh-analysis`` reports: the mesh at the box size, Monte Carlo, a curve."""

    options: MeshOptions
    mesh: Mesh
    monte_carlo: MonteCarlo | None
    nominal: NominalRun
    curve: list[Mesh] = field(default_factory=list)  # meshes at the plot's box sizes
    wall_s: float = 0.0

    def agreement(self) -> bool | None:
        """Whether the mesh MFPT lies in the Monte Carlo interval (None without Monte Carlo)."""
        if self.monte_carlo is None:
            return None
        low, high = self.monte_carlo.interval
        return bool(low <= self.mesh.summary.mfpt_linear <= high)

    @property
    def ratio(self) -> float | None:
        """Mesh MFPT over Monte Carlo's (None without Monte Carlo or with an infinite one)."""
        mc = self.monte_carlo
        if mc is None or not (math.isfinite(mc.mean) and mc.mean > 0):
            return None
        return self.mesh.summary.mfpt_linear / mc.mean

    @property
    def beyond_model(self) -> bool:
        """Whether most mesh transitions or most Monte Carlo episodes blew up: the push is
        outside what the model can integrate, and the MFPTs describe that."""
        mc = self.monte_carlo
        return 2 * self.mesh.unstable > self.mesh.transitions or (
            mc is not None and 2 * mc.unstable_episodes > mc.episodes
        )

    def instability_note(self) -> str | None:
        """One line when simulations blew up (None if none did): how many of the Monte Carlo
        episodes and mesh transitions, and, when most did, that the push is outside the
        model's range."""
        from lowdim.envs.batch_env import instability_note

        counts = [(self.mesh.unstable, self.mesh.transitions, "mesh transitions")]
        if self.monte_carlo is not None:
            mc = self.monte_carlo
            counts.append((mc.unstable_episodes, mc.episodes, "Monte Carlo episodes"))
        return instability_note(counts, f"a push of {self.options.magnitude:g} N")

    def summary(self) -> dict[str, Any]:
        """The ``--json`` object (keys ``cells``, ``mfpt_mesh``, ``mfpt_monte_carlo``, ...)."""
        s, mesh, mc = self.mesh.summary, self.mesh, self.monte_carlo
        out: dict[str, Any] = {
            "env": self.options.env,
            "box_size": mesh.box_size,
            "pushes": self.options.pushes,
            "magnitude": self.options.magnitude,
            "push_steps": self.options.push_steps,
            "cells": mesh.cells,
            # fewer than MIN_INFORMATIVE_CELLS: the MFPT is a survival time, not the mesh's
            "informative": mesh.cells >= MIN_INFORMATIVE_CELLS,
            "samples_per_cell": mesh.samples_per_cell,
            "samples": mesh.samples,
            "refine_rounds": mesh.refine_rounds,
            "min_failures": mesh.min_failures,
            "mesh_coverage": mesh.coverage,
            "mesh_counted_failures": mesh.counted_failures,
            "mesh_resolved": mesh.resolved,
            "mfpt_mesh": s.mfpt_linear,
            "mfpt_linear": s.mfpt_linear,
            "mfpt_eigen": s.mfpt_eigen,
            "mfpt_quasi_stationary": s.mfpt_quasi_stationary,
            "lambda2": s.lambda2,
            "mesh_complete": mesh.complete,
            "mesh_outside": mesh.outside,
            "mesh_failures": mesh.failures,
            "mesh_transitions": mesh.transitions,
            "mesh_sweeps": mesh.sweeps,
            "mesh_wall_s": mesh.wall_s,
            "mfpt_monte_carlo": None if mc is None else mc.mean,
            "mfpt_monte_carlo_ci": None if mc is None else list(mc.interval),
            "mfpt_monte_carlo_se": None if mc is None else mc.se,
            "mesh_over_monte_carlo": self.ratio,
            "mesh_in_monte_carlo_interval": self.agreement(),
            "mc_episodes": 0 if mc is None else mc.episodes,
            "mc_censored": 0 if mc is None else mc.censored,
            "mc_max_steps": None if mc is None else mc.max_steps,
            "mc_wall_s": None if mc is None else mc.wall_s,
            # simulations that blew up (MuJoCo reset them), counted as failures: Monte Carlo
            # episodes, mesh transitions, and the two together
            "mc_unstable": 0 if mc is None else mc.unstable_episodes,
            "mesh_unstable": mesh.unstable,
            "unstable": mesh.unstable + (0 if mc is None else mc.unstable_episodes),
            "section": self.nominal.rule.description,
            "section_period_steps": self.nominal.period,
            "seed_states": len(self.nominal.states),
            "start_cells": int((mesh.start_weights > 0).sum()),
            "wall_s": self.wall_s,
        }
        if self.curve:
            out["curve"] = [
                {"box_size": m.box_size, "cells": m.cells, "mfpt_mesh": m.summary.mfpt_linear,
                 "mfpt_eigen": m.summary.mfpt_eigen, "complete": m.complete}
                for m in self.curve
            ]  # fmt: skip
        return out


def _refine_box(mesh: Mesh, tried: int) -> bool:
    """Whether the default box size is halved after ``mesh``: too few cells to be informative,
    halvings left, and the mesh neither capped nor out of transitions (a finer one would be
    too)."""
    return (
        mesh.cells < MIN_INFORMATIVE_CELLS
        and tried <= MAX_BOX_HALVINGS
        and mesh.complete
        and mesh.resolved
    )


def analyze(
    policy: LinearPolicy,
    options: MeshOptions,
    box_size: float | None = None,
    *,
    max_cells: int = DEFAULT_MAX_CELLS,
    samples_per_cell: int | None = None,
    mc_episodes: int = DEFAULT_MC_EPISODES,
    mc_max_steps: int = DEFAULT_MC_MAX_STEPS,
    curve_box_sizes: Sequence[float] = (),
    on_stage: Callable[[str], None] | None = None,
    on_sweep: Callable[[int, int, int], None] | None = None,
    refine_rounds: int | None = None,
    min_failures: int = DEFAULT_MIN_FAILURES,
    max_transitions: int = DEFAULT_MAX_TRANSITIONS,
) -> MeshAnalysis:
    """The whole analysis: mesh at ``box_size``, Monte Carlo (``mc_episodes`` 0: skipped), and
    meshes at ``curve_box_sizes`` for a plot. ``box_size`` ``None`` (like ``samples_per_cell``):
    the task's default, halved up to :data:`MAX_BOX_HALVINGS` times while the mesh has fewer
    than :data:`MIN_INFORMATIVE_CELLS` cells (the meshes tried are the result's ``curve``)."""
    started = time.perf_counter()
    options, d = check_analysis_options(
        options,
        box_size,
        max_cells=max_cells,
        samples_per_cell=samples_per_cell,
        mc_episodes=mc_episodes,
        mc_max_steps=mc_max_steps,
        refine_rounds=refine_rounds,
        min_failures=min_failures,
        max_transitions=max_transitions,
    )
    sizes = list(check_items(BOX_SIZE, list(curve_box_sizes), "curve_box_sizes", unique=False))
    say = on_stage or (lambda _: None)
    say("undisturbed run: section levels and seed states")
    study = PolicyMeshStudy(policy, options)
    say(f"mesh at box size {d:g}")
    grow = {
        "max_cells": max_cells,
        "samples_per_cell": samples_per_cell,
        "refine_rounds": refine_rounds,
        "min_failures": min_failures,
        "max_transitions": max_transitions,
        "on_sweep": on_sweep,
    }
    mesh = study.mesh(d, **grow)
    tried = [mesh]
    # the default box: halved while the mesh is too coarse to say more than Monte Carlo does
    while box_size is None and _refine_box(mesh, len(tried)):
        d /= 2
        say(f"{mesh.cells} cells (fewer than {MIN_INFORMATIVE_CELLS}): mesh at box size {d:g}")
        mesh = study.mesh(d, **grow)
        tried.append(mesh)
    mc = None
    if mc_episodes:
        say(f"Monte Carlo: {mc_episodes} episodes")
        mc = study.monte_carlo(episodes=mc_episodes, max_steps=mc_max_steps)
    curve = list(tried) if len(tried) > 1 else []
    done = {m.box_size for m in curve}
    for x in sizes:
        if x in done or x == d:
            if x == d and x not in done:
                curve.append(mesh)
            continue
        say(f"mesh at box size {x:g} (plot)")
        curve.append(study.mesh(x, **grow))
    return MeshAnalysis(
        options=study.options,
        mesh=mesh,
        monte_carlo=mc,
        nominal=study.nominal,
        curve=sorted(curve, key=lambda m: m.box_size),
        wall_s=time.perf_counter() - started,
    )

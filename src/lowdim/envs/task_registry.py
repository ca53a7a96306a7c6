"""The registry of tasks: every fact lowdim needs about a task, in one entry per task.

It imports only the specs' data (:mod:`lowdim.envs.spec_data`); a task's entry by any
spelling of its name (:func:`lowdim.envs.tasks.get_task`) is found above it, in
:mod:`lowdim.envs.tasks`, which re-exports this module's names.

A task is its Gymnasium v5 :class:`~lowdim.envs.specs.EnvSpec` (and, optionally, a v4 one)
plus the facts the rest of lowdim reads from here instead of lists of its own:

- ``baseline_post``: the post whose policy a seed's mesh runs continue from, and the
  robustness baseline (paper Table 1 footnote: Hopper's mesh runs start from its madogram
  policies; every other task from identity);
- ``section``: the Poincare section of mesh analysis (:mod:`lowdim.analysis.section`): the
  apex for Hopper and Walker2d, the thigh phase for HalfCheetah; ``None`` for a task without
  one (``lowdim mesh-analysis`` then takes ``--section time`` only);
- ``mesh_defaults``: the calibrated defaults of ``lowdim mesh-analysis`` (box size, samples
  per cell, push magnitude and why); ``None`` for a task without calibrated ones, which then
  meshes at :data:`UNCALIBRATED`'s box size and samples and needs ``--magnitude``.

Config validation, every command's ``--env``, the report's reader and the mesh analysis derive
from :data:`TASKS`, so a new task is one :func:`register_task` call, e.g. in a module named
with ``lowdim --import MODULE``::

    from dataclasses import replace
    from lowdim.envs import env_spec, register_task

    register_task(replace(env_spec("Hopper"), name="HeavyHopper", task="HeavyHopper",
                          healthy_reward=2.0))

The paper's facts (its numbers, Table 4's levels) stay keyed by task where they are
(:mod:`lowdim.report.paper_numbers`, :mod:`lowdim.robustness`); a task without them has none.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from lowdim.envs.spec_data import _V4, _V5, VERSIONS, EnvSpec


@dataclass(frozen=True)
class SectionRule:
    """Where the section is: ``sign * state[signal]`` crosses ``level`` upwards
    (:mod:`lowdim.analysis.section`).

    Columns index the state vector ``[qpos, qvel]``. ``level``/``gate_level`` ``None``: the mean
    of that column over the undisturbed run (:func:`lowdim.analysis.section.nominal_run`
    resolves them).
    """

    description: str
    signal: int
    sign: float = 1.0
    level: float | None = None
    gate: int | None = None  # the crossing counts only while state[gate] > gate_level
    gate_level: float | None = None
    flip_angle: float | None = None  # failure when |qpos[2]| exceeds it (HalfCheetah)
    every: int | None = None  # a time section: every ``every`` control steps, no signal

    def resolved(self, nominal: np.ndarray) -> SectionRule:
        """Levels left open, filled in with the means of the undisturbed ``(n, state)`` run."""
        if self.every is not None:
            return self
        level = self.level
        if level is None:  # the level is on sign * state[signal], like value()
            level = float(self.value(nominal).mean())
        gate_level = self.gate_level
        if self.gate is not None and gate_level is None:
            gate_level = float(nominal[:, self.gate].mean())
        return replace(self, level=level, gate_level=gate_level)

    def value(self, states: np.ndarray) -> np.ndarray:
        return self.sign * states[:, self.signal]


def apex_section(nq: int) -> SectionRule:
    """The apex section of a hopper or walker whose qvel starts at state column ``nq``."""
    return SectionRule(
        "apex: torso vertical velocity qvel[1] turns non-positive above the mean torso height",
        signal=nq + 1,
        sign=-1.0,
        level=0.0,
        gate=1,
    )


DEFAULT_REFINE_ROUNDS = 10
"""Occupation-weighted refinement rounds of a mesh (:func:`lowdim.analysis.mesh.grow_mesh`)."""


@dataclass(frozen=True)
class MeshDefaults:
    """Per task: the default box size (normalised units), samples per cell and push magnitude
    (N; ``None``: none calibrated, the caller must give one), and why."""

    box_size: float
    samples_per_cell: int
    magnitude: float | None
    note: str
    refine_rounds: int = DEFAULT_REFINE_ROUNDS


UNCALIBRATED = MeshDefaults(
    box_size=4.0,
    samples_per_cell=32,
    magnitude=None,
    note="no calibrated defaults: the box size and samples of most tasks, and no push magnitude",
)
"""The mesh defaults of a task registered without its own (:attr:`Task.mesh_defaults`)."""


@dataclass(frozen=True)
class Task:
    """One task's entry (module docstring); :attr:`name` is the v5 spec's ``task``."""

    spec: EnvSpec
    v4: EnvSpec | None = None
    baseline_post: str = "identity"
    section: SectionRule | None = None
    mesh_defaults: MeshDefaults | None = None

    @property
    def name(self) -> str:
        return self.spec.task

    @property
    def mesh(self) -> MeshDefaults:
        """The mesh defaults to use: the calibrated ones, else :data:`UNCALIBRATED`."""
        return self.mesh_defaults or UNCALIBRATED

    def specs(self) -> tuple[EnvSpec, ...]:
        return (self.spec,) if self.v4 is None else (self.spec, self.v4)


TASKS: dict[str, Task] = {}
"""Every registered task by name, in registration order (the paper's three first)."""
_TASK_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,39}")


BUILTIN_TASKS: frozenset[str] = frozenset()  # sealed below, once the built-ins are in


def register_task(
    spec: EnvSpec,
    *,
    v4: EnvSpec | None = None,
    baseline_post: str = "identity",
    section: SectionRule | None = None,
    mesh_defaults: MeshDefaults | None = None,
    replace: bool = False,
) -> Task:
    """Register ``spec`` (Gymnasium v5 semantics: ``version`` 5, ``name == task``) and,
    optionally, its ``v4`` spec (``name`` ``"<task>-v4"``); the other arguments are the task's
    facts (module docstring). Registering a plugin's name again replaces its entry; a built-in
    task only with ``replace=True``, which says so on stderr and in every run's config.json and
    store's manifest (:func:`lowdim.plugins.replaced_builtin`). Raises ``ValueError`` for an
    entry that cannot work."""
    name = spec.task
    if not isinstance(name, str) or not _TASK_NAME.fullmatch(name) or spec.name != name:
        raise ValueError(
            f"a task needs a name of letters, digits and '_' (at most 40, a letter first) and "
            f"spec.name == spec.task, got name {spec.name!r}, task {spec.task!r}"
        )
    if spec.version != VERSIONS[0]:
        raise ValueError(f"{name}: spec is the v{VERSIONS[0]} entry, got version {spec.version}")
    if v4 is not None and (v4.task != name or v4.version != 4 or v4.name != f"{name}-v4"):
        raise ValueError(f"{name}: v4 must be {name}-v4's spec (task {name!r}, version 4)")
    if not isinstance(baseline_post, str) or not baseline_post:
        raise ValueError(f"{name}: baseline_post must name a post-processor")
    if name in BUILTIN_TASKS and not replace:  # a plugin would take over every result's task
        raise ValueError(
            f"{name} is one of lowdim's built-in tasks and cannot be registered again; "
            "register yours under another name (or pass replace=True, which every result records)"
        )
    if name in BUILTIN_TASKS:
        from lowdim.plugins import replaced_builtin

        replaced_builtin("task", name)
    task = Task(spec, v4, baseline_post, section, mesh_defaults)
    TASKS[name] = task
    return task


def task_names() -> tuple[str, ...]:
    """Every registered task, in registration order."""
    return tuple(TASKS)


def v4_task_names() -> tuple[str, ...]:
    """The registered tasks offered in Gymnasium v4 too."""
    return tuple(name for name, task in TASKS.items() if task.v4 is not None)


def store_env_names() -> tuple[str, ...]:
    """The environment names a results store may hold: each task, its ``-v5`` spelling, and
    its ``-v4`` where offered (exact case)."""
    out: list[str] = []
    for name, task in TASKS.items():
        out += [name, f"{name}-v5"] + ([f"{name}-v4"] if task.v4 is not None else [])
    return tuple(out)


class _LiveMapping(Mapping):
    """A read-only mapping computed from :data:`TASKS` at each use, so a module-level name
    (``lowdim.analysis.ENV_DEFAULTS``) includes a task registered after its import."""

    def __init__(self, build, label: str) -> None:
        self._build, self._label = build, label

    def __getitem__(self, key):
        return self._build()[key]

    def __iter__(self) -> Iterator:
        return iter(self._build())

    def __len__(self) -> int:
        return len(self._build())

    def __repr__(self) -> str:
        return f"{self._label}{self._build()!r}"


def live_mapping(build, label: str) -> Mapping:
    """A :class:`Mapping` view of ``build()`` (a function of the registry), read at each use."""
    return _LiveMapping(build, label)


class _LiveNames(Sequence):
    def __init__(self, build, label: str) -> None:
        self._build, self._label = build, label

    def __getitem__(self, i):  # type: ignore[override]
        return self._build()[i]

    def __len__(self) -> int:
        return len(self._build())

    def __contains__(self, name: object) -> bool:
        return name in self._build()

    def __repr__(self) -> str:
        return f"{self._label}{self._build()}"


REGISTERED_TASKS: Sequence[str] = _LiveNames(task_names, "REGISTERED_TASKS")
"""Every registered task (a live view of :data:`TASKS`'s names)."""


# ------------------------------------------------------------------------- the built-in tasks

# Mesh defaults, chosen by experiment on this project's 2-core machine, so that Monte
# Carlo fails in tens of section steps (seconds to measure) and the default mesh, refined from
# its own occupation measure, comes within 1.3x of it in a minute or a few:
# HalfCheetah (shipped identity seeds 0-3): 150 N for one control step. At 100 N seed 3 lasted
# 903 cycles (seeds 0-2: 27-64); at 150 N Monte Carlo gives 14-90 cycles.
# Walker2d (shipped identity, `lowdim train --env Walker2d --epochs 100 --seed 0`): 700 N;
# Monte Carlo 52.1 [45.4, 60.2] steps, mesh 43.1 (57 cells).
# Hopper (shipped madogram seeds 0-1, `lowdim train --env Hopper --post madogram --epochs 100
# --seed k`, both hopping, and lower-mesh continued 100 epochs from seed 0 with N 16, b 8, as
# the study trains it): 200 N; Monte Carlo 55.6, 14.8 and 138 hops. At 30 N seed 0 outlived a
# one-hour Monte Carlo; at 400 N it fell in 10. 64 samples per cell: at 32 the lower-mesh
# policy's mesh, whose six cells see a failure in about 1 of 140 steps, gave 0.72x Monte Carlo
# (64: 1.07x, 128: 0.92x): the refined rows need enough failures among their samples.
# Box size 4 in every task: the rows are weighted by the chain's occupation measure, which makes
# the mesh's MFPT right at any box size given enough samples (lowdim.analysis.mesh), so the box
# only trades cells (a few dozen here) against samples per cell.
# Sections: state columns are qpos then qvel; Hopper nq = 6, Walker2d and HalfCheetah nq = 9.
register_task(
    _V5["HalfCheetah"],
    v4=_V4["HalfCheetah"],
    section=SectionRule(
        "gait phase: back thigh angle qpos[3] crosses its undisturbed mean upwards",
        signal=3,
        flip_angle=1.0,
    ),
    mesh_defaults=MeshDefaults(
        box_size=4.0,
        samples_per_cell=32,
        magnitude=150.0,
        note="shipped identity seeds 0-3: Monte Carlo MFPT 14-90 gait cycles, mesh within 1.3x",
    ),
)
register_task(
    _V5["Hopper"],
    v4=_V4["Hopper"],
    baseline_post="madogram",  # paper Table 1 footnote
    section=apex_section(6),
    mesh_defaults=MeshDefaults(
        box_size=4.0,
        samples_per_cell=64,
        magnitude=200.0,
        note="shipped madogram seeds 0-1 and a lower-mesh policy: Monte Carlo MFPT 15-138 "
        "hops, mesh within 1.3x",
    ),
)
register_task(
    _V5["Walker2d"],
    v4=_V4["Walker2d"],
    section=apex_section(9),
    mesh_defaults=MeshDefaults(
        box_size=4.0,
        samples_per_cell=32,
        magnitude=700.0,
        note="shipped identity policy: Monte Carlo MFPT 52 steps, mesh 43 (57 cells)",
    ),
)
for _name in ("Swimmer", "Ant", "Humanoid"):
    register_task(_V5[_name], v4=_V4.get(_name))

BUILTIN_TASKS: frozenset[str] = frozenset(TASKS)
"""The tasks lowdim ships: :func:`register_task` refuses to replace them."""

"""A task's spec by name: :func:`env_spec` and :func:`canonical_env_name` take any spelling of
a registered task (``"hopper"``, ``"Hopper-v5"``, ``"Hopper-v4"``) or a ``gym:<id>``.

Finding a name needs both registries (the tasks, :mod:`lowdim.envs.task_registry`; Gymnasium's
ids, :mod:`lowdim.envs.gym_env`), so it sits above them; the specs themselves are data
(:mod:`lowdim.envs.spec_data`), which this module re-exports, so ``from lowdim.envs.specs import
EnvSpec, load_model, ...`` reads them as before.
"""

from __future__ import annotations

import re
from collections.abc import Sequence

from lowdim.envs.gym_env import canonical_gym_name, gym_spec
from lowdim.envs.gym_names import is_gym_name
from lowdim.envs.spec_data import (
    ENV_NAMES,
    TASK_NAMES,
    V4_TASKS,
    VERSIONS,
    EnvSpec,
    asset_path,
    known_mujoco_warnings_dropped,
    load_model,
)
from lowdim.envs.task_registry import TASKS

__all__ = [
    "ENV_NAMES",
    "TASK_NAMES",
    "V4_TASKS",
    "VERSIONS",
    "EnvSpec",
    "asset_path",
    "canonical_env_name",
    "env_spec",
    "known_mujoco_warnings_dropped",
    "load_model",
]


def canonical_env_name(name: str, tasks: Sequence[str] | None = None) -> str:
    """``"hopper-v5"`` -> ``"Hopper"``, ``"hopper-v4"`` -> ``"Hopper-v4"``: case-insensitive.

    ``tasks`` are the tasks the caller takes: by default every registered task
    (:data:`lowdim.envs.tasks.TASKS`: the six built-in ones, :data:`TASK_NAMES`, and any a
    plugin registered with :func:`~lowdim.envs.tasks.register_task`), which every command
    takes. No suffix or ``-v5`` is Gymnasium v5 (named by the task alone, so names saved before
    v4 existed keep their meaning); ``-v4`` is v4, offered for the tasks registered with a v4
    spec only (:data:`V4_TASKS` of the built-in ones). Raises ``ValueError`` listing the valid
    names for anything else, and saying so for the ``-v4`` of a v5-only task.
    """
    if is_gym_name(name):  # the general path: any Gymnasium id with Box spaces (gym_env)
        return canonical_gym_name(name)
    registered = tuple(TASKS)
    tasks = registered if tasks is None else tuple(tasks)
    v4_tasks = [task for task in registered if TASKS[task].v4 is not None]
    text = str(name).strip()
    match = re.fullmatch(r"(?P<task>.+?)(?:-v(?P<version>\d+))?", text.lower())
    known = None
    if match is not None:
        version = int(match["version"] or VERSIONS[0])
        known = next((task for task in registered if task.lower() == match["task"]), None)
        if known is not None and version in VERSIONS[1:] and known not in v4_tasks:
            raise ValueError(
                f"{text!r}: lowdim offers {known} in Gymnasium v{VERSIONS[0]} only (name it "
                f"{known!r} or '{known}-v{VERSIONS[0]}'); -v{version} exists for "
                f"{', '.join(v4_tasks)}"
            )
        if known in tasks and version in VERSIONS:
            return known if version == VERSIONS[0] else f"{known}-v{version}"
    offered = [task for task in tasks if task in v4_tasks]
    note = f", '-v4' selects Gymnasium v4 for {', '.join(offered)}" if offered else ""
    hint = (
        "; a task a module of yours registers needs lowdim --import MODULE; any Gymnasium "
        "environment with Box spaces is gym:<id>, e.g. gym:Pendulum-v1"
    )
    if known is not None and known not in tasks:
        hint = (
            f"; {known} is one of lowdim's batched tasks (BatchEnv, rollout, bench rollout) "
            "but not one this takes yet"
        )
    raise ValueError(
        f"unknown environment {text!r}; valid names are {', '.join(tasks)} "
        f"(case-insensitive; an optional '-v5' suffix is accepted{note}){hint}"
    )


def env_spec(name: str) -> EnvSpec:
    """The :class:`EnvSpec` of ``name``: any spelling :func:`canonical_env_name` accepts (any
    registered task); for ``gym:<id>``, its :class:`~lowdim.envs.gym_env.GymSpec` (name, task,
    obs_dim, act_dim), which is all a caller on the general path reads."""
    if is_gym_name(name):
        return gym_spec(name)  # type: ignore[return-value]

    canonical = canonical_env_name(name)
    task = TASKS[canonical.split("-v")[0]]
    return task.spec if canonical == task.name else task.v4  # type: ignore[return-value]

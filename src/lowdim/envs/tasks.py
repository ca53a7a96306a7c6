"""Tasks by name: a task's entry (:func:`get_task`) and baseline post (:func:`baseline_post`)
for any spelling of its name, and, re-exported, the registry of tasks itself
(:mod:`lowdim.envs.task_registry`: :data:`TASKS`, :func:`register_task`, ...), so ``from
lowdim.envs.tasks import TASKS, register_task`` reads it as before.

A name is resolved by :func:`lowdim.envs.specs.canonical_env_name`, which reads the registry,
so these two functions sit above both.
"""

from __future__ import annotations

from lowdim.envs.gym_names import is_gym_name
from lowdim.envs.specs import canonical_env_name
from lowdim.envs.task_registry import (
    DEFAULT_REFINE_ROUNDS,
    REGISTERED_TASKS,
    TASKS,
    UNCALIBRATED,
    MeshDefaults,
    SectionRule,
    Task,
    apex_section,
    live_mapping,
    register_task,
    store_env_names,
    task_names,
    v4_task_names,
)

__all__ = [
    "DEFAULT_REFINE_ROUNDS",
    "REGISTERED_TASKS",
    "TASKS",
    "UNCALIBRATED",
    "MeshDefaults",
    "SectionRule",
    "Task",
    "apex_section",
    "baseline_post",
    "get_task",
    "live_mapping",
    "register_task",
    "store_env_names",
    "task_names",
    "v4_task_names",
]


def get_task(env: str) -> Task:
    """The entry of ``env``: any spelling :func:`~lowdim.envs.canonical_env_name` accepts;
    ``ValueError`` for a ``gym:<id>`` environment, which has none (no section, no push body)."""
    name = canonical_env_name(env)
    if is_gym_name(name):
        raise ValueError(
            f"{name[:80]} is a Gymnasium environment, not one of lowdim's tasks "
            f"({', '.join(TASKS)}): this needs a task's entry (its Poincare section, push body "
            "and calibrated defaults)"
        )
    return TASKS[name.split("-v")[0]]


def baseline_post(env: str) -> str:
    """The post whose policies ``env``'s mesh runs continue from (:attr:`Task.baseline_post`);
    ``identity`` for a ``gym:<id>`` environment (the general path has no task entry)."""
    if is_gym_name(env):
        return "identity"
    return get_task(env).baseline_post

"""The names of the general path, ``gym:<id>``: what names one, and its Gymnasium id.

A predicate on strings, which every layer of :mod:`lowdim.envs` asks (the task registry, the
name resolution, the physics back ends), so it imports nothing; what a ``gym:<id>`` *is* (its
spaces, :func:`lowdim.envs.gym_env.gym_spec`) needs Gymnasium and lives in
:mod:`lowdim.envs.gym_env`, which re-exports these names.
"""

from __future__ import annotations

GYM_PREFIX = "gym:"
"""The prefix of an environment name on the general path: ``gym:<Gymnasium id>``."""


def is_gym_name(name: object) -> bool:
    """Whether ``name`` names the general path (``gym:<id>``, prefix in any case)."""
    return isinstance(name, str) and name.strip()[: len(GYM_PREFIX)].lower() == GYM_PREFIX


def gym_id(name: str) -> str:
    """The Gymnasium id of ``gym:<id>`` (case kept: Gymnasium's ids are case-sensitive)."""
    return name.strip()[len(GYM_PREFIX) :].strip()

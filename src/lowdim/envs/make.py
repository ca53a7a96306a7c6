"""The batch of simulations for a name and a back end: :func:`make_env`, the top of
:mod:`lowdim.envs`.

It picks the path (:class:`~lowdim.envs.GymEnv` for ``gym:<id>``, else the fast path's
:class:`~lowdim.envs.BatchEnv`) on a registered physics back end (:mod:`lowdim.envs.physics`),
so it needs both envs and the registry, and sits above them all.
"""

from __future__ import annotations

from typing import Any

from lowdim.envs.gym_env import GymEnv
from lowdim.envs.gym_names import is_gym_name
from lowdim.envs.physics import DEFAULT_PHYSICS, get_physics
from lowdim.envs.specs import env_spec


def make_env(
    name: str,
    nsim: int,
    nthread: int | None = None,
    *,
    push_body: str | None = None,
    physics: str = DEFAULT_PHYSICS,
    device: str = "cpu",
) -> Any:
    """The batch of ``nsim`` simulations of ``name``: a :class:`GymEnv` for ``gym:<id>`` (its
    ``push_body``: the body pushes act on; where the back end runs ``gym_ids``), else the fast
    path's :class:`~lowdim.envs.BatchEnv` (every registered task; pushes act on its torso,
    ``push_body`` must be that or None) on the registered back end ``physics``
    (:mod:`lowdim.envs.physics`), on ``device``."""
    backend = get_physics(physics)
    backend.check_task(name)
    if is_gym_name(name):
        return GymEnv(name, nsim, nthread, push_body=push_body)
    if push_body is not None:
        check_task_push_body(name, push_body)
    from lowdim.envs import BatchEnv  # the package's name, which tests replace to catch runs

    return BatchEnv(name, nsim, nthread=nthread, physics=backend.name, device=device)


def check_task_push_body(name: str, body: str) -> None:
    """A registered task pushes its torso: ``--push-body`` may only name that body."""
    torso = env_spec(name).torso_body
    if body != torso:
        raise ValueError(
            f"{name} is pushed on its {torso!r} (lowdim's task); --push-body {body[:40]!r} is "
            f"for gym:<id> environments (leave it out, or give {torso!r})"
        )

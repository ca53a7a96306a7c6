"""Batched MuJoCo locomotion with the exact semantics of Gymnasium v5 (HalfCheetah, Hopper,
Walker2d, the paper's three tasks, :data:`ENV_NAMES`; and Swimmer, Ant, Humanoid: all six are
:data:`TASK_NAMES`) or, for the paper's three named with a ``-v4`` suffix, of Gymnasium v4 (the
v2-era models the paper's authors used), built on ``mujoco.batch``.

- :mod:`~lowdim.envs.specs`: each task's constants per version, and its XML loaded from
  Gymnasium's package.
- :mod:`~lowdim.envs.tasks`: the registry of tasks (:func:`register_task`): each task's specs
  and the facts other modules read about it (baseline post, Poincare section, mesh defaults).
- :class:`BatchEnv`: ``nsim`` simulations stepped together on a thread pool; terminated ones
  stop stepping (``active``); results are independent of the thread count.
- :class:`GymEnv` (:mod:`~lowdim.envs.gym_env`): the general path, ``gym:<id>``: any Gymnasium
  environment with 1-D Box spaces behind the same interface; :func:`make_env` picks the path.
- :func:`rollout`: closed-loop rollouts of ``nsim`` linear policies at once (returns, lengths,
  optional recorded states), with optional action/observation noise and pushes (:class:`Push`).

The modules form layers, each importing only those below it (no import circle; the test
``tests/test_import_graph.py`` keeps it so). From the bottom: ``gym_names`` (what names a
``gym:<id>``), ``checks`` (shared argument checks), ``spec_data`` (the specs as data),
``warp_physics`` and ``disturbances``; ``task_registry``; ``gym_env``; ``specs`` (a spec by
name), ``tasks`` (a task by name) and ``rollout_common`` (what both rollout loops share);
``warp_rollout``; ``physics`` (the back ends' registry); ``batch_env``; ``rollout``,
``memory`` and ``bench``; ``make`` (:func:`make_env`) at the top.

Typical use (ARS evaluates 2N perturbed policies per epoch)::

    env = BatchEnv("Hopper", nsim=len(W), nthread=2)
    res = rollout(env, W, b, mean, std, steps=1000, rng=np.random.default_rng(0))
    res.returns, res.lengths, res.steps_taken
"""

from lowdim.envs.batch_env import BatchEnv
from lowdim.envs.disturbances import Push
from lowdim.envs.gym_env import GymEnv, GymSpec
from lowdim.envs.make import make_env
from lowdim.envs.rollout import Rollout, rollout
from lowdim.envs.rollout_common import RolloutOptions
from lowdim.envs.specs import (
    ENV_NAMES,
    TASK_NAMES,
    VERSIONS,
    EnvSpec,
    canonical_env_name,
    env_spec,
)
from lowdim.envs.tasks import (
    TASKS,
    MeshDefaults,
    SectionRule,
    Task,
    baseline_post,
    get_task,
    register_task,
    task_names,
)

__all__ = [
    "ENV_NAMES",
    "TASKS",
    "TASK_NAMES",
    "VERSIONS",
    "BatchEnv",
    "EnvSpec",
    "GymEnv",
    "GymSpec",
    "MeshDefaults",
    "Push",
    "Rollout",
    "RolloutOptions",
    "SectionRule",
    "Task",
    "baseline_post",
    "canonical_env_name",
    "env_spec",
    "get_task",
    "make_env",
    "register_task",
    "rollout",
    "task_names",
]

"""The grid of an experiment: which tasks a config asks for, and what each depends on.

:func:`build_grid` expands an :class:`~lowdim.experiment.config.ExperimentConfig` into three
stages, as the paper ran them (Section 3.4), and an optional fourth beyond the paper (the tasks
themselves are :mod:`lowdim.experiment.stages`):

1. **train** (one per env x post x seed, each env running ``config.posts_for(env)``). identity,
   madogram and variogram train from scratch for ``train.scratch_epochs``; the continued posts
   (lower-mesh, upper-mesh, correlation, mle) continue for ``train.mesh_epochs`` from the same
   seed's ``MESH_INIT_POST[env]`` run (identity; Hopper: madogram), so they depend on it. With
   ``train.shipped_identity`` an identity or baseline run whose policy ships with the package is
   *installed*, not trained (:func:`~lowdim.experiment.stages.shipped_policy`).
2. **evaluate** (one per trained policy and kind): ``none`` is the undisturbed evaluation
   (``evaluation.episodes`` x ``evaluation.steps``, returns over ``return_steps``), ``table2``
   the same policy under Table 2's noise on 1000-step rollouts.
3. **robustness** (one per env x disturbance): calibrate the disturbance level on the env's
   baseline policies (every seed) to about ``target`` failures, then measure every post's
   policies at that level (and at the paper's Table 4 level). It depends on every training run
   of its env.
4. **mesh analysis** (only with ``mesh_analysis.enabled``; one per env x seed x post in
   {baseline, lower-mesh} that the env runs): the reachable mesh of the policy under pushes,
   its cells and MFPT at each of ``mesh_analysis.box_sizes``, and a Monte Carlo MFPT of the
   same pushed map. It depends on its training run.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from lowdim.experiment.config import ExperimentConfig, mesh_analysis_posts
from lowdim.experiment.stages import (
    SHIPPED_EPOCHS,
    EvalTask,
    MeshAnalysisTask,
    RobustnessTask,
    TrainTask,
    shipped_policy,
    trains_like_paper,
)
from lowdim.postprocess import continued_posts

STAGES = ("train", "evaluate", "robustness", "mesh_analysis")
"""The stages in the order they run (a task depends only on tasks of earlier stages)."""


@dataclass
class Grid:
    train: list[TrainTask]
    evaluations: list[EvalTask]
    robustness: list[RobustnessTask]
    mesh_analysis: list[MeshAnalysisTask] = field(default_factory=list)

    def stage(self, name: str) -> list[Any]:
        """The tasks of stage ``name`` (one of :data:`STAGES`)."""
        return {
            "train": self.train,
            "evaluate": self.evaluations,
            "robustness": self.robustness,
            "mesh_analysis": self.mesh_analysis,
        }[name]

    def tasks(self) -> list[Any]:
        """Every task, stage by stage (so each after those it depends on)."""
        return [t for name in STAGES for t in self.stage(name)]

    def width(self) -> int:
        """Training runs that can run at once: the wider of the runs from scratch and the runs
        that continue them (shipped runs are not trained), at least 1."""
        trained = [t for t in self.train if t.shipped is None]
        return max(
            sum(1 for t in trained if t.init_post is None),
            sum(1 for t in trained if t.init_post is not None),
            1,
        )


def shipped_posts(config: ExperimentConfig, env: str) -> tuple[str, ...]:
    """The posts whose runs ``train.shipped_identity`` installs where shipped: identity and
    the env's baseline (the robustness baseline and mesh runs' start; Hopper: madogram)."""
    return tuple(dict.fromkeys(("identity", config.mesh_init_post(env))))


def build_grid(config: ExperimentConfig) -> Grid:
    """Every task of ``config``; training runs are listed with each run after those it
    depends on."""
    train: list[TrainTask] = []
    every = dict.fromkeys(p for env in config.envs for p in config.posts_for(env))
    continued = continued_posts()
    ordered = [p for p in every if p not in continued] + [p for p in every if p in continued]
    shipped_ok = config.train.shipped_identity and trains_like_paper(config.profile)
    for post in ordered:
        for env in config.envs:
            if post not in config.posts_for(env):
                continue
            for seed in config.seeds:
                task = TrainTask(env, post, seed, config.train.scratch_epochs)
                if post in continued:
                    task = replace(
                        task, epochs=config.train.mesh_epochs, init_post=config.mesh_init_post(env)
                    )
                elif shipped_ok and post in shipped_posts(config, env):
                    path = shipped_policy(env, seed, post)
                    if path is not None:
                        task = replace(task, shipped=path, epochs=SHIPPED_EPOCHS)
                train.append(task)
    kinds = ["none"] + (["table2"] if config.evaluation.table2 else [])
    evaluations = [EvalTask(t.env, t.post, t.seed, k) for t in train for k in kinds]
    robustness = [
        RobustnessTask(env, d, config.mesh_init_post(env), config.posts_for(env), config.seeds)
        for env in config.envs
        for d in config.robustness.disturbances
    ]
    mesh_analysis = []
    if config.mesh_analysis.enabled:
        mesh_analysis = [
            MeshAnalysisTask(env, post, seed)
            for env in config.envs
            for post in mesh_analysis_posts(config, env)
            for seed in config.seeds
        ]
    return Grid(train, evaluations, robustness, mesh_analysis)

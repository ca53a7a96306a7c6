"""The tasks of an experiment's grid: one protocol for training, evaluating, disturbing, meshing.

Every task is a small frozen dataclass (so any process, or a Ray worker, can be handed one) with

- ``stage``: ``train``, ``evaluate``, ``robustness`` or ``mesh_analysis``;
- ``key`` (unique in the grid) and ``deps``: the keys of the training runs it reads;
- ``done(store)``: its output is in the store (whole: :mod:`lowdim.experiment.store` reads
  every file as untrusted), so a finished task is skipped on resume;
- ``run(store, threads)``: do it and write its output into the store; returns a few facts for
  the manifest (a training run: the epoch it resumed from);
- ``env_steps(store)``: what its output says it simulated (for the manifest's throughput).

A :class:`TrainTask` runs :func:`lowdim.run.train` on its run folder (``resume=True``: exactly
where a killed run stopped) while it holds the run's lock, whoever calls it: the local back end's
child processes and Ray's workers call the same ``run``. With ``train.lockstep`` the local back
end trains an env's ready runs together instead (:func:`train_group`), with the same result.
The measuring tasks compute their numbers with the library
(:func:`lowdim.evaluate.evaluate_policy`, :mod:`lowdim.robustness`, :mod:`lowdim.analysis`) and
hand them to the store layer, which owns the files and the row format.
Which tasks exist and what they depend on is :func:`lowdim.experiment.grid.build_grid`'s business;
when and where they run is :mod:`lowdim.experiment.scheduler`'s.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path
from typing import Any, ClassVar, Protocol

import numpy as np

from lowdim.experiment import store as layout
from lowdim.experiment.store import Store
from lowdim.profile import PRESETS, TABLE2_ACTION_STD, TABLE2_OBS_STD, Profile

TABLE2_STEPS = 1000
"""Table 2's rollouts are 1000 steps long (returns and dimensions over the same rollout)."""

SHIPPED_EPOCHS = 100
SHIPPED_COMMAND = "lowdim train --env {env} --post {post} --epochs 100 --seed {seed}"
"""How the shipped policies were made (paper profile, default ARS: N 50, b 20)."""

TRAINING_SWITCHES = ("ars_step", "normalizer", "train_clip_actions", "env_version")
"""Profile switches that change what training produces; a shipped policy (trained under the
paper profile) stands in for a run only when they all have the paper preset's values."""

Key = tuple[Any, ...]


class GridTask(Protocol):
    """What the scheduler and both executors know of a task (module docstring)."""

    stage: ClassVar[str]

    @property
    def key(self) -> Key: ...

    @property
    def deps(self) -> tuple[Key, ...]: ...

    @property
    def label(self) -> str: ...

    def done(self, store: Store) -> bool: ...

    def run(self, store: Store, threads: int | None = None) -> dict[str, Any]: ...

    def env_steps(self, store: Store) -> int: ...


# ------------------------------------------------------------------------------- training


def shipped_policy(env: str, seed: int, post: str = "identity") -> Path | None:
    """The ``post`` policy of ``env`` and ``seed`` shipped as package data, or None (always
    for a ``gym:<id>``: none ships, its runs train from scratch)."""
    from lowdim.envs.gym_env import is_gym_name

    if is_gym_name(env):
        return None
    path = Path(str(files("lowdim") / "data" / f"{env.lower()}-{post}-seed{seed}.npz"))
    return path if path.is_file() else None


def shipped_metrics(policy: Path) -> Path | None:
    """The ``metrics.csv`` of the training run that made a shipped policy, or None (shipped
    beside it as ``<name>.metrics.csv``), so the learning curves show its epochs too."""
    path = Path(policy).with_suffix(".metrics.csv")
    return path if path.is_file() else None


def trains_like_paper(profile: Profile) -> bool:
    """Whether a run under ``profile`` trains as the shipped policies were trained."""
    return all(getattr(profile, s) == PRESETS["paper"][s] for s in TRAINING_SWITCHES)


def run_name(task: TrainTask) -> str:
    """The run's name in ``DIR/.locks`` and ``DIR/logs``."""
    return f"{layout.env_folder(task.env)}-{task.post}-seed{task.seed}"


@dataclass(frozen=True)
class TrainTask:
    env: str
    post: str
    seed: int
    epochs: int
    init_post: str | None = None  # the run this one continues from (mesh posts)
    shipped: Path | None = None  # a shipped policy installed instead of training

    stage: ClassVar[str] = "train"

    @property
    def key(self) -> Key:
        return ("train", self.env, self.post, self.seed)

    @property
    def deps(self) -> tuple[Key, ...]:
        if self.init_post is None:
            return ()
        return (("train", self.env, self.init_post, self.seed),)

    @property
    def label(self) -> str:
        return f"{self.env} {self.post} seed {self.seed}"

    def folder(self, store: Store) -> Path:
        return layout.run_dir(store.root, self.env, self.post, self.seed)

    def train_config(self, store: Store) -> Any:
        """The :class:`lowdim.run.TrainConfig` of this run (shipped: the one that made it)."""
        from lowdim.ars import ARSConfig
        from lowdim.run import TrainConfig

        config = store.config
        if self.shipped is not None:
            return TrainConfig(
                env=self.env,
                post=self.post,
                epochs=SHIPPED_EPOCHS,
                seed=self.seed,
                ars=ARSConfig(directions=Profile("paper").directions),
                profile=Profile("paper"),
            )
        init = None
        if self.init_post is not None:
            root = Path(store.root).resolve()
            init = str(layout.run_dir(root, self.env, self.init_post, self.seed))
        return TrainConfig(
            env=self.env,
            post=self.post,
            epochs=self.epochs,
            seed=self.seed,
            init=init,
            ars=config.ars,
            checkpoint_every=config.train.checkpoint_every,
            profile=config.profile,
            physics=config.train.physics,
        )

    def done(self, store: Store) -> bool:
        return layout.run_finished(self.folder(store), self.train_config(store))

    def prepare(self, store: Store) -> None:
        """Write the run's ``config.json`` (what :meth:`run` trains), or install the shipped
        policy. A folder holding another run's config is refused. The driver calls it, so a
        refusal comes before any work."""
        from lowdim._io import safe_dir

        folder = self.folder(store)
        wanted = self.train_config(store)
        safe_dir(store.root, folder)  # every level a real folder of the store's, not a link
        layout.check_run_config(folder, wanted)
        if self.shipped is not None:
            command = SHIPPED_COMMAND.format(env=self.env, post=self.post, seed=self.seed)
            metrics = shipped_metrics(self.shipped)
            layout.install_shipped_run(
                folder, wanted, self.shipped, command, metrics, root=store.root
            )
            return
        from lowdim.run import RunFolder

        run = RunFolder(folder)
        if not run.exists():
            run.write_config(wanted)

    def run(self, store: Store, threads: int | None = None, device: str = "cpu") -> dict[str, Any]:
        """Train (or resume) the run to its epochs while holding its lock, which waits for any
        other process still training the folder (an orphan of a killed reproduce); ``device``:
        where the warp back end simulates (``train.physics``)."""
        from lowdim import run as training

        folder = self.folder(store)
        config = self.train_config(store)
        with layout.run_lock(store.root, run_name(self)):
            resumed_from = 0
            run = training.RunFolder(folder)
            if run.checkpoint_path.is_file():
                resumed_from = run.load_checkpoint(env=config.env).epoch
            state = training.train(config, folder, resume=True, threads=threads, device=device)
        return {"resumed_from": resumed_from, "epochs": state.epoch}

    def env_steps(self, store: Store) -> int:
        """Env-steps its metrics record (0 for a shipped run: nothing was simulated here,
        though it ships the metrics of the run that made it)."""
        if self.shipped is not None:
            return 0
        return layout.run_timesteps(self.folder(store))

    def epochs_done(self, store: Store) -> int:
        """Epochs its metrics record (cheap: counts lines; for the progress display)."""
        from lowdim._io import open_regular

        try:
            with os.fdopen(open_regular(self.folder(store) / "metrics.csv"), "rb") as f:
                return min(self.epochs, max(0, sum(1 for _ in f) - 1))
        except OSError:
            return 0


def train_group(
    store: Store, tasks: Sequence[TrainTask], threads: int | None = None, device: str = "cpu"
) -> list[Any]:
    """Train (or resume) the runs ``tasks`` of one env in lockstep
    (:func:`lowdim.lockstep.train_lockstep`: one batched rollout per epoch, each run's folder
    bit for bit what :meth:`TrainTask.run` makes alone) while holding every run's lock, taken
    in name order. Diverged runs are named by their labels in the
    :class:`~lowdim.lockstep.LockstepDiverged` raised once the others finished."""
    from contextlib import ExitStack

    from lowdim.lockstep import LockstepDiverged, train_lockstep

    tasks = list(tasks)
    with ExitStack() as locks:
        for name in sorted(run_name(t) for t in tasks):
            locks.enter_context(layout.run_lock(store.root, name))
        configs = [t.train_config(store) for t in tasks]
        folders = [t.folder(store) for t in tasks]
        try:
            return train_lockstep(configs, folders, resume=True, threads=threads, device=device)
        except LockstepDiverged as exc:
            named = "; ".join(f"{tasks[i].label}: {why}" for i, why in exc.diverged.items())
            raise LockstepDiverged(
                f"{len(exc.diverged)} of {len(tasks)} lockstep runs diverged (the others "
                f"trained to the end): {named}",
                exc.states,
                exc.diverged,
            ) from None


def _load_policy(store: Store, env: str, post: str, seed: int) -> Any:
    from lowdim.policy import load_policy

    folder = layout.run_dir(store.root, env, post, seed)
    return load_policy(folder / "policy.npz", env=store.config.profile.env_id(env))


def _file_env_steps(content: dict | None) -> int:
    """A rows or mesh-analysis file's ``env_steps`` (0 when absent or not a sane count)."""
    value = (content or {}).get("env_steps", 0)
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 10**15:
        return value
    return 0


# ----------------------------------------------------------------------------- evaluation


@dataclass(frozen=True)
class EvalTask:
    env: str
    post: str
    seed: int
    kind: str  # "none" (undisturbed) or "table2"

    stage: ClassVar[str] = "evaluate"

    @property
    def key(self) -> Key:
        return ("evaluate", self.env, self.post, self.seed, self.kind)

    @property
    def deps(self) -> tuple[Key, ...]:
        return (("train", self.env, self.post, self.seed),)

    @property
    def label(self) -> str:
        return f"{self.env} {self.post} seed {self.seed} ({self.kind})"

    def path(self, store: Store) -> Path:
        return layout.evaluation_path(store.root, self.env, self.post, self.seed, self.kind)

    def done(self, store: Store) -> bool:
        if (
            self.kind == "none"
            and not layout.mesh_curves_path(store.root, self.env, self.post, self.seed).is_file()
        ):
            return False
        return layout.read_rows_file(self.path(store)) is not None

    def env_steps(self, store: Store) -> int:
        return _file_env_steps(layout.read_rows_file(self.path(store)))

    def sizes(self, config: Any) -> tuple[int, int]:
        """(steps, return_steps) of this evaluation's rollouts."""
        ev = config.evaluation
        if self.kind == "table2":
            return TABLE2_STEPS, min(ev.return_steps, TABLE2_STEPS)
        return ev.steps, ev.return_steps

    def run(self, store: Store, threads: int | None = None) -> dict[str, Any]:
        """Evaluate the run's policy (paper Section 3.4: undisturbed, or under Table 2's noise)
        and write its rows and, undisturbed, its mesh curves."""
        from lowdim.dims.registry import estimator_names
        from lowdim.evaluate import evaluate_policy

        started = time.perf_counter()
        config = store.config
        ev = config.evaluation
        policy = _load_policy(store, self.env, self.post, self.seed)
        steps, return_steps = self.sizes(config)
        noise = {}
        if self.kind == "table2":
            noise = {"action_std": TABLE2_ACTION_STD, "obs_std": TABLE2_OBS_STD}
        result = evaluate_policy(
            policy,
            self.env,
            episodes=ev.episodes,
            steps=steps,
            return_steps=return_steps,
            seed=ev.seed + self.seed,
            transient=ev.transient,
            profile=config.profile,
            threads=threads,
            keep_states=self.kind == "none",
            set_dimensions=True,
            **noise,
        )
        curves = None
        if self.kind == "none":
            curves = mesh_curves(result, policy, ev.transient, config.profile.mesh_d0)
        level = TABLE2_ACTION_STD if self.kind == "table2" else 0.0
        metrics = {
            "return": result.returns,
            **{name: result.dimension(name) for name in estimator_names()},
            "failed": np.asarray(result.failed, dtype=np.float64),  # an unstable one failed
            "revisit_scale": result.revisit_scale,
            "still": result.still,
        }
        metrics = {name: values for name, values in metrics.items() if values is not None}
        rows = layout.result_rows(self.env, self.post, self.seed, self.kind, level, metrics)
        extra = {
            "task": list(self.key),
            "steps": steps,
            "return_steps": return_steps,
            "terminated": int(np.sum(result.terminated)),
            "unstable_warnings": result.unstable_warnings,
            "env_steps": ev.episodes * steps * (2 if result.disturbed else 1),
            "wall_s": time.perf_counter() - started,
        }
        layout.write_evaluation(store.root, self.path(store), rows, extra, curves)
        return {}


def mesh_curves(result: Any, policy: Any, transient: int, d0: float) -> dict[str, np.ndarray]:
    """Mesh size over box size of each episode of an undisturbed evaluation, on the states
    the rollout recorded (normalised with the policy's statistics, the transient left out,
    as :func:`lowdim.evaluate.evaluate_policy` measures them).

    The box sizes are the union of every episode's Algorithm 2 search, so all episodes share one
    axis; each episode's lower/upper dimension is recomputed here and must equal the
    evaluation's (a check that the figure shows what the table reports)."""
    from lowdim.dims import mesh_dimension, mesh_sizes

    normalized = policy.normalize(result.states)
    trajectories = []
    for i in range(result.episodes):
        states = normalized[i, transient:]
        finite = np.isfinite(states).all(axis=1)
        if not finite.all():  # an episode that stopped at termination: its recorded part
            states = states[: int(np.argmin(finite))]
        trajectories.append(states)
    fits = [mesh_dimension(s, d0=d0) if len(s) >= 3 else None for s in trajectories]
    for i, fit in enumerate(fits):
        lower = np.nan if fit is None else fit.lower
        upper = np.nan if fit is None else fit.upper
        same = np.array_equal([lower, upper], [result.lower[i], result.upper[i]], equal_nan=True)
        if not same:
            raise RuntimeError(
                f"episode {i}: mesh dimension of the recorded states ({lower}, {upper}) differs "
                f"from the evaluation's ({result.lower[i]}, {result.upper[i]}); this is a bug"
            )
    sizes = [f.box_sizes for f in fits if f is not None]
    box_sizes = np.unique(np.concatenate(sizes)) if sizes else np.zeros(0)
    counts = np.zeros((result.episodes, len(box_sizes)), dtype=np.int64)
    for i, states in enumerate(trajectories):
        if len(states) >= 2 and len(box_sizes):
            counts[i] = mesh_sizes(states, box_sizes)
    return {
        "box_sizes": box_sizes,
        "mesh_sizes": counts,
        "lower": np.array([np.nan if f is None else f.lower for f in fits]),
        "upper": np.array([np.nan if f is None else f.upper for f in fits]),
        "lower_intercept": np.array([np.nan if f is None else f.lower_intercept for f in fits]),
        "fit_min_box_size": np.array(
            [np.nan if f is None else f.box_sizes[f.fit_start] for f in fits]
        ),
        "n_states": np.array([len(s) for s in trajectories]),
    }


# ----------------------------------------------------------------------------- robustness


@dataclass(frozen=True)
class RobustnessTask:
    env: str
    disturbance: str
    baseline_post: str
    posts: tuple[str, ...]
    seeds: tuple[int, ...]

    stage: ClassVar[str] = "robustness"

    @property
    def key(self) -> Key:
        return ("robustness", self.env, self.disturbance)

    @property
    def deps(self) -> tuple[Key, ...]:
        return tuple(("train", self.env, p, s) for p in self.posts for s in self.seeds)

    @property
    def label(self) -> str:
        return f"{self.env} {self.disturbance}"

    def path(self, store: Store) -> Path:
        return layout.robustness_path(store.root, self.env, self.disturbance)

    def done(self, store: Store) -> bool:
        return layout.read_rows_file(self.path(store)) is not None

    def env_steps(self, store: Store) -> int:
        return _file_env_steps(layout.read_rows_file(self.path(store)))

    def calibration(self, store: Store) -> dict | None:
        """The calibration its file records (the manifest's ``robustness``), or None."""
        content = layout.read_rows_file(self.path(store))
        value = None if content is None else content.get("calibration")
        return value if isinstance(value, dict) else None

    def run(self, store: Store, threads: int | None = None) -> dict[str, Any]:
        """Calibrate the disturbance on the baseline's policies to about ``target`` failures,
        then measure every post at that level and the paper's (Table 4); write the rows and
        the calibration."""
        from lowdim.robustness import PAPER_LEVELS, calibrate, failures

        started = time.perf_counter()
        config = store.config
        rb = config.robustness

        def policies(post: str) -> list[Any]:
            return [_load_policy(store, self.env, post, s) for s in self.seeds]

        common = dict(
            profile=config.profile,
            episodes=rb.episodes,
            steps=rb.steps,
            seed=rb.seed,
            push_rate=rb.push_rate,
            threads=threads,
        )
        baseline = policies(self.baseline_post)
        cal = calibrate(
            baseline,
            self.env,
            self.disturbance,
            target=rb.target,
            tolerance=rb.tolerance,
            max_probes=rb.max_probes,
            **common,
        )
        paper_level = PAPER_LEVELS.get((self.env, self.disturbance))
        levels = [float(cal.level)]
        if rb.paper_levels and paper_level is not None and float(paper_level) != levels[0]:
            levels.append(float(paper_level))
        rows = []
        measured = 0
        for level in levels:
            # One call per post: its seed-k policy runs with seed + k, as the baseline's did in
            # the calibration, so every post meets the same initial states and noise draws.
            for post in self.posts:
                group = baseline if post == self.baseline_post else policies(post)
                failed = np.asarray(failures(group, self.env, self.disturbance, level, **common))
                measured += len(group)
                for seed, row in zip(self.seeds, failed, strict=True):
                    rows += layout.result_rows(
                        self.env, post, seed, self.disturbance, level, {"failed": row}
                    )
        # Each probe and measurement simulates its episodes, and under the final-x rule an
        # undisturbed reference of the same size too.
        per_policy = rb.episodes * rb.steps * (2 if config.profile.failure == "final-x" else 1)
        calibration = {
            "level": float(cal.level),
            "baseline_failure_rate": float(cal.failure_rate),
            "probes": [[float(a), float(b)] for a, b in cal.probes],
            "target": float(cal.target),
            "tolerance": float(cal.tolerance),
            "converged": bool(cal.converged),
            "baseline_post": self.baseline_post,
            "paper_level": None if paper_level is None else float(paper_level),
            "push_rate": rb.push_rate if self.disturbance == "push" else None,
        }
        extra = {
            "task": list(self.key),
            "calibration": calibration,
            "env_steps": per_policy * (len(cal.probes) * len(baseline) + measured),
            "wall_s": time.perf_counter() - started,
        }
        layout.write_rows_file(self.path(store), rows, extra, root=store.root)
        return {}


# -------------------------------------------------------------------------- mesh analysis


@dataclass(frozen=True)
class MeshAnalysisTask:
    """One policy's mesh analysis: what ``lowdim mesh-analysis`` measures, at the
    config's box sizes, written to ``DIR/mesh_analysis/<env>/<post>/seed<k>.json``
    (:data:`lowdim.experiment.store.MESH_ANALYSIS_KEYS`)."""

    env: str
    post: str
    seed: int

    stage: ClassVar[str] = "mesh_analysis"

    @property
    def key(self) -> Key:
        return ("mesh_analysis", self.env, self.post, self.seed)

    @property
    def deps(self) -> tuple[Key, ...]:
        return (("train", self.env, self.post, self.seed),)

    @property
    def label(self) -> str:
        return f"{self.env} {self.post} seed {self.seed}"

    def path(self, store: Store) -> Path:
        return layout.mesh_analysis_path(store.root, self.env, self.post, self.seed)

    def done(self, store: Store) -> bool:
        # A file from before the occupation-weighted mesh (no refine_rounds) was made by the
        # first-arrival method, one from before min_failures without its added rounds; a
        # store continued today redoes them, so that one store never mixes methods (its
        # config reads the same, since the old defaults were left out).
        content = layout.read_mesh_analysis(self.path(store))
        return content is not None and all(
            key in content for key in ("refine_rounds", "min_failures")
        )

    def env_steps(self, store: Store) -> int:
        return _file_env_steps(layout.read_mesh_analysis(self.path(store)))

    def run(self, store: Store, threads: int | None = None) -> dict[str, Any]:
        """Mesh the run's policy at every box size (one :class:`~lowdim.analysis.PolicyMeshStudy`,
        so each mesh equals ``mesh_mfpt(policy, env, d, pushes=..., magnitude=...,
        max_cells=..., samples_per_cell=..., seed=...)``), then Monte Carlo if enabled, and
        write the file. A ``ValueError`` of the analysis (a policy without an undisturbed gait)
        is recorded as the file's ``error``; a damaged policy file still fails the task."""
        from lowdim._io import atomic_write_json
        from lowdim.analysis import MeshOptions, PolicyMeshStudy
        from lowdim.analysis.metastability import mesh_defaults

        started = time.perf_counter()
        ma = store.config.mesh_analysis
        defaults = mesh_defaults(self.env)
        m = defaults.samples_per_cell if ma.samples_per_cell is None else ma.samples_per_cell
        rounds = defaults.refine_rounds if ma.refine_rounds is None else ma.refine_rounds
        policy = _load_policy(store, self.env, self.post, self.seed)
        options = MeshOptions(
            env=self.env,
            pushes=ma.pushes,
            magnitude=ma.magnitude,
            seed=ma.seed,
            threads=threads,
            section=ma.section,
            section_steps=ma.section_steps,
        )
        result: dict[str, Any] = {
            "task": list(self.key),
            "env": self.env,
            "post": self.post,
            "seed": self.seed,
            "pushes": ma.pushes,
            "magnitude": ma.magnitude,
            "max_cells": ma.max_cells,
            "samples_per_cell": int(m),
            "refine_rounds": int(rounds),
            "min_failures": int(ma.min_failures),
            "max_transitions": int(ma.max_transitions),
            "section": ma.section if ma.section == "gait" else f"time {ma.section_steps}",
            "meshes": [],
            "monte_carlo": None,
            "error": None,
        }

        def finite(x: float) -> float | None:  # JSON has no infinity: null is infinite
            return float(x) if math.isfinite(x) else None

        study = None
        try:
            study = PolicyMeshStudy(policy, options)
            result["magnitude"] = float(study.options.magnitude)  # type: ignore[arg-type]
            for d in ma.box_sizes:
                mesh = study.mesh(
                    d,
                    max_cells=ma.max_cells,
                    samples_per_cell=m,
                    refine_rounds=rounds,
                    min_failures=ma.min_failures,
                    max_transitions=ma.max_transitions,
                )
                result["meshes"].append(
                    {
                        "box_size": float(d),
                        "cells": int(mesh.cells),
                        "samples": int(mesh.samples),
                        # from the undisturbed run's cells, as Monte Carlo starts
                        "mfpt_mesh": finite(mesh.summary.mfpt_linear),
                        "mfpt_eigen": finite(mesh.summary.mfpt_eigen),
                        "capped": not mesh.complete,
                        # rounds made (those added for min_failures included), the failures
                        # the rows cover and hold, and whether they cover min_failures
                        "rounds": int(mesh.refine_rounds),
                        "coverage": float(mesh.coverage),
                        "counted_failures": int(mesh.counted_failures),
                        "resolved": bool(mesh.resolved),
                        "transitions": int(mesh.transitions),
                        "wall_s": float(mesh.wall_s),
                    }
                )
            if ma.monte_carlo:
                mc = study.monte_carlo(episodes=ma.mc_episodes, max_steps=ma.mc_max_steps)
                result["monte_carlo"] = {
                    "mean": finite(mc.mean),
                    "ci": [finite(float(x)) for x in mc.interval],
                    "se": None if mc.se is None else float(mc.se),
                    "episodes": mc.episodes,
                    "censored": mc.censored,
                    "max_steps": mc.max_steps,
                    "wall_s": float(mc.wall_s),
                }
        except ValueError as exc:
            result["meshes"], result["monte_carlo"] = [], None
            result["error"] = " ".join(str(exc).split()) or type(exc).__name__
        # control steps simulated: the undisturbed run, then every section step of the meshes
        # and of Monte Carlo (one env-step per simulation per control step)
        refused = options.nominal_episodes * options.nominal_steps  # the undisturbed run ran
        result["env_steps"] = refused if study is None else study.env_steps
        result["wall_s"] = time.perf_counter() - started
        atomic_write_json(self.path(store), result, root=store.root)
        return {}

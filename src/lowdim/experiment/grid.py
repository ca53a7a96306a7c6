"""The grid of an experiment: its tasks, what each depends on, and how one task is done.

:func:`build_grid` expands an :class:`~lowdim.experiment.config.ExperimentConfig` into three
stages, as the paper ran them (Section 3.4), and an optional fourth beyond the paper:

1. **train** (:class:`TrainTask`, one per env x post x seed). identity, madogram and variogram
   train from scratch for ``train.scratch_epochs``; lower-mesh and upper-mesh continue
   (``--init``) for ``train.mesh_epochs`` from the same seed's ``MESH_INIT_POST[env]`` run
   (identity; Hopper: madogram), so they depend on it. With ``train.shipped_identity`` an
   identity or baseline (Hopper: madogram) run whose policy ships with the package is
   *installed*, not trained (see :func:`shipped_policy`). Each env runs
   ``config.posts_for(env)`` (``env_posts`` where given, else ``posts``).
2. **evaluate** (:class:`EvalTask`, one per trained policy and kind): ``none`` is the undisturbed
   evaluation (``evaluation.episodes`` x ``evaluation.steps``, returns over ``return_steps``),
   ``table2`` the same policy under Table 2's noise on 1000-step rollouts.
3. **robustness** (:class:`RobustnessTask`, one per env x disturbance): calibrate the
   disturbance level on the env's baseline policies (``MESH_INIT_POST[env]``, every seed) to
   about ``target`` failures, then measure every post's policies at that level (and at the
   paper's Table 4 level). It depends on every training run of its env.
4. **mesh analysis** (:class:`MeshAnalysisTask`, only with ``mesh_analysis.enabled``; one per
   env x seed x post in {baseline (identity; Hopper: madogram), lower-mesh} that ``posts``
   lists): the reachable mesh of the policy under pushes, its cells and MFPT at each of
   ``mesh_analysis.box_sizes`` (:func:`lowdim.analysis.mesh_mfpt`'s numbers with the config's
   ``samples_per_cell`` and ``refine_rounds``, ``lowdim mesh-analysis``'s defaults unless
   given), and a Monte Carlo MFPT of the same pushed map. It depends on its training run.

A task is done when its output is in the store (:mod:`lowdim.experiment.store`); how tasks are
scheduled is a back end's business (:mod:`lowdim.experiment.local`,
:mod:`lowdim.experiment.ray_backend`). Evaluation and robustness tasks are run by
:meth:`EvalTask.run` and :meth:`RobustnessTask.run` wherever the back end likes (``run`` is
``measure``, which writes nothing, then ``write``, so a worker can measure and a driver write);
a training task is a ``lowdim train --resume`` of a run folder whose ``config.json`` the grid
wrote (:meth:`TrainTask.prepare`), so any process (or machine) can run it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from importlib.resources import files
from pathlib import Path
from typing import Any

import numpy as np

from lowdim.experiment import store
from lowdim.experiment.config import CONTINUED_POSTS, ExperimentConfig, mesh_analysis_posts
from lowdim.profile import PRESETS, TABLE2_ACTION_STD, TABLE2_OBS_STD, Profile

TABLE2_STEPS = 1000
"""Table 2's rollouts are 1000 steps long (returns and dimensions over the same rollout)."""

SHIPPED_EPOCHS = 100
SHIPPED_COMMAND = "lowdim train --env {env} --post {post} --epochs 100 --seed {seed}"
"""How the shipped policies were made (paper profile, default ARS: N 50, b 20)."""

TRAINING_SWITCHES = ("ars_step", "normalizer", "train_clip_actions", "env_version")
"""Profile switches that change what training produces; a shipped policy (trained under the
paper profile) stands in for a run only when they all have the paper preset's values."""


def shipped_policy(env: str, seed: int, post: str = "identity") -> Path | None:
    """The ``post`` policy of ``env`` and ``seed`` shipped as package data, or None."""
    name = f"{env.lower()}-{post}-seed{seed}.npz"
    path = Path(str(files("lowdim") / "data" / name))
    return path if path.is_file() else None


def shipped_posts(config: ExperimentConfig, env: str) -> tuple[str, ...]:
    """The posts whose runs ``train.shipped_identity`` installs where shipped: identity and
    the env's baseline (the robustness baseline and mesh runs' start; Hopper: madogram)."""
    return tuple(dict.fromkeys(("identity", config.mesh_init_post(env))))


def shipped_metrics(policy: Path) -> Path | None:
    """The ``metrics.csv`` of the training run that made a shipped policy, or None (shipped
    beside it as ``<name>.metrics.csv``), so the learning curves show its epochs too."""
    path = Path(policy).with_suffix(".metrics.csv")
    return path if path.is_file() else None


def _trains_like_paper(profile: Profile) -> bool:
    return all(getattr(profile, s) == PRESETS["paper"][s] for s in TRAINING_SWITCHES)


@dataclass(frozen=True)
class TrainTask:
    env: str
    post: str
    seed: int
    epochs: int
    init_post: str | None = None  # the run this one continues from (mesh posts)
    shipped: Path | None = None  # a shipped policy installed instead of training

    @property
    def key(self) -> tuple[str, str, str, int]:
        return ("train", self.env, self.post, self.seed)

    @property
    def deps(self) -> tuple[tuple[str, str, str, int], ...]:
        if self.init_post is None:
            return ()
        return (("train", self.env, self.init_post, self.seed),)

    @property
    def label(self) -> str:
        return f"{self.env} {self.post} seed {self.seed}"

    def folder(self, out: Path) -> Path:
        return store.run_dir(out, self.env, self.post, self.seed)

    def train_config(self, config: ExperimentConfig, out: Path) -> Any:
        """The :class:`lowdim.run.TrainConfig` of this run (shipped: the one that made it)."""
        from lowdim.ars import ARSConfig
        from lowdim.run import TrainConfig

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
            init = str(store.run_dir(Path(out).resolve(), self.env, self.init_post, self.seed))
        return TrainConfig(
            env=self.env,
            post=self.post,
            epochs=self.epochs,
            seed=self.seed,
            init=init,
            ars=config.ars,
            checkpoint_every=config.train.checkpoint_every,
            profile=config.profile,
        )

    def done(self, config: ExperimentConfig, out: Path) -> bool:
        return store.run_finished(self.folder(out), self.train_config(config, out))

    def prepare(self, config: ExperimentConfig, out: Path) -> None:
        """Write the run's ``config.json`` (so ``lowdim train --resume`` runs it), or install
        the shipped policy. A folder holding another run's config is refused."""
        from lowdim._io import safe_dir

        folder = self.folder(out)
        wanted = self.train_config(config, out)
        safe_dir(out, folder)  # every level a real folder of the store's, not a link
        store.check_run_config(folder, wanted)
        if self.shipped is not None:
            command = SHIPPED_COMMAND.format(env=self.env, post=self.post, seed=self.seed)
            store.install_shipped_run(
                folder, wanted, self.shipped, command, shipped_metrics(self.shipped), root=out
            )
            return
        from lowdim.run import RunFolder

        run = RunFolder(folder)
        if not run.exists():
            run.write_config(wanted)

    def env_steps(self, out: Path) -> int:
        """Env-steps its metrics record (0 for a shipped run: nothing was simulated here,
        though it ships the metrics of the run that made it)."""
        if self.shipped is not None:
            return 0
        return store.run_timesteps(self.folder(out))


@dataclass(frozen=True)
class EvalTask:
    env: str
    post: str
    seed: int
    kind: str  # "none" (undisturbed) or "table2"

    @property
    def key(self) -> tuple[str, str, str, int, str]:
        return ("evaluate", self.env, self.post, self.seed, self.kind)

    @property
    def deps(self) -> tuple[tuple[str, str, str, int], ...]:
        return (("train", self.env, self.post, self.seed),)

    @property
    def label(self) -> str:
        return f"{self.env} {self.post} seed {self.seed} ({self.kind})"

    def path(self, out: Path) -> Path:
        return store.eval_dir(out, self.env, self.post, self.seed) / f"{self.kind}.json"

    def done(self, out: Path) -> bool:
        if self.kind == "none":
            curves = store.eval_dir(out, self.env, self.post, self.seed) / store.MESH_CURVES_NAME
            if not curves.is_file():
                return False
        return store.read_rows_file(self.path(out)) is not None

    def sizes(self, config: ExperimentConfig) -> tuple[int, int]:
        """(steps, return_steps) of this evaluation's rollouts."""
        ev = config.evaluation
        if self.kind == "table2":
            return TABLE2_STEPS, min(ev.return_steps, TABLE2_STEPS)
        return ev.steps, ev.return_steps

    def run(self, config: ExperimentConfig, out: Path, threads: int | None = None) -> int:
        """Evaluate the run's policy, write its rows (and mesh curves); returns env-steps."""
        return self.write(out, self.measure(config, out, threads))

    def write(self, out: Path, measured: dict[str, Any]) -> int:
        """Write what :meth:`measure` returned into the store; returns its env-steps."""
        if measured["curves"] is not None:
            store.write_mesh_curves(
                store.eval_dir(out, self.env, self.post, self.seed) / store.MESH_CURVES_NAME,
                measured["curves"],
                root=out,
            )
        store.write_rows_file(self.path(out), measured["rows"], measured["extra"], root=out)
        return int(measured["extra"]["env_steps"])

    def measure(
        self, config: ExperimentConfig, out: Path, threads: int | None = None
    ) -> dict[str, Any]:
        """Evaluate the run's policy and write nothing: ``rows``, ``extra`` (the rows file's
        other keys) and ``curves`` (the mesh curves, or None), for :meth:`write` (the Ray back
        end measures on a worker and writes on the driver)."""
        from lowdim.evaluate import evaluate_policy
        from lowdim.policy import load_policy

        started = time.perf_counter()
        ev = config.evaluation
        folder = store.run_dir(out, self.env, self.post, self.seed)
        policy = load_policy(folder / "policy.npz", env=config.profile.env_id(self.env))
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
        failed = result.failed  # the profile's rule; an unstable simulation failed
        level = TABLE2_ACTION_STD if self.kind == "table2" else 0.0
        disturbance = self.kind
        rows = []
        for i in range(result.episodes):
            values = {
                "return": result.returns[i],
                "lower": result.lower[i],
                "upper": result.upper[i],
                "madogram": result.madogram[i],
                "variogram": result.variogram[i],
                "correlation": result.correlation[i],
                "mle": result.mle[i],
                "failed": float(failed[i]),
            }
            for metric, value in values.items():
                if not np.isfinite(value):  # too few states to measure (a blow-up stopped it)
                    continue
                rows.append(
                    [self.env, self.post, self.seed, i, disturbance, level, metric, float(value)]
                )
        env_steps = ev.episodes * steps * (2 if result.disturbed else 1)
        extra = {
            "task": list(self.key),
            "steps": steps,
            "return_steps": return_steps,
            "terminated": int(np.sum(result.terminated)),
            "unstable_warnings": result.unstable_warnings,
            "env_steps": env_steps,
            "wall_s": time.perf_counter() - started,
        }
        return {"rows": rows, "extra": extra, "curves": curves}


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


@dataclass(frozen=True)
class RobustnessTask:
    env: str
    disturbance: str
    baseline_post: str
    posts: tuple[str, ...]
    seeds: tuple[int, ...]

    @property
    def key(self) -> tuple[str, str, str]:
        return ("robustness", self.env, self.disturbance)

    @property
    def deps(self) -> tuple[tuple[str, str, str, int], ...]:
        return tuple(("train", self.env, p, s) for p in self.posts for s in self.seeds)

    @property
    def label(self) -> str:
        return f"{self.env} {self.disturbance}"

    def path(self, out: Path) -> Path:
        return store.robustness_path(out, self.env, self.disturbance)

    def done(self, out: Path) -> bool:
        return store.read_rows_file(self.path(out)) is not None

    def run(self, config: ExperimentConfig, out: Path, threads: int | None = None) -> int:
        """Calibrate on the baseline, measure every post; write rows + calibration. Returns the
        env-steps simulated (counted from the sizes the robustness API was asked for)."""
        return self.write(out, self.measure(config, out, threads))

    def write(self, out: Path, measured: dict[str, Any]) -> int:
        """Write what :meth:`measure` returned into the store; returns its env-steps."""
        store.write_rows_file(self.path(out), measured["rows"], measured["extra"], root=out)
        return int(measured["extra"]["env_steps"])

    def measure(
        self, config: ExperimentConfig, out: Path, threads: int | None = None
    ) -> dict[str, Any]:
        """What :meth:`run` writes, written nowhere: ``rows`` and ``extra`` (the rows file's
        other keys, the calibration among them)."""
        from lowdim.policy import load_policy
        from lowdim.robustness import PAPER_LEVELS, calibrate, failures

        started = time.perf_counter()
        rb = config.robustness
        env_id = config.profile.env_id(self.env)

        def policies(post: str) -> list[Any]:
            return [
                load_policy(store.run_dir(out, self.env, post, s) / "policy.npz", env=env_id)
                for s in self.seeds
            ]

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
                    for episode, value in enumerate(row):
                        rows.append(
                            [
                                self.env,
                                post,
                                seed,
                                episode,
                                self.disturbance,
                                level,
                                "failed",
                                float(value),
                            ]
                        )
        # Each probe and measurement simulates its episodes, and under the final-x rule an
        # undisturbed reference of the same size too.
        per_policy = rb.episodes * rb.steps * (2 if config.profile.failure == "final-x" else 1)
        env_steps = per_policy * (len(cal.probes) * len(baseline) + measured)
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
            "env_steps": env_steps,
            "wall_s": time.perf_counter() - started,
        }
        return {"rows": rows, "extra": extra}


@dataclass(frozen=True)
class MeshAnalysisTask:
    """One policy's mesh analysis (issue 11): what ``lowdim mesh-analysis`` measures, at the
    config's box sizes, written to ``DIR/mesh_analysis/<env>/<post>/seed<k>.json``
    (:data:`lowdim.experiment.store.MESH_ANALYSIS_KEYS`)."""

    env: str
    post: str
    seed: int

    @property
    def key(self) -> tuple[str, str, str, int]:
        return ("mesh_analysis", self.env, self.post, self.seed)

    @property
    def deps(self) -> tuple[tuple[str, str, str, int], ...]:
        return (("train", self.env, self.post, self.seed),)

    @property
    def label(self) -> str:
        return f"{self.env} {self.post} seed {self.seed}"

    def path(self, out: Path) -> Path:
        return store.mesh_analysis_path(out, self.env, self.post, self.seed)

    def done(self, out: Path) -> bool:
        # A file from before the occupation-weighted mesh (no refine_rounds) was made by the
        # first-arrival method; a store continued today redoes it, so that one store never
        # mixes the two (its config reads the same, since the old defaults were left out).
        content = store.read_mesh_analysis(self.path(out))
        return content is not None and "refine_rounds" in content

    def run(self, config: ExperimentConfig, out: Path, threads: int | None = None) -> int:
        """Analyse the run's policy and write its file; returns its env-steps (control steps
        simulated, summed over simulations)."""
        return self.write(out, self.measure(config, out, threads))

    def write(self, out: Path, measured: dict[str, Any]) -> int:
        """Write what :meth:`measure` returned into the store (atomically); returns its
        env-steps."""
        from lowdim._io import atomic_write_json

        atomic_write_json(self.path(out), measured["result"], root=out)
        return int(measured["result"]["env_steps"])

    def measure(
        self, config: ExperimentConfig, out: Path, threads: int | None = None
    ) -> dict[str, Any]:
        """Mesh the run's policy at every box size (one :class:`~lowdim.analysis.PolicyMeshStudy`,
        so each mesh equals ``mesh_mfpt(policy, env, d, pushes=..., magnitude=...,
        max_cells=..., samples_per_cell=..., seed=...)``), then Monte Carlo if enabled; writes
        nothing. A ``ValueError`` of the analysis (a policy without an undisturbed gait) is
        recorded as the file's ``error``; a damaged policy file still fails the task."""
        import math

        from lowdim.analysis import ENV_DEFAULTS, MeshOptions, PolicyMeshStudy
        from lowdim.envs import env_spec
        from lowdim.policy import load_policy

        started = time.perf_counter()
        ma = config.mesh_analysis
        defaults = ENV_DEFAULTS[env_spec(self.env).task]
        m = defaults.samples_per_cell if ma.samples_per_cell is None else ma.samples_per_cell
        rounds = defaults.refine_rounds if ma.refine_rounds is None else ma.refine_rounds
        folder = store.run_dir(out, self.env, self.post, self.seed)
        policy = load_policy(folder / "policy.npz", env=config.profile.env_id(self.env))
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
                    d, max_cells=ma.max_cells, samples_per_cell=m, refine_rounds=rounds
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
        return {"result": result}


@dataclass
class Grid:
    train: list[TrainTask]
    evaluations: list[EvalTask]
    robustness: list[RobustnessTask]
    mesh_analysis: list[MeshAnalysisTask] = field(default_factory=list)

    def stage(self, name: str) -> list[Any]:
        """The tasks of stage ``name`` (``evaluate``, ``robustness``, ``mesh_analysis``)."""
        return {
            "evaluate": self.evaluations,
            "robustness": self.robustness,
            "mesh_analysis": self.mesh_analysis,
        }[name]


def build_grid(config: ExperimentConfig) -> Grid:
    """Every task of ``config``; training runs are listed with each run after those it
    depends on."""
    train: list[TrainTask] = []
    every = dict.fromkeys(p for env in config.envs for p in config.posts_for(env))
    ordered = [p for p in every if p not in CONTINUED_POSTS] + [
        p for p in every if p in CONTINUED_POSTS
    ]
    shipped_ok = config.train.shipped_identity and _trains_like_paper(config.profile)
    for post in ordered:
        for env in config.envs:
            if post not in config.posts_for(env):
                continue
            for seed in config.seeds:
                task = TrainTask(env, post, seed, config.train.scratch_epochs)
                if post in CONTINUED_POSTS:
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

"""One pass of ``lowdim reproduce`` over a store, whatever runs the tasks.

:func:`run_grid` is what both back ends do: check that the config can run here, claim and lock
the store, skip every task whose output is already there, install the shipped runs and write
the other runs' ``config.json`` (so a refusal comes before any work), hand the pending tasks to
an :class:`Executor`, and at the end (finished, failed or interrupted) assemble ``results.csv``
and write the manifest. Because every task is deterministic and each training run resumes
exactly (:func:`lowdim.run.train`), a killed pass continued later ends with the results of one
uninterrupted pass, at any parallelism and on either back end.

An executor only runs tasks: :class:`lowdim.experiment.local.LocalExecutor` in child processes
on this machine, :class:`lowdim.experiment.ray_backend.RayExecutor` as Ray tasks on a cluster.
It reports to the pass's :class:`Pass` (a task began, a task finished with some facts) and calls
:meth:`Pass.tick` while it waits, which refreshes the progress display.

The manifest records wall time and env-steps per stage, summed over passes, and the store's
aggregate env-steps/s (``throughput``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from lowdim.experiment import store as layout
from lowdim.experiment.config import ExperimentConfig
from lowdim.experiment.grid import STAGES, Grid, build_grid
from lowdim.experiment.stages import GridTask
from lowdim.experiment.store import Store

TASK_STAGES = STAGES[1:]
"""The measuring stages (after training)."""


class StageFailed(RuntimeError):
    """A task failed (training diverged, a simulation blew up); the message names it."""


class Executor(Protocol):
    """Runs the pending tasks of a pass (see the module docstring)."""

    jobs: int  # tasks of the widest stage at once
    threads: int  # simulation threads (CPUs) per training task

    def execute(self, store: Store, grid: Grid, pending: list[GridTask], this: Pass) -> None:
        """Run ``pending`` (every task whose deps are finished or in ``pending`` before it),
        each task after its deps; raise :class:`StageFailed` naming a failed task. On any
        exception, stop what runs (training runs checkpoint) before propagating."""
        ...

    def manifest(self, this: Pass) -> dict[str, Any] | None:
        """The manifest's ``backend`` entry, or None."""
        ...


@dataclass
class Summary:
    """What a pass did (the ``--json`` object of ``lowdim reproduce``, less the report)."""

    out: str
    runs: int
    runs_trained: int
    evaluations: int
    robustness: int
    wall_s: float
    env_steps: int
    stage_wall_s: dict[str, float] = field(default_factory=dict)
    stage_env_steps: dict[str, int] = field(default_factory=dict)
    jobs: int = 1
    threads: int = 1
    mesh_analysis: int = 0

    @property
    def env_steps_per_s(self) -> float:
        return self.env_steps / self.wall_s if self.wall_s > 0 else 0.0


class GridDisplay:
    """The progress display on ``console`` (a no-op with ``enabled=False``): one bar per
    stage, and one per training run a local executor is running.

    It is refreshed by the pass, never by a thread of its own: the robustness and evaluation
    code may fork worker processes, which must not inherit a thread that holds the console's
    lock."""

    def __init__(self, enabled: bool, console: Any = None) -> None:
        from rich.console import Console

        from lowdim._progress import timed_progress

        self.enabled = enabled
        self.progress = timed_progress(
            "{task.description}", enabled, console or Console(stderr=True)
        )

    def __enter__(self) -> GridDisplay:
        self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.stop()

    def add(self, description: str, total: float, completed: float = 0) -> Any:
        from lowdim._text import rich_safe  # a label is data (names from the config), not markup

        return self.progress.add_task(rich_safe(description), total=total, completed=completed)

    def update(self, bar: Any, **kwargs: Any) -> None:
        if "description" in kwargs:
            from lowdim._text import rich_safe

            kwargs["description"] = rich_safe(kwargs["description"])
        self.progress.update(bar, **kwargs)

    def remove(self, bar: Any) -> None:
        self.progress.remove_task(bar)

    def refresh(self) -> None:
        if self.enabled:
            self.progress.refresh()


class Pass:
    """What this pass did so far, and its display: counts, env-steps and wall time per stage,
    the facts tasks returned (the Ray manifest's ``backend.tasks``)."""

    def __init__(self, store: Store, grid: Grid, pending: list[GridTask], display: GridDisplay):
        self.store, self.grid, self.display = store, grid, display
        self.started = time.perf_counter()
        self.counts = dict.fromkeys(STAGES, 0)
        self.steps = dict.fromkeys(STAGES, 0)
        self.began: dict[str, float] = {}
        self.ended: dict[str, float] = {}
        self.tasks: list[dict[str, Any]] = []
        self.done = {t.key for t in grid.tasks()} - {t.key for t in pending}
        self.trainable = [t for t in grid.train if t.shipped is None]
        self.steps_before = {t.key: t.env_steps(store) for t in self.trainable}
        self.running: dict[Any, Any] = {}  # training run key -> its bar
        self.bars = {}
        for name in STAGES:
            tasks = grid.stage(name)
            if name == "train":
                total = max(sum(t.epochs for t in self.trainable), 1)
                self.bars[name] = display.add(name, total=total, completed=self._epochs())
            elif tasks:
                finished = sum(1 for t in tasks if t.key in self.done)
                self.bars[name] = display.add(name, total=len(tasks), completed=finished)

    def begin(self, stage: str) -> None:
        self.began.setdefault(stage, time.perf_counter() - self.started)

    def end(self, stage: str) -> None:
        self.ended[stage] = time.perf_counter() - self.started

    def running_run(self, task: GridTask) -> None:
        """A local executor started this training run (it gets a bar of its own)."""
        self.running[task.key] = self.display.add(f"  {task.label}", total=task.epochs)

    def finished(self, task: GridTask, facts: dict[str, Any] | None = None) -> None:
        """``task`` finished and its output is in the store (checked here)."""
        if not task.done(self.store):
            raise StageFailed(
                f"{task.stage} of {task.label} returned, but its output is not in the store; "
                "is --out on storage every node sees, at the same path?"
            )
        self.done.add(task.key)
        self.counts[task.stage] += 1
        if task.stage != "train":
            self.steps[task.stage] += task.env_steps(self.store)
        if task.key in self.running:
            self.display.remove(self.running.pop(task.key))
        self.end(task.stage)
        if facts:
            self.tasks.append({"stage": task.stage, "task": task.label, **facts})

    def stopped(self, task: GridTask) -> None:
        """A running training run stopped without finishing (interrupted, failed)."""
        if task.key in self.running:
            self.display.remove(self.running.pop(task.key))

    def _epochs(self) -> int:
        return sum(
            t.epochs if t.key in self.done else t.epochs_done(self.store) for t in self.trainable
        )

    def tick(self) -> None:
        """Refresh the display from the store (epochs trained, tasks finished)."""
        for key, bar in self.running.items():
            task = next(t for t in self.trainable if t.key == key)
            self.display.update(bar, completed=task.epochs_done(self.store))
        finished_runs = sum(1 for t in self.trainable if t.key in self.done)
        left = len(self.trainable) - finished_runs
        self.display.update(
            self.bars["train"],
            completed=self._epochs(),
            description=f"train: {finished_runs} done, {left} left",
        )
        for name in TASK_STAGES:
            if name in self.bars:
                finished = sum(1 for t in self.grid.stage(name) if t.key in self.done)
                self.display.update(self.bars[name], completed=finished)
        self.display.refresh()

    def wall(self) -> dict[str, float]:
        """Per stage: from its first task's start to its last task's end in this pass (a
        stage that ran nothing: 0); ``total``: the whole pass."""
        wall = {s: max(0.0, self.ended.get(s, 0.0) - self.began.get(s, 0.0)) for s in STAGES}
        wall["total"] = time.perf_counter() - self.started
        return wall

    def env_steps(self) -> dict[str, int]:
        steps = dict(self.steps)
        steps["train"] = sum(
            max(0, t.env_steps(self.store) - self.steps_before[t.key]) for t in self.trainable
        )
        steps["total"] = sum(steps[s] for s in STAGES)
        return steps


def check_ready(config: ExperimentConfig) -> None:
    """``ValueError`` before any work when this installation cannot run ``config``, or this
    machine cannot hold one of its epochs, evaluations, robustness probes or mesh analyses in
    memory: every stage's parameters are checked by the check its stage's library function
    runs, here, before the first run, so no stage refuses what an earlier one spent hours on."""
    from lowdim.envs import env_spec
    from lowdim.evaluate import check_evaluation_options
    from lowdim.limits import MAX_SEED
    from lowdim.run import check_epoch_fits_in_memory

    ev = config.evaluation
    # evaluation and robustness seed their rollouts with offsets from the training seeds
    top = max(config.seeds, default=0)
    for what, seed in (("evaluation.seed + the largest seed", ev.seed + top),
                       ("robustness.seed + the number of seeds - 1",
                        config.robustness.seed + len(config.seeds) - 1)):  # fmt: skip
        if seed > MAX_SEED:
            raise ValueError(f"{what} is {seed}, above {MAX_SEED}: use a smaller seed")
    for env in config.envs:
        name = config.profile.env_id(env)
        try:
            check_epoch_fits_in_memory(name, config.ars)
        except ValueError as exc:
            raise _keyed(exc, "ars") from None
        try:
            check_evaluation_options(
                episodes=ev.episodes,
                steps=ev.steps,
                return_steps=ev.return_steps,
                transient=ev.transient,
                n_obs=env_spec(env).obs_dim,
                env=name,
            )
        except ValueError as exc:
            raise _keyed(exc, "evaluation") from None
    if config.mesh_analysis.enabled:
        _check_mesh_analysis(config)
    if config.robustness.disturbances:
        _check_robustness(config)


def _check_robustness(config: ExperimentConfig) -> None:
    try:
        from lowdim.robustness import PAPER_LEVELS, calibrate, failures  # noqa: F401
    except ImportError as exc:
        raise ValueError(
            f"the robustness stage needs lowdim.robustness (calibrate, failures), which "
            f"this installation cannot import ({exc}); set robustness.disturbances = [] "
            "to skip the stage"
        ) from None
    from lowdim.envs import env_spec
    from lowdim.evaluate import check_evaluation_options

    rb = config.robustness  # target, tolerance, probes, push rate: checked by the TOML loader
    try:
        for env in config.envs:  # each probe: episodes rollouts of steps, one batch
            check_evaluation_options(
                episodes=rb.episodes,
                steps=rb.steps,
                return_steps=min(1000, rb.steps),
                seed=rb.seed,
                transient=rb.steps + 1,
                n_obs=env_spec(env).obs_dim,
                env=config.profile.env_id(env),
            )
    except ValueError as exc:
        raise _keyed(exc, "robustness") from None


def _check_mesh_analysis(config: ExperimentConfig) -> None:
    """The mesh-analysis stage's settings, by the check ``lowdim mesh-analysis`` runs."""
    from lowdim.analysis.metastability import MeshOptions, check_analysis_options

    ma = config.mesh_analysis
    for env in config.envs:
        options = MeshOptions(
            env=env,
            pushes=ma.pushes,
            magnitude=ma.magnitude,
            seed=ma.seed,
            section=ma.section,
            section_steps=ma.section_steps,
        )
        for d in ma.box_sizes:
            try:
                check_analysis_options(
                    options,
                    d,
                    max_cells=ma.max_cells,
                    samples_per_cell=ma.samples_per_cell,
                    mc_episodes=ma.mc_episodes if ma.monte_carlo else 0,
                    mc_max_steps=ma.mc_max_steps,
                )
            except ValueError as exc:
                raise _keyed(exc, "mesh_analysis", {"box_size": "box_sizes"}) from None


def _keyed(exc: ValueError, section: str, keys: dict[str, str] | None = None) -> ValueError:
    """A library check's error naming the config's keys (``evaluation.steps``), not the
    library's arguments; any other error prefixed with the section."""
    from lowdim.params import ParamError

    if isinstance(exc, ParamError):
        return exc.named(lambda name: f"{section}.{(keys or {}).get(name, name)}")
    return ValueError(f"{section}: {exc}")


def pending_tasks(store: Store, grid: Grid) -> tuple[list[GridTask], int]:
    """The tasks not finished yet, stage by stage, after installing the shipped runs and
    writing every pending run's ``config.json``; and how many shipped runs were installed."""
    pending: list[GridTask] = []
    installed = 0
    for task in grid.train:
        if task.done(store):
            continue
        task.prepare(store)
        if task.shipped is not None:
            installed += 1
        else:
            pending.append(task)
    for name in TASK_STAGES:
        pending += [t for t in grid.stage(name) if not t.done(store)]
    return pending, installed


def _write_outcome(
    out: Path, store: Store, grid: Grid, executor: Executor, this: Pass, complete: bool
) -> tuple[dict, dict]:
    """results.csv from the rows files, then the manifest of this pass (``complete`` or not);
    returns the pass's wall times and env-steps."""
    wall, steps = this.wall(), this.env_steps()
    layout.assemble_results(out)
    manifest = build_manifest(store, grid, wall, steps, complete)
    backend = executor.manifest(this)
    if backend is not None:
        manifest["backend"] = backend
    layout.write_manifest(out, manifest)
    return wall, steps


def run_grid(
    config: ExperimentConfig,
    out: str | Path,
    make_executor: Callable[[Grid], Executor],
    *,
    progress: bool = True,
    console: Any = None,
) -> Summary:
    """One pass of ``config``'s grid into the store ``out`` (module docstring), by the
    executor ``make_executor(grid)`` returns; it is made once the config and the store are
    known to be fine and before the store is claimed (Ray connects to its cluster there).
    SIGINT/SIGTERM (as ``KeyboardInterrupt`` or any exception the caller's handler raises)
    stops the executor's tasks after their checkpoint, writes the manifest (``complete``
    false) and propagates."""
    out = Path(out)
    check_ready(config)
    grid = build_grid(config)
    layout.check_claim(out, config.to_dict())
    executor = make_executor(grid)
    lock = layout.claim_and_lock(out, config.to_dict())
    store = Store(out, config)
    complete, this = False, None
    try:
        pending, installed = pending_tasks(store, grid)
        with GridDisplay(progress, console) as display:
            this = Pass(store, grid, pending, display)
            this.counts["train"] += installed
            try:
                executor.execute(store, grid, pending, this)
            finally:
                this.tick()
            complete = True
    finally:
        try:
            # refused while preparing the runs (a damaged run folder): nothing ran, so the
            # store's results and manifest stay as they were
            if this is not None:
                wall, steps = _write_outcome(out, store, grid, executor, this, complete)
        finally:
            lock.close()
    return Summary(
        out=str(out),
        runs=len(grid.train),
        runs_trained=this.counts["train"],
        evaluations=len(grid.evaluations),
        robustness=len(grid.robustness),
        mesh_analysis=len(grid.mesh_analysis),
        wall_s=wall["total"],
        env_steps=steps["total"],
        stage_wall_s={s: wall[s] for s in STAGES},
        stage_env_steps={s: steps[s] for s in STAGES},
        jobs=executor.jobs,
        threads=executor.threads,
    )


def build_manifest(
    store: Store, grid: Grid, wall: dict[str, float], steps: dict[str, int], complete: bool
) -> dict[str, Any]:
    """The manifest after this pass: its wall times and env-steps added to the earlier
    passes' (training env-steps are what the run folders record, so a resumed grid reports
    what it simulated once, not the epochs a kill made it redo)."""
    from lowdim.plugins import REPLACED_BUILTINS

    out, config = store.root, store.config
    previous = layout.read_manifest(out) or {}
    old_wall = previous.get("wall_s") if isinstance(previous.get("wall_s"), dict) else {}
    old_steps = previous.get("env_steps") if isinstance(previous.get("env_steps"), dict) else {}

    def add(old: dict, new: dict) -> dict:
        return {k: (old.get(k) or 0) + new.get(k, 0) for k in [*STAGES, "total"]}

    calibrations: dict[str, dict[str, Any]] = {}
    for task in grid.robustness:
        calibration = task.calibration(store)
        if calibration is not None:
            calibrations.setdefault(task.env, {})[task.disturbance] = calibration
    steps_total = add(old_steps, steps)
    steps_total["train"] = sum(t.env_steps(store) for t in grid.train)
    steps_total["total"] = sum(steps_total[s] for s in STAGES)
    wall_total = add(old_wall, wall)
    return {
        "lowdim_version": layout.lowdim_version(),
        "config": config.to_dict(),
        "profile": config.profile.to_dict(),
        "libraries": layout.library_versions(),
        "cpu": layout.cpu_info(),
        "wall_s": wall_total,
        "env_steps": steps_total,
        "robustness": calibrations,
        # A pass that stopped early leaves the store complete when every task had finished
        # already (a rerun refused on the way must not mark a finished store unfinished).
        "complete": complete or _all_done(store, grid),
        # env-steps per second of the whole store (every pass), stage by stage
        "throughput": {
            s: steps_total[s] / wall_total[s] if wall_total[s] > 0 else 0.0
            for s in (*STAGES, "total")
        },
        "shipped_runs": [str(t.folder(Store(Path("."), config))) for t in grid.train if t.shipped],
        "passes": int(previous.get("passes", 0) or 0) + 1,
        # built-in tasks or posts a plugin replaced (register_task(..., replace=True)): present
        # only then, so that such a store never reads as the built-ins'
        **({"replaced_builtins": list(REPLACED_BUILTINS)} if REPLACED_BUILTINS else {}),
    }


def _all_done(store: Store, grid: Grid) -> bool:
    try:
        return all(t.done(store) for t in grid.tasks())
    except (OSError, ValueError):  # a damaged file: not done
        return False

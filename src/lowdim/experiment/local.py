"""The local back end of ``lowdim reproduce``: the grid's tasks in child processes on this machine.

What runs and what is skipped is :func:`lowdim.experiment.scheduler.run_grid`'s business; this
module runs tasks, stage after stage, each as ``task.run(store, threads)`` in a child process
(``python -m lowdim.experiment.local PARENT STORE STAGE INDICES THREADS``; the child rebuilds the
grid from the store's own marker, so parent and child cannot disagree on it).

- **Side by side**: one run's batch (``2 * directions`` simulations, half empty once Hopper's
  rollouts end) rarely fills a machine, so independent training runs run at once, ``jobs`` of
  them with ``threads`` threads each (default: the widest stage, up to the cores).
- **Lockstep** (``train.lockstep``): one child per env trains every ready run of that env as one
  batch per epoch (:func:`lowdim.experiment.stages.train_group`, on ``device`` for warp); each
  run's folder is bit for bit the one it trains alone.
- **Measuring stages** (evaluation, robustness, mesh analysis: Python-bound simulations): up to
  one child per core, each taking every k-th task; with one child, in this process.
- **Stopping**: children get SIGTERM if reproduce dies (a training run checkpoints on it) and
  hold their run's lock (:func:`lowdim.experiment.store.run_lock`), so a restarted reproduce
  waits for an orphan; interrupted or failed, the executor stops and waits for every child, so
  the store stays resumable. Each child logs to ``DIR/logs/<run or stage worker>.log``.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from lowdim.experiment import store as layout
from lowdim.experiment.config import ExperimentConfig
from lowdim.experiment.grid import Grid, build_grid
from lowdim.experiment.scheduler import TASK_STAGES, Pass, StageFailed, Summary, run_grid
from lowdim.experiment.stages import GridTask, TrainTask, run_name, train_group
from lowdim.experiment.store import Store
from lowdim.plugins import child_environment, import_inherited

POLL_S = 0.2


def available_cores() -> int:
    from lowdim.envs.batch_env import available_cores as cores

    return cores()


def parallelism(
    grid: Grid, jobs: int | None, threads: int | None, lockstep: bool = False
) -> tuple[int, int]:
    """``(jobs, threads)``: training runs at once and simulation threads per run (with
    ``lockstep``: lockstep groups at once and threads per group).

    Given neither: as many runs as the widest training stage holds (runs from scratch, or the
    mesh runs that continue them; lockstep: one group per env that trains), at most one per
    core, and the cores split between them."""
    cores = available_cores()
    if jobs is None and threads is None:
        width = grid.width()
        if lockstep:
            width = max(1, len({t.env for t in grid.train if t.shipped is None}))
        jobs = min(cores, width)
    if jobs is None:
        jobs = max(1, cores // threads)
    if threads is None:
        threads = max(1, cores // jobs)
    return jobs, threads


class _Child:
    """A child process running tasks ``indices`` of ``stage`` (module docstring)."""

    def __init__(
        self,
        store: Store,
        stage: str,
        tasks: list[GridTask],
        indices: list[int],
        threads: int,
        log: str,
        device: str = "cpu",
    ) -> None:
        from lowdim._io import open_regular, safe_dir

        self.tasks = tasks
        self.log_path = store.root / layout.LOGS_DIR / f"{log}.log"
        self.label = tasks[0].label if stage == "train" else f"{stage} worker {log}"
        if stage == "train" and len(tasks) > 1:
            runs = ", ".join(f"{t.post} seed {t.seed}" for t in tasks[:3])
            more = ", ..." if len(tasks) > 3 else ""
            self.label = f"{tasks[0].env} {runs}{more} ({len(tasks)} in lockstep)"
        args = [str(os.getpid()), str(store.root), stage, ",".join(map(str, indices)), str(threads)]
        args += [device] if device != "cpu" else []
        safe_dir(store.root, self.log_path.parent)  # the store's own log, never a link's target
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND
        with os.fdopen(open_regular(self.log_path, flags, root=store.root), "ab") as log_file:
            # Own session: a Ctrl-C in the terminal reaches reproduce, which stops the children
            # itself (in order, so that it can wait for their checkpoints).
            self.process = subprocess.Popen(
                [sys.executable, "-m", "lowdim.experiment.local", *args],
                env={**os.environ, **child_environment()},  # the user's --import modules
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=log_file,
                start_new_session=True,
            )

    def stop(self) -> None:
        if self.process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.process.send_signal(signal.SIGTERM)

    def wait(self, timeout: float) -> None:
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                self.process.kill()
            self.process.wait()

    def failure(self) -> str:
        from lowdim._io import open_regular

        try:
            with os.fdopen(open_regular(self.log_path), "rb") as f:
                lines = f.read().decode(errors="replace").strip().splitlines()
        except OSError:
            lines = []
        last = lines[-1] if lines else "(no output)"
        what = self.label
        if self.tasks[0].stage == "train":
            what = f"training {'runs' if len(self.tasks) > 1 else 'run'} {self.label}"
        return f"{what} failed (exit {self.process.returncode}): {last} (log: {self.log_path})"


class LocalExecutor:
    """Runs tasks in child processes of this machine (module docstring)."""

    def __init__(self, jobs: int, threads: int, device: str = "cpu") -> None:
        self.jobs, self.threads, self.device = jobs, threads, device

    def manifest(self, this: Pass) -> None:
        return None

    def execute(self, store: Store, grid: Grid, pending: list[GridTask], this: Pass) -> None:
        for stage in ("train", *TASK_STAGES):
            tasks = [t for t in pending if t.stage == stage]
            this.begin(stage)
            if stage == "train":
                self._train(store, grid, tasks, this)
            else:
                self._measure(store, grid, stage, tasks, this)
            this.end(stage)

    def _train(self, store: Store, grid: Grid, pending: list[GridTask], this: Pass) -> None:
        """Every pending run, ``jobs`` children at once, each run once the run it continues has
        finished: a child per run, or with ``train.lockstep`` per group (module docstring)."""
        pending = list(pending)
        running: dict[Any, _Child] = {}
        try:
            while pending or running:
                for key, child in list(running.items()):
                    if child.process.poll() is None:
                        continue
                    del running[key]
                    if child.process.returncode != 0:
                        for task in child.tasks:  # a lockstep group's other runs may be done
                            if task.done(store):
                                this.finished(task)
                            else:
                                this.stopped(task)
                        raise StageFailed(child.failure())
                    for task in child.tasks:
                        this.finished(task)
                ready = [t for t in pending if all(d in this.done for d in t.deps)]
                for group in _groups(ready, store.config.train.lockstep):
                    if len(running) >= self.jobs:
                        break
                    for task in group:
                        pending.remove(task)
                    indices = [grid.train.index(task) for task in group]
                    log = run_name(group[0]) + ("-lockstep" if len(group) > 1 else "")
                    running[group[0].key] = _Child(
                        store, "train", group, indices, self.threads, log, self.device
                    )
                    for task in group:
                        this.running_run(task)
                if pending and not running:
                    raise StageFailed(
                        f"{pending[0].label} depends on a run that is not in the grid"
                    )
                this.tick()
                time.sleep(POLL_S)
        finally:
            _stop(running.values())

    def _measure(
        self, store: Store, grid: Grid, stage: str, pending: list[GridTask], this: Pass
    ) -> None:
        """Every pending task of a measuring stage, over up to one child per core."""
        if not pending:
            return
        workers = max(1, min(available_cores(), self.jobs * self.threads, len(pending)))
        threads = max(1, available_cores() // workers)
        if workers == 1:
            for task in pending:
                try:
                    task.run(store, threads)
                except ValueError as exc:  # a simulation that blew up, a damaged policy file
                    raise StageFailed(f"{stage} of {task.label} failed: {exc}") from None
                this.finished(task)
                this.tick()
            return
        indices = [grid.stage(stage).index(t) for t in pending]
        children = [
            _Child(
                store,
                stage,
                pending[w::workers],
                indices[w::workers],
                threads,
                f"{stage}-worker{w}",
            )
            for w in range(workers)
        ]
        left = list(pending)
        try:
            while children:
                for child in [c for c in children if c.process.poll() is not None]:
                    children.remove(child)
                    if child.process.returncode != 0:
                        raise StageFailed(child.failure())
                for task in [t for t in left if t.done(store)]:
                    left.remove(task)
                    this.finished(task)
                this.tick()
                time.sleep(POLL_S)
        finally:
            _stop(children)
        if left:
            raise StageFailed(f"{stage} of {left[0].label} did not finish")


def _groups(ready: list[Any], lockstep: bool) -> list[list[TrainTask]]:
    """The children to start for the ``ready`` runs: one run each, or with ``lockstep`` every
    ready run of an env together (envs in the grid's order)."""
    if not lockstep:
        return [[task] for task in ready]
    by_env: dict[str, list[TrainTask]] = {}
    for task in ready:
        by_env.setdefault(task.env, []).append(task)
    return list(by_env.values())


def _stop(children: Any) -> None:
    """Ask every child to stop (a training run checkpoints first) and wait for it."""
    children = list(children)
    for child in children:
        child.stop()
    for child in children:
        child.wait(timeout=60)


def run_local(
    config: ExperimentConfig,
    out: str | Path,
    *,
    jobs: int | None = None,
    threads: int | None = None,
    progress: bool = True,
    console: Any = None,
    device: str = "cpu",
) -> Summary:
    """Run the grid of ``config`` into the store ``out`` on this machine
    (:func:`lowdim.experiment.scheduler.run_grid` with a :class:`LocalExecutor`). ``device``:
    where the training runs simulate, on a ``train.physics`` that runs there (``"cuda"``: the
    GPU, for MuJoCo Warp)."""
    from lowdim.envs.physics import get_physics

    get_physics(config.train.physics).check_device(device, key="train.physics =")
    lockstep = config.train.lockstep
    return run_grid(
        config,
        out,
        lambda grid: LocalExecutor(*parallelism(grid, jobs, threads, lockstep), device=device),
        progress=progress,
        console=console,
    )


# ---------------------------------------------------------------------------- child process


def _child_main(argv: list[str]) -> None:
    """``python -m lowdim.experiment.local PARENT STORE STAGE INDICES THREADS [DEVICE]``: die
    with the parent (Linux: SIGTERM when it exits, so an orphan checkpoints and stops), then run
    the tasks of the store's own grid (training with ``train.lockstep``: all of them as one
    lockstep group, :func:`~lowdim.experiment.stages.train_group`)."""
    parent, root, stage, indices, threads, *rest = argv
    device = rest[0] if rest else "cpu"
    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    if os.getppid() != int(parent):  # the parent died before the line above took effect
        sys.exit(128 + signal.SIGTERM)
    # Outside an epoch (loading, building the simulation) a SIGTERM ends the child at once;
    # within one, training catches it, checkpoints and raises TrainingInterrupted.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    from lowdim.run import TrainingDiverged, TrainingInterrupted

    import_inherited()  # what the parent registered (lowdim --import), before the grid
    marker = layout.read_marker(root)
    if marker is None:
        sys.exit(f"lowdim: error: {root} is not a reproduce store")
    config = ExperimentConfig.from_dict(marker["config"])
    store = Store(Path(root), config)
    tasks = build_grid(config).stage(stage)
    chosen = [tasks[int(i)] for i in indices.split(",") if i]
    try:
        if stage == "train" and config.train.lockstep:
            train_group(store, chosen, int(threads), device)
        else:
            for task in chosen:
                if stage == "train":
                    task.run(store, int(threads), device=device)
                elif not task.done(store):
                    task.run(store, int(threads))
    except TrainingInterrupted as exc:
        print(f"lowdim: {exc}", file=sys.stderr)
        sys.exit(128 + exc.signum)
    except (ValueError, OSError, TrainingDiverged) as exc:
        print(f"lowdim: error: {' '.join(str(exc).split())}", file=sys.stderr)
        sys.exit(1)


if __name__ == "__main__":
    _child_main(sys.argv[1:])

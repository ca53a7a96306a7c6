"""The Ray back end of ``lowdim reproduce``: the same grid and store, as Ray tasks on a cluster.

``lowdim reproduce --backend ray [--address ADDR] [--cpus-per-run K]`` is
:func:`lowdim.experiment.scheduler.run_grid` with a :class:`RayExecutor`: every pending task
becomes one Ray task calling the same ``task.run(store, threads)`` as the local back end.

- **Dependencies are Ray's**: a task takes the ``ObjectRef`` of each pending run it reads, so
  Ray starts it once those returned; nothing polls the file system and stages overlap.
- **CPUs**: each task asks for ``num_cpus=K`` (an evaluation at most ``evaluation.episodes``)
  and simulates on exactly the CPUs Ray assigned it, never every core of the node (Ray does
  not narrow CPU affinity); BLAS pools are sized by the task's ``runtime_env``
  (:data:`BLAS_THREAD_VARS`). Results do not depend on K: bit for bit the local back end's.
- **One writer of the shared files**: workers write their tasks' files, the driver alone
  ``results.csv`` (every :data:`ASSEMBLE_EVERY_S` s) and ``manifest.json``, so ``--out`` must be
  on storage every node sees at the same path.
- **Faults**: a task whose worker or node dies is retried (:data:`MAX_RETRIES`) from its run's
  checkpoint; one that raised is not (it would raise again): the driver cancels the rest (a
  cancelled run checkpoints) and reports it. A restarted driver skips what is finished.

Ray is an optional extra: ``pip install 'lowdim[ray]'``, on every node.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Any

from lowdim.experiment import store as layout
from lowdim.experiment.config import ExperimentConfig
from lowdim.experiment.grid import Grid
from lowdim.experiment.ray_cluster import (
    BLAS_THREAD_VARS,
    connect,
    cpus_per_run,
    node_cpus,
    pinned_runtime_env,
    require_ray,
)
from lowdim.experiment.scheduler import Pass, StageFailed, Summary, run_grid
from lowdim.experiment.stages import GridTask
from lowdim.experiment.store import Store
from lowdim.plugins import child_environment, import_inherited

MAX_RETRIES = 3
"""Times a task whose worker or node died is started again (from its run's checkpoint)."""

ASSEMBLE_EVERY_S = 5.0
"""``results.csv`` is rebuilt from the rows files at most this often while tasks finish (it
reads every rows file) and once at the end."""

POLL_S = 0.5
"""How long one ``ray.wait`` waits before the progress display is refreshed."""


# ---------------------------------------------------------------------------- on a worker


def run_task(store: Store, task: GridTask, *upstream: Any) -> dict[str, Any]:
    """One task of the grid on a Ray worker: ``task.run`` on the CPUs Ray assigned.
    ``upstream``: the results of the pending runs it reads (Ray resolved the refs, so those
    runs are finished). Returns where and how it ran, for the manifest."""
    import ray

    import_inherited()  # the driver's lowdim --import modules (their registrations)
    assigned = ray.get_runtime_context().get_assigned_resources()
    cpus = max(1, int(assigned.get("CPU", 1)))
    facts = task.run(store, cpus)
    blas = sorted({str(os.environ.get(v)) for v in BLAS_THREAD_VARS})
    return {
        "node": ray.get_runtime_context().get_node_id(),
        "cpus": cpus,
        "blas_threads": blas[0] if len(blas) == 1 else blas,
        "pid": os.getpid(),
        **facts,
    }


def _failure(ray: Any, label: str, exc: BaseException) -> StageFailed:
    if isinstance(exc, ray.exceptions.RayTaskError):
        cause = exc.cause if exc.cause is not None else exc
        reason = " ".join(str(cause).split()) or type(cause).__name__
        return StageFailed(f"{label} failed: {reason}")
    reason = " ".join(str(exc).split()) or type(exc).__name__
    return StageFailed(
        f"{label} failed: {type(exc).__name__} after {MAX_RETRIES} retries ({reason}); "
        "Ray's worker logs are under /tmp/ray/session_latest/logs on the node that ran it"
    )


class RayExecutor:
    """Runs the pending tasks as Ray tasks (module docstring), ``k`` CPUs each."""

    def __init__(self, k: int, nodes: list[int], runtime_env: dict[str, Any] | None = None):
        self.k, self.nodes, self.extra = k, nodes, dict(runtime_env or {})
        self.jobs, self.threads = max(1, sum(c // k for c in nodes)), k
        self.eval_cpus = k

    def manifest(self, this: Pass) -> dict[str, Any]:
        return {
            "name": "ray",
            "cpus_per_run": self.k,
            "evaluation_cpus": self.eval_cpus,
            "nodes": len(self.nodes),
            "cluster_cpus": sum(self.nodes),
            # Stages overlap on Ray: a stage's wall_s runs from the start of the pass to its
            # last task's end.
            "stage_wall_s": "from the start of the pass to the stage's last task",
            "tasks": this.tasks,
        }

    def _options(self, cpus: int, name: str) -> dict[str, Any]:
        env = dict(self.extra)
        env_vars = {
            **pinned_runtime_env(cpus)["env_vars"],
            **child_environment(),
            **env.pop("env_vars", {}),
        }
        return {
            "num_cpus": cpus,
            "max_retries": MAX_RETRIES,  # the worker or its node died: start it again
            "retry_exceptions": False,  # it raised: it would raise again
            "runtime_env": {**env, "env_vars": env_vars},
            "name": name,
        }

    def execute(self, store: Store, grid: Grid, pending: list[GridTask], this: Pass) -> None:
        import ray

        self.eval_cpus = min(self.k, store.config.evaluation.episodes)
        remote = ray.remote(run_task)
        store_ref = ray.put(store)
        refs: dict[Any, Any] = {}  # task key -> its ref
        waiting: dict[Any, GridTask] = {}  # ref -> task
        for task in pending:  # stage by stage: every pending dep has its ref already
            cpus = self.eval_cpus if task.stage == "evaluate" else self.k
            upstream = [refs[d] for d in task.deps if d in refs]
            options = self._options(cpus, f"{task.stage} {task.label}")
            refs[task.key] = remote.options(**options).remote(store_ref, task, *upstream)
            waiting[refs[task.key]] = task
            this.begin(task.stage)
        try:
            self._stream(ray, store, waiting, this)
        finally:
            if waiting:  # interrupted or failed: stop the rest, let training runs checkpoint
                for ref in waiting:
                    with contextlib.suppress(Exception):
                        ray.cancel(ref)
                with contextlib.suppress(Exception):
                    ray.wait(list(waiting), num_returns=len(waiting), timeout=60)

    @staticmethod
    def _stream(ray: Any, store: Store, waiting: dict[Any, GridTask], this: Pass) -> None:
        """Handle each task as it finishes (``ray.wait``) until none is left, re-assembling
        ``results.csv`` as rows come in. The first failure raises :class:`StageFailed`."""
        dirty, assembled = False, time.perf_counter()
        while waiting:
            try:
                ready, _ = ray.wait(list(waiting), num_returns=len(waiting), timeout=POLL_S)
            except SystemError as exc:
                # An exception of the command's signal handler (SIGTERM), raised while Ray
                # waits, comes out of Ray's extension as a SystemError caused by it.
                if isinstance(exc.__cause__, Exception):
                    raise exc.__cause__ from None
                raise
            for ref in ready:
                task = waiting.pop(ref)
                try:
                    facts = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    what = "training run" if task.stage == "train" else task.stage
                    raise _failure(ray, f"{what} of {task.label}", exc) from None
                this.finished(task, facts)
                dirty = dirty or task.stage != "train"
            if dirty and time.perf_counter() - assembled >= ASSEMBLE_EVERY_S:
                layout.assemble_results(store.root)  # results.csv grows as tasks finish
                dirty, assembled = False, time.perf_counter()
            this.tick()


def run_ray(
    config: ExperimentConfig,
    out: str | Path,
    *,
    address: str | None = None,
    cpus: int | None = None,
    progress: bool = True,
    console: Any = None,
    runtime_env: dict[str, Any] | None = None,
) -> Summary:
    """Run the grid of ``config`` into the store ``out`` on Ray (see the module docstring).

    ``address``: the cluster (None: see :func:`connect`; a process already connected, e.g. a
    test's ``ray.init``, stays on its cluster). ``cpus``: ``--cpus-per-run`` (None: see
    :func:`cpus_per_run`). ``runtime_env``: added to every task's Ray ``runtime_env`` (its
    ``env_vars`` merged with the CPU pinning). Interrupted (``KeyboardInterrupt``, or whatever
    the caller's signal handler raises), it cancels the running tasks, whose training runs
    checkpoint, writes the manifest (``complete`` false) and propagates; a failed task raises
    :class:`StageFailed` naming it. ``train.lockstep`` is refused (``ValueError``) before
    anything runs: Ray trains each run as a task of its own."""
    if config.train.lockstep:
        raise ValueError(
            "train.lockstep: the Ray back end trains each run as a Ray task of its own; "
            "run lockstep groups with --backend local, or set train.lockstep = false"
        )
    ray = require_ray()
    # Workers on other nodes open the same paths: the store must be named absolutely.
    out = Path(out).resolve()
    connected_here = False

    def make_executor(grid: Grid) -> RayExecutor:
        nonlocal connected_here
        connected_here = connect(address)
        nodes = node_cpus()
        return RayExecutor(cpus_per_run(grid, cpus, nodes), nodes, runtime_env)

    try:
        return run_grid(config, out, make_executor, progress=progress, console=console)
    finally:
        if connected_here:
            ray.shutdown()

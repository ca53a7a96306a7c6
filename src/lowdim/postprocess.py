"""Reward post-processors: divide a rollout's return by a dimension of its trajectory.

Paper Section 3.1, equation (post)::

    R_*(s, a) = (1 / D_*(s)) * sum_t r(s_t, a_t, s_{t+1})

The agent (ARS) sees ``R_*`` instead of the return, so among policies with similar returns it
prefers the ones whose closed-loop trajectory has a lower fractional dimension. ``D_*`` is measured
on the states the policy acted on, normalised with the policy's running mean/std (Appendix).

- ``identity``: ``D = 1``; the return is unchanged (plain ARS).
- ``lower-mesh`` / ``upper-mesh``: the clipped mesh dimension of Section 3.1,
  ``D = clip(dim(states[Tr:]), 1, n_obs / 2)`` with ``Tr = 200`` steps of transient left out; a
  rollout that terminated early gets the worst value ``n_obs / 2`` so that falling over is never a
  way to a small dimension.
- ``correlation`` / ``mle``: beyond the paper, the correlation dimension and the
  maximum-likelihood dimension of :mod:`lowdim.dims`, clipped and measured like the mesh ones
  (``Tr`` left out, ``n_obs / 2`` for a terminated rollout).
- ``lower-mesh-noisy``: ``lower-mesh`` trained under Table 2's noise (action 0.01, observation
  0.001 std) on every training rollout: the paper's own suggestion (Section 4, "if we were to add
  noise at training time, the learning may be able to find ways to lower the mesh dimension that
  is more robust to noise").
- ``madogram`` / ``variogram``: the variation estimators of the Appendix (order 1 / 2) over the
  whole rollout, inserted directly (no clipping, no transient, as in the paper). Decisions where
  the paper is silent: a terminated rollout is measured over the states it has (termination
  already costs it its remaining rewards); a rollout too short to measure (fewer than 3 states)
  or whose estimate is not a finite positive number gets ``n_obs / 2`` like a failed mesh.

A post-processor is a small object with a ``name``: subclass :class:`PostProcessor`, implement
``dimension`` for one rollout, and :func:`register` it; :func:`make_postprocessor` builds one by
name. With ``workers > 1`` a batch of rollouts is measured in parallel: on a pool of worker
processes (a mesh dimension of a 1000-step rollout is many small NumPy calls, so threads would
mostly wait for the GIL), or on threads where processes cannot be forked safely (another Python
thread is running: a progress bar, Ray, Jupyter). Call :func:`start_workers` early to fork them
while the process is still single-threaded. Each rollout's ``D`` is a pure function of its
states, so the result never depends on the number or kind of workers.
"""

from __future__ import annotations

import gc
import itertools
import multiprocessing
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from lowdim.profile import TABLE2_ACTION_STD, TABLE2_OBS_STD

TRANSIENT_STEPS = 200
"""Tr of Section 3.1: states before this step are left out of the mesh dimension."""


@dataclass(frozen=True)
class PostProcessed:
    """Post-processed returns and the dimension ``D`` each return was divided by."""

    returns: np.ndarray
    dims: np.ndarray


class PostProcessor:
    """Divides each rollout's return by a dimension of its (normalised) states.

    The class attributes are the post-processor's entry in the registry (:func:`register`),
    which the rest of lowdim reads instead of lists of its own: the config's choices, the
    experiment's training plan, the report's reader and tables, the CLI's help.
    """

    name: ClassVar[str] = ""
    needs_states: ClassVar[bool] = True
    continues_baseline: ClassVar[bool] = False
    """Trained for ``train.mesh_epochs`` from the seed's baseline policy (identity; Hopper:
    madogram), as the paper trains its mesh posts (Table 1 footnote), rather than from scratch
    for ``train.scratch_epochs``."""
    report_tables: ClassVar[tuple[str, ...]] = ()
    """The report's tables that compare it with the baseline (:data:`REPORT_TABLES`); every
    post appears in Table 4 (robustness) and the learning curves whatever this says."""
    train_action_std: ClassVar[float] = 0.0
    """Gaussian noise (std) on every training rollout's actions (0: none, as the paper)."""
    train_obs_std: ClassVar[float] = 0.0
    """Gaussian noise (std) on the observations the policy sees in training (0: none)."""

    @classmethod
    def training_noise(cls) -> dict[str, float]:
        """The rollout options of its training noise (empty without noise)."""
        noise = {"action_std": cls.train_action_std, "obs_std": cls.train_obs_std}
        return {key: float(value) for key, value in noise.items() if value}

    def dimension(self, states: np.ndarray, terminated: bool) -> float:
        """``D`` for one rollout: ``states`` (length, n_obs), normalised, until termination."""
        raise NotImplementedError

    def __call__(
        self,
        returns: np.ndarray,
        states: np.ndarray | None,
        lengths: np.ndarray,
        terminated: np.ndarray,
        *,
        threads: int = 1,
    ) -> PostProcessed:
        """Post-process a batch: ``returns`` (P,), ``states`` (P, T, n_obs) normalised with the
        policy's statistics, ``lengths`` (P,) valid rows of each, ``terminated`` (P,) bool."""
        returns = np.asarray(returns, dtype=np.float64)
        if not self.needs_states:
            dims = _dimensions(self, [(np.empty((0, 0)), bool(t)) for t in terminated])
            dims = _checked_dims(self, dims)
            return PostProcessed(returns / dims, dims)
        if states is None:
            raise ValueError(f"the {self.name} post-processor needs the rollouts' states")
        jobs = [(states[i, : int(lengths[i])], bool(terminated[i])) for i in range(len(returns))]
        workers = min(threads, len(jobs))
        dims = _parallel_dimensions(self, jobs, workers) if workers > 1 else _dimensions(self, jobs)
        dims = _checked_dims(self, dims)
        return PostProcessed(returns / dims, dims)


class PostProcessorError(ValueError):
    """A post-processor failed on a rollout or gave a dimension that is not a number > 0."""


def _dimensions(post: PostProcessor, jobs: list[tuple[np.ndarray, bool]]) -> list[float]:
    try:
        return [post.dimension(states, terminated) for states, terminated in jobs]
    except Exception as exc:  # a plugin's code: one line naming it, not a traceback
        raise PostProcessorError(
            f"post-processor {post.name!r} failed on a rollout: {type(exc).__name__}: {exc}"
        ) from None


def _checked_dims(post: PostProcessor, dims: Sequence[float]) -> np.ndarray:
    """``dims`` as floats, or a :class:`PostProcessorError`: a dimension that is negative, 0,
    NaN or not a number would flip or void the training signal (the return is divided by
    it) without a word."""
    try:
        values = np.asarray(dims, dtype=np.float64)
    except (TypeError, ValueError):
        raise PostProcessorError(
            f"post-processor {post.name!r} returned a dimension that is not a number"
        ) from None
    bad = ~(np.isfinite(values) & (values > 0))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise PostProcessorError(
            f"post-processor {post.name!r} returned dimension {float(values[i])!r} for "
            f"rollout {i}; a dimension must be a finite number > 0 (the return is divided by it)"
        )
    return values


_PROCESS_POOLS: dict[int, ProcessPoolExecutor] = {}
"""Started pools by size; they last until the interpreter exits (concurrent.futures joins them)."""
_POOL_THREADS: set[threading.Thread] = set()
"""The Python threads our pools run (their manager and queue feeder): no reason not to fork."""


def _init_worker(parent: int) -> None:
    # Ctrl-C reaches the whole process group; the training loop handles it, not the workers.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # A worker forked while the training loop's SIGTERM handler was installed would run it.
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # The parent's pid comes from the parent: os.getppid() here would name init (or a
    # subreaper) if the parent died before this worker got this far, and it would never exit.
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    """End this worker once the process that forked it is gone (SIGKILL, out of memory): the
    copies of the task pipe the workers inherit from each other keep it open, so without this
    a worker would wait for work for ever."""
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(0)


def _fork_is_safe() -> bool:
    """Fork only from a process with no other Python thread: one that holds a lock at the fork
    (a progress bar writing to stderr, Ray's or Jupyter's service threads) leaves it locked
    forever in the child, which can hang the worker and the training that waits on it. Native
    threads (MuJoCo's, OpenBLAS's) hold no Python lock, and glibc and OpenBLAS handle fork."""
    others = set(threading.enumerate()) - _POOL_THREADS - {threading.main_thread()}
    return "fork" in multiprocessing.get_all_start_methods() and not others


def _process_pool(workers: int) -> ProcessPoolExecutor | None:
    """A lasting pool of at least ``workers`` processes (None: use threads instead).

    A started pool that is large enough is reused; a new one is forked only where
    :func:`_fork_is_safe`. Fork, not spawn: a spawned worker re-imports the user's ``__main__``
    script, which breaks scripts without an ``if __name__ == "__main__"`` guard. The workers only
    run NumPy code, and :func:`start_workers` lets callers fork them early.
    """
    large_enough = [size for size in _PROCESS_POOLS if size >= workers]
    if large_enough:
        return _PROCESS_POOLS[min(large_enough)]
    if not _fork_is_safe():
        return None
    before = set(threading.enumerate())
    # A worker must never free what it inherited: garbage that owns a native thread pool
    # (MuJoCo's, e.g. a dropped BatchEnv) would have its destructor join threads that do not
    # exist in the child, which hangs or aborts the worker. So garbage is freed here, where its
    # threads live, and whatever the parent holds is frozen out of the workers' collections.
    gc.collect()
    gc.freeze()
    try:
        pool = ProcessPoolExecutor(
            workers,
            mp_context=multiprocessing.get_context("fork"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        list(pool.map(abs, range(workers)))  # fork every worker now
    except (OSError, ValueError, BrokenProcessPool):
        return None
    finally:
        gc.unfreeze()  # the parent collects as before
        _POOL_THREADS.update(set(threading.enumerate()) - before)
    _PROCESS_POOLS[workers] = pool
    return pool


def start_workers(workers: int) -> None:
    """Fork the worker processes of ``workers``-way post-processing now, before simulation
    threads or a progress bar start; later calls with ``threads <= workers`` reuse them."""
    if workers > 1:
        _process_pool(workers)


def _parallel_dimensions(
    post: PostProcessor, jobs: list[tuple[np.ndarray, bool]], workers: int
) -> list[float]:
    """``D`` of every job on ``workers`` processes, one contiguous slice each, in job order."""
    bounds = [k * len(jobs) // workers for k in range(workers + 1)]
    slices = [jobs[lo:hi] for lo, hi in itertools.pairwise(bounds)]
    pool = _process_pool(workers)
    if pool is not None:
        try:
            parts = list(pool.map(_dimensions, [post] * workers, slices))
            return [d for part in parts for d in part]
        except BrokenProcessPool:  # a worker died: start a fresh pool next time
            for size in [size for size, p in _PROCESS_POOLS.items() if p is pool]:
                del _PROCESS_POOLS[size]
            pool.shutdown(wait=False, cancel_futures=True)
        except (pickle.PicklingError, AttributeError, TypeError):
            pass  # e.g. a post-processor class defined inside a function: use threads
    with ThreadPoolExecutor(max_workers=workers) as threads:
        parts = list(threads.map(_dimensions, [post] * workers, slices))
    return [d for part in parts for d in part]


def _worst(states: np.ndarray) -> float:
    """``n_obs / 2``: the paper's worst-case dimension of a system (Section 3.1)."""
    return states.shape[1] / 2.0


class Identity(PostProcessor):
    """``D = 1``: the return is passed through unchanged (the identity post-processor)."""

    name = "identity"
    needs_states = False

    def dimension(self, states: np.ndarray, terminated: bool) -> float:
        return 1.0


class AfterTransient(PostProcessor):
    """A clipped dimension of the states after the transient (Section 3.1):
    ``clip(measure(s[Tr:]), 1, n_obs/2)``, and ``n_obs/2`` for a terminated rollout, one too
    short to measure (fewer than ``min_states`` states after ``Tr``) or a non-finite value.
    ``transient`` is set from the ARS config's ``Tr`` by training."""

    min_states: ClassVar[int] = 2

    def __init__(self, transient: int = TRANSIENT_STEPS) -> None:
        if transient < 0:
            raise ValueError(f"transient must be >= 0 steps, got {transient}")
        self.transient = int(transient)

    def measure(self, states: np.ndarray) -> float:
        raise NotImplementedError

    def dimension(self, states: np.ndarray, terminated: bool) -> float:
        worst = _worst(states)
        tail = states[self.transient :]
        if terminated or len(tail) < self.min_states or not np.all(np.isfinite(tail)):
            return worst
        value = float(self.measure(tail))
        return float(np.clip(value, 1.0, worst)) if np.isfinite(value) else worst


class MeshDimension(AfterTransient):
    """Clipped mesh dimension (Section 3.1, Algorithm 2): ``clip(dim(s[Tr:]), 1, n_obs/2)``."""

    bound: ClassVar[str] = "lower"

    def __init__(self, transient: int = TRANSIENT_STEPS, **mesh_options: float) -> None:
        super().__init__(transient)
        self.mesh_options = mesh_options

    def measure(self, states: np.ndarray) -> float:
        from lowdim.dims import mesh_dimension

        return getattr(mesh_dimension(states, **self.mesh_options), self.bound)


class LowerMesh(MeshDimension):
    name = "lower-mesh"
    bound = "lower"
    continues_baseline = True
    report_tables = ("mesh", "set")


class LowerMeshUnderNoise(LowerMesh):
    """``lower-mesh`` trained with Table 2's noise on every rollout (paper Section 4's
    suggestion): ARS then favours policies whose dimension stays low when disturbed."""

    name = "lower-mesh-noisy"
    train_action_std = TABLE2_ACTION_STD
    train_obs_std = TABLE2_OBS_STD


class UpperMesh(MeshDimension):
    name = "upper-mesh"
    bound = "upper"
    continues_baseline = True
    report_tables = ("mesh",)


class SetDimension(AfterTransient):
    """A dimension of the set of states (not of the time series), clipped like the mesh ones.
    Subclasses name the estimator of :mod:`lowdim.dims` (``estimator``); the validation suite
    found both closer to the truth than the mesh dimensions at rollout lengths
    (docs/estimators.md)."""

    estimator: ClassVar[str] = ""
    min_states = 3
    continues_baseline = True
    report_tables = ("set",)

    def measure(self, states: np.ndarray) -> float:
        import lowdim.dims

        return getattr(lowdim.dims, self.estimator)(states)


class Correlation(SetDimension):
    """Grassberger-Procaccia correlation dimension (:func:`lowdim.dims.correlation_dimension`)."""

    name = "correlation"
    estimator = "correlation_dimension"


class MaximumLikelihood(SetDimension):
    """Levina-Bickel maximum-likelihood dimension (:func:`lowdim.dims.mle_dimension`)."""

    name = "mle"
    estimator = "mle_dimension"


class Variation(PostProcessor):
    """Variation estimator of order ``p`` (Appendix, eq. var) over the whole rollout.

    ``authors=True`` uses the authors' released variant (L1 norm, not raised to the power p),
    which reproduces the paper's variogram columns; the default is the paper's equation.
    """

    order: ClassVar[float] = 1.0
    report_tables = ("variation",)

    def __init__(self, authors: bool = False) -> None:
        self.authors = bool(authors)

    def dimension(self, states: np.ndarray, terminated: bool) -> float:
        from lowdim.dims import variation_dimension

        worst = _worst(states)
        if len(states) < 3 or not np.all(np.isfinite(states)):
            return worst
        value = float(variation_dimension(states, order=self.order, **_variant(self.authors)))
        return value if np.isfinite(value) and value > 0 else worst


class Madogram(Variation):
    name = "madogram"
    order = 1.0


class Variogram(Variation):
    name = "variogram"
    order = 2.0


def _variant(authors: bool) -> dict[str, object]:
    """Keyword arguments selecting the authors' variation variant in :mod:`lowdim.dims`."""
    return {"norm": "authors"} if authors else {}


POSTPROCESSORS: dict[str, Callable[..., PostProcessor]] = {}
"""Registry: post-processor name -> factory (a :class:`PostProcessor` subclass), in the order
the report lists them."""

REPORT_TABLES: dict[str, str] = {
    "mesh": "Tables 1 and 2: mesh dimensions and returns, noiseless and under noise",
    "variation": "Table 3: variation dimensions beside the lower mesh dimension (vs identity)",
    "set": "Table 6 (beyond the paper): correlation and MLE dimensions",
}
"""The report tables a post-processor can ask to be compared in (``report_tables``)."""


def register(
    factory: Callable[..., PostProcessor], name: str | None = None, *, replace: bool = False
) -> None:
    """Make ``factory`` available by name everywhere: :func:`make_postprocessor`, ``lowdim
    train --post``, a reproduce config's ``posts`` and the report (one function and this call
    are all a new post-processor needs; see the README's example). A factory that is not a
    :class:`PostProcessor` subclass is trained from scratch and appears in no comparison table
    but Table 4. A built-in name is refused unless ``replace=True``, which says so on stderr
    and in every run's config.json and store's manifest
    (:func:`lowdim.plugins.replaced_builtin`)."""
    key = name or getattr(factory, "name", "")
    if not key or not isinstance(key, str) or key != key.strip().lower().replace("_", "-"):
        raise ValueError(
            f"a post-processor needs a non-empty lower-case name with '-' for spaces, got {key!r}"
        )
    unknown = set(getattr(factory, "report_tables", ())) - set(REPORT_TABLES)
    if unknown:
        raise ValueError(
            f"{key}: unknown report tables {sorted(unknown)}; "
            f"choose from {', '.join(REPORT_TABLES)}"
        )
    if key in BUILTIN_POSTS and POSTPROCESSORS.get(key) is not factory:
        if not replace:
            raise ValueError(
                f"{key!r} is one of lowdim's built-in post-processors and cannot be registered "
                "again; register yours under another name (or pass replace=True, which every "
                "result records)"
            )
        from lowdim.plugins import replaced_builtin

        replaced_builtin("post-processor", key)
    POSTPROCESSORS[key] = factory


BUILTIN_POSTS: frozenset[str] = frozenset()  # sealed once the built-ins are registered

for _cls in (
    Identity,
    Madogram,
    Variogram,
    LowerMesh,
    UpperMesh,
    Correlation,
    MaximumLikelihood,
    LowerMeshUnderNoise,
):
    register(_cls)
BUILTIN_POSTS = frozenset(POSTPROCESSORS)


class EstimatorPost(SetDimension):
    """``D`` = a registered estimator's value (:mod:`lowdim.dims.registry`), clipped like the
    mesh ones; one subclass per estimator that names a post not registered otherwise."""

    estimator_name: ClassVar[str] = ""

    def measure(self, states: np.ndarray) -> float:
        from lowdim.dims.registry import measure

        return measure(states, names=(self.estimator_name,))[0][self.estimator_name]

    def __reduce__(self):  # a worker process rebuilds it by name (the class is made at run time)
        return (_rebuild_post, (self.name, self.transient))


def _rebuild_post(name: str, transient: int) -> PostProcessor:
    return POSTPROCESSORS[name](transient)


def _estimator_post(estimator) -> None:
    """Register the post of a registered estimator that names a post not registered yet: an
    :class:`EstimatorPost`, continued from the baseline and compared in Table 6, like
    ``correlation`` and ``mle``."""
    if estimator.post is None or estimator.post in POSTPROCESSORS:
        return
    attributes = {
        "name": estimator.post,
        "estimator_name": estimator.name,
        "__doc__": f"D = the {estimator.name!r} estimator of lowdim.dims.registry.",
    }
    register(type(f"EstimatorPost[{estimator.post}]", (EstimatorPost,), attributes))


def _follow_estimators() -> None:
    from lowdim.dims.registry import on_register

    on_register(_estimator_post)


_follow_estimators()


def postprocessor_names() -> tuple[str, ...]:
    """Every registered post-processor, in the report's order."""
    return tuple(POSTPROCESSORS)


class _RegisteredNames(Sequence[str]):
    """The registry's names as a sequence read at each use, so a module-level constant
    (``lowdim.report.reader.POSTS``) includes a post registered after that module's import."""

    def __getitem__(self, i):  # type: ignore[override]
        return postprocessor_names()[i]

    def __len__(self) -> int:
        return len(POSTPROCESSORS)

    def __contains__(self, name: object) -> bool:
        return name in POSTPROCESSORS

    def __repr__(self) -> str:
        return f"REGISTERED_POSTS{postprocessor_names()}"


REGISTERED_POSTS: Sequence[str] = _RegisteredNames()
"""Every registered post-processor (a live view of :data:`POSTPROCESSORS`'s names)."""


def continued_posts() -> tuple[str, ...]:
    """The posts trained from the seed's baseline policy (``continues_baseline``)."""
    return tuple(n for n, f in POSTPROCESSORS.items() if getattr(f, "continues_baseline", False))


def posts_in_table(table: str) -> tuple[str, ...]:
    """The posts that ask to be compared in the report's ``table`` (:data:`REPORT_TABLES`)."""
    if table not in REPORT_TABLES:
        raise ValueError(f"unknown report table {table!r}; choose from {', '.join(REPORT_TABLES)}")
    return tuple(n for n, f in POSTPROCESSORS.items() if table in getattr(f, "report_tables", ()))


def make_postprocessor(name: str | PostProcessor, **options: object) -> PostProcessor:
    """The post-processor called ``name`` (a :class:`PostProcessor` is returned as is)."""
    if isinstance(name, PostProcessor):
        return name
    key = str(name).strip().lower().replace("_", "-")
    if key not in POSTPROCESSORS:
        valid = ", ".join(POSTPROCESSORS)
        raise ValueError(f"unknown post-processor {name!r}; choose one of: {valid}")
    return POSTPROCESSORS[key](**options)

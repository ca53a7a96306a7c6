"""The estimator validation suite: every estimator on sets of known dimension.

For each reference system (:data:`lowdim.dims.reference.SYSTEMS`) x size ``n`` x noise level x
realisation, one set is drawn and every applicable estimator is run on it; the summary per
(system, n, noise, estimator) is the mean estimate, its bias (mean - known), standard deviation
over realisations, root-mean-square error and the mean wall time per call.

Which estimator is compared with which known value (:class:`Estimator` ``target``):

- ``lower-mesh``, ``upper-mesh`` (Algorithm 2 of the paper) -> the box-counting dimension;
- ``correlation`` (Grassberger-Procaccia) and ``mle`` (Levina-Bickel) -> the correlation
  dimension (for the MLE, a nearest-neighbour estimate of the local dimension, this is the
  closest of the published values: it lies between the correlation and box dimensions, which
  differ by at most 0.05 here);
- ``madogram``, ``variogram`` -> the dimension of the graph of the time series (1 for every
  smooth flow, ``2 - H`` for fractional Brownian motion).

An estimator runs on a system only where the system knows its target: the fBm rows have only the
variation estimators (the set of states of a 1-D path is an interval; its graph is what is
rough), the maps (Henon, Sierpinski) have no graph dimension, so no variation estimators.

The correlation and MLE estimators are in the table when their modules
(:mod:`lowdim.dims.correlation`, :mod:`lowdim.dims.mle`) can be imported.

The gaits (exactly and nearly periodic closed curves, the van der Pol limit cycle,
fixed points with jitter; ``family="gait"`` in :data:`~lowdim.dims.reference.SYSTEMS`) run like
the other systems; the fixed points, whose jitter is their noise (``takes_noise=False``), run at
noise 0 only.

Peer estimators (``estimators(peers=True)``, ``SuiteConfig(peers=True)``, ``lowdim bench
estimators --peers``; ``pip install 'lowdim[peers]'``), all against the correlation dimension,
each at its package's defaults:

- ``skdim-corrint``, ``skdim-mle``, ``skdim-twonn``, ``skdim-mom``: scikit-dimension's
  ``skdim.id.CorrInt()``, ``MLE()``, ``TwoNN()``, ``MOM()``, ``.fit(x).dimension_`` on the
  states;
- ``nolds-corr-dim``: ``nolds.corr_dim`` (Grassberger-Procaccia, radii 0.1 to 0.5 times the
  standard deviation of all entries, RANSAC line fit). nolds delay-embeds a scalar series; the
  states are passed whole with ``emb_dim=1`` (each embedded vector is then one state) and a
  ``dist`` that is the Euclidean distance between states, so it measures the same set as the
  others. Its RANSAC fit draws from NumPy's global random state: it is seeded (0) for the call
  and restored after, so the suite stays deterministic. It holds all ``n**2`` distances
  (800 MB at n = 10,000).

A peer that raises or returns a non-finite value on a set gives NaN (a failed estimate) in its
row; its warnings are silenced.

Determinism: the set of realisation ``r`` of system ``s`` at size ``n`` is drawn from
``SeedSequence(seed, spawn_key=(crc32(s), n, r))`` (its first spawned child; the second draws
the noise, the same standard normals scaled for every noise level, so noise levels are
paired). A row's numbers therefore do not depend on which other systems, sizes or noise levels
are run, on the order of the work, or on how many processes do it; the timings do.
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from lowdim.dims.reference import SYSTEMS, add_noise
from lowdim.dims.registry import TARGETS

__all__ = [
    "FULL",
    "PEERS",
    "QUICK",
    "TARGETS",
    "Estimator",
    "SuiteConfig",
    "SuiteResult",
    "check_config",
    "estimators",
    "markdown_tables",
    "noises_for",
    "peer_estimators",
    "run_suite",
]


@dataclass(frozen=True)
class Estimator:
    """An entry of the estimator table: ``fn(x) -> float`` and the known value it targets."""

    name: str
    fn: Callable[[np.ndarray], float]
    target: str  # a key of TARGETS
    description: str


PEERS = ("skdim-corrint", "skdim-mle", "skdim-twonn", "skdim-mom", "nolds-corr-dim")
"""The peer estimators' names (:func:`peer_estimators`), in display order."""

_PEERS_HINT = "pip install 'lowdim[peers]'"
_SKDIM_CLASSES = {
    "skdim-corrint": "CorrInt",
    "skdim-mle": "MLE",
    "skdim-twonn": "TwoNN",
    "skdim-mom": "MOM",
}


def _peer_call(fn: Callable[[np.ndarray], Any], x: np.ndarray) -> float:
    """``float(fn(x))`` with the peer's warnings silenced; whatever it raises becomes a
    ValueError (a failed estimate, NaN in the table)."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return float(fn(x))
    except ValueError:
        raise
    except Exception as exc:  # a peer's failure, whatever it is, is a failed estimate
        raise ValueError(f"{type(exc).__name__}: {exc}") from exc


def _skdim_dimension(class_name: str, x: np.ndarray) -> float:
    import skdim

    return _peer_call(lambda s: getattr(skdim.id, class_name)().fit(s).dimension_, x)


def _state_distance(vectors: np.ndarray, vector: np.ndarray) -> np.ndarray:
    """nolds' ``dist(2d-array, 1d-array)`` for embedded vectors that are whole states
    (``emb_dim=1``: shapes ``(k, 1, d)`` and ``(1, d)``): the Euclidean distance of each."""
    diff = np.asarray(vectors, dtype=np.float64) - vector
    flat = diff.reshape(diff.shape[0], math.prod(diff.shape[1:]))  # (0, d) for the last state
    return np.sqrt((flat**2).sum(axis=1))


def _nolds_corr_dim(x: np.ndarray) -> float:
    import nolds

    def call(states: np.ndarray) -> float:
        # RANSAC (sklearn, no random_state) draws from NumPy's legacy global state
        saved = np.random.get_state()  # noqa: NPY002
        np.random.seed(0)  # noqa: NPY002
        try:
            return nolds.corr_dim(states, 1, dist=_state_distance)
        finally:
            np.random.set_state(saved)  # noqa: NPY002

    return _peer_call(call, np.asarray(x, dtype=np.float64))


def _import_problem(module: str) -> str | None:
    """Why ``module`` does not import (any exception: nolds 0.6.3 raises a TypeError on
    Python 3.11), or None."""
    import importlib
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # nolds 0.6.2 on pkg_resources: deprecated
            importlib.import_module(module)
    except Exception as exc:
        return f"{module}: {type(exc).__name__}: {exc}"
    return None


def peer_estimators() -> dict[str, Estimator]:
    """The peer estimators (module docstring), name -> :class:`Estimator`; ``ImportError``
    saying ``pip install 'lowdim[peers]'`` when scikit-dimension or nolds does not import."""
    problems = [p for p in map(_import_problem, ("skdim", "nolds")) if p]
    if problems:
        raise ImportError(
            f"the peer estimators need scikit-dimension and nolds: {_PEERS_HINT} "
            f"({'; '.join(problems)})"
        )
    from functools import partial

    table = {
        name: Estimator(
            name,
            partial(_skdim_dimension, class_name),
            "correlation",
            f"scikit-dimension skdim.id.{class_name}() at its defaults (peer)",
        )
        for name, class_name in _SKDIM_CLASSES.items()
    }
    table["nolds-corr-dim"] = Estimator(
        "nolds-corr-dim",
        _nolds_corr_dim,
        "correlation",
        "nolds.corr_dim on the states (emb_dim=1, Euclidean distance), its defaults (peer)",
    )
    return table


def estimators(peers: bool = False) -> dict[str, Estimator]:
    """The estimator table, name -> :class:`Estimator`, in display order: every registered
    estimator (:mod:`lowdim.dims.registry`; named as its post where it has one, so the lower
    mesh dimension is ``lower-mesh``); ``peers=True`` adds :func:`peer_estimators` (an
    ``ImportError`` when their packages are missing)."""
    from functools import partial

    from lowdim.dims.registry import estimators as registered

    table = {}
    for entry in registered().values():
        name = entry.post or entry.name
        table[name] = Estimator(name, partial(_registered, entry.name), entry.target,
                                entry.description or entry.label or entry.name)  # fmt: skip
    if peers:
        table.update(peer_estimators())
    return table


def _registered(name: str, x: np.ndarray) -> float:
    from lowdim.dims.registry import get_estimator

    entry = get_estimator(name)
    return entry.value(entry.compute(x, {}))


def noises_for(system: str, noises: Iterable[float]) -> tuple[float, ...]:
    """The noise levels ``system`` runs at: all of them, or only 0 for a system whose own
    jitter is its noise (``takes_noise=False``: the fixed points)."""
    if SYSTEMS[system].takes_noise:
        return tuple(noises)
    return tuple(v for v in noises if v == 0)


@dataclass(frozen=True)
class SuiteConfig:
    """What to run. ``estimator_names`` empty: every estimator of :func:`estimators`
    (``peers=True``: with the peer estimators). ``realisations_at`` overrides
    ``realisations`` for the sizes it names (fewer for the largest, where the run is slow)."""

    systems: tuple[str, ...] = tuple(SYSTEMS)
    sizes: tuple[int, ...] = (800, 2000, 10_000)
    noises: tuple[float, ...] = (0.0, 0.01)
    realisations: int = 30
    estimator_names: tuple[str, ...] = ()
    seed: int = 0
    realisations_at: tuple[tuple[int, int], ...] = ()
    peers: bool = False

    def realisations_for(self, n: int) -> int:
        return dict(self.realisations_at).get(n, self.realisations)

    def chosen_estimators(self) -> tuple[str, ...]:
        return self.estimator_names or tuple(estimators(self.peers))


FULL = SuiteConfig()
"""The whole suite: every system (the 10 reference sets and the 7 gaits) x n in (800,
2000, 10000) x noise in (0, 0.01) x 30 realisations."""
QUICK = SuiteConfig(sizes=(800,), realisations=2)
"""A small version for tests and a first look: n = 800 (the paper's), 2 realisations."""


def check_config(config: SuiteConfig) -> SuiteConfig:
    """``config`` with its names and numbers checked; ``ValueError`` says what is wrong."""
    table = estimators(config.peers)
    unknown = [s for s in config.systems if s not in SYSTEMS]
    if unknown or not config.systems:
        raise ValueError(
            f"unknown system {unknown[0]!r}; choose from {', '.join(SYSTEMS)}"
            if unknown
            else "choose at least one system"
        )
    unknown = [e for e in config.estimator_names if e not in table]
    if unknown:
        if unknown[0] in PEERS:
            raise ValueError(
                f"{unknown[0]!r} is a peer estimator: ask for the peers (peers=True, --peers)"
            )
        missing = {"correlation", "mle"} - set(table)
        hint = f" ({', '.join(sorted(missing))} not importable here)" if missing else ""
        raise ValueError(f"unknown estimator {unknown[0]!r}; choose from {', '.join(table)}{hint}")
    if not config.sizes:
        raise ValueError("choose at least one size")
    for n in config.sizes:
        if isinstance(n, bool) or not isinstance(n, int) or not 10 <= n <= MAX_SUITE_SIZE:
            raise ValueError(
                f"every size must be an integer from 10 to {MAX_SUITE_SIZE:,} states, got {n!r}"
            )
    for noise in config.noises:
        if not (math.isfinite(noise) and noise >= 0):
            raise ValueError(f"every noise level must be a finite number >= 0, got {noise!r}")
    if not config.noises:
        raise ValueError("choose at least one noise level")
    counts = [config.realisations, *(r for _, r in config.realisations_at)]
    if any(
        isinstance(r, bool) or not isinstance(r, int) or not 1 <= r <= MAX_REALISATIONS
        for r in counts
    ):
        raise ValueError(
            f"realisations must be integers from 1 to {MAX_REALISATIONS:,}, got {counts}"
        )
    for n, _ in config.realisations_at:
        if n not in config.sizes:
            raise ValueError(f"realisations_at names size {n}, which is not one of the sizes")
    if not isinstance(config.seed, int) or config.seed < 0:
        raise ValueError(f"the seed must be an integer >= 0, got {config.seed!r}")
    if len(set(config.systems)) < len(config.systems) or len(set(config.sizes)) < len(config.sizes):
        raise ValueError("a system or size is named twice")
    pairs = [(s, e) for s in config.systems for e in config.chosen_estimators()]
    if not any(table[e].target in SYSTEMS[s].known for s, e in pairs):
        raise ValueError(
            "none of the chosen estimators applies to the chosen systems (the variation "
            "estimators need a time series with a graph dimension: a flow or fBm; the others "
            "a set: not fBm)"
        )
    if not any(noises_for(s, config.noises) for s in config.systems):
        raise ValueError(
            "the chosen systems (fixed points) run at noise 0 only: add 0 to the noise levels"
        )
    return config


MAX_SUITE_SIZE = 1_000_000
"""The most states one reference set may have (the estimators' documented range; 10^6 x 17
states are 136 MB)."""
MAX_REALISATIONS = 10_000
"""The most sets per system, size and noise level: 30 resolve a bias to a few hundredths."""
MAX_JOBS = 256
"""The most worker processes over realisations."""


@dataclass(frozen=True)
class _Task:
    system: str
    n: int
    realisation: int
    noises: tuple[float, ...]
    estimator_names: tuple[str, ...]
    seed: int
    peers: bool = False


def _stable_id(name: str) -> int:
    return zlib.crc32(name.encode())


def realisation_rngs(
    seed: int, system: str, n: int, realisation: int
) -> tuple[np.random.Generator, np.random.SeedSequence]:
    """The generator of one realisation's set, and the seed sequence of its noise."""
    root = np.random.SeedSequence(seed, spawn_key=(_stable_id(system), n, realisation))
    set_seq, noise_seq = root.spawn(2)
    return np.random.default_rng(set_seq), noise_seq


# (system, n, noise, estimator, realisation) -> (value, seconds, error or "")
_Record = tuple[str, int, float, str, int, float, float, str]


def _run_task(task: _Task) -> list[_Record]:
    """One realisation: draw the set, add each noise level, run each applicable estimator."""
    system = SYSTEMS[task.system]
    table = estimators(task.peers)
    rng, noise_seq = realisation_rngs(task.seed, task.system, task.n, task.realisation)
    clean = system(task.n, rng, noise=0.0)
    out: list[_Record] = []
    for noise in noises_for(task.system, task.noises):
        x = add_noise(clean, noise, np.random.default_rng(noise_seq))
        for name in task.estimator_names:
            estimator = table[name]
            if estimator.target not in system.known:
                continue
            error = ""
            start = time.perf_counter()
            try:
                value = float(estimator.fn(x))
            except (ValueError, ArithmeticError) as exc:
                value, error = math.nan, f"{type(exc).__name__}: {exc}"
            seconds = time.perf_counter() - start
            if not error and not math.isfinite(value):
                error = f"non-finite estimate {value}"
            out.append((task.system, task.n, noise, name, task.realisation, value, seconds, error))
    return out


@dataclass
class SuiteResult:
    """:func:`run_suite`'s result: ``rows`` (one summary dict per system, n, noise, estimator,
    in the config's order), ``records`` (every estimate), ``wall_s``, ``jobs``."""

    config: SuiteConfig
    rows: list[dict[str, Any]]
    records: list[_Record] = field(repr=False)
    wall_s: float
    jobs: int

    def to_dict(self) -> dict[str, Any]:
        """Everything as JSON-ready values (``lowdim bench estimators --json``)."""
        table = estimators(self.config.peers)
        names = self.config.chosen_estimators()
        return {
            "rows": self.rows,
            "systems": {
                s: {
                    "known": SYSTEMS[s].known,
                    "citation": SYSTEMS[s].citation,
                    "description": SYSTEMS[s].description,
                    "family": SYSTEMS[s].family,
                }
                for s in self.config.systems
            },
            "estimators": {
                e: {"target": table[e].target, "description": table[e].description} for e in names
            },
            "config": {
                **{
                    k: list(v) if isinstance(v, tuple) else v
                    for k, v in asdict(self.config).items()
                },
                "estimator_names": list(names),
                "realisations_at": {str(n): r for n, r in self.config.realisations_at},
            },
            "total_estimates": len(self.records),
            "failed_estimates": sum(1 for r in self.records if r[7]),
            "wall_s": self.wall_s,
            "jobs": self.jobs,
        }


def _summaries(config: SuiteConfig, records: Iterable[_Record]) -> list[dict[str, Any]]:
    table = estimators(config.peers)
    grouped: dict[tuple[str, int, float, str], list[_Record]] = {}
    for record in records:
        grouped.setdefault(record[:4], []).append(record)
    rows = []
    for s in config.systems:
        for n in config.sizes:
            for noise in config.noises:
                for e in config.chosen_estimators():
                    group = sorted(grouped.get((s, n, noise, e), []), key=lambda r: r[4])
                    if not group:
                        continue
                    target = table[e].target
                    known = SYSTEMS[s].known[target]
                    values = np.array([r[5] for r in group])
                    finite = values[np.isfinite(values)]
                    mean = float(finite.mean()) if finite.size else math.nan
                    std = float(finite.std(ddof=1)) if finite.size >= 2 else math.nan
                    bias = mean - known
                    errors = [r[7] for r in group if r[7]]
                    rows.append(
                        {
                            "system": s,
                            "n": n,
                            "noise": noise,
                            "estimator": e,
                            "target": target,
                            "known": known,
                            "mean": mean,
                            "bias": bias,
                            "std": std,
                            "rmse": float(np.sqrt(np.mean((finite - known) ** 2)))
                            if finite.size
                            else math.nan,
                            "time_ms": 1e3 * float(np.mean([r[6] for r in group])),
                            "realisations": len(group),
                            "failed": len(errors),
                            "first_error": errors[0] if errors else None,
                        }
                    )
    return rows


def run_suite(
    config: SuiteConfig = FULL,
    *,
    jobs: int = 1,
    on_progress: Callable[[int, int], None] | None = None,
) -> SuiteResult:
    """Run the suite; ``jobs`` > 1 spreads realisations over that many processes (the same
    numbers, other timings). ``on_progress(done, total)`` after each realisation."""
    config = check_config(config)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be an integer >= 1, got {jobs!r}")
    names = config.chosen_estimators()
    table = estimators(config.peers)
    tasks = [
        _Task(s, n, r, tuple(config.noises), names, config.seed, config.peers)
        for s in config.systems
        for n in config.sizes
        for r in range(config.realisations_for(n))
        if any(table[e].target in SYSTEMS[s].known for e in names) and noises_for(s, config.noises)
    ]
    total = len(tasks)
    records: list[_Record] = []
    start = time.perf_counter()
    if on_progress is not None:
        on_progress(0, total)
    if jobs == 1 or total <= 1:
        for done, task in enumerate(tasks, 1):
            records += _run_task(task)
            if on_progress is not None:
                on_progress(done, total)
    else:
        records = _run_parallel(tasks, jobs, on_progress)
    wall = time.perf_counter() - start
    records.sort(key=lambda r: r[:5])
    return SuiteResult(config, _summaries(config, records), records, wall, jobs)


def _run_parallel(
    tasks: list[_Task], jobs: int, on_progress: Callable[[int, int], None] | None
) -> list[_Record]:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # "spawn": a fresh interpreter per worker, never a fork of a process that may hold a
    # progress-display thread. The largest tasks first, so the pool ends together.
    ordered = sorted(tasks, key=lambda t: -t.n)
    records: list[_Record] = []
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        pending = {pool.submit(_run_task, task) for task in ordered}
        done_count = 0
        try:
            while pending:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    records += future.result()
                    done_count += 1
                    if on_progress is not None:
                        on_progress(done_count, len(tasks))
        except BaseException:
            for future in pending:
                future.cancel()
            raise
    return records


# --- presentation (plain text: the CLI prints it, docs/estimators.md holds it) ------------------


def _pm(row: Mapping[str, Any] | None) -> str:
    if row is None:
        return ""
    if not math.isfinite(row["bias"]):
        return "failed"
    std = row["std"]
    text = f"{row['bias']:+.2f} ± {std:.2f}" if math.isfinite(std) else f"{row['bias']:+.2f}"
    if row["failed"]:
        text += f" ({row['failed']} failed)"
    return text


def bias_table(result: SuiteResult) -> tuple[list[str], list[list[str]]]:
    """Header and rows: one row per system, n, noise; one ``bias ± std`` column per estimator."""
    names = list(result.config.chosen_estimators())
    by_key = {(r["system"], r["n"], r["noise"], r["estimator"]): r for r in result.rows}
    header = ["system", "known box/corr/graph", "n", "noise", *names]
    lines = []
    for s in result.config.systems:
        known = SYSTEMS[s].known
        known_text = "/".join(
            f"{known[k]:.3g}" if k in known else "-" for k in ("box", "correlation", "graph")
        )
        for n in result.config.sizes:
            for noise in result.config.noises:
                cells = [_pm(by_key.get((s, n, noise, e))) for e in names]
                if any(cells):
                    lines.append([s, known_text, str(n), f"{noise:g}", *cells])
    return header, lines


def time_table(result: SuiteResult) -> tuple[list[str], list[list[str]]]:
    """Header and rows: mean milliseconds per call per estimator (rows) and n (columns),
    averaged over the systems and noise levels it ran on."""
    sizes = list(result.config.sizes)
    header = ["estimator", *(f"n = {n}" for n in sizes)]
    lines = []
    for e in result.config.chosen_estimators():
        cells = []
        for n in sizes:
            times = [r["time_ms"] for r in result.rows if r["estimator"] == e and r["n"] == n]
            cells.append(f"{np.mean(times):.3g}" if times else "")
        if any(cells):
            lines.append([e, *cells])
    return header, lines


def markdown_tables(result: SuiteResult) -> str:
    """The bias table and the time table as Markdown."""

    def markdown(header: list[str], lines: list[list[str]], left: int) -> str:
        align = ["---" if i < left else "---:" for i in range(len(header))]
        out = ["| " + " | ".join(header) + " |", "|" + "|".join(align) + "|"]
        out += ["| " + " | ".join(line) + " |" for line in lines]
        return "\n".join(out)

    return (
        "Bias (mean - known) ± standard deviation over realisations:\n\n"
        + markdown(*bias_table(result), 2)
        + "\n\nMean time per call (ms):\n\n"
        + markdown(*time_table(result), 1)
        + "\n"
    )


SPEED_SIZES = (800, 10_000)
"""The sizes of the speed benchmark: a training rollout after its transient, an evaluation's."""
SPEED_PERIOD = 37.3
"""Samples per turn of the benchmark's gait (a drifting closed curve in 17 coordinates)."""


def speed_ratios(
    sizes: Iterable[int] = SPEED_SIZES, repeats: int = 5, seed: int = 0
) -> list[dict[str, Any]]:
    """The time of the correlation and MLE dimensions (one :func:`set_dimensions` call gives
    both) over that of :func:`mesh_dimension` on the same states, in this process, at each
    size: the gait of :func:`lowdim.dims.reference.periodic_orbit` (``SPEED_PERIOD`` samples a
    turn, noise 0.01). Each time is the fastest of ``repeats`` calls after one warm-up call, so
    the ratio is a property of the code rather than of a noisy machine's slowest moment."""
    from lowdim.dims import mesh_dimension
    from lowdim.dims.reference import periodic_orbit
    from lowdim.dims.scaling import set_dimensions

    rows = []
    for n in sizes:
        x = periodic_orbit(int(n), np.random.default_rng(seed), period=SPEED_PERIOD)
        best = {}
        for name, fn in (("mesh", mesh_dimension), ("set", set_dimensions)):
            fn(x)
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                fn(x)
                times.append(time.perf_counter() - start)
            best[name] = min(times)
        rows.append(
            {
                "n": int(n),
                "mesh_ms": 1e3 * best["mesh"],
                "correlation_and_mle_ms": 1e3 * best["set"],
                "ratio": best["set"] / best["mesh"],
            }
        )
    return rows

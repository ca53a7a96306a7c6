"""Growing the reachable mesh of a disturbed map, and its Markov chain (Saglam & Byl 2015).

Mesh-based analysis (paper Sections 1-2; Byl & Tedrake 2009; Saglam & Byl 2015) studies a
system through a *step map* ``x_{n+1} = F(x_n, w_n)`` -- for a walker, the map from one
Poincare section crossing to the next under a disturbance ``w_n`` -- with some outcomes being
failure. The disturbance is one of ``K`` values, each with probability ``1/K``. The mesh covers
the states the map can reach with cells, and the map between cells is a Markov chain:

1. Seed: the states of an undisturbed run, each put in its cell.
2. Sweep: apply each of the ``K`` disturbances, for one step of the map, to every *sample* not
   yet expanded: a cell keeps as its samples the first ``m`` states that land in it
   (``samples_per_cell``; the first is its *representative*). Each outcome is failure, or a
   cell -- an existing one, or a new one -- which keeps the outcome as a sample if it has room.
3. Repeat until a sweep finds nothing new to expand (the reachable mesh is closed), or the cap.

A cell's row of the chain averages its samples: each outcome has probability ``1/(n K)`` for a
cell with ``n <= m`` samples. With ``m = 1`` this is the classic mesh, every state moved to its
cell's representative before each step. With more, it is the Monte Carlo form of Ulam's method
(the cell-averaged transfer operator, sampled where the dynamics actually land).

Why a coarse mesh is wrong, and the refinement that fixes it. A cell's row is right for the
chain exactly when it averages the cell's states *with the weights the walker visits them*:
if ``G`` is the expected number of visits before failure from the start ``mu0`` (``G = mu0 +
G P``) and each row ``I`` averages ``P(x, .)`` over ``G`` restricted to ``I``, then the cell
totals ``g_I = G(I)`` solve ``g = mu0 + g Q`` for the lumped chain, so its MFPT ``g 1`` is the
true one, *at any box size* (the same argument with the quasi-stationary law instead of ``G``
gives the exact ``lambda2``). The first ``m`` states to arrive are not so weighted: they are the
ones the sweeps reach first, one or two pushes from the undisturbed gait, so a cell that also
holds states several pushes out (which fail more) is averaged over its safest states only, and
the mesh overestimates the MFPT (the shipped Walker2d at d = 4: 451 steps with 8 first
arrivals a cell, 170 with 32, against Monte Carlo's 52). ``refine_rounds`` > 0 then redraws the
samples from that measure: each round solves the current chain for ``G``, weighs every recorded
arrival of a cell (a seed: ``1 / n_seeds``; an outcome of sample ``s`` of cell ``c``: ``G_c w_s
/ (W_c K)``), draws from them by systematic resampling, expands those not yet expanded, and
gives every cell newly reachable samples of its own (its first ``m`` arrivals, as in growth).
The fixed point of the rounds is the exact weighting, and the rows of the rounds after a
burn-in are pooled (a sample drawn twice counts twice; a first arrival no longer drawn counts
0). What remains is sampling error, which shrinks with the samples and rounds; the box size
only trades cells against samples per cell. The same draws are seeded (``seed``), so a mesh
is repeatable.

Where the draws go. A round draws ``m`` x cells states, shared among the cells by Neyman's
allocation: in proportion to ``G_c s_c``, where ``s_c`` is the spread (standard deviation) over
the cell's outcomes of the steps to failure the current chain gives their destinations (0 for
a failure), with at least ``m / 16`` each. A row's error moves the MFPT by the cell's visits
times that error, and the error shrinks as ``s_c / sqrt(draws)``, so this allocation makes the
MFPT's sampling error smallest for the draws: the cells the walker lives in and the cells
where it is decided whether it falls get the states. The same number in every cell (as first
built) let a chain settle on a guess: on a lower-mesh HalfCheetah of the demo (70 cells, 32 a
cell, Monte Carlo 24.0 [20.9, 27.7] section steps) ten rounds gave 46.8, and the MFPT of single
rounds jumped between 12 and 480; with the allocation, 24.2.

Long-lived policies: covering enough failures. The MFPT ``T`` is one over the failure
probability per step under the occupation measure, and the rows estimate it from their samples'
outcomes: ``n`` counted samples under ``K`` pushes, drawn from that measure, hold about
``n K / T`` failures, the *coverage* (:attr:`Mesh.coverage`), and with a handful the chain's
rare transitions (into the cells that fail) are guessed, not measured. Guessed low, the MFPT
comes out far too long (a HalfCheetah policy surviving 4,460 steps under Monte Carlo gave 3.2
million from 742 samples, 26,000 from 2,794: a coverage of one). Failures counted in the rows
do not measure this: the fringe cells, each given its first samples, fail often and weigh
little. So after its ``refine_rounds`` the refinement keeps adding rounds, each drawing twice
the samples per cell of the one before, the rows pooling the latest two thirds of all rounds
(the first, drawn from a chain far from its fixed point, fade out), until the coverage reaches
``min_failures`` (a
relative error of about ``1 / sqrt(min_failures)``) or the mesh has made ``max_transitions``
step-map evaluations; a mesh stopped by the budget is *unresolved* (:attr:`Mesh.resolved`), and
reports say so. Short-lived policies cover thousands of failures in the first rounds and add
none; a policy of MFPT ``T`` needs about ``min_failures T`` transitions, as Monte Carlo does.

Cells are boxes of the box mesh of :mod:`lowdim.dims` (paper Section 2.1): a state's cell is
its key ``round(feature / d)`` (element-wise, NumPy's ``rint``, exactly as
:class:`lowdim.dims.BoxMesh` keys it), on the *features* the step map reports (for a policy:
the normalised observation), while the samples keep the full state the map needs to
continue (for MuJoCo: qpos and qvel). Looking a key up is one dictionary access, so growing the
mesh is linear in the transitions, the O(n) of box meshing instead of the nearest-neighbour
search of earlier meshes.

The cap: at most ``max_cells`` cells. Once it is reached, sweeps still expand every sample
already in the mesh (and cells still gain samples), but an outcome that would open a new cell
goes to an *outside* state, absorbing like failure: the MFPT of a capped mesh is then a lower
bound (:attr:`Mesh.complete` says whether that happened, :attr:`Mesh.outside` how often).

Nothing here knows about MuJoCo: the map is any callable ``step(states, disturbance)`` taking
``(n, state_dim)`` states and ``(n,)`` disturbance indices in ``[0, K)`` and returning a
:class:`StepOutcome`. All ``samples x K`` outcomes of one sweep are one call, so a simulator can
run them as one batch. The tests mesh a 1-D noisy linear map with this very code.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from lowdim.analysis.markov import (
    FAIL,
    ChainSummary,
    absorption_times,
    occupation_measure,
    summarize_chain,
    transient_block,
)
from lowdim.limits import (
    MAX_CELLS,
    MAX_MESH_TRANSITIONS,
    MAX_MIN_FAILURES,
    MAX_REFINE_ROUNDS,  # re-exported: the bounds live in lowdim.limits
    MAX_SAMPLES_PER_CELL,
    MIN_BOX_SIZE,
    check_count,
)
from lowdim.params import Rule, check

# The rules of a mesh's settings (lowdim.params): grow_mesh, lowdim mesh-analysis and the
# [mesh_analysis] table of a reproduce config check with these.
BOX_SIZE = Rule(
    "box_size",
    float,
    low=MIN_BOX_SIZE,
    meaning="box size d of the mesh, in policy-normalised units [4]",
    hint="box sizes are in policy-normalised units (the default is 4)",
)
CELL_CAP = Rule(
    "max_cells",
    int,
    low=1,
    limit=MAX_CELLS,
    meaning="cap on the mesh's cells: a capped mesh's MFPT is a lower bound [5000]",
)
SAMPLES_PER_CELL = Rule(
    "samples_per_cell",
    int,
    low=1,
    limit=MAX_SAMPLES_PER_CELL,
    meaning="states expanded per cell on average (Ulam; cost x this) [the task's default, 32]",
)
REFINE_ROUNDS = Rule(
    "refine_rounds",
    int,
    low=0,
    limit=MAX_REFINE_ROUNDS,
    meaning="occupation-weighted redraws of each cell's samples (0: the first to arrive) [10]",
)

MIN_FAILURES = Rule(
    "min_failures",
    int,
    low=0,
    limit=MAX_MIN_FAILURES,
    meaning="failures the refined rows must cover (counted transitions / MFPT): rounds are "
    "added until they do (0: none added) [50]",
)
TRANSITION_BUDGET = Rule(
    "max_transitions",
    int,
    low=1,
    limit=MAX_MESH_TRANSITIONS,
    meaning="step-map evaluations after which no round is added for min_failures [400000]",
)
DEFAULT_MIN_FAILURES = 50
DEFAULT_MAX_TRANSITIONS = 400_000

OUTSIDE = -2
"""Destination index of an outcome that left a capped mesh (counted as failure)."""


@dataclass
class StepOutcome:
    """One step of the map for ``n`` states: where each went, its features, did it fail."""

    states: np.ndarray  # (n, state_dim) next states (rows of failed ones are not used)
    features: np.ndarray  # (n, feature_dim) what cells are keyed on
    failed: np.ndarray  # (n,) bool
    unstable: np.ndarray | None = None  # (n,) bool: failed because the simulation blew up


class StepMap(Protocol):
    """A disturbed step map: ``K`` disturbances, applied to a batch of states at once."""

    n_disturbances: int

    def __call__(self, states: np.ndarray, disturbance: np.ndarray) -> StepOutcome: ...


def box_keys(features: np.ndarray, box_size: float) -> np.ndarray:
    """Integer box keys ``rint(features / d)``, one row per state (as :class:`BoxMesh` keys)."""
    if not (math.isfinite(box_size) and box_size > 0):
        raise ValueError(f"box size must be a positive finite number, got {box_size!r}")
    with np.errstate(over="ignore", invalid="ignore"):
        keys = np.rint(np.asarray(features, dtype=np.float64) / box_size) + 0.0
    if not np.isfinite(keys).all() or (np.abs(keys) >= 2**62).any():
        raise ValueError(
            f"box size {box_size:g} is too small for these features (keys overflow); "
            "use a larger box size"
        )
    return keys.astype(np.int64)


@dataclass
class Mesh:
    """The reachable mesh of a step map at one box size, and its chain.

    Each cell holds ``n_samples[c] <= samples_per_cell`` sample states, the first ones that
    landed in it; sample ``s`` belongs to cell ``sample_cell[s]`` and ``dst[s, k]`` is where
    disturbance ``k`` took it. With one sample per cell, samples and cells are the same.
    """

    box_size: float
    n_disturbances: int
    samples_per_cell: int
    sample_states: np.ndarray  # (samples, state_dim)
    sample_features: np.ndarray  # (samples, feature_dim)
    sample_cell: np.ndarray  # (samples,) the cell of each sample
    keys: np.ndarray  # (cells, feature_dim) int64 box keys
    dst: np.ndarray  # (samples, K) next cell per disturbance; FAIL or OUTSIDE
    start_weights: np.ndarray  # (cells,) how many seed states fell in each cell
    sweeps: int
    transitions: int  # step-map evaluations made (samples x K)
    wall_s: float
    complete: bool  # True: no outcome was refused by the cap
    unstable: int = 0  # failed outcomes whose simulation blew up (MuJoCo reset it)
    # (samples,) how many times each sample counts in its cell's row; None: once each. The
    # occupation-weighted refinement (module docstring) sets it: a sample drawn twice counts
    # twice, one no longer drawn (an early, first-to-arrive one) counts 0.
    sample_weight: np.ndarray | None = None
    refine_rounds: int = 0  # rounds made, the ones added for min_failures included
    min_failures: int = 0
    summary: ChainSummary = field(init=False)

    def __post_init__(self) -> None:
        self.summary = summarize_chain(self.transition_block(), self.start_weights)

    @property
    def cells(self) -> int:
        return len(self.keys)

    @property
    def samples(self) -> int:
        return len(self.sample_states)

    @property
    def n_samples(self) -> np.ndarray:
        """``(cells,)`` samples each cell holds (1 .. ``samples_per_cell`` without refinement;
        with it, every state ever expanded there)."""
        return np.bincount(self.sample_cell, minlength=self.cells)

    @property
    def weights(self) -> np.ndarray:
        """``(samples,)`` each sample's count in its cell's row (:attr:`sample_weight`)."""
        if self.sample_weight is None:
            return np.ones(len(self.sample_cell))
        return np.asarray(self.sample_weight, dtype=np.float64)

    @property
    def rep_states(self) -> np.ndarray:
        """``(cells, state_dim)``: each cell's first sample, its representative."""
        return self.sample_states[self._first_samples()]

    @property
    def rep_features(self) -> np.ndarray:
        return self.sample_features[self._first_samples()]

    def _first_samples(self) -> np.ndarray:
        return np.unique(self.sample_cell, return_index=True)[1]  # every cell has a sample

    @property
    def outside(self) -> int:
        """Outcomes that left the capped mesh (0 when :attr:`complete`)."""
        return int((self.dst == OUTSIDE).sum())

    @property
    def failures(self) -> int:
        """Outcomes that failed (sample, disturbance pairs)."""
        return int((self.dst == FAIL).sum())

    @property
    def counted_transitions(self) -> int:
        """Outcomes of the samples the rows count, each sample once (``K`` per sample)."""
        return int((self.weights[: len(self.dst)] > 0).sum()) * self.n_disturbances

    @property
    def coverage(self) -> float:
        """Failures the rows cover: :attr:`counted_transitions` over the mesh MFPT, the failures
        that many transitions drawn from the occupation measure hold (module docstring); 0
        for a mesh that never fails."""
        return _coverage(self.counted_transitions, self.summary.mfpt_linear)

    @property
    def counted_failures(self) -> int:
        """Failed (or outside) outcomes of the samples the rows count, each sample once: what
        the rows' failure probabilities rest on (module docstring)."""
        return _counted_failures(self.dst, self.weights)

    @property
    def resolved(self) -> bool:
        """Whether the rows cover at least :attr:`min_failures` failures (:attr:`coverage`;
        module docstring); False: the budget stopped the refinement first."""
        return self.coverage >= self.min_failures

    def transition_block(self) -> sp.csr_matrix:
        """``Q``: cell-to-cell probabilities; outside counts as failure.

        A cell's row averages its samples' outcomes: ``w_s / (W_c K)`` per outcome for a sample
        of weight ``w_s`` in a cell of total weight ``W_c`` (:attr:`weights`; all 1 without
        refinement: the Monte Carlo form of Ulam's method). A cell none of whose samples
        counts (possible only with refinement, where every cell reached keeps one) fails.
        """
        return _transition_block(self.cells, self.sample_cell, self.dst, self.weights)


def _coverage(counted_transitions: int, mfpt: float) -> float:
    return counted_transitions / mfpt if math.isfinite(mfpt) and mfpt > 0 else 0.0


def _counted_failures(dst: np.ndarray, weights: np.ndarray) -> int:
    counted = np.zeros(len(dst), dtype=bool)
    counted[: len(weights)] = np.asarray(weights)[: len(dst)] > 0
    return int(np.isin(dst[counted], (FAIL, OUTSIDE)).sum())


def _transition_block(
    cells: int, sample_cell: np.ndarray, dst: np.ndarray, weights: np.ndarray
) -> sp.csr_matrix:
    k = dst.shape[1]
    total = np.bincount(sample_cell, weights=weights, minlength=cells)
    used = weights > 0
    src = np.repeat(sample_cell[used], k)
    to = dst[used].ravel().copy()
    to[to == OUTSIDE] = FAIL
    prob = np.repeat(weights[used] / (k * total[sample_cell[used]]), k)
    return transient_block(cells, src, to, prob)


class _Grower:
    """The growing mesh: cells, every *arrival* (a state that landed in a cell: a seed, or an
    outcome of an expanded sample) and the samples (arrivals that were expanded)."""

    def __init__(self, step: StepMap, box_size: float, max_cells: int, m: int) -> None:
        self.step, self.d, self.max_cells, self.m = step, box_size, max_cells, m
        self.k = int(step.n_disturbances)
        self.index: dict[bytes, int] = {}
        self.keys: list[np.ndarray] = []
        # arrivals (seeds first): state, features, cell (OUTSIDE if the cap refused it), and
        # the sample whose outcome it was (-1: a seed)
        self.a_state: list[np.ndarray] = []
        self.a_feat: list[np.ndarray] = []
        self.a_cell: list[int] = []
        self.a_src: list[int] = []
        self.a_sample: dict[int, int] = {}  # arrival -> its sample, once expanded
        # samples: arrival, cell, and their K outcomes as arrival ids (-1: failed or outside)
        self.s_arrival: list[int] = []
        self.s_cell: list[int] = []
        self.s_out: list[np.ndarray] = []
        self.s_dst: list[np.ndarray] = []  # the same as cells (FAIL, OUTSIDE)
        self.sweeps = self.transitions = self.unstable = 0
        self.complete = True

    def arrive(self, states: np.ndarray, features: np.ndarray, src: np.ndarray) -> np.ndarray:
        """Record arrivals; returns their ids (cells opened as the cap allows)."""
        first = len(self.a_cell)
        for key, state, feature, origin in zip(
            box_keys(features, self.d), states, features, src, strict=True
        ):
            cell = self.index.get(key.tobytes())
            if cell is None:
                if len(self.keys) >= self.max_cells:
                    cell = OUTSIDE
                    self.complete = False
                else:
                    cell = self.index[key.tobytes()] = len(self.keys)
                    self.keys.append(key)
            self.a_state.append(state)
            self.a_feat.append(feature)
            self.a_cell.append(cell)
            self.a_src.append(int(origin))
        return np.arange(first, len(self.a_cell))

    def expand(self, arrivals: np.ndarray, on_sweep: Callable | None) -> np.ndarray:
        """Make samples of these (not yet expanded) arrivals and take every disturbance from
        each, as one call of the map; returns the new arrivals (in cells)."""
        arrivals = np.asarray(arrivals, dtype=np.int64)
        if not len(arrivals):
            return arrivals
        if on_sweep is not None:
            on_sweep(self.sweeps, len(self.keys), len(arrivals))
        self.sweeps += 1
        k = self.k
        first = len(self.s_cell)
        states = np.asarray([self.a_state[a] for a in arrivals])
        out = self.step(np.repeat(states, k, axis=0), np.tile(np.arange(k), len(arrivals)))
        self.transitions += len(arrivals) * k
        if out.unstable is not None:
            self.unstable += int(np.sum(out.unstable))
        ok = ~np.asarray(out.failed, dtype=bool)
        src = np.repeat(np.arange(first, first + len(arrivals)), k)
        ids = np.full(len(arrivals) * k, -1, dtype=np.int64)
        ids[ok] = self.arrive(out.states[ok], out.features[ok], src[ok])
        cell_of = np.asarray(self.a_cell, dtype=np.int64)
        dst = np.where(ids >= 0, cell_of[np.maximum(ids, 0)], FAIL)
        outside = dst == OUTSIDE
        ids[outside] = -1
        for j, a in enumerate(arrivals):
            self.a_sample[int(a)] = first + j
            self.s_arrival.append(int(a))
            self.s_cell.append(int(cell_of[a]))
            self.s_out.append(ids[j * k : (j + 1) * k])
            self.s_dst.append(dst[j * k : (j + 1) * k])
        return ids[ids >= 0]

    def first_m(self, arrivals: np.ndarray, held: np.ndarray) -> np.ndarray:
        """Of these arrivals, those that are among the first ``m`` of their cell (``held``
        counts per cell, updated)."""
        picked = []
        for a in arrivals:
            c = self.a_cell[a]
            if c >= 0 and held[c] < self.m:
                held[c] += 1
                picked.append(a)
        return np.asarray(picked, dtype=np.int64)

    def grow(self, arrivals: np.ndarray, held: np.ndarray, on_sweep: Callable | None) -> list:
        """Expand the first ``m`` arrivals of each cell, and theirs, until nothing is left:
        the reachable mesh's closure. Returns the samples made."""
        made: list[int] = []
        frontier = self.first_m(arrivals, held)
        while len(frontier):
            first = len(self.s_cell)
            new = self.expand(frontier, on_sweep)
            made += range(first, len(self.s_cell))
            held = np.concatenate([held, np.zeros(len(self.keys) - len(held), dtype=np.int64)])
            frontier = self.first_m(new, held)
        return made


def grow_mesh(
    step: StepMap,
    seed_states: np.ndarray,
    seed_features: np.ndarray,
    box_size: float,
    *,
    max_cells: int = 5000,
    samples_per_cell: int = 1,
    refine_rounds: int = 0,
    burn_in: int | None = None,
    seed: int = 0,
    min_failures: int = 0,
    max_transitions: int = DEFAULT_MAX_TRANSITIONS,
    on_sweep: Callable[[int, int, int], None] | None = None,
) -> Mesh:
    """The reachable mesh of ``step`` from the seeds (module docstring), at box size ``d``.

    ``seed_states``/``seed_features`` are ``(n, state_dim)``/``(n, feature_dim)``; the first
    ``samples_per_cell`` states to land in a box (seeds first) become its samples, each expanded
    under every disturbance. ``refine_rounds`` > 0 then redraws every cell's samples that many
    times from the chain's own occupation measure (module docstring), ``burn_in`` of them
    (default: a third, rounded down) left out of the final rows;
    ``seed`` seeds those draws. With refinement, rounds are then added (pooled) until the
    rows cover ``min_failures`` failures (:attr:`Mesh.coverage`) or ``max_transitions`` step-map
    evaluations are made (module docstring; :attr:`Mesh.resolved`).
    ``on_sweep(sweep, cells, frontier)`` is called before each batch
    of expansions (progress; ``frontier``: samples about to be expanded).
    """
    started = time.perf_counter()
    seed_states = np.atleast_2d(np.asarray(seed_states, dtype=np.float64))
    seed_features = np.atleast_2d(np.asarray(seed_features, dtype=np.float64))
    if len(seed_states) == 0 or len(seed_states) != len(seed_features):
        raise ValueError("give at least one seed, with one feature row per seed state")
    max_cells = check(CELL_CAP, max_cells)
    m = check(SAMPLES_PER_CELL, samples_per_cell)
    rounds = check(REFINE_ROUNDS, refine_rounds)
    if burn_in is None:
        burn_in = rounds // 3
    burn_in = check_count(burn_in, "burn_in", 0, max(rounds - 1, 0))
    min_failures = check(MIN_FAILURES, min_failures)
    max_transitions = check(TRANSITION_BUDGET, max_transitions)
    if int(step.n_disturbances) < 1:
        raise ValueError(f"the step map needs at least one disturbance, got {step.n_disturbances}")
    box_size = check(BOX_SIZE, box_size)
    box_keys(seed_features[:1], box_size)  # keys that overflow: before any simulation

    g = _Grower(step, box_size, max_cells, m)
    seeds = g.arrive(seed_states, seed_features, np.full(len(seed_states), -1))
    seed_cells = np.asarray(g.a_cell, dtype=np.int64)[seeds]
    g.grow(seeds, np.zeros(len(g.keys), dtype=np.int64), on_sweep)
    weights = np.ones(len(g.s_cell))
    rng = np.random.default_rng([int(seed), 0x3E5])
    history: list[tuple[np.ndarray, np.ndarray]] = []  # each round's weights (sparse)
    r = 0
    while r < rounds or (
        0 < rounds
        and r < MAX_REFINE_ROUNDS
        and g.transitions < max_transitions
        and _round_coverage(g, weights, seed_cells) < min_failures
    ):
        if r >= rounds:  # an added round: twice the draws, within the budget left
            room = (max_transitions - g.transitions) // (g.k * len(g.keys))
            g.m = int(min(2 * g.m, MAX_SAMPLES_PER_CELL, max(m, room)))
        picks = _occupation_draw(g, weights, seeds, seed_cells, rng)
        drawn = _close(g, np.bincount(picks, minlength=len(g.s_cell)).astype(np.float64), on_sweep)
        history.append((np.flatnonzero(drawn), drawn[drawn > 0]))
        r += 1
        # the rows pool the rounds after the burn-in; once rounds are added, only the latest
        # two thirds, so that rounds drawn from a chain still far from its fixed point (a
        # long-lived policy's first rounds) fade out
        burn = burn_in if r <= rounds else max(burn_in, r // 3)
        weights = _pooled(history[burn:] if r > burn else history[-1:], len(g.s_cell))
    cells = len(g.keys)
    start = np.bincount(seed_cells[seed_cells >= 0], minlength=cells).astype(np.float64)
    return Mesh(
        box_size=box_size,
        n_disturbances=g.k,
        samples_per_cell=m,
        sample_states=np.asarray([g.a_state[a] for a in g.s_arrival]),
        sample_features=np.asarray([g.a_feat[a] for a in g.s_arrival]),
        sample_cell=np.asarray(g.s_cell, dtype=np.int64),
        keys=np.asarray(g.keys).reshape(cells, seed_features.shape[1]),
        dst=_dst(g),
        start_weights=start,
        sweeps=g.sweeps,
        transitions=g.transitions,
        wall_s=time.perf_counter() - started,
        complete=g.complete,
        unstable=g.unstable,
        sample_weight=None if rounds == 0 else weights,
        refine_rounds=r,
        min_failures=min_failures if rounds else 0,
    )


def _pooled(rounds: list[tuple[np.ndarray, np.ndarray]], n: int) -> np.ndarray:
    """The rounds' weights summed, one per sample (``n`` samples; rounds are sparse)."""
    total = np.zeros(n)
    for index, value in rounds:
        total[index] += value  # one round draws a sample once in its weights: no repeats
    return total


def _round_coverage(g: _Grower, weights: np.ndarray, seed_cells: np.ndarray) -> float:
    """:attr:`Mesh.coverage` of the mesh so far (its MFPT: the occupation measure's total)."""
    counted = int((weights > 0).sum()) * g.k
    return _coverage(counted, float(_occupation(g, _chain(g, weights), seed_cells).sum()))


def _dst(g: _Grower) -> np.ndarray:
    return np.asarray(g.s_dst, dtype=np.int64).reshape(len(g.s_cell), g.k)


def _padded(g: _Grower, weights: np.ndarray) -> np.ndarray:
    """``weights`` for every sample (the ones made since count 0)."""
    return np.concatenate([weights, np.zeros(len(g.s_cell) - len(weights))])


def _chain(g: _Grower, weights: np.ndarray) -> sp.csr_matrix:
    """The current chain's ``Q``, its rows averaging the samples with ``weights``."""
    cell_of = np.asarray(g.s_cell, dtype=np.int64)
    return _transition_block(len(g.keys), cell_of, _dst(g), _padded(g, weights))


def _occupation(g: _Grower, Q: sp.csr_matrix, seed_cells: np.ndarray) -> np.ndarray:
    """The chain's expected visits per cell before failure from the seeds' cells: ``G`` of
    ``G = mu0 + G Q`` (module docstring)."""
    mu = np.bincount(seed_cells[seed_cells >= 0], minlength=len(g.keys)) / len(seed_cells)
    return occupation_measure(Q, mu)


def _occupation_draw(
    g: _Grower,
    weights: np.ndarray,
    seeds: np.ndarray,
    seed_cells: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """``m`` samples a cell on average, drawn (systematic resampling) from its arrivals with
    weights of the chain's occupation measure: a seed ``1/n_seeds``, an outcome of sample ``s``
    in cell ``c`` ``G_c w_s / (W_c K)``. The ``m`` x cells draws are shared among the cells by
    visits x spread (:func:`_draws_per_cell`, module docstring). Arrivals not yet expanded are
    expanded; returns sample ids."""
    cells, k = len(g.keys), g.k
    Q = _chain(g, weights)
    occupation = _occupation(g, Q, seed_cells)
    cell_of_sample = np.asarray(g.s_cell, dtype=np.int64)
    total = np.bincount(cell_of_sample, weights=weights, minlength=cells)
    n_arrivals = len(g.a_cell)
    w = np.zeros(n_arrivals)
    w[seeds] = 1.0 / len(seeds)
    out = np.asarray(g.s_out, dtype=np.int64).reshape(len(cell_of_sample), k)
    share = np.where(weights > 0, weights / np.maximum(total[cell_of_sample], 1e-300), 0.0)
    mass = np.repeat(occupation[cell_of_sample] * share / k, k)
    flat = out.ravel()
    np.add.at(w, flat[flat >= 0], mass[flat >= 0])
    a_cell = np.asarray(g.a_cell, dtype=np.int64)
    w[a_cell < 0] = 0.0
    order = np.lexsort((np.arange(n_arrivals), a_cell))  # by cell, in arrival order
    order = order[a_cell[order] >= 0]
    wc = np.bincount(a_cell[order], weights=w[order], minlength=cells)
    cum = np.cumsum(w[order])
    start = np.concatenate([[0.0], np.cumsum(wc)[:-1]])
    drawn = np.flatnonzero(wc > 0)
    spread = _outcome_spread(g, weights, Q)
    n = _draws_per_cell(wc[drawn], spread[drawn], g.m)
    u = np.repeat(rng.random(len(drawn)), n)
    cell = np.repeat(drawn, n)
    rank = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)  # 0 .. n_c - 1 in each cell
    targets = start[cell] + wc[cell] * (u + rank) / np.repeat(n, n)
    at = np.searchsorted(cum, targets, side="right").clip(0, len(order) - 1)
    picked = order[at]
    # rounding may land a target on a neighbouring cell's first arrival: keep each in its cell
    picked = picked[a_cell[picked] == cell]
    new = np.unique(picked[[int(a) not in g.a_sample for a in picked]])
    g.expand(new, None)
    return np.asarray([g.a_sample[int(a)] for a in picked], dtype=np.int64)


def _fewest_draws(m: int) -> int:
    """The draws every reachable cell gets, however rarely visited: a sixteenth of the mean."""
    return max(1, m // 16)


def _draws_per_cell(visits: np.ndarray, spread: np.ndarray, m: int) -> np.ndarray:
    """``m`` x cells draws shared in proportion to ``visits x spread`` (rounded, at least
    :func:`_fewest_draws` each): Neyman's allocation, the one that makes the MFPT's sampling
    error smallest, as a cell's row errs by its outcomes' spread over the draws and weighs in
    the MFPT by its visits (module docstring). No spread anywhere: by visits alone."""
    need = visits * spread
    if not need.sum() > 0:
        need = visits
    share = need / need.sum()
    return np.maximum(_fewest_draws(m), np.rint(m * len(visits) * share)).astype(np.int64)


def _outcome_spread(g: _Grower, weights: np.ndarray, Q: sp.csr_matrix) -> np.ndarray:
    """Per cell, the standard deviation over its counted samples' outcomes (weighted as its
    row) of the steps to failure the current chain gives their destinations (0 for failure):
    how much one more draw tells about the MFPT. A cell without counted samples gets the
    largest spread (nothing is known of it); a chain with a closed set that never fails
    (infinite times) gets 1 everywhere. ``Q``: the chain of these weights (:func:`_chain`)."""
    cells = len(g.keys)
    cell_of = np.asarray(g.s_cell, dtype=np.int64)
    dst = _dst(g)
    w = _padded(g, weights)
    t = absorption_times(Q)
    if not np.isfinite(t).all():
        return np.ones(cells)
    value = np.where(dst >= 0, t[np.maximum(dst, 0)], 0.0)  # FAIL and OUTSIDE: 0 steps left
    total = np.bincount(cell_of, weights=w, minlength=cells)
    share = np.where(w > 0, w / np.maximum(total[cell_of], 1e-300), 0.0)
    mean = np.bincount(cell_of, weights=share * value.mean(axis=1), minlength=cells)
    square = np.bincount(cell_of, weights=share * (value**2).mean(axis=1), minlength=cells)
    spread = np.sqrt(np.maximum(square - mean**2, 0.0))
    known = total > 0
    spread[~known] = spread[known].max() if known.any() else 1.0
    return spread


def _close(g: _Grower, weights: np.ndarray, on_sweep: Callable | None) -> np.ndarray:
    """Give every cell that a counted sample can reach a counted sample: cells opened by the
    new samples are grown as the first mesh was (their first ``m`` arrivals), and a cell whose
    samples all stopped counting counts its arrivals from counted samples (all of them, up to
    ``m``). Returns the weights, one per sample (new samples count once)."""
    while True:
        n = len(g.s_cell)
        w = _padded(g, weights)
        cell_of = np.asarray(g.s_cell, dtype=np.int64)
        counted = np.bincount(cell_of[w > 0], minlength=len(g.keys))
        out = np.asarray(g.s_out, dtype=np.int64).reshape(n, g.k)[w > 0].ravel()
        out = out[out >= 0]
        a_cell = np.asarray(g.a_cell, dtype=np.int64)
        bare = out[counted[a_cell[out]] == 0]
        if not len(bare):
            return w
        held = counted.copy()
        chosen = g.first_m(np.unique(bare), held)
        fresh = np.asarray([a for a in chosen if int(a) not in g.a_sample], dtype=np.int64)
        g.expand(fresh, on_sweep)
        w = _padded(g, w)
        for a in chosen:
            w[g.a_sample[int(a)]] += 1.0
        weights = w

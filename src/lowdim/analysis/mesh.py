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
(the cell-averaged transfer operator, sampled where the dynamics actually land), whose bias at
a given box size is smaller: a single representative is usually the cell's earliest, most
nominal state, so the deviations that add up to a fall are forgotten at each step.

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
from numbers import Integral
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from lowdim.analysis.markov import FAIL, ChainSummary, summarize_chain, transient_block
from lowdim.limits import MAX_SAMPLES_PER_CELL  # re-exported: the bound lives in lowdim.limits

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
        """``(cells,)`` samples each cell holds (1 .. ``samples_per_cell``)."""
        return np.bincount(self.sample_cell, minlength=self.cells)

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

    def transition_block(self) -> sp.csr_matrix:
        """``Q``: cell-to-cell probabilities; outside counts as failure.

        A cell's row averages its samples' outcomes: ``1 / (n_samples K)`` per outcome (the
        Monte Carlo form of Ulam's method when a cell holds several samples).
        """
        k = self.dst.shape[1]
        src = np.repeat(self.sample_cell, k)
        dst = self.dst.ravel().copy()
        dst[dst == OUTSIDE] = FAIL
        prob = np.repeat(1.0 / (k * self.n_samples[self.sample_cell]), k)
        return transient_block(self.cells, src, dst, prob)


def grow_mesh(
    step: StepMap,
    seed_states: np.ndarray,
    seed_features: np.ndarray,
    box_size: float,
    *,
    max_cells: int = 5000,
    samples_per_cell: int = 1,
    on_sweep: Callable[[int, int, int], None] | None = None,
) -> Mesh:
    """The reachable mesh of ``step`` from the seeds (module docstring), at box size ``d``.

    ``seed_states``/``seed_features`` are ``(n, state_dim)``/``(n, feature_dim)``; the first
    ``samples_per_cell`` states to land in a box (seeds first) become its samples, each expanded
    under every disturbance. ``on_sweep(sweep, cells, frontier)`` is called before each sweep
    (progress; ``frontier``: samples about to be expanded).
    """
    started = time.perf_counter()
    seed_states = np.atleast_2d(np.asarray(seed_states, dtype=np.float64))
    seed_features = np.atleast_2d(np.asarray(seed_features, dtype=np.float64))
    if len(seed_states) == 0 or len(seed_states) != len(seed_features):
        raise ValueError("give at least one seed, with one feature row per seed state")
    if isinstance(max_cells, bool) or not isinstance(max_cells, Integral) or max_cells < 1:
        raise ValueError(f"max_cells must be a positive integer, got {max_cells!r}")
    m = samples_per_cell
    if isinstance(m, bool) or not isinstance(m, Integral) or not 1 <= m <= MAX_SAMPLES_PER_CELL:
        raise ValueError(
            f"samples_per_cell must be an integer from 1 to {MAX_SAMPLES_PER_CELL}, got {m!r}"
        )
    max_cells, m = int(max_cells), int(m)
    k = int(step.n_disturbances)
    if k < 1:
        raise ValueError(f"the step map needs at least one disturbance, got {k}")

    index: dict[bytes, int] = {}  # key row as bytes -> cell; one dict access per outcome
    keys: list[np.ndarray] = []
    held: list[int] = []  # samples per cell
    weights: list[int] = []
    states: list[np.ndarray] = []  # per sample
    features: list[np.ndarray] = []
    owner: list[int] = []

    def land(key: np.ndarray, state: np.ndarray, feature: np.ndarray) -> int | None:
        """The cell of ``key`` (opened if the cap allows; None if not); keep the state as one
        of its samples if it has room."""
        cell = index.get(key.tobytes())
        if cell is None:
            if len(keys) >= max_cells:
                return None
            cell = index[key.tobytes()] = len(keys)
            keys.append(key)
            held.append(0)
            weights.append(0)
        if held[cell] < m:
            held[cell] += 1
            states.append(state.copy())
            features.append(feature.copy())
            owner.append(cell)
        return cell

    for key, state, feature in zip(
        box_keys(seed_features, box_size), seed_states, seed_features, strict=True
    ):
        cell = land(key, state, feature)
        if cell is not None:
            weights[cell] += 1
    dst_rows: list[np.ndarray] = []  # dst of samples 0, 1, ... in order of expansion
    frontier = np.arange(len(states))
    sweeps = transitions = unstable = 0
    complete = True
    while len(frontier):
        if on_sweep is not None:
            on_sweep(sweeps, len(keys), len(frontier))
        sweeps += 1
        batch = np.repeat(np.asarray([states[i] for i in frontier]), k, axis=0)
        disturbance = np.tile(np.arange(k), len(frontier))
        out = step(batch, disturbance)
        transitions += len(batch)
        if out.unstable is not None:
            unstable += int(np.sum(out.unstable))
        out_keys = box_keys(np.where(out.failed[:, None], 0.0, out.features), box_size)
        dst = np.full(len(batch), FAIL, dtype=np.int64)
        first_new = len(states)
        for j in np.flatnonzero(~out.failed):
            cell = land(out_keys[j], out.states[j], out.features[j])
            if cell is None:
                dst[j] = OUTSIDE
                complete = False
            else:
                dst[j] = cell
        dst_rows.extend(dst.reshape(len(frontier), k))
        frontier = np.arange(first_new, len(states))
    return Mesh(
        box_size=float(box_size),
        n_disturbances=k,
        samples_per_cell=m,
        sample_states=np.asarray(states),
        sample_features=np.asarray(features),
        sample_cell=np.asarray(owner, dtype=np.int64),
        keys=np.asarray(keys).reshape(len(keys), seed_features.shape[1]),
        dst=np.asarray(dst_rows, dtype=np.int64).reshape(len(states), k),
        start_weights=np.asarray(weights, dtype=np.float64),
        sweeps=sweeps,
        transitions=transitions,
        wall_s=time.perf_counter() - started,
        complete=complete,
        unstable=unstable,
    )

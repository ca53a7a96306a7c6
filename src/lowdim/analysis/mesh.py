"""Growing the reachable mesh of a disturbed map, and its Markov chain (Saglam & Byl 2015).

Mesh-based analysis (paper Sections 1-2; Byl & Tedrake 2009; Saglam & Byl 2015) studies a
system through a *step map* ``x_{n+1} = F(x_n, w_n)`` -- for a walker, the map from one
Poincare section crossing to the next under a disturbance ``w_n`` -- with some outcomes being
failure. The disturbance is one of ``K`` values, each with probability ``1/K``. The mesh covers
the states the map can reach with cells, and the map between cells is a Markov chain:

1. Seed: the states of an undisturbed run, each put in its cell.
2. Sweep: from every cell not yet expanded, apply each of the ``K`` disturbances to the cell's
   *representative* (the first state that landed in it) for one step of the map. Each outcome
   is failure, or a cell -- an existing one, or a new one whose representative it becomes.
3. Repeat until a sweep finds no new cell (the reachable mesh is closed), or the cap.

Cells are boxes of the box mesh of :mod:`lowdim.dims` (paper Section 2.1): a state's cell is
its key ``round(feature / d)`` (element-wise, NumPy's ``rint``, exactly as
:class:`lowdim.dims.BoxMesh` keys it), on the *features* the step map reports (for a policy:
the normalised observation), while the representative keeps the full state the map needs to
continue (for MuJoCo: qpos and qvel). Looking a key up is one dictionary access, so growing the
mesh is linear in the transitions, the O(n) of box meshing instead of the nearest-neighbour
search of earlier meshes.

The cap: at most ``max_cells`` cells. Once it is reached, sweeps still expand every cell already
in the mesh, but an outcome that would open a new cell goes to an *outside* state, absorbing
like failure: the MFPT of a capped mesh is then a lower bound (:attr:`Mesh.complete` says
whether that happened, :attr:`Mesh.outside` how often).

Nothing here knows about MuJoCo: the map is any callable ``step(states, disturbance)`` taking
``(n, state_dim)`` states and ``(n,)`` disturbance indices in ``[0, K)`` and returning a
:class:`StepOutcome`. All ``cells x K`` outcomes of one sweep are one call, so a simulator can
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

from lowdim.analysis.markov import FAIL, ChainSummary, summarize_chain, transient_block

OUTSIDE = -2
"""Destination index of an outcome that left a capped mesh (counted as failure)."""


@dataclass
class StepOutcome:
    """One step of the map for ``n`` states: where each went, its features, did it fail."""

    states: np.ndarray  # (n, state_dim) next states (rows of failed ones are not used)
    features: np.ndarray  # (n, feature_dim) what cells are keyed on
    failed: np.ndarray  # (n,) bool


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
    """The reachable mesh of a step map at one box size, and its chain."""

    box_size: float
    n_disturbances: int
    rep_states: np.ndarray  # (cells, state_dim): first state that landed in each cell
    rep_features: np.ndarray  # (cells, feature_dim)
    keys: np.ndarray  # (cells, feature_dim) int64 box keys
    dst: np.ndarray  # (cells, K) next cell per disturbance; FAIL or OUTSIDE
    start_weights: np.ndarray  # (cells,) how many seed states fell in each cell
    sweeps: int
    transitions: int  # step-map evaluations made (cells x K)
    wall_s: float
    complete: bool  # True: no outcome was refused by the cap
    summary: ChainSummary = field(init=False)

    def __post_init__(self) -> None:
        self.summary = summarize_chain(self.transition_block(), self.start_weights)

    @property
    def cells(self) -> int:
        return len(self.rep_states)

    @property
    def outside(self) -> int:
        """Outcomes that left the capped mesh (0 when :attr:`complete`)."""
        return int((self.dst == OUTSIDE).sum())

    @property
    def failures(self) -> int:
        """Outcomes that failed (cell, disturbance pairs)."""
        return int((self.dst == FAIL).sum())

    def transition_block(self) -> sp.csr_matrix:
        """``Q``: cell-to-cell probabilities (1/K per disturbance); outside counts as failure."""
        n, k = self.dst.shape
        src = np.repeat(np.arange(n), k)
        dst = self.dst.ravel().copy()
        dst[dst == OUTSIDE] = FAIL
        return transient_block(n, src, dst, np.full(n * k, 1.0 / k))


def grow_mesh(
    step: StepMap,
    seed_states: np.ndarray,
    seed_features: np.ndarray,
    box_size: float,
    *,
    max_cells: int = 5000,
    on_sweep: Callable[[int, int, int], None] | None = None,
) -> Mesh:
    """The reachable mesh of ``step`` from the seeds (module docstring), at box size ``d``.

    ``seed_states``/``seed_features`` are ``(n, state_dim)``/``(n, feature_dim)``; the first
    seed in a box becomes its representative. ``on_sweep(sweep, cells, frontier)`` is called
    before each sweep (progress).
    """
    started = time.perf_counter()
    seed_states = np.atleast_2d(np.asarray(seed_states, dtype=np.float64))
    seed_features = np.atleast_2d(np.asarray(seed_features, dtype=np.float64))
    if len(seed_states) == 0 or len(seed_states) != len(seed_features):
        raise ValueError("give at least one seed, with one feature row per seed state")
    if not isinstance(max_cells, int) or max_cells < 1:
        raise ValueError(f"max_cells must be a positive integer, got {max_cells!r}")
    k = int(step.n_disturbances)
    if k < 1:
        raise ValueError(f"the step map needs at least one disturbance, got {k}")

    index: dict[bytes, int] = {}  # key row as bytes -> cell; one dict access per outcome
    states: list[np.ndarray] = []
    features: list[np.ndarray] = []
    keys: list[np.ndarray] = []
    weights: list[int] = []

    def add(key: np.ndarray, state: np.ndarray, feature: np.ndarray) -> int:
        index[key.tobytes()] = len(states)
        states.append(state)
        features.append(feature)
        keys.append(key)
        weights.append(0)
        return len(states) - 1

    for key, state, feature in zip(
        box_keys(seed_features, box_size), seed_states, seed_features, strict=True
    ):
        cell = index.get(key.tobytes())
        if cell is None:
            cell = add(key, state, feature) if len(states) < max_cells else None
        if cell is not None:
            weights[cell] += 1
    dst_rows: list[np.ndarray] = []  # dst of cells 0, 1, ... in order of expansion
    frontier = np.arange(len(states))
    sweeps = transitions = 0
    complete = True
    while len(frontier):
        if on_sweep is not None:
            on_sweep(sweeps, len(states), len(frontier))
        sweeps += 1
        batch = np.repeat(np.asarray([states[i] for i in frontier]), k, axis=0)
        disturbance = np.tile(np.arange(k), len(frontier))
        out = step(batch, disturbance)
        transitions += len(batch)
        out_keys = box_keys(np.where(out.failed[:, None], 0.0, out.features), box_size)
        dst = np.full(len(batch), FAIL, dtype=np.int64)
        first_new = len(states)
        for j in np.flatnonzero(~out.failed):
            cell = index.get(out_keys[j].tobytes())
            if cell is None:
                if len(states) >= max_cells:
                    dst[j] = OUTSIDE
                    complete = False
                    continue
                cell = add(out_keys[j], out.states[j].copy(), out.features[j].copy())
            dst[j] = cell
        dst_rows.extend(dst.reshape(len(frontier), k))
        frontier = np.arange(first_new, len(states))
    return Mesh(
        box_size=float(box_size),
        n_disturbances=k,
        rep_states=np.asarray(states),
        rep_features=np.asarray(features),
        keys=np.asarray(keys),
        dst=np.asarray(dst_rows, dtype=np.int64).reshape(len(states), k),
        start_weights=np.asarray(weights, dtype=np.float64),
        sweeps=sweeps,
        transitions=transitions,
        wall_s=time.perf_counter() - started,
        complete=complete,
    )

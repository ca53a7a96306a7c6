"""Sets of known fractional dimension, sampled like the project's rollouts.

Every generator is ``f(n, rng, *, noise=0.01, ...) -> np.ndarray`` of shape ``(n, d)``: ``n``
consecutive states drawn with ``rng`` (a :class:`numpy.random.Generator`; the same generator
state gives the same array), each column z-scored, then Gaussian noise of standard deviation
``noise`` added to every entry (``noise=0`` for the clean set). :data:`SYSTEMS` is the registry
that :mod:`lowdim.dims.suite` runs: name -> :class:`ReferenceSystem` (generator, the known
dimensions and what kind each is, the citation).

What is known, and which estimator it is compared with:

- ``box``: the box-counting (capacity) dimension of the set, what the lower and upper mesh
  dimensions estimate. For smooth manifolds and for the Sierpinski triangle it equals the
  Hausdorff dimension.
- ``correlation``: the correlation dimension of the natural measure (Grassberger & Procaccia
  1983), what the correlation-sum and nearest-neighbour (MLE) estimators see. It equals
  ``box`` for the tori (uniform measure on a manifold) and the Sierpinski triangle (equal
  weights), and is below it for the strange attractors (Henon: 1.21 against 1.26).
- ``graph``: the dimension of the graph ``t -> x(t)`` of the time series, what the madogram
  and variogram estimate: 1 for any smooth flow sampled in time (limit cycle, tori, Lorenz,
  Rossler), ``2 - H`` for fractional Brownian motion. Not defined for the maps (Henon,
  Sierpinski), whose consecutive states are not samples of a continuous curve.

How the time series are made, so they look like a 20 Hz rollout of a ~0.4 s gait:

- Quasi-periodic orbits (limit cycle, 2-torus, 3-torus). The angle ``j`` advances by
  ``2 pi a_j`` per sample with ``a_1 = 1 / (7 + sqrt 10)`` (10.16 samples per fundamental
  period, irrational, so the sampled orbit never closes), ``a_2 = a_1 / phi`` (golden mean)
  and ``a_3 = a_1 / (1 + sqrt 2)`` (silver mean). ``1, a_1, a_2, a_3`` are rationally
  independent (``a_1`` lies in Q(sqrt 10), the ratios in Q(sqrt 5, sqrt 2) without sqrt 10),
  so the sampled orbit is dense in the whole torus and not on a sub-torus (``a_3 = a_1 /
  phi**2`` would be: ``1/phi**2 = 1 - 1/phi``). Random initial angles per realisation. The
  features ``cos(k theta_j) / k``, ``sin(k theta_j) / k`` for ``k = 1, 2, 3`` go through a
  fixed random linear map into 17 dimensions (:func:`embedding_matrix`; the same map for every
  realisation and seed), a smooth embedding of the torus.
- Lorenz (sigma 10, rho 28, beta 8/3) and Rossler (a = b = 0.2, c = 5.7) attractors:
  :func:`scipy.integrate.solve_ivp` (DOP853, rtol = atol = 1e-9, states read from its dense
  output) from a random initial condition per realisation, a transient dropped (50 time units
  Lorenz, 200 Rossler), sampled every ``dt`` = 0.075 (Lorenz: mean time between maxima of z is
  0.75, so 10 samples per loop) and 0.6 (Rossler: mean return time 5.86, 9.8 samples per
  loop). The three coordinates go through a fixed random linear map into 17 dimensions (rank
  3: an affine copy of the attractor, which changes no dimension).
- Henon map (a = 1.4, b = 0.3): consecutive iterates after a transient of 1000, random start
  near the origin; Sierpinski triangle: the chaos game (each step halfway to a random vertex),
  transient 50. Both are mapped linearly into 17 dimensions like the attractors.
- Fractional Brownian motion with Hurst exponent H: exact Gaussian samples by the
  Davies-Harte circulant embedding (FFT), ``n`` points of the path ``B(0) = 0, B(k) = sum of
  k fractional Gaussian noise steps``. One column by default (the textbook setting of the
  variation estimators): the set of states of a 1-D path is an interval, so only its graph
  dimension ``2 - H`` is of interest. ``columns=c`` gives ``c`` independent paths; the
  Euclidean increments still scale like ``lag**H``, so the variation estimators' target is
  unchanged.

Gaits, the sets a rollout of a trained walker gives, on which an estimator must read
1 however exactly the samples of the closed curve repeat and 0 for a trajectory standing still
(``family="gait"`` in :data:`SYSTEMS`):

- ``periodic-P`` for P = 20, 100, 200: the harmonic features of the limit cycle with the angle
  ``2 pi ((t mod P) / P)`` at step ``t`` (an integer remainder before the one division), so
  every turn repeats the first bit for bit: ``x[t] == x[t + P]``; ``n / P`` turns (at n = 800,
  40 turns of 20 samples or 4 of 200).
- ``drifting-99.01``: the same closed curve with a period of 99.01 samples, so each turn's
  samples fall 0.01 of a step behind the previous turn's and no state repeats before 9901
  samples (100 turns).
- ``van-der-pol``: the limit cycle of the van der Pol oscillator (mu = 1, period 6.6633),
  integrated like Lorenz from a random start, a transient of 100 time units (15 turns; the
  cycle attracts by a factor of about 1e-3 per turn) dropped, sampled every ``period / 61.7``
  (61.7 samples per turn), linear map into 17 dimensions.
- ``fixed-point-below`` and ``fixed-point-above``: every state is one point ``p`` (the fixed
  map of the number 1 into 17 dimensions, standard normal coordinates) plus i.i.d. Gaussian
  jitter of standard deviation 1e-11 (below the mesh's smallest box size 1e-9: a still
  trajectory, dimension 0) or 1e-3 (a Gaussian cloud in 17 coordinates: dimension 17, which
  estimators read far lower at small n). These are **not** z-scored (that would blow the
  jitter up to unit size) and their ``noise`` argument adds nothing: the jitter is their
  noise, and the suite runs them without added noise only (``takes_noise=False``).

Pass ``embed_dim=None`` for the native coordinates (2-D Henon, Sierpinski and van der Pol,
3-D Lorenz and Rossler, the 6m harmonic features of a torus or a closed curve), still z-scored
(a fixed point has no native coordinates: ``None`` gives 17); :func:`henon_orbit`,
:func:`chaos_game` and :func:`fbm` return the raw, unscaled samples.

Pure NumPy/SciPy; nothing else from :mod:`lowdim` is imported. Every operation here is
elementwise or an FFT (the 17-D maps are explicit sums, not BLAS products), so the arrays are
the same bit for bit at any thread count.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np

__all__ = [
    "EMBED_DIM",
    "SYSTEMS",
    "ReferenceSystem",
    "add_noise",
    "chaos_game",
    "embedding_matrix",
    "fbm",
    "fbm_series",
    "fgn",
    "fixed_point",
    "henon",
    "henon_orbit",
    "lorenz",
    "periodic_orbit",
    "quasi_periodic",
    "rossler",
    "sierpinski",
    "van_der_pol",
    "zscore_columns",
]

EMBED_DIM = 17
"""Dimension of the embedding space: HalfCheetah's and Walker2d's observations have 17."""

NOISE = 0.01
"""Default noise: the standard deviation added to every z-scored entry."""

_EMBED_SEED = 18_2026  # the fixed maps into 17-D: one per (input dimension, output dimension)

PHI = (1 + math.sqrt(5)) / 2
STEP_CYCLES = 1 / (7 + math.sqrt(10))
"""Cycles of the fundamental angle per sample (10.16 samples per period)."""
FREQUENCY_RATIOS = (1.0, 1 / PHI, 1 / (1 + math.sqrt(2)))
"""Angle frequencies relative to the fundamental: 1, golden mean, silver mean."""
HARMONICS = 3

LORENZ_DT = 0.075
ROSSLER_DT = 0.6
VAN_DER_POL_PERIOD = 6.66328685932313
"""Period of the van der Pol limit cycle at mu = 1 (DOP853 at 1e-13, upward zero crossings)."""
VAN_DER_POL_SAMPLES_PER_TURN = 61.7
PERIODS = (20, 100, 200)
"""Samples per turn of the exactly periodic gaits."""
DRIFTING_PERIOD = 99.01
JITTER_BELOW = 1e-11
"""Jitter of the still fixed point: below the mesh's smallest box size (``d_min`` = 1e-9)."""
JITTER_ABOVE = 1e-3
_ODE_TOLERANCE = 1e-9


# --- helpers -------------------------------------------------------------------------------


def _check_n(n: Any, least: int = 2) -> int:
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < least:
        raise ValueError(f"n must be an integer >= {least}, got {n!r}")
    return int(n)


def _check_noise(noise: Any) -> float:
    noise = float(noise)
    if not (math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
    return noise


def _check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    return rng


def zscore_columns(x: np.ndarray) -> np.ndarray:
    """Each column minus its mean, over its standard deviation (a constant column: centred)."""
    x = np.asarray(x, dtype=np.float64)
    std = x.std(axis=0)
    return (x - x.mean(axis=0)) / np.where(std > 0, std, 1.0)


def add_noise(x: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    """``x`` plus i.i.d. Gaussian noise of standard deviation ``noise`` (``x`` itself for 0)."""
    noise = _check_noise(noise)
    if noise == 0:
        return x
    return x + noise * rng.standard_normal(x.shape)


def embedding_matrix(n_in: int, n_out: int = EMBED_DIM) -> np.ndarray:
    """The fixed random linear map ``(n_in, n_out)`` into ``n_out`` dimensions: standard
    normal entries from a fixed seed, so every realisation and every suite seed sees the same
    set. Full rank ``min(n_in, n_out)`` (almost surely; checked)."""
    matrix = np.random.default_rng([_EMBED_SEED, n_in, n_out]).standard_normal((n_in, n_out))
    if np.linalg.matrix_rank(matrix) < min(n_in, n_out):  # pragma: no cover (measure zero)
        raise AssertionError("degenerate embedding matrix")
    return matrix


def _embed(x: np.ndarray, embed_dim: int | None) -> np.ndarray:
    """``x @ embedding_matrix`` as an explicit sum over input columns (no BLAS: the same bits
    at any thread count); ``None`` keeps the native coordinates."""
    if embed_dim is None:
        return x
    embed_dim = _check_n(embed_dim, 1)
    matrix = embedding_matrix(x.shape[1], embed_dim)
    out = np.zeros((x.shape[0], embed_dim))
    for j in range(x.shape[1]):
        out += x[:, j : j + 1] * matrix[j]
    return out


def _finish(
    x: np.ndarray, rng: np.random.Generator, noise: float, embed_dim: int | None
) -> np.ndarray:
    """Embed, z-score each column, add the noise (in that order)."""
    return add_noise(zscore_columns(_embed(x, embed_dim)), noise, rng)


# --- quasi-periodic orbits -----------------------------------------------------------------


def quasi_periodic(
    n: int,
    rng: np.random.Generator,
    *,
    torus_dim: int = 1,
    noise: float = NOISE,
    embed_dim: int | None = EMBED_DIM,
) -> np.ndarray:
    """``n`` consecutive samples of a quasi-periodic flow on a ``torus_dim``-torus (1: a limit
    cycle), embedded smoothly into ``embed_dim`` dimensions (module docstring)."""
    n, rng, noise = _check_n(n), _check_rng(rng), _check_noise(noise)
    if torus_dim not in (1, 2, 3):
        raise ValueError(f"torus_dim must be 1, 2 or 3, got {torus_dim!r}")
    start = rng.uniform(0.0, 2 * np.pi, size=torus_dim)
    steps = np.arange(n, dtype=np.float64)
    features = []
    for j in range(torus_dim):
        # the angle in cycles, wrapped to [0, 1) before the 2 pi: accurate for long series
        cycles = np.mod(steps * (STEP_CYCLES * FREQUENCY_RATIOS[j]), 1.0)
        theta = start[j] + 2 * np.pi * cycles
        for k in range(1, HARMONICS + 1):
            features += [np.cos(k * theta) / k, np.sin(k * theta) / k]
    return _finish(np.stack(features, axis=1), rng, noise, embed_dim)


# --- maps ----------------------------------------------------------------------------------


def henon_orbit(
    n: int, rng: np.random.Generator, *, a: float = 1.4, b: float = 0.3, transient: int = 1000
) -> np.ndarray:
    """``(n, 2)`` consecutive iterates ``x' = 1 - a x**2 + y, y' = b x`` of the Henon map after
    ``transient`` iterates from a random start in [-0.1, 0.1]**2 (inside the basin)."""
    n, rng = _check_n(n), _check_rng(rng)
    x, y = (float(v) for v in rng.uniform(-0.1, 0.1, size=2))
    out = np.empty((n, 2))
    for i in range(transient + n):
        x, y = 1.0 - a * x * x + y, b * x
        if i >= transient:
            out[i - transient] = x, y
    if not np.isfinite(out).all():  # pragma: no cover (the start is in the basin)
        raise AssertionError("the Henon orbit escaped")
    return out


def henon(
    n: int, rng: np.random.Generator, *, noise: float = NOISE, embed_dim: int | None = EMBED_DIM
) -> np.ndarray:
    """The Henon attractor (a = 1.4, b = 0.3), mapped linearly into ``embed_dim`` dimensions."""
    noise = _check_noise(noise)
    return _finish(henon_orbit(n, rng), rng, noise, embed_dim)


SIERPINSKI_VERTICES = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, math.sqrt(3) / 2]])


def chaos_game(n: int, rng: np.random.Generator, *, transient: int = 50) -> np.ndarray:
    """``(n, 2)`` points of the chaos game on :data:`SIERPINSKI_VERTICES`: from a uniform
    random point of the triangle, each step goes halfway to a vertex chosen uniformly; the
    first ``transient`` points are dropped (after 50 halvings a point is within 1e-15 of
    the triangle). The points sample the uniform (equal-weight self-similar) measure."""
    n, rng = _check_n(n), _check_rng(rng)
    u, v = rng.uniform(size=2)
    if u + v > 1:  # uniform in the triangle: fold the unit square along its diagonal
        u, v = 1 - u, 1 - v
    corners = SIERPINSKI_VERTICES
    point = corners[0] + u * (corners[1] - corners[0]) + v * (corners[2] - corners[0])
    choice = rng.integers(0, 3, size=transient + n)
    px, py = float(point[0]), float(point[1])
    vx, vy = corners[:, 0].tolist(), corners[:, 1].tolist()
    out = np.empty((n, 2))
    for i, c in enumerate(choice.tolist()):
        px, py = 0.5 * (px + vx[c]), 0.5 * (py + vy[c])
        if i >= transient:
            out[i - transient] = px, py
    return out


def sierpinski(
    n: int, rng: np.random.Generator, *, noise: float = NOISE, embed_dim: int | None = EMBED_DIM
) -> np.ndarray:
    """The Sierpinski triangle by the chaos game, mapped linearly into ``embed_dim`` dims."""
    noise = _check_noise(noise)
    return _finish(chaos_game(n, rng), rng, noise, embed_dim)


# --- flows ---------------------------------------------------------------------------------


def _lorenz_rhs(t: float, s: np.ndarray, sigma: float, rho: float, beta: float) -> list[float]:
    x, y, z = s
    return [sigma * (y - x), x * (rho - z) - y, x * y - beta * z]


def _rossler_rhs(t: float, s: np.ndarray, a: float, b: float, c: float) -> list[float]:
    x, y, z = s
    return [-y - z, x + a * y, b + z * (x - c)]


def _integrate(
    rhs: Callable[..., list[float]], start: np.ndarray, n: int, dt: float, transient: float
) -> np.ndarray:
    from scipy.integrate import solve_ivp

    times = transient + dt * np.arange(n)
    solution = solve_ivp(
        rhs,
        (0.0, float(times[-1])),
        start,
        method="DOP853",
        t_eval=times,
        rtol=_ODE_TOLERANCE,
        atol=_ODE_TOLERANCE,
    )
    if not solution.success:  # pragma: no cover
        raise RuntimeError(f"integration failed: {solution.message}")
    return solution.y.T.copy()


def lorenz(
    n: int,
    rng: np.random.Generator,
    *,
    noise: float = NOISE,
    embed_dim: int | None = EMBED_DIM,
    dt: float = LORENZ_DT,
    transient: float = 50.0,
) -> np.ndarray:
    """The Lorenz attractor (sigma 10, rho 28, beta 8/3) sampled every ``dt``."""
    n, rng, noise = _check_n(n), _check_rng(rng), _check_noise(noise)
    start = np.array([0.0, 0.0, 25.0]) + rng.uniform(-10.0, 10.0, size=3)
    rhs = partial(_lorenz_rhs, sigma=10.0, rho=28.0, beta=8.0 / 3.0)
    return _finish(_integrate(rhs, start, n, dt, transient), rng, noise, embed_dim)


def rossler(
    n: int,
    rng: np.random.Generator,
    *,
    noise: float = NOISE,
    embed_dim: int | None = EMBED_DIM,
    dt: float = ROSSLER_DT,
    transient: float = 200.0,
) -> np.ndarray:
    """The Rossler attractor (a = b = 0.2, c = 5.7) sampled every ``dt``."""
    n, rng, noise = _check_n(n), _check_rng(rng), _check_noise(noise)
    start = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0, 1)])
    rhs = partial(_rossler_rhs, a=0.2, b=0.2, c=5.7)
    return _finish(_integrate(rhs, start, n, dt, transient), rng, noise, embed_dim)


# --- fractional Brownian motion --------------------------------------------------------------


def _check_hurst(hurst: Any) -> float:
    hurst = float(hurst)
    if not 0 < hurst < 1:
        raise ValueError(f"the Hurst exponent must lie in (0, 1), got {hurst!r}")
    return hurst


def fgn(n: int, rng: np.random.Generator, hurst: float, columns: int = 1) -> np.ndarray:
    """``(n, columns)`` independent fractional Gaussian noise series (unit variance), exact.

    Davies & Harte (1987), as in Wood & Chan (1994) and Dietrich & Newsam (1997): the
    autocovariance ``g(k) = (|k+1|**2H - 2|k|**2H + |k-1|**2H) / 2`` is embedded in a
    circulant of size ``M = 2 * 2**ceil(log2 n)``, whose eigenvalues ``lam`` (an FFT) are
    nonnegative for fGn (Craigmile 2003); with ``Z`` complex standard normal,
    ``FFT(sqrt(lam / M) * Z)`` has real and imaginary parts that are two independent series
    with exactly the covariance ``g``.
    """
    n, rng, hurst = _check_n(n, 1), _check_rng(rng), _check_hurst(hurst)
    columns = _check_n(columns, 1)
    half = 1 << max(1, math.ceil(math.log2(n)))
    size = 2 * half
    k = np.arange(half + 1, dtype=np.float64)
    two_h = 2 * hurst
    gamma = 0.5 * (np.abs(k + 1) ** two_h - 2 * k**two_h + np.abs(k - 1) ** two_h)
    row = np.concatenate([gamma, gamma[-2:0:-1]])  # circulant first row, length `size`
    eigenvalues = np.fft.fft(row).real
    if eigenvalues.min() < -1e-8 * eigenvalues.max():  # pragma: no cover (Craigmile 2003)
        raise AssertionError("circulant embedding not nonnegative definite")
    scale = np.sqrt(np.clip(eigenvalues, 0.0, None) / size)
    out = np.empty((n, columns))
    for j in range(0, columns, 2):
        z = rng.standard_normal(size) + 1j * rng.standard_normal(size)
        y = np.fft.fft(scale * z)
        out[:, j] = y.real[:n]
        if j + 1 < columns:
            out[:, j + 1] = y.imag[:n]
    return out


def fbm(n: int, rng: np.random.Generator, hurst: float, columns: int = 1) -> np.ndarray:
    """``(n, columns)`` fractional Brownian paths ``B(0) = 0``, ``B(k) = sum of k fGn steps``
    (unit-variance steps: ``Var(B(k) - B(j)) = |k - j|**2H`` exactly)."""
    n = _check_n(n)
    steps = fgn(n - 1, rng, hurst, columns)
    return np.vstack([np.zeros((1, steps.shape[1])), np.cumsum(steps, axis=0)])


def fbm_series(
    n: int,
    rng: np.random.Generator,
    *,
    hurst: float,
    noise: float = NOISE,
    columns: int = 1,
) -> np.ndarray:
    """Fractional Brownian motion with Hurst exponent ``hurst`` as a trajectory: ``columns``
    independent paths (1 by default), z-scored, plus noise. Graph dimension ``2 - hurst``."""
    noise = _check_noise(noise)
    return _finish(fbm(n, rng, hurst, columns), rng, noise, None)


# --- gaits ----------------------------------------------------------------------


def periodic_orbit(
    n: int,
    rng: np.random.Generator,
    *,
    period: float,
    noise: float = NOISE,
    embed_dim: int | None = EMBED_DIM,
) -> np.ndarray:
    """``n`` samples of the limit cycle's closed curve (the harmonic features of
    :func:`quasi_periodic` with ``torus_dim=1``, random initial angle) at ``period`` samples
    per turn. An integer ``period`` P gives the angle ``2 pi ((t mod P) / P)`` from an integer
    remainder, so ``x[t]`` and ``x[t + P]`` are the same bits (``noise=0``); any other period
    wraps ``t / period`` to [0, 1), and the turns drift against the samples."""
    n, rng, noise = _check_n(n), _check_rng(rng), _check_noise(noise)
    if isinstance(period, bool) or not isinstance(period, int | np.integer | float):
        raise TypeError(f"period must be a number, got {type(period).__name__}")
    if not (math.isfinite(period) and period >= 2):
        raise ValueError(f"period must be a finite number >= 2 samples, got {period!r}")
    start = rng.uniform(0.0, 2 * np.pi, size=1)
    steps = np.arange(n, dtype=np.int64)
    if isinstance(period, int | np.integer):
        cycles = (steps % int(period)) / int(period)  # the same remainder, the same bits
    else:
        cycles = np.mod(steps / float(period), 1.0)
    theta = start[0] + 2 * np.pi * cycles
    features = []
    for k in range(1, HARMONICS + 1):
        features += [np.cos(k * theta) / k, np.sin(k * theta) / k]
    return _finish(np.stack(features, axis=1), rng, noise, embed_dim)


def _van_der_pol_rhs(t: float, s: np.ndarray, mu: float) -> list[float]:
    x, y = s
    return [y, mu * (1.0 - x * x) * y - x]


def van_der_pol(
    n: int,
    rng: np.random.Generator,
    *,
    noise: float = NOISE,
    embed_dim: int | None = EMBED_DIM,
    dt: float = VAN_DER_POL_PERIOD / VAN_DER_POL_SAMPLES_PER_TURN,
    transient: float = 100.0,
) -> np.ndarray:
    """The van der Pol limit cycle (mu = 1) after ``transient``, sampled every ``dt`` (61.7
    samples per turn by default), mapped linearly into ``embed_dim`` dimensions."""
    n, rng, noise = _check_n(n), _check_rng(rng), _check_noise(noise)
    start = rng.uniform(-3.0, 3.0, size=2)
    rhs = partial(_van_der_pol_rhs, mu=1.0)
    return _finish(_integrate(rhs, start, n, dt, transient), rng, noise, embed_dim)


def fixed_point(
    n: int,
    rng: np.random.Generator,
    *,
    jitter: float,
    noise: float = NOISE,
    embed_dim: int | None = EMBED_DIM,
) -> np.ndarray:
    """``n`` states at one point plus i.i.d. Gaussian jitter of standard deviation ``jitter``
    in each of ``embed_dim`` coordinates (``None``: 17). The point is the fixed map of the
    number 1 (:func:`embedding_matrix` ``(1, embed_dim)``: order-1 coordinates, the same for
    every realisation). Not z-scored; ``noise`` is checked and adds nothing (the jitter is this
    set's noise)."""
    n, rng = _check_n(n), _check_rng(rng)
    _check_noise(noise)
    jitter = float(jitter)
    if not (math.isfinite(jitter) and jitter >= 0):
        raise ValueError(f"jitter must be a finite number >= 0, got {jitter!r}")
    dim = EMBED_DIM if embed_dim is None else _check_n(embed_dim, 1)
    point = embedding_matrix(1, dim)[0]
    return point + jitter * rng.standard_normal((n, dim))


# --- the registry --------------------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceSystem:
    """A set of known dimension: ``generator(n, rng, noise=...)`` and what is known of it.

    ``known`` maps a kind of dimension (``"box"``: box-counting/Hausdorff of the set;
    ``"correlation"``: correlation dimension of its natural measure; ``"graph"``: dimension of
    the graph of the time series) to its value; a kind that does not apply is absent.
    ``family`` tells the gaits from the other reference sets; ``takes_noise`` is False for a set
    whose own jitter is its noise (the fixed points: added noise would make another set).
    """

    name: str
    generator: Callable[..., np.ndarray]
    known: dict[str, float]
    citation: str
    description: str
    kind: str  # "flow", "map", "process" or "point" (a fixed point: not z-scored)
    notes: dict[str, str] = field(default_factory=dict)
    family: str = "reference"  # "reference" or "gait"
    takes_noise: bool = True  # False: the suite runs it without added noise only

    def __call__(self, n: int, rng: np.random.Generator, *, noise: float = NOISE) -> np.ndarray:
        return self.generator(n, rng, noise=noise)


_SMOOTH_GRAPH = (
    "the graph of a smooth (C1) function of time has dimension 1 (Falconer 2014, Ch. 11)"
)
_FALCONER = (
    "K. Falconer, Fractal Geometry: Mathematical Foundations and Applications, 3rd ed., Wiley 2014"
)

SYSTEMS: dict[str, ReferenceSystem] = {
    "limit-cycle": ReferenceSystem(
        "limit-cycle",
        partial(quasi_periodic, torus_dim=1),
        {"box": 1.0, "correlation": 1.0, "graph": 1.0},
        "a smooth closed curve (a C1 embedded circle) has dimension 1 in every sense; "
        + _SMOOTH_GRAPH,
        "periodic orbit, 10.16 samples per period, smooth map into 17-D",
        "flow",
    ),
    "torus-2": ReferenceSystem(
        "torus-2",
        partial(quasi_periodic, torus_dim=2),
        {"box": 2.0, "correlation": 2.0, "graph": 1.0},
        "a smoothly embedded 2-torus carries the uniform (Lebesgue) measure of the dense "
        "quasi-periodic orbit: dimension 2 in every sense; " + _SMOOTH_GRAPH,
        "quasi-periodic orbit, frequencies 1 : 1/phi, smooth map into 17-D",
        "flow",
    ),
    "torus-3": ReferenceSystem(
        "torus-3",
        partial(quasi_periodic, torus_dim=3),
        {"box": 3.0, "correlation": 3.0, "graph": 1.0},
        "a smoothly embedded 3-torus with its uniform measure: dimension 3; " + _SMOOTH_GRAPH,
        "quasi-periodic orbit, frequencies 1 : 1/phi : 1/(1+sqrt 2), smooth map into 17-D",
        "flow",
    ),
    "henon": ReferenceSystem(
        "henon",
        henon,
        {"box": 1.26, "correlation": 1.21},
        "box-counting (capacity) 1.261 +- 0.003: D. A. Russell, J. D. Hanson, E. Ott, "
        "'Dimension of strange attractors', Phys. Rev. Lett. 45, 1175 (1980); correlation "
        "1.21 +- 0.01: P. Grassberger, I. Procaccia, 'Measuring the strangeness of strange "
        "attractors', Physica D 9, 189 (1983)",
        "Henon map a = 1.4, b = 0.3, consecutive iterates, linear map into 17-D",
        "map",
    ),
    "lorenz": ReferenceSystem(
        "lorenz",
        lorenz,
        {"box": 2.06, "correlation": 2.05, "graph": 1.0},
        "box-counting 2.06 +- 0.01: M. J. McGuinness, 'The fractal dimension of the Lorenz "
        "attractor', Phys. Lett. A 99, 5 (1983), equal to the Kaplan-Yorke (Lyapunov) "
        "dimension 2.062 from the exponents (0.906, 0, -14.572) in J. C. Sprott, Chaos and "
        "Time-Series Analysis, Oxford 2003; correlation 2.05 +- 0.01: Grassberger & "
        "Procaccia, Physica D 9, 189 (1983); " + _SMOOTH_GRAPH,
        f"Lorenz sigma 10, rho 28, beta 8/3, dt {LORENZ_DT} (10 samples per loop), linear map "
        "into 17-D",
        "flow",
    ),
    "rossler": ReferenceSystem(
        "rossler",
        rossler,
        {"box": 2.01, "correlation": 2.01, "graph": 1.0},
        "Kaplan-Yorke (Lyapunov) dimension 2.013 from the exponents (0.0714, 0, -5.3943): "
        "J. C. Sprott, Chaos and Time-Series Analysis, Oxford 2003 (Appendix A); no "
        "correlation dimension is as well established, and the Kaplan-Yorke value bounds it "
        "from above (Grassberger & Procaccia 1983), so 2.01 stands for both; " + _SMOOTH_GRAPH,
        f"Rossler a = b = 0.2, c = 5.7, dt {ROSSLER_DT} (9.8 samples per loop), linear map "
        "into 17-D",
        "flow",
    ),
    "sierpinski": ReferenceSystem(
        "sierpinski",
        sierpinski,
        {"box": math.log(3) / math.log(2), "correlation": math.log(3) / math.log(2)},
        "similarity dimension log 3 / log 2 = 1.585 (open set condition: Hausdorff = box "
        "dimension, and every Renyi dimension of the equal-weight measure): " + _FALCONER,
        "Sierpinski triangle by the chaos game, linear map into 17-D",
        "map",
    ),
}
for _hurst in (0.3, 0.5, 0.7):
    SYSTEMS[f"fbm-{_hurst}"] = ReferenceSystem(
        f"fbm-{_hurst}",
        partial(fbm_series, hurst=_hurst),
        {"graph": 2.0 - _hurst},
        "the graph of fractional Brownian motion with Hurst exponent H has Hausdorff and box "
        "dimension 2 - H almost surely: " + _FALCONER + " (Ch. 16); exact samples by R. B. "
        "Davies, D. S. Harte, 'Tests for Hurst effect', Biometrika 74, 95 (1987)",
        f"fractional Brownian motion H = {_hurst}, one column (Davies-Harte)",
        "process",
    )
del _hurst

_CLOSED_CURVE = (
    "a smooth closed curve (a C1 embedded circle) has dimension 1 in every sense, and the "
    "natural measure of a curve sampled at a fixed step is its arc-length measure, however "
    "often the samples repeat; " + _SMOOTH_GRAPH
)
for _period in PERIODS:
    SYSTEMS[f"periodic-{_period}"] = ReferenceSystem(
        f"periodic-{_period}",
        partial(periodic_orbit, period=_period),
        {"box": 1.0, "correlation": 1.0, "graph": 1.0},
        _CLOSED_CURVE,
        f"exactly periodic closed curve, {_period} samples per turn (x[t] == x[t + {_period}] "
        "bit for bit), smooth map into 17-D",
        "flow",
        family="gait",
    )
del _period
SYSTEMS[f"drifting-{DRIFTING_PERIOD}"] = ReferenceSystem(
    f"drifting-{DRIFTING_PERIOD}",
    partial(periodic_orbit, period=DRIFTING_PERIOD),
    {"box": 1.0, "correlation": 1.0, "graph": 1.0},
    _CLOSED_CURVE,
    f"nearly periodic closed curve, {DRIFTING_PERIOD} samples per turn (each turn 0.01 of a "
    "step behind the last), smooth map into 17-D",
    "flow",
    family="gait",
)
SYSTEMS["van-der-pol"] = ReferenceSystem(
    "van-der-pol",
    van_der_pol,
    {"box": 1.0, "correlation": 1.0, "graph": 1.0},
    "the attracting limit cycle of the van der Pol oscillator is a smooth closed curve: "
    "dimension 1 (B. van der Pol, 'On relaxation-oscillations', Phil. Mag. 2, 978 (1926); "
    "S. H. Strogatz, Nonlinear Dynamics and Chaos, 2nd ed., Westview 2015, Sec. 7.5); "
    + _SMOOTH_GRAPH,
    f"van der Pol mu = 1 after a transient, {VAN_DER_POL_SAMPLES_PER_TURN} samples per turn, "
    "linear map into 17-D",
    "flow",
    family="gait",
)
SYSTEMS["fixed-point-below"] = ReferenceSystem(
    "fixed-point-below",
    partial(fixed_point, jitter=JITTER_BELOW),
    {"box": 0.0, "correlation": 0.0},
    "a single point has dimension 0 in every sense; the jitter (std 1e-11) lies below the "
    "smallest box size 1e-9 of the mesh dimensions, the resolution at which the states are "
    "one point (" + _FALCONER + ", Ch. 3)",
    "a still trajectory: one point in 17-D plus i.i.d. Gaussian jitter of std 1e-11, not z-scored",
    "point",
    family="gait",
    takes_noise=False,
)
SYSTEMS["fixed-point-above"] = ReferenceSystem(
    "fixed-point-above",
    partial(fixed_point, jitter=JITTER_ABOVE),
    {"box": float(EMBED_DIM), "correlation": float(EMBED_DIM)},
    "the i.i.d. Gaussian jitter (std 1e-3, far above the smallest box size 1e-9) fills 17 "
    "coordinates: a Gaussian measure with a positive density on R^17 has correlation and "
    "box dimension 17 at small scales; estimators read far less at small n (a "
    "17-dimensional cloud needs exponentially many points: J.-P. Eckmann, D. Ruelle, "
    "'Fundamental limitations for estimating dimensions and Lyapunov exponents in dynamical "
    "systems', Physica D 56, 185 (1992))",
    "a jittered fixed point: one point in 17-D plus i.i.d. Gaussian jitter of std 1e-3, "
    "not z-scored",
    "point",
    family="gait",
    takes_noise=False,
)

"""Correlation dimension (Grassberger-Procaccia) and maximum-likelihood dimension, read above
the scale at which a trajectory revisits itself (lowdim.dims.scaling).

Bounds come from many seeds (40 for the i.i.d. sets, 10 for the time series) with room to
spare, and stay narrow enough to catch a wrong slope, a missing Theiler window or a missing
MacKay-Ghahramani correction.
"""

from __future__ import annotations

import functools
import math
import re
import warnings

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from lowdim.dims import (
    as_trajectory,
    correlation_dimension,
    mesh_dimension,
    mle_dimension,
    pair_counts,
    set_dimensions,
    theiler_window,
)

ESTIMATORS = [correlation_dimension, mle_dimension]

# --- sets of known dimension, sampled like 20 Hz rollouts of a ~0.4 s gait -------------------

_STEP_CYCLES = 1 / (7 + math.sqrt(10))  # 10.16 samples per fundamental period, irrational
_RATIOS = (1.0, 2 / (1 + math.sqrt(5)), 1 / (1 + math.sqrt(2)))  # 1, golden, silver mean


def _zscore(x):
    return (x - x.mean(axis=0)) / x.std(axis=0)


def _embed(features, seed):
    """A fixed random linear map into 17 dimensions, then each column z-scored."""
    matrix = np.random.default_rng(seed).standard_normal((features.shape[1], 17))
    return _zscore(features @ matrix)


def torus(n, rng, dims=2):
    """Quasi-periodic orbit on a ``dims``-torus (1: a limit cycle): the harmonics ``cos(k
    theta) / k``, ``sin(k theta) / k``, ``k = 1..3``, of each angle, mapped into 17-D."""
    steps = np.arange(n)
    features = []
    for ratio in _RATIOS[:dims]:
        theta = 2 * np.pi * np.mod(steps * _STEP_CYCLES * ratio, 1.0) + rng.uniform(0, 2 * np.pi)
        for k in (1, 2, 3):
            features += [np.cos(k * theta) / k, np.sin(k * theta) / k]
    return _embed(np.array(features).T, seed=dims)


@functools.cache
def lorenz(n, seed, dt=0.075):
    """The Lorenz attractor (dimension 2.06) from a random start, 50 time units of transient
    dropped, sampled every ``dt`` (about 10 samples per loop), mapped linearly into 17-D."""

    def field(_, s):
        return [10 * (s[1] - s[0]), s[0] * (28 - s[2]) - s[1], s[0] * s[1] - 8 / 3 * s[2]]

    times = 50 + dt * np.arange(n)
    start = np.random.default_rng(seed).normal(size=3) * 5 + [0, 0, 25]
    sol = solve_ivp(
        field, (0, times[-1]), start, method="DOP853", t_eval=times, rtol=1e-8, atol=1e-8
    )
    x = _embed(_zscore(sol.y.T), seed=7)
    x.flags.writeable = False  # shared between tests
    return x


def iid(name, n, rng):
    if name == "segment":
        return rng.uniform(size=(n, 1)) * [[1.0, -2.0, 0.5]]  # a segment in 3-D
    if name == "circle":
        angle = rng.uniform(0, 2 * np.pi, n)
        return np.c_[np.cos(angle), np.sin(angle)]
    return rng.uniform(size=(n, {"square": 2, "cube": 3}[name]))


# --- exact pieces ----------------------------------------------------------------------------


def test_pair_counts_match_brute_force_with_a_theiler_window():
    x = np.random.default_rng(0).normal(size=(300, 3))
    radii = np.array([0.0, 0.2, 0.5, 1.0, 2.0, 10.0])
    i, j = np.triu_indices(300, 1)
    dist = np.linalg.norm(x[i] - x[j], axis=1)
    for w in (0, 1, 5):
        brute = [int(np.sum((dist <= r) & (j - i > w))) for r in radii]
        assert pair_counts(x, radii, theiler=w).tolist() == brute


def test_pair_counts_on_a_lattice_count_ties_at_the_radius():
    x = np.arange(10.0)  # 9 pairs at distance 1, 8 at 2
    assert pair_counts(x, [0.5, 1.0, 2.0]).tolist() == [0, 9, 17]
    assert pair_counts(x, [1.0, 2.0], theiler=1).tolist() == [0, 8]
    assert pair_counts(x * 2.0**1000, [2.0**1000]).tolist() == [9]  # the squares overflow


def test_theiler_window_of_a_sampled_circle():
    # The autocorrelation of (cos, sin) at lag l is cos(2 pi l / P): it stays >= 1/e up to
    # l = 0.196 P.
    for period, expected in ((10.0, 1), (50.0, 9)):
        t = 2 * np.pi * np.arange(2000) / period
        assert theiler_window(np.c_[np.cos(t), np.sin(t)]) == expected
    assert theiler_window(np.random.default_rng(0).normal(size=(2000, 3))) == 0
    assert theiler_window(np.ones((50, 2))) == 0


# --- i.i.d. sets of integer dimension --------------------------------------------------------

# Over 40 seeds at n = 2000 both estimators stayed within 0.03 of 1 and 2 - 0.11 .. 2, and the
# cube in 3 - 0.24 .. 3 - 0.14 (points near the faces have fewer neighbours: both err low).
IID_BOUNDS = {
    "segment": (0.9, 1.05),
    "circle": (0.9, 1.1),
    "square": (1.8, 2.1),
    "cube": (2.6, 3.1),
}


@pytest.mark.parametrize("name", list(IID_BOUNDS))
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_iid_sets_of_known_dimension(estimator, name):
    low, high = IID_BOUNDS[name]
    for seed in (0, 1):
        assert low < estimator(iid(name, 2000, np.random.default_rng(seed))) < high


# --- time series like rollouts ---------------------------------------------------------------


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_limit_cycle_of_800_states(estimator):
    # 10 realisations: correlation 1.04, MLE 1.09 (its fixed k sees the orbit's even spacing).
    for seed in (0, 1):
        assert 0.95 < estimator(torus(800, np.random.default_rng(seed), dims=1)) < 1.15


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_lorenz_attractor_of_800_states(estimator):
    # 10 realisations: 2.07 +- 0.06 (correlation), 2.06 +- 0.06 (MLE).
    for seed in (0, 1):
        assert 1.85 < estimator(lorenz(800, seed)) < 2.3


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_two_torus_of_10000_states(estimator):
    # 2,000 states resolve this torus coarsely (2.26-2.83 over two seeds, docs/estimators.md);
    # at 10,000 both read 2.10-2.12, far from a curve (1) or a 3-torus.
    assert 1.8 < estimator(torus(10_000, np.random.default_rng(0))) < 2.35


@pytest.mark.parametrize("estimator", [correlation_dimension])
def test_without_a_window_the_torus_errs_further(estimator):
    # 10 realisations of 800 states: theiler=0 adds 0.019 (correlation) and 0.029 (MLE) to
    # the automatic window's estimate; any window from 1 to 5 gives the same.
    for seed in (0, 1):
        x = torus(800, np.random.default_rng(seed))
        assert theiler_window(x) == 1
        assert 0.01 < estimator(x, theiler=0) - estimator(x) < 0.05


def _with_copies(n, copies, rng):
    """i.i.d. states in a square, each followed by near copies of itself: the copies are
    close in space only because they are close in time."""
    x = np.repeat(rng.uniform(size=(n, 2)), copies, axis=0)
    moved = np.arange(n * copies) % copies != 0
    x[moved] += 1e-4 * rng.normal(size=(int(moved.sum()), 2))
    return x


# --- input checks ----------------------------------------------------------------------------

BAD_INPUTS = [
    [[0.0, 1.0], [np.nan, 2.0], [3.0, 4.0]],
    [[0.0, np.inf], [1.0, 2.0]],
    [[1.0, 2.0]],  # one state
    np.zeros((3, 2, 2)),
    np.zeros((0, 3)),
    5.0,
    [["a", "b"], ["c", "d"]],
]


@pytest.mark.parametrize("bad", BAD_INPUTS, ids=range(len(BAD_INPUTS)))
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_bad_inputs_raise_as_trajectory_errors(estimator, bad):
    with pytest.raises(ValueError) as expected:
        as_trajectory(bad)
    with pytest.raises(ValueError, match=re.escape(str(expected.value))):
        estimator(bad)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"theiler": -1},
        {"theiler": True},
        {"theiler": 1.5},
        {"theiler": "none"},
        {"theiler": 49},  # leaves no pair of 50 states
    ],
)
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_bad_theiler_windows(estimator, kwargs):
    with pytest.raises(ValueError, match="theiler"):
        estimator(np.random.default_rng(0).normal(size=(50, 2)), **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"min_neighbors": 0}, "min_neighbors"),
        ({"max_neighbors": 1.0}, "max_neighbors"),
        ({"max_fraction": 0}, "max_fraction"),
        ({"max_fraction": 1.5}, "max_fraction"),
        ({"window": 1.0}, "window"),
    ],
)
def test_bad_correlation_fit_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        correlation_dimension(np.random.default_rng(0).normal(size=(50, 2)), **kwargs)


# --- invariance ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lorenz_states():
    return lorenz(800, 0)


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_column_permutation_translation_and_scaling_leave_the_estimate(estimator, lorenz_states):
    x = lorenz_states
    reference = estimator(x)
    columns = np.random.default_rng(0).permutation(x.shape[1])
    for changed in (x[:, columns], x + 123.25, x * 3.7, -x):
        assert estimator(changed) == pytest.approx(reference, abs=1e-9)
    assert estimator(x * 2.0**900) == reference  # powers of two: the same bits
    assert estimator(x * 2.0**-20) == reference
    assert estimator(x * 2.0**-900) == 0.0  # all motion below the 1e-9 resolution


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_without_a_window_row_order_does_not_matter(estimator, lorenz_states):
    x = lorenz_states[:400]  # every state a reference (past 500, a fixed random subsample)
    shuffled = x[np.random.default_rng(1).permutation(x.shape[0])]
    assert estimator(shuffled, theiler=0) == pytest.approx(estimator(x, theiler=0), abs=1e-9)


def test_one_column_is_a_1d_array():
    x = np.random.default_rng(0).uniform(size=500)
    for estimator in ESTIMATORS:
        assert estimator(x) == estimator(x[:, None])


# --- duplicates and degenerate inputs --------------------------------------------------------


def _quietly(estimator, x, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        value = estimator(x, **kwargs)
    assert isinstance(value, float)
    assert math.isfinite(value)
    return value


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_standing_still_is_dimension_zero(estimator):
    assert _quietly(estimator, np.ones((100, 3))) == 0.0
    assert _quietly(estimator, [[2.0, 1.0], [2.0, 1.0]]) == 0.0


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_degenerate_inputs_give_finite_values_without_warnings(estimator):
    rng = np.random.default_rng(0)
    square = rng.uniform(size=(400, 2))
    cases = [
        [[0.0], [1.0]],  # two states
        [[0.0], [1.0], [3.0]],
        np.tile([[0.0, 0.0], [1.0, 1.0]], (50, 1)),  # two states, alternating
        np.repeat(square, 3, axis=0),  # every state three times
        np.r_[square, np.zeros((300, 2))],  # a long stop
        np.eye(6),  # every neighbour at the same distance
        np.r_[square, square[:1] * (1 + 2**-52)],  # a state and a copy one unit apart
        np.r_[square, [[0.0, 0.5], [1e-300, 0.5]]],  # so close the square of it underflows
        square * 1e-300,
        square * 1e300,
    ]
    for x in cases:
        assert 0.0 <= _quietly(estimator, x) <= as_trajectory(x).shape[1]


def test_mesh_contract_inputs_are_accepted():
    x = [[0, 1], [2, 3], [4, 7], [1, 1]]  # integers, a list of lists
    for estimator in ESTIMATORS:
        assert math.isfinite(estimator(x))
        assert estimator(x) == estimator(np.asarray(x, dtype=np.float64))


def test_a_trajectory_that_never_comes_back_is_measured_above_the_window():
    """On a path that does not recur, the close pairs are mostly near in time; the radius grid
    must be placed by the pairs the fit counts (outside the window), or the fit lands on a few
    radii with almost no pairs (a straight segment read 0.0, the best score as a post)."""
    segment = np.linspace(0.0, 1.0, 500)[:, None]
    assert theiler_window(segment) == 50
    assert 0.9 < correlation_dimension(segment) < 1.1
    assert 0.75 < mle_dimension(segment) < 1.1  # 0.81: an even lattice, 50 steps left out
    walk = np.cumsum(np.random.default_rng(1).normal(size=(2000, 11)), axis=0)
    assert correlation_dimension(walk) > 1.5  # a drifting walk is never a low-dimensional orbit


# --- gaits: a closed curve visited many times (issue: estimators that read a gait) -----------


def closed_curve(period, turns, *, drift=0.0):
    """An ellipse-like closed curve (a circle with a small second harmonic) sampled
    ``period`` times a turn for ``turns`` turns, mapped linearly into 17-D and z-scored.
    With ``drift == 0`` every turn repeats the first bit for bit; otherwise the period is
    ``period + drift`` samples, so each turn is shifted a little along the curve."""
    steps = np.arange(period * turns)
    if drift:
        cycles = np.mod(steps / (period + drift), 1.0)
    else:
        cycles = (steps % period) / period  # exact: x[t] == x[t + period]
    theta = 2 * np.pi * cycles
    features = np.c_[np.cos(theta), np.sin(theta), 0.2 * np.cos(2 * theta)]
    return _embed(features, seed=31)


# Measured (correlation / MLE): 1.05-1.10 / 1.04-1.16 at 100-200 samples a turn; at 50 and 20
# samples a turn the bias is larger (1.07-1.35 / 1.16-1.7: a lattice of few points, listed in
# docs/estimators.md, not yet within 0.15). The estimators before read 0.000 on all of them.
@pytest.mark.parametrize(("period", "turns"), [(100, 8), (150, 8), (200, 4), (200, 10)])
@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_an_exactly_periodic_closed_curve_reads_one(estimator, period, turns):
    x = closed_curve(period, turns)
    assert np.array_equal(x[:period], x[period : 2 * period])  # repeats bit for bit
    assert abs(estimator(x) - 1.0) < 0.15


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_a_drifting_closed_curve_reads_one(estimator):
    x = closed_curve(99, 8, drift=0.01)  # a period of 99.01 steps: no state repeats
    assert not np.array_equal(x[:99], x[99:198])
    assert abs(estimator(x) - 1.0) < 0.25


def test_a_gait_is_reported_as_revisiting_itself_with_its_period():
    found = set_dimensions(closed_curve(100, 8))
    assert found.revisits and found.revisit_lag == 100
    drifting = set_dimensions(closed_curve(99, 8, drift=0.01))
    assert drifting.revisits and drifting.revisit_lag == 99
    assert drifting.revisit_scale > 1e-6  # copies a little apart, not to the last digit
    noisy = torus(2000, np.random.default_rng(0), dims=2)  # a torus: passes never coincide
    assert not set_dimensions(noisy).revisits


def test_a_limit_cycle_with_noise_reads_one_at_ten_thousand_states():
    rng = np.random.default_rng(3)
    x = torus(10_000, rng, dims=1) + 0.01 * rng.standard_normal((10_000, 17))
    found = set_dimensions(x)
    assert 0.85 < found.correlation < 1.2
    assert 0.85 < found.mle < 1.35
    assert found.pool == 10_000 and found.references == 500  # bounded work


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_motion_below_the_resolution_is_no_motion(estimator):
    rng = np.random.default_rng(0)
    point = rng.uniform(-1, 1, size=17)
    assert _quietly(estimator, point + 1e-11 * rng.standard_normal((1000, 17))) == 0.0
    # one state within 1e-10 of a point: the estimators before read 10.7 and 12.2
    assert _quietly(estimator, point + 2e-11 * rng.uniform(-1, 1, (1000, 17))) == 0.0


@pytest.mark.parametrize("estimator", ESTIMATORS)
def test_estimates_never_exceed_the_number_of_coordinates(estimator):
    rng = np.random.default_rng(0)
    for x in (np.eye(6), rng.standard_normal((300, 2)), [[0, 0], [1, 0], [0, 1]]):
        assert estimator(x) <= as_trajectory(x).shape[1]
    capped = set_dimensions(np.eye(6))
    assert capped.capped or max(capped.correlation, capped.mle) < 6


def test_the_mesh_dimension_is_held_at_the_number_of_coordinates():
    mesh = mesh_dimension([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])  # read 2.7 before
    assert mesh.lower <= 2.0 and mesh.upper <= 2.0 and mesh.capped


_MEMORY_SCRIPT = """
import resource, sys
import numpy as np
limit = {limit} * 2**20
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from lowdim.dims import set_dimensions
rng = np.random.default_rng(0)
t = np.arange({n})
theta = 2 * np.pi * t / (7 + 10 ** 0.5)
x = np.c_[np.cos(theta), np.sin(theta), np.cos(2 * theta)] @ rng.standard_normal((3, 17))
found = set_dimensions(x + 0.01 * rng.standard_normal(x.shape))
print(found.correlation, found.mle)
"""


def test_a_long_trajectory_runs_in_bounded_memory():
    """10^5 states in 17 coordinates (13.6 MB) under an address-space limit that an n x n
    matrix (80 GB) or the old k = n / 40 neighbours (about 1.6 GB) would break."""
    import subprocess
    import sys

    script = _MEMORY_SCRIPT.format(limit=1200, n=100_000)
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    correlation, mle = map(float, done.stdout.split())
    assert 0.8 < correlation < 1.3 and 0.8 < mle < 1.4


_WIDE_SCRIPT = """
import resource
import numpy as np
limit = 1200 * 2**20
resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
from lowdim.dims import set_dimensions
x = np.random.default_rng(0).standard_normal((5, 200_000))
found = set_dimensions(x)
print(found.correlation, found.mle)
"""


def test_more_coordinates_than_states_allocates_no_square_of_the_coordinates():
    """5 states in 200,000 coordinates (8 MB): the principal-axes rotation of d > n states goes
    through the states' span (an SVD of 5 x 200,000), not a d x d matrix (298 GiB)."""
    import subprocess
    import sys

    done = subprocess.run(
        [sys.executable, "-c", _WIDE_SCRIPT], capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-2000:]
    correlation, mle = map(float, done.stdout.split())
    assert 0.0 <= correlation <= 5 and 0.0 <= mle <= 5  # at most the states' span


def test_the_span_rotation_keeps_the_estimates_of_the_coordinates_it_drops():
    """A wide set and the same set with its coordinates rotated read the same (distances kept
    by both the eigen- and the SVD path; rounding aside)."""
    rng = np.random.default_rng(4)
    t = np.arange(60) * 2 * np.pi / 9.7
    narrow = np.c_[np.cos(t), np.sin(t)] @ rng.standard_normal((2, 80))  # 60 states, 80 coords
    rotation = np.linalg.qr(rng.standard_normal((80, 80)))[0]
    a, b = set_dimensions(narrow), set_dimensions(narrow @ rotation)
    assert a.correlation == pytest.approx(b.correlation, abs=1e-6)
    assert a.mle == pytest.approx(b.mle, abs=1e-6)


def test_a_set_a_few_resolutions_wide_does_not_crash():
    """A policy that all but stands still (steps of 1e-10, the whole set 1.5e-9 wide, just
    above the resolution): every neighbour a reference asks for is a copy, which left the top
    radius no distance to read (an IndexError in the study's evaluation of a HalfCheetah MLE
    policy). Both estimates stay in [0, n_dims]."""
    rng = np.random.default_rng(7)
    x = 1.0 + np.cumsum(rng.uniform(-1e-10, 1e-10, (9800, 17)), axis=0) * 0.05
    x[:, 0] += np.linspace(0.0, 1.5e-9, 9800)
    found = set_dimensions(x)
    assert 0.0 <= found.correlation <= 17 and 0.0 <= found.mle <= 17
    assert found.revisits

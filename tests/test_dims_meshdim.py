"""Algorithm 2: lower and upper mesh dimensions on sets of known dimension."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from lowdim.dims import mesh_dimension, mesh_sizes

TOL = 0.02  # the bracket may miss the true value by this much


def segment(rng, n):
    return rng.uniform(size=n)[:, None] * np.array([0.6, 0.8, 0.0])


def circle(rng, n):
    angle = rng.uniform(0, 2 * np.pi, n)
    return np.c_[np.cos(angle), np.sin(angle)]


def square(rng, n):
    return rng.uniform(size=(n, 2))


def sierpinski(rng, n):
    """The chaos game: jump halfway to a random corner of a triangle, again and again."""
    corners = [(0.0, 0.0), (1.0, 0.0), (0.5, math.sqrt(3) / 2)]
    px = py = 0.0
    points = []
    for corner in rng.integers(0, 3, n + 50).tolist():
        cx, cy = corners[corner]
        px, py = (px + cx) / 2, (py + cy) / 2
        points.append((px, py))
    return np.array(points[50:])  # after 50 jumps the point is on the attractor to 1e-15


def lorenz(n, h=0.005, every=4, transient=500):
    """The Lorenz system (10, 28, 8/3) by classic RK4, one state every ``every`` steps."""

    def f(x, y, z):
        return 10.0 * (y - x), x * (28.0 - z) - y, x * y - 8.0 / 3.0 * z

    x, y, z = 1.0, 1.0, 1.0
    states = []
    for step in range((n + transient) * every):
        a = f(x, y, z)
        b = f(x + h / 2 * a[0], y + h / 2 * a[1], z + h / 2 * a[2])
        c = f(x + h / 2 * b[0], y + h / 2 * b[1], z + h / 2 * b[2])
        e = f(x + h * c[0], y + h * c[1], z + h * c[2])
        x += h / 6 * (a[0] + 2 * b[0] + 2 * c[0] + e[0])
        y += h / 6 * (a[1] + 2 * b[1] + 2 * c[1] + e[1])
        z += h / 6 * (a[2] + 2 * b[2] + 2 * c[2] + e[2])
        if step % every == 0:
            states.append((x, y, z))
    return np.array(states[transient:])


KNOWN = [
    ("segment", segment, 1.0),
    ("circle", circle, 1.0),
    ("square", square, 2.0),
    ("sierpinski", sierpinski, math.log(3) / math.log(2)),
]


@pytest.mark.parametrize(("name", "make", "true_dim"), KNOWN, ids=[k[0] for k in KNOWN])
def test_lower_and_upper_bracket_the_true_dimension(name, make, true_dim):
    result = mesh_dimension(make(np.random.default_rng(0), 16_000))
    assert result.lower <= true_dim + TOL
    assert result.upper >= true_dim - TOL
    assert result.lower > 0.6 * true_dim  # a bracket, not just any two numbers


@pytest.mark.parametrize(("name", "make", "true_dim"), KNOWN, ids=[k[0] for k in KNOWN])
def test_lower_rises_toward_the_truth_with_more_points(name, make, true_dim):
    lowers = [mesh_dimension(make(np.random.default_rng(1), n)).lower for n in (1000, 16_000)]
    assert lowers[0] + 0.01 < lowers[1] <= true_dim + TOL


def test_lorenz_attractor_is_bracketed_and_lower_rises():
    states = lorenz(20_000)
    true_dim = 2.06
    short, long = mesh_dimension(states[:2500]), mesh_dimension(states)
    assert long.lower <= true_dim + TOL
    assert long.upper >= true_dim - TOL
    assert short.lower + 0.05 < long.lower


def test_standing_still_has_dimension_zero_without_warnings():
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        result = mesh_dimension(np.full((1000, 17), 0.3))
    assert result.lower == 0.0 and result.upper == 0.0
    assert math.copysign(1.0, result.lower) == 1.0  # 0.0, not -0.0
    assert set(result.mesh_sizes.tolist()) == {1}
    assert result.box_sizes[0] <= 1e-9  # shrank all the way to d_min


def test_search_follows_algorithm_2():
    rng = np.random.default_rng(5)
    x = circle(rng, 3000)
    r = mesh_dimension(x)
    n_upper = round(0.8 * len(x))
    ratios = r.box_sizes[1:] / r.box_sizes[:-1]
    np.testing.assert_allclose(ratios, 1.5)
    assert np.isclose(r.box_sizes, 1e-2).any()  # d0 is one of the sizes
    assert r.mesh_sizes[0] >= n_upper and (r.mesh_sizes[1:] < n_upper).any()
    assert r.mesh_sizes[-1] == 1 and r.mesh_sizes[-2] > 1
    assert r.mesh_sizes.tolist() == mesh_sizes(x, r.box_sizes).tolist()
    # Fit region: every point below 4/5 of the data size.
    assert (r.mesh_sizes[r.fit_start :] < n_upper).all()
    assert r.mesh_sizes[r.fit_start - 1] >= n_upper


def test_lower_is_the_least_squares_slope_and_upper_the_steepest_segment():
    r = mesh_dimension(sierpinski(np.random.default_rng(2), 4000))
    log_d = np.log(r.box_sizes[r.fit_start :])
    log_m = np.log(r.mesh_sizes[r.fit_start :])
    slope, intercept = np.polyfit(log_d, log_m, 1)
    assert r.lower == pytest.approx(-slope, rel=1e-12)
    assert r.lower_intercept == pytest.approx(intercept, rel=1e-12)
    segment_slopes = -np.diff(log_m) / np.diff(log_d)
    assert r.upper == pytest.approx(segment_slopes[:-1].max(), rel=1e-12)  # last one left out
    seg = r.upper_segment
    assert r.upper == pytest.approx(
        -(np.log(r.mesh_sizes[seg + 1]) - np.log(r.mesh_sizes[seg]))
        / (np.log(r.box_sizes[seg + 1]) - np.log(r.box_sizes[seg]))
    )
    plain = mesh_dimension(sierpinski(np.random.default_rng(2), 4000), exclude_last_segment=False)
    assert plain.upper == pytest.approx(segment_slopes.max(), rel=1e-12)


def test_last_segment_into_one_box_is_left_out_by_default():
    # Four tight clusters at the corners of a square of side 10: for d in (6.7, 20) the mesh
    # has 4 boxes, and the next size puts all in one, the steepest segment of all.
    rng = np.random.default_rng(4)
    corners = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    x = np.repeat(corners, 250, axis=0) + rng.normal(size=(1000, 2)) * 1e-3
    default = mesh_dimension(x)
    plain = mesh_dimension(x, exclude_last_segment=False)
    log_m = np.log(plain.mesh_sizes[plain.fit_start :])
    log_d = np.log(plain.box_sizes[plain.fit_start :])
    last_slope = -(log_m[-1] - log_m[-2]) / (log_d[-1] - log_d[-2])
    assert last_slope > 2  # steeper than any set in 2 coordinates: held at 2, and said so
    assert plain.upper == 2.0 and plain.capped
    assert default.upper_segment < plain.upper_segment  # the default leaves the last one out
    assert plain.upper_segment == len(plain.mesh_sizes) - 2


def test_parameters_are_used():
    x = circle(np.random.default_rng(6), 2000)
    r = mesh_dimension(x, scale=2.0, d0=0.05, upper_ratio=0.5)
    np.testing.assert_allclose(r.box_sizes[1:] / r.box_sizes[:-1], 2.0)
    assert np.isclose(r.box_sizes, 0.05).any()
    assert r.mesh_sizes[0] >= 1000 and r.mesh_sizes[1] < 1000


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scale": 1.0}, "scale"),
        ({"scale": np.nan}, "scale"),
        ({"d0": 0.0}, "box size"),
        ({"d_min": -1.0}, "box size"),
        ({"upper_ratio": 0.0}, "upper_ratio"),
        ({"upper_ratio": 1.5}, "upper_ratio"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        mesh_dimension(np.random.default_rng(0).normal(size=(50, 2)), **kwargs)


def test_two_states_still_give_a_fit():
    r = mesh_dimension(np.array([[0.0, 0.0], [1.0, 1.0]]))
    assert math.isfinite(r.lower) and r.lower >= 0
    assert r.mesh_sizes[-1] == 1

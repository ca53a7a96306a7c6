"""The estimator validation suite: reference sets of known dimension, the suite, its command.

Pure (no simulator); the bounds are generous on purpose: they catch a wrong generator (a wrong
Hurst exponent, a set off its attractor, a broken seed), not a change of the last digit.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from lowdim.dims import reference, suite
from lowdim.dims.reference import (
    SYSTEMS,
    chaos_game,
    fbm,
    fbm_series,
    fixed_point,
    henon_orbit,
    periodic_orbit,
)
from lowdim.dims.suite import PEERS, QUICK, SuiteConfig, check_config, estimators, run_suite
from lowdim.dims.variation import madogram

CHEAP = ("limit-cycle", "henon", "sierpinski", "fbm-0.5")  # no ODE integration
GAITS = tuple(s for s in SYSTEMS if SYSTEMS[s].family == "gait")
MESH_AND_VARIATION = ("lower-mesh", "upper-mesh", "madogram", "variogram")


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


# --- reference sets ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_every_generator_gives_n_finite_zscored_states_of_its_dimension(name):
    system = SYSTEMS[name]
    x = system(60, rng(), noise=0.0)
    width = 1 if system.kind == "process" else reference.EMBED_DIM
    assert x.shape == (60, width) and x.dtype == np.float64
    assert np.isfinite(x).all()
    if system.kind == "point":  # a fixed point is not z-scored: its jitter stays small
        assert np.ptp(x, axis=0).max() < 0.1 and not system.takes_noise
    else:
        np.testing.assert_allclose(x.mean(axis=0), 0.0, atol=1e-9)
        np.testing.assert_allclose(x.std(axis=0), 1.0, atol=1e-9)
    assert set(system.known) <= {"box", "correlation", "graph"} and system.citation
    assert system.family in ("reference", "gait")


@pytest.mark.parametrize("name", CHEAP)
def test_the_same_generator_state_gives_the_same_bits_and_another_seed_another_set(name):
    system = SYSTEMS[name]
    a, b, c = (system(300, rng(seed)) for seed in (7, 7, 8))
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


@pytest.mark.parametrize("name", ["limit-cycle", "fbm-0.3"])
def test_noise_is_added_after_zscoring(name):
    system = SYSTEMS[name]
    clean = system(2000, rng(3), noise=0.0)
    noisy = system(2000, rng(3), noise=0.05)
    # the set is drawn first, the noise last, from the same generator
    assert np.std(noisy - clean) == pytest.approx(0.05, rel=0.1)
    assert abs(float(np.mean(noisy - clean))) < 0.01


def test_the_embedding_map_is_fixed_and_full_rank():
    a, b = reference.embedding_matrix(3), reference.embedding_matrix(3)
    assert a.shape == (3, 17) and np.array_equal(a, b)
    assert np.linalg.matrix_rank(reference.embedding_matrix(18)) == 17


def test_the_quasi_periodic_orbit_never_closes():
    """An irrational step: no two states of a long limit-cycle sample coincide."""
    x = SYSTEMS["limit-cycle"](5000, rng(), noise=0.0)
    rounded = np.unique(np.round(x, 9), axis=0)
    assert len(rounded) == 5000


def test_henon_iterates_follow_the_map_and_stay_in_the_attractors_box():
    xy = henon_orbit(5000, rng(1))
    x, y = xy[:, 0], xy[:, 1]
    np.testing.assert_allclose(x[1:], 1 - 1.4 * x[:-1] ** 2 + y[:-1], atol=1e-12)
    np.testing.assert_allclose(y[1:], 0.3 * x[:-1], atol=1e-15)
    # the attractor lies in x in [-1.285, 1.273], y in [-0.386, 0.382]
    assert x.min() > -1.29 and x.max() < 1.28 and np.abs(y).max() < 0.39
    assert x.max() - x.min() > 2.4  # and fills that box (not stuck on a periodic orbit)


def test_chaos_game_points_lie_in_the_triangle_and_outside_its_holes():
    p = chaos_game(5000, rng(2))
    # barycentric coordinates of (0,0), (1,0), (1/2, sqrt3/2)
    l2 = p[:, 1] / (math.sqrt(3) / 2)
    l1 = p[:, 0] - 0.5 * l2
    l0 = 1 - l1 - l2
    bary = np.c_[l0, l1, l2]
    assert (bary > -1e-12).all()
    # the first and second level holes: some barycentric coordinate is >= 1/2, and within
    # that corner triangle, scaled by 2, the same again
    assert (bary.max(axis=1) >= 0.5 - 1e-12).all()
    corner = bary.argmax(axis=1)
    inner = 2 * bary
    inner[np.arange(len(p)), corner] -= 1  # coordinates in the corner triangle
    assert (inner.max(axis=1) >= 0.5 - 1e-12).all()
    # and the three corners are visited about equally
    assert np.bincount(corner, minlength=3).min() > 1400


@pytest.mark.parametrize("hurst", [0.3, 0.5, 0.7])
def test_fbm_increment_variance_scales_like_lag_to_the_2h(hurst):
    paths = fbm(4096, rng(5), hurst, columns=6)
    lags = np.array([1, 2, 4, 8, 16, 32])
    var = np.array([np.mean((paths[lag:] - paths[:-lag]) ** 2) for lag in lags])
    slope = np.polyfit(np.log(lags), np.log(var), 1)[0]
    assert slope == pytest.approx(2 * hurst, abs=0.08)  # H off by 0.05 would fail
    assert var[0] == pytest.approx(1.0, rel=0.1)  # unit-variance steps


def test_fbm_graph_dimension_is_read_by_the_madogram():
    for hurst in (0.3, 0.7):
        x = fbm_series(4000, rng(6), hurst=hurst, noise=0.0)
        assert madogram(x) == pytest.approx(2 - hurst, abs=0.1)


# --- gaits (issue 31) -------------------------------------------------------------------------


def test_there_are_seven_gaits_with_their_known_dimensions():
    assert GAITS == (
        "periodic-20",
        "periodic-100",
        "periodic-200",
        "drifting-99.01",
        "van-der-pol",
        "fixed-point-below",
        "fixed-point-above",
    )
    for name in GAITS[:5]:
        assert SYSTEMS[name].known == {"box": 1.0, "correlation": 1.0, "graph": 1.0}
    assert SYSTEMS["fixed-point-below"].known == {"box": 0.0, "correlation": 0.0}
    assert SYSTEMS["fixed-point-above"].known == {"box": 17.0, "correlation": 17.0}


@pytest.mark.parametrize("period", [20, 100, 200])
def test_a_periodic_gait_repeats_its_first_turn_bit_for_bit(period):
    n = 3 * period + 7
    x = SYSTEMS[f"periodic-{period}"](n, rng(4), noise=0.0)
    assert x.shape == (n, reference.EMBED_DIM)
    assert np.array_equal(x[period:], x[:-period])  # x[t] == x[t + P], every bit
    assert len(np.unique(x[:period], axis=0)) == period  # P distinct states per turn
    # the same closed curve as the limit cycle's features: 6 harmonics, rank 6 in 17-D
    assert np.linalg.matrix_rank(x - x.mean(axis=0), tol=1e-8) == 6


def test_the_drifting_gait_never_repeats_but_each_turn_lies_close_to_the_last():
    x = SYSTEMS["drifting-99.01"](1000, rng(4), noise=0.0)
    assert len(np.unique(x, axis=0)) == 1000  # no state repeats (before 9901 samples)
    step = np.linalg.norm(np.diff(x, axis=0), axis=1)
    turn = np.linalg.norm(x[99:] - x[:-99], axis=1)  # 99 samples: 0.01 step short of a turn
    assert np.median(turn / step[: len(turn)]) < 0.03
    assert (turn > 0).all()


def test_the_van_der_pol_gait_turns_in_the_intended_number_of_samples():
    xy = SYSTEMS["van-der-pol"].generator(2000, rng(2), noise=0.0, embed_dim=None)
    assert xy.shape == (2000, 2)
    u = xy[:, 0]
    up = np.nonzero((u[:-1] < 0) & (u[1:] >= 0))[0]
    crossings = up + u[up] / (u[up] - u[up + 1])  # linear interpolation of upward crossings
    turns = np.diff(crossings)
    assert len(turns) >= 30
    samples = reference.VAN_DER_POL_SAMPLES_PER_TURN
    assert np.mean(turns) == pytest.approx(samples, rel=1e-3)
    assert np.ptp(turns) < 0.1  # on the limit cycle after the transient: every turn alike
    x = SYSTEMS["van-der-pol"](500, rng(2), noise=0.0)
    assert x.shape == (500, 17) and np.linalg.matrix_rank(x, tol=1e-8) == 2


def test_the_still_fixed_point_spreads_below_the_mesh_resolution_and_is_not_zscored():
    x = SYSTEMS["fixed-point-below"](2000, rng(5))
    point = reference.embedding_matrix(1)[0]
    assert x.shape == (2000, 17)
    assert np.ptp(x, axis=0).max() < 1e-9  # the mesh's smallest box size
    assert np.abs(x - point).max() < 1e-9 and np.abs(point).max() > 0.1
    assert x.std(axis=0).mean() == pytest.approx(reference.JITTER_BELOW, rel=0.1)
    assert len(np.unique(x, axis=0)) == 2000  # jittered, not one repeated state


def test_the_jittered_fixed_point_is_a_gaussian_cloud_in_17_coordinates():
    x = SYSTEMS["fixed-point-above"](2000, rng(5))
    np.testing.assert_allclose(x.std(axis=0), reference.JITTER_ABOVE, rtol=0.1)
    centred = (x - x.mean(axis=0)) / reference.JITTER_ABOVE
    assert np.linalg.matrix_rank(centred, tol=1e-6) == 17
    np.testing.assert_allclose(np.cov(centred.T), np.eye(17), atol=0.12)


@pytest.mark.parametrize("name", ["fixed-point-below", "fixed-point-above"])
def test_the_noise_argument_adds_nothing_to_a_fixed_point(name):
    system = SYSTEMS[name]
    assert np.array_equal(system(100, rng(1), noise=0.0), system(100, rng(1), noise=0.05))
    with pytest.raises(ValueError, match="noise must be"):
        system(10, rng(), noise=-1.0)


@pytest.mark.parametrize("name", GAITS)
def test_a_gait_is_the_same_for_the_same_generator_state_and_another_for_another(name):
    system = SYSTEMS[name]
    a, b, c = (system(300, rng(seed), noise=0.0) for seed in (7, 7, 8))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.array_equal(system(300, rng(7)), system(300, rng(7)))  # with the noise too


def test_bad_gait_arguments_are_refused():
    with pytest.raises(ValueError, match="period must be"):
        periodic_orbit(10, rng(), period=1)
    with pytest.raises(ValueError, match="period must be"):
        periodic_orbit(10, rng(), period=math.inf)
    with pytest.raises(TypeError, match="period must be a number"):
        periodic_orbit(10, rng(), period="20")
    with pytest.raises(ValueError, match="jitter must be"):
        fixed_point(10, rng(), jitter=-1e-3)


def test_bad_generator_arguments_are_refused():
    with pytest.raises(ValueError, match="n must be an integer"):
        SYSTEMS["henon"](1, rng())
    with pytest.raises(ValueError, match="noise must be"):
        SYSTEMS["henon"](10, rng(), noise=-1.0)
    with pytest.raises(ValueError, match="Hurst"):
        fbm(10, rng(), 1.0)
    with pytest.raises(TypeError, match="Generator"):
        SYSTEMS["henon"](10, 0)


# --- the suite --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def quick_result():
    return run_suite(QUICK)


def test_the_quick_suite_runs_every_system_and_applicable_estimator(quick_result):
    rows = quick_result.rows
    table = estimators()
    assert {r["system"] for r in rows} == set(SYSTEMS)
    for row in rows:
        assert table[row["estimator"]].target in SYSTEMS[row["system"]].known
        assert row["realisations"] == 2 and row["time_ms"] > 0
        if row["system"] in GAITS and row["estimator"] not in MESH_AND_VARIATION:
            continue  # correlation and MLE on repeating samples: issue 31, not pinned here
        assert row["failed"] == 0 and math.isfinite(row["mean"])
        assert row["bias"] == pytest.approx(row["mean"] - row["known"])
    still = {r["noise"] for r in rows if r["system"].startswith("fixed-point")}
    assert still == {0.0}  # their jitter is their noise
    fbm_estimators = {r["estimator"] for r in rows if r["system"].startswith("fbm")}
    assert fbm_estimators == {"madogram", "variogram"}
    henon_estimators = {r["estimator"] for r in rows if r["system"] == "henon"}
    assert "madogram" not in henon_estimators and "lower-mesh" in henon_estimators


def test_the_lower_mesh_dimension_of_the_limit_cycle_is_near_one(quick_result):
    (row,) = [
        r
        for r in quick_result.rows
        if (r["system"], r["estimator"], r["noise"]) == ("limit-cycle", "lower-mesh", 0.0)
    ]
    assert 0.8 < row["mean"] < 1.5


def test_the_suite_is_deterministic_whatever_else_is_run_and_in_processes(quick_result):
    subset = dataclasses.replace(
        QUICK,
        systems=("henon", "limit-cycle"),
        noises=(0.01,),
        estimator_names=("lower-mesh", "madogram"),
    )
    alone = run_suite(subset, jobs=2)
    together = {r[:5]: r[5] for r in quick_result.records}
    assert alone.records and all(together[r[:5]] == r[5] for r in alone.records)
    other = run_suite(dataclasses.replace(subset, seed=1))
    assert [r[5] for r in other.records] != [r[5] for r in alone.records]


def test_the_quick_suite_runs_the_gaits_with_the_mesh_and_variation_estimators():
    config = dataclasses.replace(QUICK, systems=GAITS, estimator_names=MESH_AND_VARIATION)
    result = run_suite(config)
    cells = {(r["system"], r["noise"], r["estimator"]) for r in result.rows}
    for name in GAITS:
        noises = (0.0,) if name.startswith("fixed-point") else (0.0, 0.01)
        names = MESH_AND_VARIATION[:2] if name.startswith("fixed-point") else MESH_AND_VARIATION
        assert {(s, v, e) for s, v, e in cells if s == name} == {
            (name, v, e) for v in noises for e in names
        }
    for row in result.rows:
        assert row["realisations"] == 2 and row["failed"] == 0
        assert math.isfinite(row["mean"]) and math.isfinite(row["std"])
    text = suite.markdown_tables(result)
    assert "| periodic-20 | 1/1/1 |" in text and "| fixed-point-above | 17/17/- |" in text
    assert result.to_dict()["systems"]["van-der-pol"]["family"] == "gait"


def test_bad_configs_are_refused_with_a_reason():
    for config, message in [
        (SuiteConfig(systems=("nope",)), "unknown system 'nope'"),
        (SuiteConfig(estimator_names=("nope",)), "unknown estimator 'nope'"),
        (SuiteConfig(sizes=(5,)), "integer from 10 to 1,000,000"),
        (SuiteConfig(noises=(math.nan,)), "noise level"),
        (SuiteConfig(realisations=0), "realisations"),
        (SuiteConfig(sizes=(800,), realisations_at=((2000, 3),)), "not one of the sizes"),
        (SuiteConfig(systems=("henon",), estimator_names=("madogram",)), "applies"),
        (SuiteConfig(systems=("fixed-point-below",), noises=(0.01,)), "noise 0 only"),
        (SuiteConfig(estimator_names=("skdim-mle",)), "peer estimator"),
    ]:
        with pytest.raises(ValueError, match=message):
            check_config(config)


# --- lowdim bench estimators ------------------------------------------------------------------


def test_cli_quick_json_has_the_rows_and_matches_the_library(cli, quick_result):
    result = cli("bench", "estimators", "--quick", "--json", "--systems", ",".join(CHEAP))
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert {"rows", "systems", "estimators", "config", "wall_s", "failed_estimates"} <= set(out)
    assert out["config"]["realisations"] == 2 and out["config"]["sizes"] == [800]
    row = out["rows"][0]
    keys = {"system", "n", "noise", "estimator", "target", "known", "mean", "bias", "std"}
    assert keys | {"rmse", "time_ms", "realisations", "failed"} <= set(row)
    # the same numbers as those systems' rows of the whole quick suite
    library = [r["mean"] for r in quick_result.rows if r["system"] in CHEAP]
    assert [r["mean"] for r in out["rows"]] == library


def test_cli_human_tables_markdown_and_plot(cli, tmp_path):
    plot = tmp_path / "suite.png"
    args = ("bench", "estimators", "--quick", "--systems", "limit-cycle,fbm-0.7")
    args += ("--estimators", "lower-mesh,madogram")
    result = cli(*args, "--realisations", 1, "--plot", plot, "--no-progress")
    assert result.exit_code == 0, result.output
    assert "limit-cycle" in result.stdout and "mean time per call" in result.stdout
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    result = cli(*args, "--markdown", "--sizes", "100,200", "--noise", "0")
    assert result.exit_code == 0, result.output
    assert "| fbm-0.7 |" in result.stdout and "| n = 200 |" in result.stdout


@pytest.mark.parametrize(
    "args",
    [
        ("--sizes", "800,abc"),
        ("--sizes", "5"),
        ("--systems", "lorenz,nope"),
        ("--estimators", "nope"),
        ("--realisations", "0"),
        ("--noise", "-1"),
        ("--realisations-at", "10000"),
        ("--plot", "out.txt"),
        ("--json", "--markdown"),
    ],
)
def test_cli_bad_option_exits_2_with_one_line(cli, args):
    result = cli("bench", "estimators", "--quick", *args)
    assert result.exit_code == 2, (args, result.output)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lowdim: error:"), lines


def test_cli_gaits_selects_the_gait_family(cli):
    args = ("bench", "estimators", "--quick", "--json", "--systems", "gaits", "--sizes", "200")
    result = cli(*args, "--estimators", "lower-mesh", "--realisations", 1, "--no-progress")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert tuple(out["systems"]) == GAITS and out["failed_estimates"] == 0


# --- peer estimators (scikit-dimension, nolds: optional) -----------------------------------------


def test_lowdim_dims_imports_without_the_peers():
    code = (
        "import sys, lowdim.dims, lowdim.dims.suite as s; s.estimators(); "
        "assert not {'skdim', 'nolds', 'sklearn'} & set(sys.modules), sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_asking_for_missing_peers_says_how_to_install_them(monkeypatch, cli):
    monkeypatch.setattr(suite, "_import_problem", lambda module: f"{module}: missing")
    with pytest.raises(ImportError, match=r"pip install 'lowdim\[peers\]'"):
        estimators(peers=True)
    assert "lower-mesh" in estimators()  # the default table does not ask
    result = cli("bench", "estimators", "--quick", "--peers")
    assert result.exit_code == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "lowdim[peers]" in lines[0], lines
    result = cli("bench", "estimators", "--quick", "--estimators", "nolds-corr-dim")
    assert result.exit_code == 2 and "--peers" in result.stderr


def test_a_failing_peer_call_is_a_value_error():
    def broken(x):
        raise RuntimeError("boom")

    with pytest.raises(ValueError, match="RuntimeError: boom"):
        suite._peer_call(broken, np.zeros((3, 2)))


def _peers_or_skip():
    """skdim and nolds, or skip (nolds 0.6.3 raises a TypeError on import on Python 3.11)."""
    for module in ("skdim", "nolds"):
        problem = suite._import_problem(module)
        if problem:
            pytest.skip(f"peer package not importable: {problem}")
    pytest.importorskip("skdim")
    return pytest.importorskip("nolds")


def test_the_peer_estimators_give_finite_values_on_a_closed_curve():
    _peers_or_skip()
    table = estimators(peers=True)
    assert tuple(table)[-len(PEERS) :] == PEERS
    x = SYSTEMS["limit-cycle"](400, rng(1), noise=0.0)
    for name in PEERS:
        assert table[name].target == "correlation"
        value = table[name].fn(x)
        assert math.isfinite(value) and 0 < value < 17, name
        assert table[name].fn(x) == value  # deterministic


def test_nolds_is_given_the_states_whole_and_leaves_the_global_random_state_alone():
    nolds = _peers_or_skip()
    x = SYSTEMS["henon"](300, rng(2), noise=0.0)
    np.random.seed(0)  # noqa: NPY002 (nolds' RANSAC draws from the legacy global state)
    expected = nolds.corr_dim(x[:, 0], 1)  # one column: nolds' own scalar path
    np.random.seed(123)  # noqa: NPY002
    before = np.random.get_state()[1].copy()  # noqa: NPY002
    assert suite._nolds_corr_dim(x[:, :1]) == expected
    assert np.array_equal(np.random.get_state()[1], before)  # noqa: NPY002
    # the whole state: distances between 17-D states, not a delay embedding of one column
    d = suite._state_distance(x[1:, None, :], x[0][None, :])
    np.testing.assert_allclose(d, np.linalg.norm(x[1:] - x[0], axis=1))
    assert suite._state_distance(np.zeros((0, 1, 17)), x[0][None, :]).shape == (0,)


def test_a_peer_that_fails_on_a_set_gives_nan_in_the_table_not_a_crash(monkeypatch):
    def raises(x):
        raise RuntimeError("the peer broke")

    def wrapped(fn):
        return lambda x: suite._peer_call(fn, x)

    fakes = {
        "skdim-mle": suite.Estimator("skdim-mle", wrapped(raises), "correlation", "raises"),
        "nolds-corr-dim": suite.Estimator(
            "nolds-corr-dim", wrapped(lambda x: math.nan), "correlation", "NaN"
        ),
    }
    monkeypatch.setattr(suite, "peer_estimators", lambda: fakes)
    config = SuiteConfig(
        systems=("periodic-20",),
        sizes=(100,),
        noises=(0.0,),
        realisations=2,
        estimator_names=("skdim-mle", "nolds-corr-dim", "lower-mesh"),
        peers=True,
    )
    result = run_suite(config)
    rows = {r["estimator"]: r for r in result.rows}
    assert rows["skdim-mle"]["first_error"] == "ValueError: RuntimeError: the peer broke"
    assert rows["nolds-corr-dim"]["first_error"] == "non-finite estimate nan"
    for name in ("skdim-mle", "nolds-corr-dim"):
        assert rows[name]["failed"] == 2 and math.isnan(rows[name]["mean"])
    assert rows["lower-mesh"]["failed"] == 0
    (line,) = suite.bias_table(result)[1]
    assert line[4:6] == ["failed", "failed"] and line[6] != "failed"


def test_cli_peers_runs_the_peer_estimators(cli):
    _peers_or_skip()
    args = ("bench", "estimators", "--quick", "--json", "--peers", "--systems", "limit-cycle")
    result = cli(*args, "--sizes", "200", "--realisations", 1, "--no-progress")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert set(PEERS) <= set(out["estimators"]) and out["config"]["peers"] is True
    assert {r["estimator"] for r in out["rows"]} >= set(PEERS)

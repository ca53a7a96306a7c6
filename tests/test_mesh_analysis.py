"""The reachable mesh against Monte Carlo on a known system, and ``lowdim mesh-analysis``.

The 1-D noisy linear map ``x' = a x + w`` with failure ``|x'| > c`` is meshed by the very code
that meshes a policy (lowdim.analysis.mesh.grow_mesh); its mesh MFPT must agree with Monte
Carlo of the map itself within the interval. The command is checked for its refusals (before
any simulation) and on one short real run of the shipped HalfCheetah policy.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.stats import norm
from typer.testing import CliRunner

import lowdim.analysis as analysis
from lowdim.analysis import StepOutcome, grow_mesh, monte_carlo
from lowdim.analysis.mesh import OUTSIDE
from lowdim.cli import app
from lowdim.commands.demo import embedded_policy_path
from lowdim.dims import BoxMesh
from lowdim.experiment.stages import shipped_policy
from lowdim.policy import LinearPolicy, load_policy

CHEETAH = embedded_policy_path()
WALKER = shipped_policy("Walker2d", 0)


class NoisyLinearMap:
    """``x' = a x + w_k`` (``w_k``: K quantiles of N(0, sigma)); fails at ``|x'| > c``."""

    def __init__(self, a: float = 0.8, sigma: float = 0.3, c: float = 1.0, k: int = 16) -> None:
        self.a, self.c, self.n_disturbances = a, c, k
        self.w = sigma * norm.ppf((np.arange(k) + 0.5) / k)
        self.calls = 0

    def __call__(self, states: np.ndarray, disturbance: np.ndarray) -> StepOutcome:
        self.calls += 1
        x = self.a * states + self.w[disturbance][:, None]
        return StepOutcome(x, x, np.abs(x[:, 0]) > self.c)


@pytest.fixture(scope="module")
def linear_mc():
    return monte_carlo(
        NoisyLinearMap(), np.zeros((1, 1)), episodes=4000, max_steps=5000,
        rng=np.random.default_rng(0),
    )  # fmt: skip


def test_mesh_mfpt_of_a_noisy_linear_map_agrees_with_monte_carlo(linear_mc):
    step = NoisyLinearMap()
    mesh = grow_mesh(step, np.zeros((1, 1)), np.zeros((1, 1)), 0.01)
    assert mesh.complete and mesh.cells == pytest.approx(2 * 1.0 / 0.01, abs=3)
    low, high = linear_mc.interval
    assert linear_mc.censored == 0 and 40 < linear_mc.mean < 80  # measurable: tens of steps
    # from x = 0, as Monte Carlo starts: the linear-system form is the same quantity
    assert low < mesh.summary.mfpt_linear < high
    # one sweep per step of the map: all cells x K outcomes of a sweep are one call
    assert step.calls == mesh.sweeps and mesh.transitions == mesh.cells * step.n_disturbances
    # the quasi-stationary forms: 1/(1-lambda2) and -1/log(lambda2) about 1/2 step apart
    s = mesh.summary
    assert s.mfpt_quasi_stationary - s.mfpt_eigen == pytest.approx(0.5, abs=0.02)
    assert s.mfpt_eigen < s.mfpt_linear  # x = 0 is the safest start


def test_quasi_stationary_mfpt_agrees_with_monte_carlo_from_the_quasi_stationary_states():
    # start Monte Carlo from the cells' representatives drawn by the quasi-stationary q
    from lowdim.analysis.markov import quasi_stationary

    step = NoisyLinearMap()
    mesh = grow_mesh(step, np.zeros((1, 1)), np.zeros((1, 1)), 0.01)
    q = quasi_stationary(mesh.transition_block())
    rng = np.random.default_rng(5)
    starts = mesh.rep_states[rng.choice(mesh.cells, size=4000, p=q)]
    mc = monte_carlo(step, starts, episodes=4000, max_steps=5000, rng=rng)
    low, high = mc.interval
    assert low < mesh.summary.mfpt_quasi_stationary < high


def test_coarse_meshes_are_worse_and_keys_are_the_box_mesh_keys(linear_mc):
    errors = []
    for d in (0.2, 0.05, 0.01):
        mesh = grow_mesh(NoisyLinearMap(), np.zeros((1, 1)), np.zeros((1, 1)), d)
        errors.append(abs(mesh.summary.mfpt_linear - linear_mc.mean))
        # one representative per box: lowdim.dims' box mesh of them has exactly the cells
        assert len(BoxMesh(mesh.rep_features, d)) == mesh.cells
        np.testing.assert_array_equal(BoxMesh(mesh.rep_features, d).box_keys, np.sort(mesh.keys, 0))
    assert errors[2] < errors[0]


def test_the_cap_makes_a_lower_bound():
    full = grow_mesh(NoisyLinearMap(), np.zeros((1, 1)), np.zeros((1, 1)), 0.02)
    capped = grow_mesh(NoisyLinearMap(), np.zeros((1, 1)), np.zeros((1, 1)), 0.02, max_cells=30)
    assert full.complete and not capped.complete and capped.cells == 30
    assert capped.outside == int((capped.dst == OUTSIDE).sum()) > 0
    assert capped.summary.mfpt_linear < full.summary.mfpt_linear


def test_several_samples_per_cell_average_their_outcomes():
    # each row of Q is the mean over the cell's samples of where the K disturbances took them
    d, m = 0.1, 3
    step = NoisyLinearMap(k=8)
    mesh = grow_mesh(step, np.zeros((1, 1)), np.zeros((1, 1)), d, samples_per_cell=m)
    assert mesh.complete and mesh.samples_per_cell == m
    held = mesh.n_samples
    assert held.min() >= 1 and held.max() == m and mesh.samples == held.sum() > mesh.cells
    assert mesh.transitions == mesh.samples * step.n_disturbances
    # every sample lies in its own cell; the first sample is the representative
    np.testing.assert_array_equal(
        np.rint(mesh.sample_features / d).astype(np.int64), mesh.keys[mesh.sample_cell]
    )
    np.testing.assert_array_equal(
        mesh.rep_states, mesh.sample_states[np.unique(mesh.sample_cell, return_index=True)[1]]
    )
    # recount Q from the map itself
    cell_of = {tuple(key): c for c, key in enumerate(mesh.keys)}
    expected = np.zeros((mesh.cells, mesh.cells))
    for state, cell in zip(mesh.sample_states, mesh.sample_cell, strict=True):
        out = step(np.repeat(state[None], 8, 0), np.arange(8))
        for j in np.flatnonzero(~out.failed):
            key = tuple(np.rint(out.features[j] / d).astype(np.int64))
            expected[cell, cell_of[key]] += 1.0 / (8 * held[cell])
    np.testing.assert_allclose(mesh.transition_block().toarray(), expected, atol=1e-15)


class TwoStateMap:
    """States 0.0 and 0.1 share box 0 (d = 1): from 0.0 push 0 stays, push 1 goes to 0.1; from
    0.1 push 0 returns to 0.0, push 1 fails. By hand, ``t = (I - Q)^-1 1`` on the two states is
    ``t(0.0) = 6``, ``t(0.1) = 4``, and the visits before failure from 0.0 are 4 and 2."""

    n_disturbances = 2

    def __call__(self, states: np.ndarray, disturbance: np.ndarray) -> StepOutcome:
        x = states[:, 0]
        at_b = x > 0.05
        nxt = np.where(disturbance == 0, 0.0, 0.1)
        failed = at_b & (disturbance == 1)
        nxt = np.where(at_b & (disturbance == 0), 0.0, nxt)[:, None]
        return StepOutcome(nxt, nxt, failed)


def test_a_cell_merging_a_safe_and_a_failing_state_against_the_chain_solved_by_hand():
    from lowdim.analysis.markov import occupation_measure, summarize_chain

    # the two states as their own chain: MFPT 6 from 0.0, visits 4 and 2
    Q = np.array([[0.5, 0.5], [0.5, 0.0]])
    assert summarize_chain(Q, np.array([1.0, 0.0])).mfpt_linear == pytest.approx(6.0, abs=1e-12)
    np.testing.assert_allclose(occupation_measure(Q, np.array([1.0, 0.0])), [4.0, 2.0])
    seed = np.zeros((1, 1))
    # one sample per cell: the cell is its first state, 0.0, which never fails
    classic = grow_mesh(TwoStateMap(), seed, seed, 1.0)
    assert classic.cells == 1 and classic.summary.mfpt_linear == math.inf
    # the first 2 states to arrive are both 0.0; the first 4 are 0.0, 0.0, 0.1, 0.0: their
    # outcomes averaged fail 1 time in 8, t = 8 (by hand) where the truth is 6
    assert grow_mesh(TwoStateMap(), seed, seed, 1.0, samples_per_cell=2).summary.mfpt_linear == (
        math.inf
    )
    held = grow_mesh(TwoStateMap(), seed, seed, 1.0, samples_per_cell=4)
    np.testing.assert_array_equal(held.sample_states[:, 0], [0.0, 0.0, 0.1, 0.0])
    assert held.summary.mfpt_linear == pytest.approx(8.0, rel=1e-12)
    # weighted by the chain's own visits (4 : 2) the one-cell chain is exact: t = 6, up to the
    # draws' rounding of those weights to samples
    for m in (2, 4, 32):
        refined = grow_mesh(TwoStateMap(), seed, seed, 1.0, samples_per_cell=m, refine_rounds=30)
        assert refined.cells == 1 and refined.refine_rounds == 30
        assert refined.summary.mfpt_linear == pytest.approx(6.0, rel=0.2 if m < 32 else 0.1), m
        x, w = refined.sample_states[:, 0], refined.weights  # 0.0 counts twice as often
        assert w[x < 0.05].sum() / w[x > 0.05].sum() == pytest.approx(2.0, rel=0.3), m


def test_a_coarse_refined_mesh_agrees_with_monte_carlo_within_ten_percent(linear_mc):
    # 5 cells on |x| < 1: the first states to arrive overestimate safety by a lot, the rows
    # weighted by the chain's occupation measure agree with Monte Carlo (4,000 episodes: 1.6%)
    seed = np.zeros((1, 1))
    assert linear_mc.se / linear_mc.mean < 0.02
    classic = grow_mesh(NoisyLinearMap(), seed, seed, 0.5)
    assert abs(classic.summary.mfpt_linear / linear_mc.mean - 1) > 0.2
    refined = grow_mesh(
        NoisyLinearMap(), seed, seed, 0.5, samples_per_cell=64, refine_rounds=10, seed=3
    )
    assert refined.cells <= 6 and refined.complete
    assert refined.summary.mfpt_linear == pytest.approx(linear_mc.mean, rel=0.1)
    again = grow_mesh(
        NoisyLinearMap(), seed, seed, 0.5, samples_per_cell=64, refine_rounds=10, seed=3
    )
    assert again.summary.mfpt_linear == refined.summary.mfpt_linear  # seeded: repeatable


class NoisyRotationMap:
    """A 2-D map: ``x' = 0.9 R(0.6) x + w_k``, ``w_k`` K points of a circle of radius 0.25 (the
    K pushes); fails at ``|x'| > 1``."""

    def __init__(self, k: int = 12) -> None:
        self.n_disturbances = k
        angle = 2 * np.pi * (np.arange(k) + 0.5) / k
        self.w = 0.25 * np.stack([np.cos(angle), np.sin(angle)], 1)
        c, s = np.cos(0.6), np.sin(0.6)
        self.a = 0.9 * np.array([[c, -s], [s, c]])

    def __call__(self, states: np.ndarray, disturbance: np.ndarray) -> StepOutcome:
        x = states @ self.a.T + self.w[disturbance]
        return StepOutcome(x, x, np.hypot(x[:, 0], x[:, 1]) > 1.0)


def test_a_refined_mesh_of_a_noisy_2d_map_agrees_with_monte_carlo_within_ten_percent():
    seed = np.zeros((1, 2))
    mc = monte_carlo(
        NoisyRotationMap(), seed, episodes=4000, max_steps=5000, rng=np.random.default_rng(1)
    )
    assert mc.censored == 0 and 10 < mc.mean < 200 and mc.se / mc.mean < 0.02
    # the first 16 states to arrive in each of the 69 cells: a safe gait's (256 against 75)
    first = grow_mesh(NoisyRotationMap(), seed, seed, 0.25, samples_per_cell=16)
    assert first.summary.mfpt_linear > 2 * mc.mean
    mesh = grow_mesh(NoisyRotationMap(), seed, seed, 0.25, samples_per_cell=32, refine_rounds=10)
    assert mesh.complete and mesh.cells < 100
    assert mesh.summary.mfpt_linear == pytest.approx(mc.mean, rel=0.1)


def test_draws_are_shared_by_visits_times_spread():
    # Neyman's allocation: 16 a cell on average, by visits x spread, never below 16 // 16
    visits, spread = np.array([10.0, 1.0, 1.0, 4.0]), np.array([1.0, 1.0, 0.0, 0.5])
    n = analysis.mesh._draws_per_cell(visits, spread, 16)
    np.testing.assert_array_equal(n, [49, 5, 1, 10])  # 64 x (10, 1, 0, 2) / 13, rounded
    # no spread anywhere (a chain that never fails, say): by visits alone
    np.testing.assert_array_equal(
        analysis.mesh._draws_per_cell(visits, 0 * spread, 4), [10, 1, 1, 4]
    )


@pytest.mark.parametrize("name", ["linear", "rotation"])
def test_refined_rows_are_drawn_where_they_move_the_mfpt(name):
    """The pooled draws per cell follow the cell's visits (G) times the spread of its outcomes'
    steps to failure, recomputed here from the final chain: an equal share per cell, or one by
    visits alone, would not (the linear map's centre is visited most, its edges decide)."""
    from lowdim.analysis.markov import absorption_times, occupation_measure

    step, d = (NoisyLinearMap(), 0.5) if name == "linear" else (NoisyRotationMap(), 0.25)
    seed = np.zeros((1, step.w.shape[1] if step.w.ndim == 2 else 1))
    mesh = grow_mesh(step, seed, seed, d, samples_per_cell=64, refine_rounds=10, seed=0)
    drawn = np.bincount(mesh.sample_cell, weights=mesh.weights, minlength=mesh.cells)
    Q = mesh.transition_block()
    visits = occupation_measure(Q, mesh.start_weights / mesh.start_weights.sum())
    t = absorption_times(Q)
    steps_left = np.where(mesh.dst >= 0, t[np.maximum(mesh.dst, 0)], 0.0).mean(axis=1)
    share = mesh.weights / drawn[mesh.sample_cell]
    mean = np.bincount(mesh.sample_cell, weights=share * steps_left, minlength=mesh.cells)
    spread = np.sqrt(
        np.bincount(mesh.sample_cell, weights=share * steps_left**2, minlength=mesh.cells) - mean**2
    )
    assert np.corrcoef(drawn, visits * spread)[0, 1] > 0.95
    assert np.corrcoef(drawn, visits)[0, 1] < np.corrcoef(drawn, visits * spread)[0, 1]
    assert drawn.max() > 3 * drawn.min()
    pooled_rounds = 10 - 10 // 3
    assert drawn.min() >= pooled_rounds * (64 // 16)


def test_monte_carlo_standard_error():
    from lowdim.analysis.montecarlo import standard_error

    steps, failed = np.array([10, 30, 20, 40]), np.ones(4, dtype=bool)
    assert standard_error(steps, failed) == pytest.approx(25 * math.sqrt((1 - 1 / 25) / 4))
    assert standard_error(steps, np.zeros(4, dtype=bool)) is None  # nothing failed
    assert standard_error(np.ones(3), np.ones(3, dtype=bool)) == 0.0  # fails at once: certain


def test_one_sample_per_cell_is_the_classic_mesh_and_more_still_agree(linear_mc):
    one = grow_mesh(NoisyLinearMap(), np.zeros((1, 1)), np.zeros((1, 1)), 0.01)
    assert one.samples == one.cells and (one.n_samples == 1).all()
    np.testing.assert_array_equal(one.sample_cell, np.arange(one.cells))
    low, high = linear_mc.interval
    for m in (4, 16):
        mesh = grow_mesh(
            NoisyLinearMap(), np.zeros((1, 1)), np.zeros((1, 1)), 0.02, samples_per_cell=m
        )
        assert low < mesh.summary.mfpt_linear < high, m
    with pytest.raises(ValueError, match="samples_per_cell"):
        grow_mesh(NoisyLinearMap(), np.zeros((1, 1)), np.zeros((1, 1)), 0.1, samples_per_cell=0)


# --- the command ---------------------------------------------------------------------------------

runner = CliRunner()


def run(*args: object):
    return runner.invoke(app, ["mesh-analysis", *map(str, args)])


def assert_one_line_error(result, *fragments: str, code: int = 2) -> None:
    assert result.exit_code == code, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.mark.parametrize(
    "args,fragment",
    [
        (["--box-size", "0"], "--box-size"),
        (["--box-size", "-1"], "--box-size"),
        (["--box-size", "nan"], "--box-size"),
        (["--pushes", "0"], "--pushes"),
        (["--magnitude", "-5"], "--magnitude"),
        (["--magnitude", "nan"], "--magnitude"),
        (["--magnitude", "inf"], "--magnitude"),
        (["--push-steps", "0"], "--push-steps"),
        (["--max-cells", "0"], "--max-cells"),
        (["--samples-per-cell", "0"], "--samples-per-cell"),
        (["--samples-per-cell", "1025"], "at most 1024"),
        (["--min-failures", "-1"], "--min-failures"),
        (["--max-transitions", "0"], "--max-transitions"),
        (["--mc-episodes", "-1"], "--mc-episodes"),
        (["--mc-max-steps", "0"], "--mc-max-steps"),
        (["--seed", "-1"], "--seed"),
        (["--threads", "0"], "--threads"),
        (["--env", "Reacher"], "unknown environment"),
        (["--env", "Hopper"], "made for HalfCheetah"),
        (["--section", "apex"], "--section"),
        (["--section", "time", "--section-steps", "0"], "--section-steps"),
        (["--section", "time", "--section-steps", "401"], "at most 400"),
        (["--section", "time", "--section-steps", "5", "--push-steps", "6"], "--push-steps"),
        (["--plot", "figure.txt"], ".png"),
        (["--plot", "/no/such/folder/f.png"], "existing folder"),
        (["--plot", "f.png", "--plot-sizes", "1,x"], "--plot-sizes"),
        (["--plot", "f.png", "--plot-sizes", "1,-2"], "--plot-sizes"),
    ],
)
def test_bad_input_is_one_line_before_any_simulation(no_simulation, args, fragment):
    assert_one_line_error(run(CHEETAH, *args), fragment)


def test_bad_policy_files_are_refused(no_simulation, tmp_path):
    assert_one_line_error(run(tmp_path / "missing.npz", "--env", "Hopper"), "does not exist")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    assert_one_line_error(run(junk, "--env", "Hopper"))
    walker = LinearPolicy.zeros(17, 6, env="Walker2d").save(tmp_path / "walker.npz")
    assert_one_line_error(run(walker, "--env", "Hopper"), "made for Walker2d")


@pytest.mark.jitter
def test_a_policy_that_falls_undisturbed_is_reported(tmp_path):
    hopper = LinearPolicy.zeros(11, 3, env="Hopper").save(tmp_path / "hopper.npz")
    r = run(hopper, "--no-progress", "--mc-episodes", "0")
    assert_one_line_error(r, "without any push", code=1)


@pytest.mark.jitter
@pytest.mark.slow
def test_short_real_run_on_the_shipped_cheetah(tmp_path):
    plot = tmp_path / "mfpt.png"
    r = run(
        CHEETAH, "--box-size", 4, "--magnitude", 300, "--mc-episodes", 24, "--mc-max-steps", 200,
        "--samples-per-cell", 2, "--plot", plot, "--plot-sizes", "1,2", "--threads", 2, "--json",
        "--no-progress",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    for key in ("cells", "mfpt_mesh", "mfpt_monte_carlo", "mfpt_linear", "lambda2", "wall_s",
                "mfpt_monte_carlo_se"):  # fmt: skip
        assert isinstance(out[key], int | float) and math.isfinite(out[key]) and out[key] > 0, key
    low, high = out["mfpt_monte_carlo_ci"]
    assert 0 < low <= out["mfpt_monte_carlo"] <= high < math.inf
    inside = low <= out["mfpt_mesh"] <= high
    assert out["mesh_in_monte_carlo_interval"] is inside
    assert ("is above the Monte Carlo interval" in r.stderr or "is below" in r.stderr) != inside
    assert 0 < out["lambda2"] < 1 and out["mesh_complete"] is True
    assert out["box_size"] == 4.0 and out["magnitude"] == 300.0 and out["pushes"] == 8
    assert out["samples_per_cell"] == 2 and out["cells"] < out["samples"]
    # 300 N fells it in a few steps: the default rounds already hold the failures sought
    assert out["refine_rounds"] == analysis.ENV_DEFAULTS["HalfCheetah"].refine_rounds
    assert out["mesh_resolved"] is True and out["min_failures"] == 50
    assert out["mesh_coverage"] >= 50 and out["mesh_counted_failures"] > 0
    assert 0 < out["mfpt_monte_carlo_se"] < out["mfpt_monte_carlo"]
    assert out["mesh_over_monte_carlo"] == pytest.approx(out["mfpt_mesh"] / out["mfpt_monte_carlo"])
    assert out["mfpt_mesh"] == out["mfpt_linear"] and out["mfpt_eigen"] > 0
    assert [c["box_size"] for c in out["curve"]] == [4.0, 8.0]
    assert out["section_period_steps"] == 5.0  # the shipped gait: one cycle per 5 steps
    assert plot.stat().st_size > 10_000 and plot.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.jitter
@pytest.mark.slow
def test_mesh_mfpt_api_is_repeatable_and_thread_independent():
    policy = load_policy(CHEETAH, env="HalfCheetah")
    one = analysis.mesh_mfpt(policy, "HalfCheetah", 4.0, magnitude=300.0, threads=1)
    two = analysis.mesh_mfpt(policy, "HalfCheetah", 4.0, magnitude=300.0, threads=2)
    assert one == two and isinstance(one[0], int) and math.isfinite(one[1])
    with pytest.raises(ValueError, match=r"^box_size"):  # the API names its arguments
        analysis.mesh_mfpt(policy, "HalfCheetah", 0.0)
    with pytest.raises(ValueError, match=r"^pushes"):
        analysis.mesh_mfpt(policy, "HalfCheetah", 1.0, pushes=0)


@pytest.mark.parametrize(
    "kwargs,fragment",
    [
        ({"box_size": 0.0}, "box_size"),
        ({"max_cells": 0}, "max_cells"),
        ({"samples_per_cell": 0}, "samples_per_cell"),
        ({"samples_per_cell": True}, "samples_per_cell"),
        ({"samples_per_cell": 2.0}, "samples_per_cell"),
        ({"samples_per_cell": 10**9}, "at most 1024"),
    ],
)
def test_mesh_mfpt_refuses_bad_settings_before_simulating(no_simulation, kwargs, fragment):
    policy = load_policy(CHEETAH, env="HalfCheetah")
    with pytest.raises(ValueError, match=fragment):
        analysis.mesh_mfpt(policy, "HalfCheetah", **{"box_size": 2.0, **kwargs})


def test_numpy_integers_are_integers():
    mesh = grow_mesh(
        NoisyLinearMap(), np.zeros((1, 1)), np.zeros((1, 1)), 0.1,
        max_cells=np.int64(100), samples_per_cell=np.int64(2),
    )  # fmt: skip
    assert mesh.samples_per_cell == 2 and type(mesh.samples_per_cell) is int


@pytest.mark.jitter
@pytest.mark.slow
def test_shipped_walker_keeps_its_gait_and_the_defaults_fail_it_in_tens_of_steps():
    # lowdim train --env Walker2d --epochs 100 --seed 0: it walks (apex every ~24 steps) and
    # the default push (700 N) fells it in tens of section steps: Monte Carlo is quick to
    # measure. Rounding moves the numbers (56 [41, 78] on one machine, longest run 182), so
    # the bounds are wide: 2.5x around the interval, the cap over twice the longest run.
    r = run(
        WALKER, "--box-size", 8, "--samples-per-cell", 4, "--refine-rounds", 2,
        "--min-failures", 0, "--mc-episodes", 40, "--mc-max-steps", 400, "--threads", 2,
        "--json", "--no-progress",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["env"] == "Walker2d" and out["magnitude"] == 700.0
    assert out["samples_per_cell"] == 4 and out["refine_rounds"] == 2
    assert 18 <= out["section_period_steps"] <= 30 and out["seed_states"] >= 100
    low, high = out["mfpt_monte_carlo_ci"]
    assert out["mc_censored"] == 0 and 15 < low < out["mfpt_monte_carlo"] < high < 150


@pytest.mark.jitter
@pytest.mark.parametrize(("env", "every"), [("HalfCheetah", 5), ("Walker2d", 24)])
def test_time_section_is_the_closed_loop_sampled_every_k_steps(env, every):
    # the states are the undisturbed run every k control steps after the transient, and the
    # unpushed map takes each to the next (restarted from qpos, qvel: equal up to rounding that
    # k steps amplify, ~1e-10 relative from a 1e-12 start (--fp-jitter); a mesh cell is ~1e-1)
    from lowdim.analysis.section import PushedSectionMap, nominal_run, push_angles, time_section

    policy = load_policy(shipped_policy(env, 0))
    nominal = nominal_run(policy, env, seed=0, rule=time_section(env, every))
    per_episode = (1000 - 200) // every + 1
    # episodes that fall or go over undisturbed are left out (which ones is rounding's call)
    assert nominal.terminated <= 2
    alive = 4 - nominal.terminated
    assert nominal.states.shape == (alive * per_episode, 18) and nominal.period == every
    step = PushedSectionMap(
        policy, env, nominal.rule, push_angles(2, np.random.default_rng(0)), 0.0, period=every
    )
    first = np.arange(per_episode - 1)  # episode 0, each state but its last
    out = step(nominal.states[first], np.zeros(len(first), dtype=np.int64))
    assert not out.failed.any()
    np.testing.assert_allclose(out.states, nominal.states[first + 1], rtol=1e-8, atol=1e-8)
    assert step.env_steps == every * len(first)  # exactly k control steps per section step


@pytest.mark.jitter
@pytest.mark.slow
def test_a_policy_without_a_gait_is_pointed_to_the_time_section(tmp_path):
    # a HalfCheetah policy that holds still never crosses its thigh section
    still = LinearPolicy.zeros(17, 6, env="HalfCheetah").save(tmp_path / "still.npz")
    r = run(still, "--no-progress", "--mc-episodes", "0")
    assert_one_line_error(r, "--section time", code=1)
    r = run(
        still, "--section", "time", "--section-steps", 10, "--box-size", 4,
        "--mc-episodes", 10, "--mc-max-steps", 50, "--json", "--no-progress",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["section"] == "time: every 10 control steps" and out["section_period_steps"] == 10
    assert out["cells"] >= 1 and out["mc_episodes"] == 10


@pytest.mark.jitter
def test_a_cheetah_that_flips_undisturbed_is_refused(tmp_path):
    # HalfCheetah never terminates: a policy that goes over without any push (a random linear
    # policy does, in all 4 episodes) has nothing to mesh, on either section
    policy = LinearPolicy.zeros(17, 6, env="HalfCheetah")
    policy.W[:] = np.random.default_rng(0).normal(0.0, 1.0, policy.W.shape)
    path = policy.save(tmp_path / "flips.npz")
    for extra in ([], ["--section", "time", "--section-steps", 10]):
        r = run(path, "--no-progress", "--mc-episodes", "0", *extra)
        assert_one_line_error(r, "without any push", code=1)


def test_the_default_box_is_halved_until_the_mesh_has_structure(monkeypatch):
    """A one-cell mesh's MFPT is a geometric survival time that agrees with Monte Carlo by
    construction: with the default box size the mesh is grown again at half the size while it
    has fewer than 10 cells (at most 3 times), and every mesh tried is kept as the curve; a box
    size the user gives is kept as given."""
    from types import SimpleNamespace

    import lowdim.analysis.metastability as meta

    grown: list[float] = []

    class CellsGrowAsTheBoxShrinks:
        def __init__(self, policy, options):
            self.options, self.nominal = options, None

        def mesh(self, d, **_):
            grown.append(d)
            return SimpleNamespace(box_size=d, cells=int(12 / d), complete=True, resolved=True)

    monkeypatch.setattr(meta, "PolicyMeshStudy", CellsGrowAsTheBoxShrinks)
    options = meta.MeshOptions(env="HalfCheetah", magnitude=150.0)
    result = meta.analyze(None, options, mc_episodes=0)  # default box 4: 3, 6, then 12 cells
    assert grown == [4.0, 2.0, 1.0] and result.mesh.box_size == 1.0 and result.mesh.cells == 12
    assert [m.box_size for m in result.curve] == [1.0, 2.0, 4.0]
    grown.clear()
    result = meta.analyze(None, options, 4.0, mc_episodes=0)
    assert grown == [4.0] and result.mesh.cells == 3 and result.curve == []
    grown.clear()
    monkeypatch.setattr(meta, "MIN_INFORMATIVE_CELLS", 10_000)  # never reached: 3 halvings
    assert meta.analyze(None, options, mc_episodes=0).mesh.box_size == 0.5
    assert grown == [4.0, 2.0, 1.0, 0.5]

"""A long-lived map's mesh must cover failures: refinement adds rounds until its rows do.

A mesh's MFPT ``T`` is one over the failure probability per step under the occupation measure;
``n`` counted samples under ``K`` disturbances cover about ``n K / T`` failures (the coverage),
and a small mesh of a map that survives ``T`` steps covers a handful (lowdim.analysis.mesh,
"Long-lived policies"). These tests mesh a noisy linear map that survives about 1,300 steps,
with the very code that meshes a policy, and check that ``min_failures`` makes the rows cover
that many failures and brings the MFPT to Monte Carlo's; that a budget stops a map that never
fails and says so; and that a map rich in failures is meshed exactly as without the criterion.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from lowdim.analysis import StepOutcome, grow_mesh, monte_carlo
from lowdim.analysis.mesh import FAIL


class NoisyLinearMap:
    """``x' = a x + w_k`` (``w_k``: K quantiles of N(0, sigma)); fails at ``|x'| > c``."""

    def __init__(self, sigma: float, a: float = 0.8, c: float = 1.0, k: int = 16) -> None:
        self.a, self.c, self.n_disturbances = a, c, k
        self.w = sigma * norm.ppf((np.arange(k) + 0.5) / k)

    def __call__(self, states: np.ndarray, disturbance: np.ndarray) -> StepOutcome:
        x = self.a * states + self.w[disturbance][:, None]
        return StepOutcome(x, x, np.abs(x[:, 0]) > self.c)


SEED = np.zeros((1, 1))
LONG_LIVED = 0.2  # sigma: about 1,300 steps to failure from x = 0


@pytest.fixture(scope="module")
def long_lived_mc():
    mc = monte_carlo(
        NoisyLinearMap(LONG_LIVED), SEED, episodes=4000, max_steps=100_000,
        rng=np.random.default_rng(0),
    )  # fmt: skip
    assert mc.censored == 0 and 500 < mc.mean < 5000 and mc.se / mc.mean < 0.03
    return mc


def mesh(sigma: float = LONG_LIVED, **kwargs):
    settings = {"samples_per_cell": 2, "refine_rounds": 10, **kwargs}
    return grow_mesh(NoisyLinearMap(sigma), SEED, SEED, 0.5, **settings)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_rounds_are_added_until_the_rows_hold_the_failures(long_lived_mc, seed):
    few = mesh(seed=seed)  # 5 cells x 2 samples x 16 pushes: about one failure covered
    assert few.refine_rounds == 10 and few.coverage < 5 and few.counted_failures < 30
    enough = mesh(seed=seed, min_failures=300, max_transitions=1_000_000)
    assert enough.resolved and enough.coverage >= 300
    assert enough.refine_rounds > 10 and enough.transitions > 10 * few.transitions
    # the coverage: the counted samples' outcomes (each sample once) over the mesh MFPT
    counted = enough.weights > 0
    assert enough.counted_transitions == 16 * int(counted.sum())
    assert enough.coverage == pytest.approx(enough.counted_transitions / enough.summary.mfpt_linear)
    assert enough.counted_failures == int((enough.dst[counted] == FAIL).sum())
    # ~1/sqrt(300) = 6% sampling error (and Monte Carlo's 1.6%): within 10% on every seed
    assert enough.summary.mfpt_linear == pytest.approx(long_lived_mc.mean, rel=0.1)


def test_the_spread_over_seeds_shrinks_with_the_failures_seen(long_lived_mc):
    def spread(**kwargs) -> float:
        ratios = [mesh(seed=s, **kwargs).summary.mfpt_linear / long_lived_mc.mean for s in range(4)]
        return max(ratios) - min(ratios)

    assert spread(min_failures=300, max_transitions=1_000_000) < spread()


def test_a_map_that_never_fails_stops_at_the_budget_unresolved():
    safe = mesh(sigma=0.01, min_failures=10, max_transitions=5_000)
    assert not safe.resolved and safe.counted_failures == 0 and safe.coverage == 0
    assert math.isinf(safe.summary.mfpt_linear)
    one_round = 16 * 2 * safe.cells  # every cell's samples under every push, at most
    assert 5_000 <= safe.transitions <= 5_000 + one_round
    assert safe.min_failures == 10 and safe.refine_rounds > 10


def test_a_map_rich_in_failures_is_meshed_as_without_the_criterion():
    # sigma 0.3 fails within ~60 steps: the 10 rounds hold hundreds of failures already
    plain = mesh(sigma=0.3, samples_per_cell=16)
    asked = mesh(sigma=0.3, samples_per_cell=16, min_failures=50)
    assert plain.coverage >= 50 and asked.refine_rounds == plain.refine_rounds == 10
    np.testing.assert_array_equal(asked.dst, plain.dst)
    np.testing.assert_array_equal(asked.weights, plain.weights)
    assert asked.summary.mfpt_linear == plain.summary.mfpt_linear


def test_without_refinement_no_round_is_added():
    classic = mesh(refine_rounds=0, min_failures=1_000)
    assert classic.refine_rounds == 0 and classic.min_failures == 0 and classic.resolved


@pytest.mark.parametrize(
    "kwargs,fragment",
    [
        ({"min_failures": -1}, "min_failures"),
        ({"min_failures": 1.5}, "min_failures"),
        ({"max_transitions": 0}, "max_transitions"),
        ({"max_transitions": 10**12}, "max_transitions"),
    ],
)
def test_bad_settings_are_refused(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        mesh(**kwargs)

"""The MFPT math of lowdim.analysis.markov and the Monte Carlo interval, on hand-solved chains."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from lowdim.analysis import markov
from lowdim.analysis.markov import (
    FAIL,
    absorption_times,
    cells_that_can_fail,
    leading_eigenvalue,
    mfpt_from,
    mfpt_from_eigenvalue,
    quasi_stationary,
    summarize_chain,
    transient_block,
)
from lowdim.analysis.mesh import StepOutcome
from lowdim.analysis.montecarlo import exposure_interval, mean_steps_to_failure, monte_carlo


@pytest.fixture(params=["dense", "sparse"])
def eigen_path(request, monkeypatch):
    """Run a test through the dense eigenvalues and through ARPACK on the shifted matrix."""
    if request.param == "sparse":
        monkeypatch.setattr(markov, "DENSE_EIGEN_MAX", 0)
    return request.param


@pytest.mark.parametrize("p", [0.0, 0.3, 0.9, 0.999])
def test_one_state_chain_with_survival_p(p):
    # stay with probability p, fail with 1 - p: steps to failure are geometric
    s = summarize_chain(sp.csr_matrix([[p]]))
    assert s.lambda2 == pytest.approx(p, abs=1e-15)
    assert s.mfpt_linear == pytest.approx(1 / (1 - p), rel=1e-12)
    assert s.mfpt_quasi_stationary == pytest.approx(1 / (1 - p), rel=1e-12)
    assert s.mfpt_eigen == (0.0 if p == 0 else pytest.approx(-1 / math.log(p), rel=1e-12))


def test_one_state_chain_that_never_fails():
    s = summarize_chain(sp.csr_matrix([[1.0]]))
    assert s.lambda2 == 1.0 and s.mfpt_eigen == math.inf and s.mfpt_linear == math.inf


def test_three_state_cycle_solved_by_hand(eigen_path):
    # 0 -> 1 -> 2 -> 0 (with probability 1/2, else fail): t2 = 1 + t0 / 2, t1 = 1 + t2,
    # t0 = 1 + t1, so t0 = 6, t1 = 5, t2 = 4; lambda**3 = 1/2. The chain is periodic, so its
    # eigenvalues lie on a circle: the case ARPACK needs the shift for.
    src, dst = np.array([0, 1, 2, 2]), np.array([1, 2, 0, FAIL])
    Q = transient_block(3, src, dst, np.array([1.0, 1.0, 0.5, 0.5]))
    np.testing.assert_allclose(absorption_times(Q), [6.0, 5.0, 4.0], rtol=1e-12)
    lam = leading_eigenvalue(Q)
    assert lam == pytest.approx(0.5 ** (1 / 3), rel=1e-9)
    s = summarize_chain(Q, start=np.array([1.0, 0.0, 0.0]))
    assert s.mfpt_linear == pytest.approx(6.0, rel=1e-12)
    assert s.mfpt_eigen == pytest.approx(-1 / math.log(0.5 ** (1 / 3)), rel=1e-9)
    # averaged over the uniform start: (6 + 5 + 4) / 3
    assert summarize_chain(Q).mfpt_linear == pytest.approx(5.0, rel=1e-12)


def test_three_state_chain_with_branching_by_hand():
    # 0: stay 0.5, to 1 0.25, fail 0.25; 1: to 0 0.5, to 2 0.5; 2: fail always (t2 = 1).
    # t1 = 1 + t0/2 + 1/2; t0 = 1 + t0/2 + t1/4 -> t0 = 1 + t0/2 + 3/8 + t0/8 -> t0 = 11/3
    Q = sp.csr_matrix([[0.5, 0.25, 0.0], [0.5, 0.0, 0.5], [0.0, 0.0, 0.0]])
    t = absorption_times(Q)
    np.testing.assert_allclose(t, [11 / 3, 1 + 11 / 6 + 0.5, 1.0], rtol=1e-12)
    # lambda: root of det(Q - x I) = -x (x**2 - x/2 - 1/8) -> x = (1/2 + sqrt(1/4 + 1/2)) / 2
    assert leading_eigenvalue(Q) == pytest.approx((0.5 + math.sqrt(0.75)) / 2, rel=1e-12)


def test_quasi_stationary_average_is_one_over_one_minus_lambda(eigen_path):
    rng = np.random.default_rng(3)
    n = 40
    Q = rng.random((n, n)) * (rng.random((n, n)) < 0.2)
    Q *= (0.97 + 0.03 * rng.random(n))[:, None] / Q.sum(axis=1, keepdims=True).clip(1e-12)
    Q = sp.csr_matrix(Q)
    lam, q, t = leading_eigenvalue(Q), quasi_stationary(Q), absorption_times(Q)
    np.testing.assert_allclose(q @ Q.toarray(), lam * q, atol=1e-12)
    assert mfpt_from(t, q) == pytest.approx(1 / (1 - lam), rel=1e-9)


def test_sparse_eigenvalue_equals_dense_on_a_large_chain(monkeypatch):
    # a birth-death chain on 1500 states, failing off both ends
    n = 1500
    i = np.arange(n)
    src = np.concatenate([i, i, i])
    dst = np.concatenate([np.where(i > 0, i - 1, FAIL), np.where(i < n - 1, i + 1, FAIL), i])
    Q = transient_block(n, src, dst, np.full(3 * n, 1 / 3))
    exact = 1 / 3 + 2 / 3 * math.cos(math.pi / (n + 1))  # tridiagonal Toeplitz spectrum
    assert leading_eigenvalue(Q) == pytest.approx(exact, rel=1e-10)
    # the iterative solve of (I - Q) t = 1 (large chains) equals the LU one
    lu = spla.splu((sp.identity(n, format="csc") - Q).tocsc()).solve(np.ones(n))
    np.testing.assert_allclose(absorption_times(Q), lu, rtol=1e-9)


def test_closed_set_that_never_fails_has_infinite_times():
    # 0 <-> 1 forever; 2 fails half the time and else goes to 0; 3 only fails
    Q = sp.csr_matrix([[0, 1, 0, 0], [1, 0, 0, 0], [0.5, 0, 0, 0], [0, 0, 0, 0.0]])
    t = absorption_times(Q)
    assert np.isinf(t[:3]).all() and t[3] == 1.0  # 2: half its runs never end
    assert leading_eigenvalue(Q) == pytest.approx(1.0)
    assert mfpt_from(t, np.array([0, 0, 0, 1.0])) == 1.0
    assert mfpt_from(t, np.array([1, 0, 0, 1.0])) == math.inf


@pytest.mark.parametrize("seed", range(20))
def test_a_chain_that_never_fails_has_lambda2_exactly_one(seed):
    # 10 cells, 8 equally likely moves each, no failure: a mesh whose pushes never fell it.
    # Dense eigenvalues round lambda2 to 1 - 4e-16 for about a third of such chains, which
    # read as an MFPT of 2e15 steps instead of infinity.
    rng = np.random.default_rng(seed)
    src = np.repeat(np.arange(10), 8)
    dst = rng.integers(0, 10, size=80)
    Q = transient_block(10, src, dst, np.full(80, 1 / 8))
    summary = summarize_chain(Q)
    assert summary.lambda2 == 1.0 and summary.mfpt_eigen == math.inf
    assert summary.mfpt_linear == math.inf == summary.mfpt_quasi_stationary
    assert not cells_that_can_fail(Q).any()
    # the first move of every cell fails: finite again, every cell can fail
    dst[::8] = FAIL
    Q = transient_block(10, src, dst, np.full(80, 1 / 8))
    assert cells_that_can_fail(Q).all()
    fails = summarize_chain(Q)
    assert fails.lambda2 < 1 and math.isfinite(fails.mfpt_eigen)


def test_a_stored_zero_is_no_transition():
    # cell 0 only fails; cell 1 loops on itself and holds a stored zero towards cell 0
    Q = sp.csr_matrix((np.array([0.0, 1.0]), (np.array([1, 1]), np.array([0, 1]))), shape=(2, 2))
    assert Q.nnz == 2
    assert list(cells_that_can_fail(Q)) == [True, False]
    summary = summarize_chain(Q, np.array([1.0, 0.0]))
    assert summary.mfpt_linear == 1.0 and summary.lambda2 == 1.0


def test_transient_block_refuses_bad_transitions():
    with pytest.raises(ValueError, match="sums to"):
        transient_block(1, np.array([0, 0]), np.array([0, 0]), np.array([0.6, 0.6]))
    with pytest.raises(ValueError, match="indices"):
        transient_block(2, np.array([0]), np.array([2]), np.array([1.0]))
    with pytest.raises(ValueError, match=">= 0"):
        transient_block(2, np.array([0]), np.array([1]), np.array([-0.1]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        mfpt_from_eigenvalue(float("nan"))


def test_garwood_interval_textbook_values():
    # 10 failures over 100 steps: rate in [chi2(.025, 20), chi2(.975, 22)] / 200
    low, high = exposure_interval(10, 100.0)
    assert low == pytest.approx(200 / 36.7807, rel=1e-4)
    assert high == pytest.approx(200 / 9.59078, rel=1e-4)
    assert exposure_interval(0, 50.0)[1] == math.inf
    assert mean_steps_to_failure(np.array([3, 5, 10]), np.array([True, True, False])) == 9.0


class _Survive:
    """The 1-state chain as a step map: survive with probability p (disturbance k < p K)."""

    def __init__(self, p: float, k: int = 100) -> None:
        self.n_disturbances, self.cut = k, round(p * k)

    def __call__(self, states: np.ndarray, disturbance: np.ndarray) -> StepOutcome:
        return StepOutcome(states, states, disturbance >= self.cut)


def test_monte_carlo_of_a_geometric_variable_covers_the_mean():
    mc = monte_carlo(
        _Survive(0.96), np.zeros((1, 1)), episodes=2000, max_steps=10_000,
        rng=np.random.default_rng(0),
    )  # fmt: skip
    assert mc.censored == 0 and mc.mean == pytest.approx(mc.steps.mean())
    low, high = mc.interval
    assert low < 25.0 < high and high / low < 1.2


def test_monte_carlo_censoring_keeps_the_estimate():
    # censored at 20 steps, the exposure estimator still finds the mean of 25
    mc = monte_carlo(
        _Survive(0.96), np.zeros((1, 1)), episodes=20_000, max_steps=20,
        rng=np.random.default_rng(1),
    )  # fmt: skip
    assert mc.censored > 0.3 * mc.episodes and mc.steps.max() == 20
    low, high = mc.interval
    assert low < 25.0 < high

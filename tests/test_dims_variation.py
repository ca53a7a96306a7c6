"""Variation estimators (Appendix A.1) on fractional Brownian motion and exact small cases."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from lowdim.dims import madogram, power_variation, variation_dimension, variogram


def fractional_brownian_motion(rng, n_states, hurst, n_dims=1):
    """Exact fBm by circulant embedding (Davies & Harte) of fractional Gaussian noise."""
    lags = np.arange(n_states)
    autocov = 0.5 * (
        np.abs(lags + 1) ** (2 * hurst) - 2 * lags ** (2 * hurst) + np.abs(lags - 1) ** (2 * hurst)
    )
    circulant_row = np.concatenate([autocov, autocov[-2:0:-1]])
    eigenvalues = np.fft.fft(circulant_row).real
    assert eigenvalues.min() > -1e-9  # the embedding is valid for fGn
    size = circulant_row.size
    noise = rng.normal(size=(n_dims, size)) + 1j * rng.normal(size=(n_dims, size))
    fgn = np.fft.fft(np.sqrt(np.clip(eigenvalues, 0, None) / size) * noise, axis=1).real
    increments = fgn[:, : n_states - 1].T
    return np.vstack([np.zeros((1, n_dims)), np.cumsum(increments, axis=0)])


@pytest.mark.parametrize("hurst", [0.3, 0.5, 0.8])
def test_madogram_and_variogram_estimate_two_minus_hurst(hurst):
    x = fractional_brownian_motion(np.random.default_rng(int(hurst * 10)), 10_000, hurst)
    assert madogram(x) == pytest.approx(2 - hurst, abs=0.05)
    assert variogram(x) == pytest.approx(2 - hurst, abs=0.05)
    assert variation_dimension(x, order=0.5) == pytest.approx(2 - hurst, abs=0.05)


@pytest.mark.parametrize("hurst", [0.3, 0.8])
def test_vector_states_use_the_euclidean_norm(hurst):
    x = fractional_brownian_motion(np.random.default_rng(42), 10_000, hurst, n_dims=3)
    assert madogram(x) == pytest.approx(2 - hurst, abs=0.05)
    assert variogram(x) == pytest.approx(2 - hurst, abs=0.05)


@pytest.mark.parametrize("hurst", [0.3, 0.5, 0.8])
def test_authors_variant_variogram_is_two_minus_half_hurst(hurst):
    x = fractional_brownian_motion(np.random.default_rng(7), 10_000, hurst, n_dims=2)
    assert variogram(x, norm="authors") == pytest.approx(2 - hurst / 2, abs=0.03)
    assert madogram(x, norm="authors") == pytest.approx(2 - hurst, abs=0.05)


def test_exact_values_on_a_tiny_series():
    x = [0.0, 1.0, 3.0, 2.0]  # lag-1 steps 1, 2, -1; lag-2 steps 3, 1
    # DESIGN.md normaliser 1 / (2 (n - l)): P1 = 4/6, P2 = 4/4.
    assert power_variation(x, 1) == pytest.approx(4 / 6)
    assert power_variation(x, 2) == pytest.approx(1.0)
    assert madogram(x) == pytest.approx(2 - math.log(1.5) / math.log(2))
    # Order 2: P1 = 6/6, P2 = 10/4.
    assert variogram(x) == pytest.approx(2 - math.log(2.5) / (2 * math.log(2)))
    # The authors' code: sum of |steps| (never squared), normaliser 1 / (2n - l).
    assert power_variation(x, 1, 2.0, norm="authors") == pytest.approx(4 / 7)
    expected = 2 - math.log((4 / 6) / (4 / 7)) / (2 * math.log(2))
    assert variogram(x, norm="authors") == pytest.approx(expected)


def test_vector_differences_exact():
    x = [[0.0, 0.0], [3.0, 4.0], [3.0, 4.0]]  # steps of length 5 and 0; lag 2: length 5
    assert power_variation(x, 1, 1.0) == pytest.approx(5 / 4)
    assert power_variation(x, 2, 1.0) == pytest.approx(5 / 2)
    assert power_variation(x, 1, 2.0) == pytest.approx(25 / 4)
    assert power_variation(x, 1, 1.0, norm="authors") == pytest.approx(7 / 5)  # L1: 3 + 4


def test_smooth_curve_has_dimension_one():
    t = np.linspace(0, 1, 5000)
    x = np.c_[np.sin(3 * t), t**2]
    assert madogram(x) == pytest.approx(1.0, abs=1e-3)
    assert variogram(x) == pytest.approx(1.0, abs=1e-3)


def test_standing_still_and_period_two_without_warnings():
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        assert madogram(np.full((100, 3), 1.25)) == 1.0
        assert variogram(np.full((100, 3), 1.25)) == 1.0
        assert madogram(np.tile([0.0, 1.0], 50)) == math.inf


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"order": 0.0}, "order"), ({"order": -1.0}, "order"), ({"norm": "l1"}, "norm")],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        variation_dimension(np.arange(10.0), **kwargs)


def test_needs_three_states():
    with pytest.raises(ValueError, match="need at least 3 states"):
        madogram(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="lag"):
        power_variation(np.arange(5.0), 0)

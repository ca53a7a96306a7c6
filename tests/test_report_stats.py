"""The report's seed statistics (lowdim.report.stats): the bootstrap interval of the difference
from the baseline (paired by seed when the seeds match, independent otherwise), the
interquartile mean, and how the tables print them."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sp_stats

from lowdim.report import stats
from lowdim.report.stats import CellStats, Comparison, cell_stats, compare
from lowdim.report.tables import CSV_COLUMNS, _row, _seed_test, _test_text


def _cell(per_seed: dict[int, float], rollouts: int = 2) -> CellStats:
    """A cell whose seed ``s`` has mean ``per_seed[s]`` (``rollouts`` equal rollouts each)."""
    rows = [(s, v) for s, v in per_seed.items() for _ in range(rollouts)]
    return cell_stats(pd.DataFrame(rows, columns=["seed", "value"]))


def _paired_reference(base: np.ndarray, cand: np.ndarray) -> tuple[float, float]:
    result = sp_stats.bootstrap(
        (cand - base,),
        np.mean,
        confidence_level=stats.CONFIDENCE,
        n_resamples=stats.N_RESAMPLES,
        method="percentile",
        random_state=np.random.default_rng(stats.BOOTSTRAP_SEED),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def test_constant_paired_difference_is_the_interval() -> None:
    base_values = [1.3, 0.4, 2.9, 1.7, 0.8]  # wide spread between seeds
    base = _cell(dict(enumerate(base_values)))
    cand = _cell({s: v - 0.2 for s, v in enumerate(base_values)})
    test = compare(base, cand)
    assert test.paired
    assert test.difference == pytest.approx(-0.2)
    # every seed is exactly 0.2 lower: paired, the interval is that value (unpaired would be
    # about +-1 wide, and a swapped sign would give +0.2)
    assert test.diff_low == pytest.approx(-0.2, abs=1e-12)
    assert test.diff_high == pytest.approx(-0.2, abs=1e-12)
    assert test.diff_note == ""
    # the Welch test is unchanged: it sees two overlapping groups
    p = sp_stats.ttest_ind(cand.per_seed, base.per_seed, equal_var=False).pvalue
    assert test.p_value == pytest.approx(p, rel=1e-12)
    assert test.p_value > 0.5


def test_paired_interval_with_spread_excludes_zero_for_a_large_difference() -> None:
    rng = np.random.default_rng(1)
    base_values = rng.normal(3.0, 1.0, size=8)  # between-seed spread 1.0
    shift = -0.5 + rng.normal(0.0, 0.05, size=8)  # per-seed differences: -0.5, spread 0.05
    cand_values = base_values + shift
    seeds = range(10, 18)
    base = _cell(dict(zip(seeds, base_values, strict=True)))
    cand = _cell(dict(zip(seeds, cand_values, strict=True)))
    test = compare(base, cand)
    assert test.paired
    true_diff = float(np.mean(cand_values - base_values))
    assert test.difference == pytest.approx(true_diff)
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_low < true_diff < test.diff_high
    assert test.diff_high < 0  # excludes 0, on the right side
    assert test.diff_high - test.diff_low < 0.2  # paired: narrow, far below the seed spread
    low, high = _paired_reference(np.asarray(base.per_seed), np.asarray(cand.per_seed))
    assert (test.diff_low, test.diff_high) == pytest.approx((low, high), rel=1e-12)
    # the t-test alone does not see it (groups overlap), the paired interval does
    assert test.p_value is not None and test.p_value > 0.05


def test_paired_interval_contains_zero_for_the_same_distribution() -> None:
    rng = np.random.default_rng(2)
    base_values = rng.normal(1.0, 0.3, size=10)
    cand_values = rng.normal(1.0, 0.3, size=10)
    base = _cell(dict(enumerate(base_values)))
    cand = _cell(dict(enumerate(cand_values)))
    test = compare(base, cand)
    assert test.paired
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_low < 0 < test.diff_high
    assert test.diff_low <= test.difference <= test.diff_high


def test_pairs_by_seed_not_by_position() -> None:
    """Seeds given in any order are matched seed by seed (cell_stats sorts them)."""
    base = cell_stats(pd.DataFrame({"seed": [2, 0, 1, 3], "value": [5.0, 1.0, 9.0, 3.0]}))
    cand = cell_stats(pd.DataFrame({"seed": [3, 1, 0, 2], "value": [4.0, 10.0, 2.0, 6.0]}))
    test = compare(base, cand)
    assert test.paired
    assert (test.diff_low, test.diff_high) == (pytest.approx(1.0), pytest.approx(1.0))


def test_different_seeds_bootstrap_two_independent_samples() -> None:
    base_values = [1.0, 1.4, 0.7, 1.2]
    cand_values = [2.1, 2.6, 1.9, 2.3, 2.0]
    base = _cell(dict(zip(range(4), base_values, strict=True)))
    cand = _cell(dict(zip(range(4, 9), cand_values, strict=True)))
    test = compare(base, cand)
    assert not test.paired
    diff = float(np.mean(cand_values) - np.mean(base_values))
    assert test.difference == pytest.approx(diff)
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_low < diff < test.diff_high
    assert test.diff_low > 0  # candidate higher: positive, not swapped
    ref = sp_stats.bootstrap(
        (np.array(cand_values), np.array(base_values)),
        lambda x, y, axis=-1: np.mean(x, axis=axis) - np.mean(y, axis=axis),
        paired=False,
        confidence_level=stats.CONFIDENCE,
        n_resamples=stats.N_RESAMPLES,
        method="percentile",
        random_state=np.random.default_rng(stats.BOOTSTRAP_SEED),
    ).confidence_interval
    assert (test.diff_low, test.diff_high) == pytest.approx((ref.low, ref.high), rel=1e-12)


def test_same_count_but_different_seeds_is_not_paired() -> None:
    """Equal-length groups whose seeds differ: independent, so a shared per-position shift
    does not make a zero-width interval."""
    values = [1.3, 0.4, 2.9, 1.7]
    base = _cell(dict(zip((0, 1, 2, 3), values, strict=True)))
    cand = _cell(dict(zip((4, 5, 6, 7), [v - 0.2 for v in values], strict=True)))
    test = compare(base, cand)
    assert not test.paired
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_high - test.diff_low > 0.5
    assert test.diff_low < -0.2 < test.diff_high


@pytest.mark.parametrize("n_base,n_cand", [(2, 2), (2, 5), (5, 2)])
def test_fewer_than_three_seeds_have_no_interval(n_base: int, n_cand: int) -> None:
    base = _cell({s: float(s) for s in range(n_base)})
    cand = _cell({s: float(s) + 1.5 for s in range(n_cand)})
    test = compare(base, cand)
    assert test.diff_low is None and test.diff_high is None
    assert test.diff_note == "n/a (needs 3+ seeds in both)"
    assert test.p_value is not None  # the t-test still runs with 2 seeds, as before
    assert test.difference == pytest.approx(np.mean(cand.per_seed) - np.mean(base.per_seed))


def test_one_seed_keeps_the_test_note() -> None:
    test = compare(_cell({0: 1.0}), _cell({0: 2.0}))
    assert test.diff_low is None and test.diff_high is None
    assert test.note == "n/a (needs 2+ seeds in both)"
    assert test.diff_note.startswith("n/a")


def test_comparison_old_positional_call_defaults_to_no_interval() -> None:
    test = Comparison(None, None, 0.5, "Welch", "n/a (x)")
    assert test.diff_low is None and test.diff_high is None


def test_iqm_is_the_trimmed_mean_of_the_seed_means() -> None:
    cell = _cell({0: 1.0, 1: 2.0, 2: 3.0, 3: 100.0}, rollouts=3)
    assert cell.iqm == pytest.approx(2.5)
    assert cell.iqm == pytest.approx(sp_stats.trim_mean([1.0, 2.0, 3.0, 100.0], 0.25))
    assert cell.seed_mean == pytest.approx(26.5)  # the plain mean, pulled by the outlier
    # of the per-seed means, not of the rollouts: unequal rollouts within a seed
    rows = pd.DataFrame({"seed": [0, 0, 1, 2, 3], "value": [0.0, 2.0, 2.0, 3.0, 100.0]})
    assert cell_stats(rows).iqm == pytest.approx(2.5)


def _frame_row(base: CellStats, cand: CellStats, metric: str = "lower"):
    test = compare(base, cand)
    record = _row(
        "table1", "E", "lower-mesh", "identity", metric, "none", 0.0, "", cand, test, None
    )
    frame = pd.DataFrame.from_records([record], columns=CSV_COLUMNS)
    return next(frame.itertuples(index=False)), test


def test_row_and_test_text_show_the_interval() -> None:
    base_values = [1.0, 1.5, 0.5, 2.0]
    base = _cell(dict(enumerate(base_values)))
    cand = _cell({s: v - 0.2 + 0.05 * (s % 2) for s, v in enumerate(base_values)})
    row, test = _frame_row(base, cand)
    assert CSV_COLUMNS[-3:] == ["diff_ci_low", "diff_ci_high", "iqm"]
    assert row.diff_ci_low == test.diff_low and row.diff_ci_high == test.diff_high
    assert row.iqm == pytest.approx(cand.iqm)
    text = _test_text("lower", row, "identity")
    expected = (
        f"{test.difference:.2f} [{test.diff_low:.2f}, {test.diff_high:.2f}], p = {test.p_value:.3f}"
    )
    assert text == expected
    assert text.startswith("-0.")
    # a return is printed as whole numbers, the interval too
    row, test = _frame_row(
        _cell({0: 100.0, 1: 200.0, 2: 300.0}), _cell({0: 150.0, 1: 260.0, 2: 340.0}), "return"
    )
    text = _test_text("return", row, "identity")
    assert text.startswith(f"+{test.difference:.0f} [{test.diff_low:.0f}, {test.diff_high:.0f}], ")


def test_test_text_without_an_interval_is_as_before() -> None:
    row, test = _frame_row(_cell({0: 1.0, 1: 2.0}), _cell({0: 1.5, 1: 2.7}))
    assert test.diff_low is None
    assert _test_text("lower", row, "identity") == f"+{test.difference:.2f}, p = {test.p_value:.3f}"
    base_row = row._replace(post="identity")
    assert _test_text("lower", base_row, "identity") == "(baseline)"


def test_baseline_row_has_no_interval_but_an_iqm() -> None:
    cell = _cell({0: 1.0, 1: 2.0, 2: 3.0, 3: 100.0})
    record = _row("table1", "E", "identity", "identity", "lower", "none", 0.0, "", cell, None, None)
    assert record["diff_ci_low"] is None and record["diff_ci_high"] is None
    assert record["iqm"] == pytest.approx(2.5)
    assert list(record) == CSV_COLUMNS


def test_table5_seed_test_pairs_only_matching_seeds() -> None:
    base, cand = [10.0, 20.0, 30.0, 40.0], [8.0, 18.0, 28.0, 38.0]
    paired = _seed_test(base, cand, [0, 1, 2, 3], [0, 1, 2, 3])
    assert paired.paired and paired.diff_low == pytest.approx(-2.0)
    assert paired.diff_high == pytest.approx(-2.0)
    unpaired = _seed_test(base, cand, [0, 1, 2, 3], [4, 5, 6, 7])
    assert not unpaired.paired and unpaired.diff_high - unpaired.diff_low > 5
    assert not _seed_test(base, cand).paired  # unknown seeds: independent
    assert paired.p_value == pytest.approx(unpaired.p_value)  # the Welch test is the same


def test_findings_read_a_difference_by_its_interval():
    """The report's sentences decide by the interval of the difference where there is one (a
    paired interval can exclude 0 where an unpaired Welch test does not reach 0.05)."""
    from lowdim.report.summary import _verdict

    assert "excludes 0 (Welch p = 0.106)" in _verdict(0.106, "", (-0.25, -0.04), "failed")
    assert "[-0.25, -0.04]" in _verdict(0.106, "", (-0.25, -0.04), "failed")
    assert "includes 0: no difference is resolved" in _verdict(0.02, "", (-0.1, 0.3), "lower")
    assert "excludes 0" in _verdict(0.5, "", (0.1, 0.3), "lower")  # above 0 too
    assert _verdict(0.01, "") == "the seeds support the difference (p = 0.010)"
    assert "do not support" in _verdict(0.2, "")

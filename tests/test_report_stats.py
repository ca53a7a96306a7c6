"""The report's seed statistics (lowdim.report.stats): the t interval of the difference from
the baseline and the t-test beside it, one procedure (paired by seed when the seeds match,
Welch otherwise) so they never disagree; Holm's adjustment across a table; the interquartile
mean; and how the tables and the report's sentences print them."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy import stats as sp_stats

from lowdim.report import stats
from lowdim.report.stats import CellStats, Comparison, cell_stats, compare
from lowdim.report.tables import CSV_COLUMNS, _row, _seed_test, _test_text


def _cell(per_seed: dict[int, float], rollouts: int = 2) -> CellStats:
    """A cell whose seed ``s`` has mean ``per_seed[s]`` (``rollouts`` equal rollouts each)."""
    rows = [(s, v) for s, v in per_seed.items() for _ in range(rollouts)]
    return cell_stats(pd.DataFrame(rows, columns=["seed", "value"]))


def _welch_reference(base: np.ndarray, cand: np.ndarray) -> tuple[float, float, float]:
    """scipy's Welch test: (p, low, high) of ``mean(cand) - mean(base)``."""
    result = sp_stats.ttest_ind(cand, base, equal_var=False)
    ci = result.confidence_interval(confidence_level=stats.CONFIDENCE)
    return float(result.pvalue), float(ci.low), float(ci.high)


def _paired_reference(base: np.ndarray, cand: np.ndarray) -> tuple[float, float, float]:
    """scipy's paired t-test: (p, low, high) of the mean per-seed difference."""
    result = sp_stats.ttest_rel(cand, base)
    ci = result.confidence_interval(confidence_level=stats.CONFIDENCE)
    return float(result.pvalue), float(ci.low), float(ci.high)


def _excludes_zero(test: Comparison) -> bool:
    assert test.diff_low is not None and test.diff_high is not None
    return test.diff_low > 0 or test.diff_high < 0


def test_constant_paired_difference_has_no_interval() -> None:
    """Every seed exactly 0.2 lower: the per-seed differences have no spread, so the paired t
    interval and test are undefined (said, not a made-up zero-width interval)."""
    base_values = [1.3, 0.4, 2.9, 1.7, 0.8]  # wide spread between seeds
    base = _cell(dict(enumerate(base_values)))
    cand = _cell({s: v - 0.2 for s, v in enumerate(base_values)})
    test = compare(base, cand)
    assert test.paired and test.method == stats.PAIRED_METHOD
    assert test.difference == pytest.approx(-0.2)
    assert test.p_value is None and test.diff_low is None and test.diff_high is None
    assert test.note == test.diff_note == "n/a (the per-seed differences do not vary)"


def test_paired_interval_with_spread_excludes_zero_for_a_large_difference() -> None:
    rng = np.random.default_rng(1)
    base_values = rng.normal(3.0, 1.0, size=8)  # between-seed spread 1.0
    shift = -0.5 + rng.normal(0.0, 0.05, size=8)  # per-seed differences: -0.5, spread 0.05
    cand_values = base_values + shift
    seeds = range(10, 18)
    base = _cell(dict(zip(seeds, base_values, strict=True)))
    cand = _cell(dict(zip(seeds, cand_values, strict=True)))
    test = compare(base, cand)
    assert test.paired and test.df == 7
    true_diff = float(np.mean(cand_values - base_values))
    assert test.difference == pytest.approx(true_diff)
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_low < true_diff < test.diff_high
    assert test.diff_high < 0  # excludes 0, on the right side
    assert test.diff_high - test.diff_low < 0.2  # paired: narrow, far below the seed spread
    p, low, high = _paired_reference(np.asarray(base.per_seed), np.asarray(cand.per_seed))
    assert (test.diff_low, test.diff_high) == pytest.approx((low, high), rel=1e-9)
    # the test is the interval's own: paired, so it sees the shift the groups' overlap hides
    assert test.p_value == pytest.approx(p, rel=1e-9)
    assert test.p_value < 0.001
    welch_p = sp_stats.ttest_ind(cand_values, base_values, equal_var=False).pvalue
    assert welch_p > 0.05  # an unpaired test would not see it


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
    assert test.p_value is not None and test.p_value > 0.05


def test_pairs_by_seed_not_by_position() -> None:
    """Seeds given in any order are matched seed by seed (cell_stats sorts them)."""
    base = cell_stats(pd.DataFrame({"seed": [2, 0, 1, 3], "value": [5.0, 1.0, 9.0, 3.0]}))
    cand = cell_stats(pd.DataFrame({"seed": [3, 1, 0, 2], "value": [4.2, 10.0, 1.9, 6.1]}))
    test = compare(base, cand)
    assert test.paired
    by_seed = np.array([1.9, 10.0, 6.1, 4.2]) - np.array([1.0, 9.0, 5.0, 3.0])
    p, low, high = _paired_reference(np.zeros(4), by_seed)
    assert test.difference == pytest.approx(by_seed.mean())
    assert (test.p_value, test.diff_low, test.diff_high) == pytest.approx((p, low, high))
    assert test.diff_high - test.diff_low < 1.0  # by position the differences would be wild


def test_different_seeds_are_two_independent_samples_welch() -> None:
    base_values = [1.0, 1.4, 0.7, 1.2]
    cand_values = [2.1, 2.6, 1.9, 2.3, 2.0]
    base = _cell(dict(zip(range(4), base_values, strict=True)))
    cand = _cell(dict(zip(range(4, 9), cand_values, strict=True)))
    test = compare(base, cand)
    assert not test.paired and test.method == stats.WELCH_METHOD
    diff = float(np.mean(cand_values) - np.mean(base_values))
    assert test.difference == pytest.approx(diff)
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_low < diff < test.diff_high
    assert test.diff_low > 0  # candidate higher: positive, not swapped
    p, low, high = _welch_reference(np.array(base_values), np.array(cand_values))
    assert (test.p_value, test.diff_low, test.diff_high) == pytest.approx((p, low, high), rel=1e-9)
    # Welch-Satterthwaite df, between min(n) - 1 and n1 + n2 - 2
    va, vb = np.var(base_values, ddof=1) / 4, np.var(cand_values, ddof=1) / 5
    df = (va + vb) ** 2 / (va**2 / 3 + vb**2 / 4)
    assert test.df == pytest.approx(df) and 3 <= test.df <= 7


def test_same_count_but_different_seeds_is_not_paired() -> None:
    """Equal-length groups whose seeds differ: independent, so a shared per-position shift
    does not make a narrow interval."""
    values = [1.3, 0.4, 2.9, 1.7]
    base = _cell(dict(zip((0, 1, 2, 3), values, strict=True)))
    cand = _cell(dict(zip((4, 5, 6, 7), [v - 0.2 for v in values], strict=True)))
    test = compare(base, cand)
    assert not test.paired
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_high - test.diff_low > 0.5
    assert test.diff_low < -0.2 < test.diff_high


@pytest.mark.parametrize("n_base,n_cand", [(2, 2), (2, 5), (5, 2)])
def test_two_seeds_are_enough_for_an_interval(n_base: int, n_cand: int) -> None:
    base = _cell({s: 0.8 * float(s) ** 2 for s in range(n_base)})
    cand = _cell({s: float(s) + 1.5 for s in range(n_cand)})
    test = compare(base, cand)
    assert test.p_value is not None and test.diff_low is not None and test.diff_high is not None
    assert test.diff_note == "" and test.note == ""
    assert test.paired == (n_base == n_cand)
    assert test.difference == pytest.approx(np.mean(cand.per_seed) - np.mean(base.per_seed))
    assert _excludes_zero(test) == (test.p_value < 0.05)


def test_one_seed_keeps_the_test_note() -> None:
    test = compare(_cell({0: 1.0}), _cell({0: 2.0}))
    assert test.diff_low is None and test.diff_high is None and test.p_value is None
    assert test.note == "n/a (needs 2+ seeds in both)"
    assert test.diff_note == test.note


def test_two_constant_groups_have_no_interval() -> None:
    test = compare(_cell({0: 1.0, 1: 1.0, 2: 1.0}), _cell({3: 2.0, 4: 2.0}))
    assert not test.paired
    assert test.p_value is None and test.diff_low is None
    assert test.note == "n/a (no spread between seeds)"
    assert test.difference == pytest.approx(1.0)
    # one constant group and one that varies: Welch is defined (df = n - 1 of the other)
    test = compare(_cell({0: 1.0, 1: 1.0, 2: 1.0}), _cell({3: 2.0, 4: 2.5, 5: 1.5}))
    assert test.p_value is not None and test.df == pytest.approx(2.0)


def _shifted_to_p(base: np.ndarray, cand: np.ndarray, p: float, *, paired: bool) -> np.ndarray:
    """``cand`` shifted so that the two-sided t-test (paired or Welch) of ``cand`` against
    ``base`` has p-value ``p`` exactly (the shift moves the mean, not the standard error)."""
    if paired:
        d = cand - base
        se, df = d.std(ddof=1) / np.sqrt(d.size), d.size - 1
    else:
        va, vb = base.var(ddof=1) / base.size, cand.var(ddof=1) / cand.size
        se = np.sqrt(va + vb)
        df = (va + vb) ** 2 / (va**2 / (base.size - 1) + vb**2 / (cand.size - 1))
    wanted = -sp_stats.t.ppf(1 - p / 2, df) * se  # a negative difference with that p
    return cand + (wanted - (cand.mean() - base.mean()))


@pytest.mark.parametrize("paired", [False, True])
@pytest.mark.parametrize("p", [0.1, 0.106, 0.051, 0.049, 0.03])
def test_the_interval_and_its_test_agree_at_a_built_p(paired: bool, p: float) -> None:
    """A difference built to sit at p = 0.1 (the report's old "excludes 0 (Welch p = 0.106)")
    has an interval that includes 0; at p = 0.03 it excludes 0; paired and unpaired."""
    rng = np.random.default_rng(7)
    base_values = rng.normal(0.15, 0.12, size=10)
    cand_values = _shifted_to_p(
        base_values, base_values + rng.normal(0.0, 0.1, size=10), p, paired=paired
    )
    cand_seeds = range(10) if paired else range(10, 20)
    base = _cell(dict(enumerate(base_values)))
    cand = _cell(dict(zip(cand_seeds, cand_values, strict=True)))
    test = compare(base, cand)
    assert test.paired == paired
    assert test.p_value == pytest.approx(p, rel=1e-6)
    reference = _paired_reference if paired else _welch_reference
    assert test.p_value == pytest.approx(reference(base_values, cand_values)[0], rel=1e-9)
    assert test.diff_low is not None and test.diff_high is not None
    if p < 0.05:
        assert test.diff_high < 0  # excludes 0
    else:
        assert test.diff_low < 0 < test.diff_high  # includes 0


sample = st.lists(
    st.floats(-100.0, 100.0, allow_nan=False, allow_infinity=False), min_size=1, max_size=12
)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # scipy on near-identical values
@settings(max_examples=300, deadline=None)
@given(base=sample, cand=sample, paired=st.booleans())
def test_interval_excludes_zero_exactly_when_p_is_below_alpha(
    base: list[float], cand: list[float], paired: bool
) -> None:
    if paired:
        n = min(len(base), len(cand))
        base, cand = base[:n], cand[:n]
    test = stats.t_comparison(np.array(base), np.array(cand), paired=paired)
    if test.p_value is None:
        assert test.diff_low is None and test.diff_high is None and test.note
        return
    assert test.diff_low is not None and test.diff_high is not None
    assert test.diff_low <= test.difference <= test.diff_high
    reference = _paired_reference if paired else _welch_reference
    assert test.p_value == pytest.approx(
        reference(np.array(base), np.array(cand))[0], rel=1e-6, abs=1e-12
    )
    assume(abs(test.p_value - stats.ALPHA) > 1e-9)  # at the boundary rounding decides
    assert _excludes_zero(test) == (test.p_value < stats.ALPHA)


def test_holm_on_a_hand_computed_example() -> None:
    # sorted: 0.005 x4 = 0.02; 0.01 x3 = 0.03; 0.03 x2 = 0.06; 0.04 x1 = 0.04 -> max 0.06
    assert stats.holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # no test (None) is not counted: m = 2
    assert stats.holm([None, 0.5, 0.2]) == [None, pytest.approx(0.5), pytest.approx(0.4)]
    assert stats.holm([0.6, 0.7]) == [1.0, 1.0]  # capped at 1
    assert stats.holm([]) == []
    assert stats.holm([0.02]) == [pytest.approx(0.02)]  # one test: unchanged


def test_with_holm_adjusts_per_task() -> None:
    from lowdim.report.tables import _with_holm

    frame = pd.DataFrame(
        {
            "env": ["A", "A", "A", "B", "B"],
            "p_value": [None, 0.01, 0.04, 0.01, 0.03],
        }
    )
    out = _with_holm(frame)
    assert math.isnan(out["p_holm"][0])
    assert list(out["p_holm"][1:]) == pytest.approx([0.02, 0.04, 0.02, 0.03])
    assert "p_holm" not in frame  # the input is left alone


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
    assert CSV_COLUMNS[-6:] == [
        "diff_ci_low",
        "diff_ci_high",
        "iqm",
        "p_holm",
        "test_method",
        "t_df",
    ]
    assert row.diff_ci_low == test.diff_low and row.diff_ci_high == test.diff_high
    assert row.iqm == pytest.approx(cand.iqm)
    assert row.test_method == stats.PAIRED_METHOD and row.t_df == 3
    text = _test_text("lower", row, "identity")
    expected = (
        f"{test.difference:.2f} [{test.diff_low:.2f}, {test.diff_high:.2f}], "
        f"paired p = {test.p_value:.3f}"
    )
    assert text == expected  # no Holm column filled in: none shown
    assert text.startswith("-0.")
    held = row._replace(p_holm=0.42)
    assert _test_text("lower", held, "identity") == expected + ", Holm p = 0.420"
    # a return is printed as whole numbers, the interval too; other seeds: Welch
    row, test = _frame_row(
        _cell({0: 100.0, 1: 200.0, 2: 300.0}), _cell({3: 150.0, 4: 260.0, 5: 340.0}), "return"
    )
    text = _test_text("return", row, "identity")
    assert text.startswith(f"+{test.difference:.0f} [{test.diff_low:.0f}, {test.diff_high:.0f}], ")
    assert "Welch p = " in text


def test_test_text_without_a_test_says_why() -> None:
    row, test = _frame_row(_cell({0: 1.0}), _cell({0: 1.5}))
    assert test.diff_low is None and test.p_value is None
    assert _test_text("lower", row, "identity") == "+0.50, n/a (needs 2+ seeds in both)"
    base_row = row._replace(post="identity")
    assert _test_text("lower", base_row, "identity") == "(baseline)"


def test_baseline_row_has_no_interval_but_an_iqm() -> None:
    cell = _cell({0: 1.0, 1: 2.0, 2: 3.0, 3: 100.0})
    record = _row("table1", "E", "identity", "identity", "lower", "none", 0.0, "", cell, None, None)
    assert record["diff_ci_low"] is None and record["diff_ci_high"] is None
    assert record["iqm"] == pytest.approx(2.5)
    assert list(record) == CSV_COLUMNS


def test_table5_seed_test_pairs_only_matching_seeds() -> None:
    base, cand = [10.0, 20.0, 30.0, 40.0], [8.0, 18.5, 27.5, 38.0]
    paired = _seed_test(base, cand, [0, 1, 2, 3], [0, 1, 2, 3])
    assert paired.paired and paired.diff_high - paired.diff_low < 3
    assert paired.p_value == pytest.approx(sp_stats.ttest_rel(cand, base).pvalue)
    unpaired = _seed_test(base, cand, [0, 1, 2, 3], [4, 5, 6, 7])
    assert not unpaired.paired and unpaired.diff_high - unpaired.diff_low > 5
    welch = sp_stats.ttest_ind(cand, base, equal_var=False).pvalue
    assert unpaired.p_value == pytest.approx(welch)
    assert not _seed_test(base, cand).paired  # unknown seeds: independent


def test_verdict_never_says_excludes_zero_beside_a_large_p() -> None:
    from lowdim.report.summary import _verdict

    resolved = _verdict(0.012, "", (-0.25, -0.04), "failed", p_holm=0.03, paired=True, family=9)
    assert "the seeds resolve it" in resolved and "[-0.25, -0.04], excludes 0" in resolved
    assert "paired p = 0.012" in resolved
    assert "holds after Holm's adjustment over the table's 9 comparisons (p = 0.030)" in resolved
    chance = _verdict(0.012, "", (-0.25, -0.04), "failed", p_holm=0.11, family=9)
    assert "Welch p = 0.012" in chance and "but not after Holm's adjustment" in chance
    assert "(p = 0.110)" in chance
    unresolved = _verdict(0.106, "", (-0.3, 0.02), "failed", p_holm=0.6, family=9)
    assert unresolved.startswith("no difference is resolved")
    assert "[-0.30, 0.02], includes 0 (Welch p = 0.106; Holm-adjusted" in unresolved
    assert "excludes 0" not in unresolved
    # an interval and a p from two procedures (the report's old bootstrap beside Welch): never
    # "excludes 0" read as resolved beside p > 0.05
    old = _verdict(0.106, "", (-0.25, -0.04), "failed")
    assert old.startswith("not resolved") and "disagrees" in old
    # a bound that rounds to 0 is shown with the digits that say which side it is on
    assert "[-0.20, 0.0031], includes 0" in _verdict(0.053, "", (-0.2, 0.0031), "failed")
    assert "[-0.20, -0.0031], excludes 0" in _verdict(0.04, "", (-0.2, -0.0031), "failed")
    assert "no interval or test" in _verdict(None, "n/a (the per-seed differences do not vary)")
    assert _verdict(None, "n/a (needs 2+ seeds in both)").endswith("needs 2+ seeds in both")
    assert _verdict(0.01, "") == "the seeds support the difference (Welch p = 0.010)"
    assert "do not resolve" in _verdict(0.2, "")


def test_method_paragraph_names_the_procedure_and_its_references() -> None:
    from lowdim.report.summary import method_paragraph

    text = method_paragraph()
    for needle in (
        "per-seed mean",
        "paired t",
        "Welch",
        "Holm 1979",
        "Welch 1947",
        "Agarwal et al. 2021",
        "Colas et al. 2018",
        "excludes 0 exactly when p < 0.05",
    ):
        assert needle in text
    assert "\n" not in text  # one paragraph

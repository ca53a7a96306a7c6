"""The statistics behind every table cell: what the paper prints, and what the seeds support.

A cell summarises one metric of one post-processor on one task over ``seeds x rollouts``
values. The paper prints ``mean +/- std`` over all of them together; that std mixes two kinds
of variation (between seeds, the thing a reader wants to generalise over, and between rollouts
of one policy), so the report adds what treats the **seed** as the unit of replication:

- the per-seed means (each seed's rollouts averaged), printed in full, and their
  interquartile mean (IQM: ``scipy.stats.trim_mean(per_seed, 0.25)``, the mean of the middle
  half, robust to one seed far from the others; rliable's habit, Agarwal et al. 2021);
- a 95% bootstrap confidence interval of the mean over seeds (``scipy.stats.bootstrap``,
  percentile method, on the per-seed means; fixed random state, so a report is reproducible);
- against the task's baseline post-processor, the difference of the seed means with its 95%
  percentile-bootstrap interval (an interval estimate, not a p-value alone): **paired** by seed
  when both groups have the same seeds (a lower-mesh run of seed k continues the identity run
  of seed k, so the per-seed differences are resampled), two independent samples otherwise;
- and a two-sided Welch t-test on the per-seed means
  (``scipy.stats.ttest_ind(equal_var=False)``): a small p-value says the seeds support a
  difference, a large one that they do not (not that there is none).

With fewer than :data:`MIN_SEEDS_CI` seeds a bootstrap interval means nothing (3 seeds give 10
distinct resamples), and a t-test needs two seeds per group and some spread: those cases are
"n/a" with the reason, never a crash or a made-up number.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats as sp_stats

CONFIDENCE = 0.95
N_RESAMPLES = 9999
BOOTSTRAP_SEED = 0
MIN_SEEDS_CI = 3
MIN_SEEDS_TEST = 2


@dataclass(frozen=True)
class CellStats:
    """One metric of one post-processor on one task."""

    mean: float  # over seeds x rollouts (as the paper prints)
    std: float  # population std (ddof 0, numpy's default, as the authors' code) of the same
    n_values: int
    seeds: tuple[int, ...]
    per_seed: tuple[float, ...]  # mean of each seed's rollouts, in ``seeds`` order
    ci_low: float | None
    ci_high: float | None
    ci_note: str  # "" when the interval exists, else why not
    iqm: float = math.nan  # interquartile mean of ``per_seed`` (trim_mean, 25% each end)

    @property
    def seed_mean(self) -> float:
        """Mean of the per-seed means (what the interval is about)."""
        return float(np.mean(self.per_seed))


@dataclass(frozen=True)
class Comparison:
    """A post-processor's per-seed means against the baseline's."""

    p_value: float | None
    statistic: float | None
    difference: float  # candidate seed mean - baseline seed mean
    method: str
    note: str  # "" when the test ran, else why not
    # 95% percentile-bootstrap interval of ``difference`` (paired by seed when both groups have
    # the same seeds); None with fewer than MIN_SEEDS_CI seeds in either group
    diff_low: float | None = None
    diff_high: float | None = None
    diff_note: str = ""  # "" when the interval exists, else why not
    paired: bool = False  # whether the interval resampled per-seed differences


def cell_stats(values: pd.DataFrame) -> CellStats:
    """``values`` has columns ``seed`` and ``value`` (one row per rollout)."""
    if values.empty:
        raise ValueError("a table cell needs at least one value")
    per_seed_series = values.groupby("seed", sort=True)["value"].mean()
    per_seed = per_seed_series.to_numpy(dtype=np.float64)
    all_values = values["value"].to_numpy(dtype=np.float64)
    low, high, note = bootstrap_ci(per_seed)
    return CellStats(
        mean=float(all_values.mean()),
        std=float(all_values.std()),
        n_values=int(all_values.size),
        seeds=tuple(int(s) for s in per_seed_series.index),
        per_seed=tuple(float(v) for v in per_seed),
        ci_low=low,
        ci_high=high,
        ci_note=note,
        iqm=float(sp_stats.trim_mean(per_seed, 0.25)),
    )


def bootstrap_ci(per_seed: np.ndarray) -> tuple[float | None, float | None, str]:
    """95% percentile-bootstrap interval of the mean of ``per_seed``; (None, None, why) when
    there are too few seeds."""
    per_seed = np.asarray(per_seed, dtype=np.float64)
    if per_seed.size < MIN_SEEDS_CI:
        return None, None, f"n/a ({per_seed.size} seed{'s' * (per_seed.size != 1)})"
    if np.ptp(per_seed) == 0:  # every seed equal: the interval is that value
        value = float(per_seed[0])
        return value, value, ""
    return _percentile_interval((per_seed,), np.mean)


def _percentile_interval(
    samples: tuple[np.ndarray, ...], statistic: object, **options: object
) -> tuple[float | None, float | None, str]:
    """The module's 95% percentile-bootstrap interval of ``statistic`` over ``samples``
    (fixed random state, so a report is reproducible)."""
    result = sp_stats.bootstrap(
        samples,
        statistic,
        confidence_level=CONFIDENCE,
        n_resamples=N_RESAMPLES,
        method="percentile",
        random_state=np.random.default_rng(BOOTSTRAP_SEED),
        vectorized=True,
        **options,
    )
    low, high = float(result.confidence_interval.low), float(result.confidence_interval.high)
    if not (math.isfinite(low) and math.isfinite(high)):
        return None, None, "n/a (degenerate resamples)"
    return low, high, ""


def compare(baseline: CellStats, candidate: CellStats) -> Comparison:
    """Two-sided Welch t-test of ``candidate``'s per-seed means against ``baseline``'s, and a
    bootstrap interval of the difference of seed means (:func:`difference_ci`)."""
    a = np.asarray(baseline.per_seed, dtype=np.float64)
    b = np.asarray(candidate.per_seed, dtype=np.float64)
    difference = float(b.mean() - a.mean())
    method = "Welch t-test on per-seed means"
    paired = tuple(baseline.seeds) == tuple(candidate.seeds)
    low, high, diff_note = difference_ci(a, b, paired=paired)
    interval = {"diff_low": low, "diff_high": high, "diff_note": diff_note, "paired": paired}
    if a.size < MIN_SEEDS_TEST or b.size < MIN_SEEDS_TEST:
        return Comparison(
            None, None, difference, method, "n/a (needs 2+ seeds in both)", **interval
        )
    if np.ptp(a) == 0 and np.ptp(b) == 0:
        return Comparison(
            None, None, difference, method, "n/a (no spread between seeds)", **interval
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # near-constant groups: NaN, handled
        result = sp_stats.ttest_ind(b, a, equal_var=False)
    p, t = float(result.pvalue), float(result.statistic)
    if not math.isfinite(p):
        return Comparison(None, None, difference, method, "n/a (test undefined)", **interval)
    return Comparison(p, t, difference, method, "", **interval)


def _mean_difference(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def difference_ci(
    baseline: np.ndarray, candidate: np.ndarray, *, paired: bool
) -> tuple[float | None, float | None, str]:
    """95% percentile-bootstrap interval of ``mean(candidate) - mean(baseline)`` over seeds.

    ``paired``: the two arrays are matched seed by seed (same seeds, same order) and the
    per-seed differences ``candidate[i] - baseline[i]`` are resampled (:func:`bootstrap_ci`);
    otherwise the two groups are resampled independently. (None, None, why) with fewer than
    :data:`MIN_SEEDS_CI` seeds in either group."""
    a = np.asarray(baseline, dtype=np.float64)
    b = np.asarray(candidate, dtype=np.float64)
    if a.size < MIN_SEEDS_CI or b.size < MIN_SEEDS_CI:
        return None, None, f"n/a (needs {MIN_SEEDS_CI}+ seeds in both)"
    if paired:
        if a.size != b.size:
            raise ValueError("a paired interval needs the same seeds in both groups")
        return bootstrap_ci(b - a)
    if np.ptp(a) == 0 and np.ptp(b) == 0:  # both constant: the difference is that value
        value = float(b[0] - a[0])
        return value, value, ""
    return _percentile_interval((b, a), _mean_difference, paired=False)


def wilson_interval(failures: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a proportion (for failure-rate bars when seeds are too few)."""
    if n <= 0:
        return math.nan, math.nan
    z = float(sp_stats.norm.ppf(0.5 + confidence / 2))
    p = failures / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def format_p(p: float | None, note: str = "") -> str:
    """``p = 0.012``, ``p < 0.001``, or the note (``n/a (...)``)."""
    if p is None:
        return note or "n/a"
    if p < 0.001:
        return "p < 0.001"
    return f"p = {p:.3f}"

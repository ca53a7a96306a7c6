"""The statistics behind every table cell: what the paper prints, and what the seeds support.

A cell summarises one metric of one post-processor on one task over ``seeds x rollouts``
values. The paper prints ``mean +/- std`` over all of them together; that std mixes two kinds
of variation (between seeds, the thing a reader wants to generalise over, and between rollouts
of one policy), so the report adds what treats the **seed** as the unit of replication (each
seed's rollouts averaged into one per-seed mean; Colas et al. 2018 on why the seed is the unit
and how few seeds resolve how little):

- descriptive, per arm: the per-seed means printed in full, their interquartile mean (IQM:
  ``scipy.stats.trim_mean(per_seed, 0.25)``, the mean of the middle half, robust to one seed
  far from the others) and a 95% percentile-bootstrap interval of the mean over seeds
  (``scipy.stats.bootstrap`` on the per-seed means, fixed random state so a report is
  reproducible): rliable's interval estimates (Agarwal et al. 2021, "Deep RL at the edge of the
  statistical precipice", IQM with a stratified bootstrap; one task per cell here, so the
  strata are the one task);
- against the task's baseline post-processor, **one procedure gives both the interval and the
  test** of the difference of seed means (:func:`t_comparison`), so "the interval excludes 0"
  and "p < 0.05" never disagree: the paired t interval and paired t-test on the per-seed
  differences when both groups have the same seeds (a lower-mesh run of seed k continues the
  identity run of seed k), Welch's t interval and test (Welch 1947; Welch-Satterthwaite df)
  for two independent groups otherwise. (The report once printed a paired percentile
  bootstrap interval beside an unpaired Welch test: two procedures, which disagreed, an
  interval excluding 0 beside p = 0.106; and a percentile bootstrap over 10 seeds undercovers,
  having neither the t quantile nor the n - 1 in the variance);
- across the comparisons of one table of one task, Holm's (1979) step-down adjusted p-values
  (:func:`holm`): a table tests every post x metric (x level), and some small p-values among
  nine or more are expected by chance.

With fewer than :data:`MIN_SEEDS_CI` seeds a bootstrap interval means nothing (3 seeds give 10
distinct resamples), and a t interval needs two seeds per group and some spread: those cases are
"n/a" with the reason, never a crash or a made-up number.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats as sp_stats

CONFIDENCE = 0.95
N_RESAMPLES = 9999
BOOTSTRAP_SEED = 0
MIN_SEEDS_CI = 3
MIN_SEEDS_TEST = 2
ALPHA = 1 - CONFIDENCE  # a p-value below it <=> the interval of the difference excludes 0
WELCH_METHOD = "Welch t on per-seed means"
PAIRED_METHOD = "paired t on per-seed differences"
SPREAD_RTOL = 1e-12  # a spread this small relative to the values is rounding, not variation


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
    """A post-processor's per-seed means against the baseline's: the difference of seed means,
    its 95% t interval and the two-sided t-test of 0, one procedure (:func:`t_comparison`)."""

    p_value: float | None
    statistic: float | None  # t
    difference: float  # candidate seed mean - baseline seed mean
    method: str  # WELCH_METHOD or PAIRED_METHOD
    note: str  # "" when the test ran, else why not
    # 95% t interval of ``difference`` (the test's own: excludes 0 <=> p < ALPHA); None where
    # the test is undefined (too few seeds, no spread)
    diff_low: float | None = None
    diff_high: float | None = None
    diff_note: str = ""  # "" when the interval exists, else why not
    paired: bool = False  # paired by seed (same seeds in both groups) or Welch
    df: float | None = None  # the t distribution's degrees of freedom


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
    """``candidate``'s per-seed means against ``baseline``'s: the difference of seed means, its
    95% t interval and the two-sided t-test, one procedure (:func:`t_comparison`).

    **Paired** by seed when both groups have the same seeds (a lower-mesh run of seed k
    continues the identity run of seed k: the paired t interval and test on the per-seed
    differences), **Welch** otherwise (unequal variances, Welch-Satterthwaite df)."""
    a = np.asarray(baseline.per_seed, dtype=np.float64)
    b = np.asarray(candidate.per_seed, dtype=np.float64)
    paired = tuple(baseline.seeds) == tuple(candidate.seeds)
    return t_comparison(a, b, paired=paired)


def t_comparison(baseline: np.ndarray, candidate: np.ndarray, *, paired: bool) -> Comparison:
    """The 95% t interval of ``mean(candidate) - mean(baseline)`` and the two-sided t-test of
    0, from the same estimate, standard error and degrees of freedom, so the interval excludes
    0 exactly when p < ``1 - CONFIDENCE`` (up to rounding at the boundary).

    ``paired``: the arrays are matched seed by seed (same seeds, same order): the paired t on the
    per-seed differences, ``n - 1`` df (``scipy.stats.ttest_rel``). Otherwise Welch's t with the
    Welch-Satterthwaite df (``scipy.stats.ttest_ind(equal_var=False)``; Welch 1947).
    Degenerate cases have neither interval nor p-value, with the reason in ``note`` and
    ``diff_note``: fewer than :data:`MIN_SEEDS_TEST` seeds in a group, or no spread (every
    per-seed difference equal, or both groups constant: the standard error is 0 and a t
    interval would be a point the data do not justify)."""
    a = np.asarray(baseline, dtype=np.float64)
    b = np.asarray(candidate, dtype=np.float64)
    if paired and a.size != b.size:
        raise ValueError("a paired comparison needs the same seeds in both groups")
    difference = float(b.mean() - a.mean()) if a.size and b.size else math.nan
    method = PAIRED_METHOD if paired else WELCH_METHOD

    def undefined(why: str) -> Comparison:
        return Comparison(None, None, difference, method, why, diff_note=why, paired=paired)

    if a.size < MIN_SEEDS_TEST or b.size < MIN_SEEDS_TEST:
        return undefined(f"n/a (needs {MIN_SEEDS_TEST}+ seeds in both)")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return undefined("n/a (a value is not finite)")
    # spread below rounding of the values themselves is none (seed - 0.2 differs by 1e-16)
    tiny = SPREAD_RTOL * max(float(np.abs(a).max()), float(np.abs(b).max()))
    if paired:
        d = b - a
        difference = float(d.mean())
        if np.ptp(d) <= tiny:
            return undefined("n/a (the per-seed differences do not vary)")
        se = float(d.std(ddof=1)) / math.sqrt(d.size)
        df = float(d.size - 1)
    else:
        if np.ptp(a) <= tiny and np.ptp(b) <= tiny:
            return undefined("n/a (no spread between seeds)")
        va, vb = float(a.var(ddof=1)) / a.size, float(b.var(ddof=1)) / b.size
        se = math.sqrt(va + vb)
        if not se > 0:  # a spread that underflows
            return undefined("n/a (test undefined)")
        wa, wb = va / (va + vb), vb / (va + vb)  # Welch-Satterthwaite, scale-free
        df = 1.0 / (wa**2 / (a.size - 1) + wb**2 / (b.size - 1))
    if not (se > 0 and math.isfinite(se) and math.isfinite(df)):
        return undefined("n/a (test undefined)")
    t = difference / se
    p = float(2.0 * sp_stats.t.sf(abs(t), df))
    half = float(sp_stats.t.ppf(0.5 + CONFIDENCE / 2, df)) * se
    return Comparison(
        p,
        t,
        difference,
        method,
        "",
        diff_low=difference - half,
        diff_high=difference + half,
        paired=paired,
        df=df,
    )


def holm(p_values: Sequence[float | None]) -> list[float | None]:
    """Holm's (1979) step-down adjusted p-values of one family of tests, in the input order.

    The ``m`` p-values that exist (None: no test) are sorted, ``p_(i)`` becomes
    ``min(1, max_{j <= i} (m - j + 1) p_(j))``; rejecting where the adjusted p is below alpha
    controls the family-wise error rate at alpha under any dependence between the tests."""
    present = [(p, i) for i, p in enumerate(p_values) if p is not None and not math.isnan(p)]
    present.sort()
    m = len(present)
    out: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(present):
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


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

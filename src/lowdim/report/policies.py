"""The per-policy analysis: does a policy's dimension go with how often it fails?

Tables 1-4 compare post-processors (arms) by their seed means. The paper's claim is about
policies, though: a policy whose trajectory has a lower dimension should fail less under
noise and pushes. So here the unit is the **policy**, one ``(env, post, seed)``, all arms
pooled (10 seeds x 3 arms = 30 policies per task in the committed study), and everything is
read from the results store alone:

- per policy, the failure rate under each robustness disturbance at the level Table 4 shows
  first (the manifest's calibrated level; :func:`lowdim.report.tables._levels`), and the mean
  over its undisturbed episodes of every metric the store has (:func:`metrics`), plus the
  mesh-analysis cells and MFPT (:func:`~lowdim.report.reader.read_mesh_analyses`) where the
  store has that stage;
- per ``(env, disturbance, metric)``: Spearman's rank correlation rho of failure rate with the
  metric and its two-sided p-value (``scipy.stats.spearmanr``; ranks, because neither a
  dimension nor a failure rate need be linear in the other, and because a few policies far
  out would dominate a Pearson correlation over 30 points);
- a 95% bootstrap interval of rho over policies (:func:`bootstrap_rho`): the policies are
  resampled with replacement, rho recomputed, and the 2.5th and 97.5th percentiles taken
  (Efron & Tibshirani 1993, *An Introduction to the Bootstrap*, ch. 13). The percentile
  interval is transformation-respecting: it is the interval one would get after any monotone
  normalising transform of rho (Fisher's z, for a correlation) and back, without having to
  know the transform, which is why it is acceptable for a bounded, skewed statistic like rho
  near +-1; it is not bias-corrected (BCa would be, but its jackknife acceleration is unstable
  with the many tied failure rates of 0). The interval and the p-value answer different
  questions (the p-value: how surprising rho is if the two are independent; the interval: how
  rho varies over resampled sets of policies), so near p = 0.05 they can disagree; the report
  says rho's interval and p side by side;
- the **partial** Spearman correlation with the return partialled out
  (:func:`partial_spearman`): rank all three, then the partial Pearson correlation of the ranks
  ``r_xy.z = (r_xy - r_xz r_yz) / sqrt((1 - r_xz^2)(1 - r_yz^2))``, with a t-test on
  ``n - 3`` degrees of freedom (Conover 1999, *Practical Nonparametric Statistics*, 5.4). It
  asks whether the metric tells anything about failures beyond what the return tells: a fast
  gait can both fail more and read a higher dimension.

**Degenerate policies** (:func:`degenerate_reasons`) are named, not averaged in silently: a
policy *fell* when any undisturbed episode failed (terminated early), and is *still* when its
mean ``still`` share (the share of steps that barely move the normalised state) exceeds
:data:`STILL_LIMIT` (it stands or lies still). Such a policy reads a low dimension for that
reason alone, so the table is computed twice: over all policies and over the others.
Stores written before ``still`` existed lack it; degeneracy is then from falls only, and the
report says so. ``revisit_scale > 0`` marks an episode whose trajectory comes back to its own
states (a converged, exactly periodic gait); :func:`revisit_summary` tests per arm whether the
policies that revisit are the ones with the low lower mesh dimension.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats as sp_stats

from lowdim._text import markdown_safe
from lowdim.report.reader import POSTS, Store, read_mesh_analyses
from lowdim.report.tables import METRIC_LABELS, ROBUSTNESS_DISTURBANCES, _levels

MESH_METRICS = ("mesh_cells", "mesh_mfpt")
"""From the mesh-analysis files: cells of the reachable mesh and its MFPT (one box size)."""
_ORDER = ("lower", "upper", "correlation", "mle", "madogram", "variogram")


def estimator_metrics() -> tuple[str, ...]:
    """The dimension estimators the report's "does a lower dimension go with fewer failures?"
    sentences are about: every registered one (:mod:`lowdim.dims.registry`), the built-ins in
    the report's row order, a plugin's after them."""
    from lowdim.dims.registry import estimator_names

    names = estimator_names()
    return (*(n for n in _ORDER if n in names), *(n for n in names if n not in _ORDER))


def metrics() -> tuple[str, ...]:
    """The undisturbed per-episode metrics correlated with failure, in the report's order."""
    return (*estimator_metrics(), "return")


def _label(metric: str) -> str:
    own = {"mesh_cells": "Mesh cells", "mesh_mfpt": "Mesh MFPT"}
    return own.get(metric) or METRIC_LABELS.get(metric, metric)


STILL_LIMIT = 0.5
"""A policy whose mean ``still`` share exceeds this stands or lies still more than it moves."""
N_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95
MIN_POLICIES = 5
"""Fewer policies than this give no rank correlation worth printing (n/a)."""
SUBSETS = ("all", "non-degenerate")
CSV_COLUMNS = [
    "env", "disturbance", "metric", "subset", "n", "rho", "rho_low", "rho_high", "p",
    "partial_rho", "partial_p",
]  # fmt: skip


@dataclass
class Policies:
    """One task's policies: ``frame`` is indexed by ``(post, seed)`` and holds the metric
    means (:func:`metrics`, :data:`MESH_METRICS` where present), ``fail_<disturbance>`` per
    disturbance analysed, ``still`` and ``revisiting`` where the store has them, and
    ``degenerate`` (``""``, ``"fell"``, ``"still"`` or ``"fell, still"``)."""

    env: str
    frame: pd.DataFrame
    levels: dict[str, tuple[str, float]]  # disturbance -> (level kind, level)
    metrics: list[str]  # the metric columns present, in report order
    mesh_box: float | None = None  # the box size the mesh columns are at
    has_still: bool = False
    has_revisit: bool = False

    @property
    def degenerate(self) -> pd.Series:
        return self.frame["degenerate"] != ""


@dataclass
class PolicyAnalysis:
    """The per-policy analysis of a store: one :class:`Policies` per task and the long table
    (:data:`CSV_COLUMNS`, the ``per_policy.csv``)."""

    policies: list[Policies]
    table: pd.DataFrame
    notes: list[str] = field(default_factory=list)


def _means(rows: pd.DataFrame) -> pd.DataFrame:
    """Per-policy mean of each metric: ``(post, seed)`` x metric."""
    return rows.pivot_table(index=["post", "seed"], columns="metric", values="value")


def degenerate_reasons(undisturbed: pd.DataFrame) -> pd.Series:
    """``(post, seed) -> reason`` from one task's undisturbed rows: ``"fell"`` when any
    episode failed, ``"still"`` when the mean ``still`` share exceeds :data:`STILL_LIMIT`,
    both joined by ``", "``, ``""`` for a policy that is neither."""
    means = _means(undisturbed)
    falls = undisturbed[undisturbed["metric"] == "failed"].groupby(["post", "seed"])["value"]
    fell = falls.max().reindex(means.index).fillna(0.0) > 0
    still = means["still"] > STILL_LIMIT if "still" in means else pd.Series(False, means.index)
    reasons = [
        ", ".join(name for name, flag in (("fell", f), ("still", s)) if flag)
        for f, s in zip(fell, still.fillna(False), strict=True)
    ]
    return pd.Series(reasons, index=means.index, name="degenerate")


def _mesh_columns(store: Store, env: str) -> tuple[pd.DataFrame | None, float | None]:
    """Mesh cells and MFPT per policy at the finest box size every analysed policy of ``env``
    has (a finer mesh has more structure; one shared size keeps the policies comparable)."""
    before = list(store.notes)
    rows = read_mesh_analyses(store)
    store.notes[:] = list(dict.fromkeys([*before, *store.notes]))  # Table 5 read them too
    mine = [r for r in rows or [] if r.env == env and r.error is None and r.box_size is not None]
    if not mine:
        return None, None
    boxes = [{r.box_size for r in mine if (r.post, r.seed) == k} for k in _keys(mine)]
    shared = set.intersection(*boxes)
    if not shared:
        return None, None
    box = min(shared)
    frame = pd.DataFrame(
        [(r.post, r.seed, float(r.cells), r.mfpt_mesh) for r in mine if r.box_size == box],
        columns=["post", "seed", "mesh_cells", "mesh_mfpt"],
    )
    return frame.groupby(["post", "seed"]).first(), box


def _keys(rows: list) -> list[tuple[str, int]]:
    return list(dict.fromkeys((r.post, r.seed) for r in rows))


def _failure_rates(store: Store, env: str) -> tuple[pd.DataFrame, dict[str, tuple[str, float]]]:
    """``fail_<disturbance>`` per policy at the first level Table 4 lists (calibrated first)."""
    rows = store.results
    rows = rows[(rows["env"] == env) & (rows["metric"] == "failed")]
    columns: dict[str, pd.Series] = {}
    levels: dict[str, tuple[str, float]] = {}
    for dist in ROBUSTNESS_DISTURBANCES:
        found = _levels(store, env, dist)
        at = rows[rows["disturbance"] == dist]
        if not found or at.empty:
            continue
        kind, level = found[0]
        at = at[np.isclose(at["level"], level)]
        if at.empty:
            continue
        columns[f"fail_{dist}"] = at.groupby(["post", "seed"])["value"].mean()
        levels[dist] = (kind, level)
    return pd.DataFrame(columns), levels


def task_policies(store: Store, env: str) -> Policies | None:
    """The policies of ``env`` with everything the analysis needs, or None when the store
    has no robustness rows or no undisturbed evaluation for it."""
    rates, levels = _failure_rates(store, env)
    rows = store.results
    undisturbed = rows[(rows["env"] == env) & (rows["disturbance"] == "none")]
    if rates.empty or undisturbed.empty:
        return None
    means = _means(undisturbed)
    present = [m for m in metrics() if m in means and means[m].notna().any()]
    frame = means[present].join(rates, how="inner")
    mesh, box = _mesh_columns(store, env)
    if mesh is not None:
        frame = frame.join(mesh, how="left")
        present += [m for m in MESH_METRICS if frame[m].notna().any()]
    has_still = "still" in means
    has_revisit = "revisit_scale" in means
    if has_still:
        frame["still"] = means["still"]
    if has_revisit:
        frame["revisiting"] = _revisiting(undisturbed).reindex(frame.index)
    frame["degenerate"] = degenerate_reasons(undisturbed).reindex(frame.index).fillna("")
    order = {p: i for i, p in enumerate(POSTS)}
    frame = frame.sort_index(key=lambda ix: ix.map(order) if ix.name == "post" else ix)
    return Policies(env, frame, levels, present, box, has_still, has_revisit)


def _revisiting(undisturbed: pd.DataFrame) -> pd.Series:
    """A policy revisits when at least half its undisturbed episodes come back to their own
    states (``revisit_scale > 0``): its gait converged to a cycle, not one lucky episode."""
    scale = undisturbed[undisturbed["metric"] == "revisit_scale"]
    return (scale["value"] > 0).groupby([scale["post"], scale["seed"]]).mean() >= 0.5


MIN_OFF_MODE = 3
"""A side on which fewer policies than this differ from its most common value (17 policies
that never fail beside one that does) gives no rank correlation: rho would be that one
policy's rank, and its bootstrap interval an artefact of whether a resample holds it."""


def _usable(*sides: np.ndarray) -> bool:
    """Enough pairs, and enough spread on every side, for a rank correlation to mean much."""
    if sides[0].size < MIN_POLICIES:
        return False
    for values in sides:
        _, counts = np.unique(values, return_counts=True)
        if values.size - counts.max() < MIN_OFF_MODE:
            return False
    return True


def spearman(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Spearman's rho and its two-sided p-value (``scipy.stats.spearmanr``); NaN for fewer
    than :data:`MIN_POLICIES` pairs or a side with under :data:`MIN_OFF_MODE` policies off
    its most common value."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not _usable(x, y):
        return math.nan, math.nan
    result = sp_stats.spearmanr(x, y)
    return float(result.statistic), float(result.pvalue)


def _rowwise_pearson(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a - a.mean(axis=1, keepdims=True)
    b = b - b.mean(axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):  # a constant resample: NaN, dropped
        return (a * b).sum(axis=1) / np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))


def bootstrap_rho(
    x: np.ndarray, y: np.ndarray, *, n_resamples: int = N_RESAMPLES, seed: int = BOOTSTRAP_SEED
) -> tuple[float, float]:
    """95% percentile-bootstrap interval of Spearman's rho over the pairs (the policies),
    from a fixed-seed generator so a report is reproducible. Resamples in which one side is
    constant have no rho and are left out; NaN where :func:`spearman` is."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not _usable(x, y):
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, x.size, size=(n_resamples, x.size))
    rho = _rowwise_pearson(sp_stats.rankdata(x[pick], axis=1), sp_stats.rankdata(y[pick], axis=1))
    rho = rho[np.isfinite(rho)]
    if rho.size < n_resamples / 2:  # mostly constant resamples: no interval worth printing
        return math.nan, math.nan
    tail = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(rho, [tail, 100 - tail])
    return float(low), float(high)


def partial_spearman(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[float, float]:
    """Spearman correlation of ``x`` and ``y`` with ``z`` partialled out, and its two-sided
    p-value (t on ``n - 3`` degrees of freedom); NaN where undefined (where :func:`spearman`
    is, for any pair of the three, or ``z`` a monotone function of ``x`` or ``y``)."""
    x, y, z = (np.asarray(v, dtype=float) for v in (x, y, z))
    n = x.size
    if not _usable(x, y, z):
        return math.nan, math.nan
    rx, ry, rz = (sp_stats.rankdata(v) for v in (x, y, z))
    r = np.corrcoef([rx, ry, rz])
    r_xy, r_xz, r_yz = r[0, 1], r[0, 2], r[1, 2]
    denominator = (1 - r_xz**2) * (1 - r_yz**2)
    if denominator <= 1e-12:
        return math.nan, math.nan
    partial = float(np.clip((r_xy - r_xz * r_yz) / math.sqrt(denominator), -1.0, 1.0))
    if abs(partial) == 1.0:
        return partial, 0.0
    t = partial * math.sqrt((n - 3) / (1 - partial**2))
    return partial, float(2 * sp_stats.t.sf(abs(t), n - 3))


def _record(policies: Policies, dist: str, metric: str, subset: str) -> dict[str, object]:
    frame = policies.frame
    if subset == "non-degenerate":
        frame = frame[~policies.degenerate]
    columns = [f"fail_{dist}", metric] + ([] if metric == "return" else ["return"])
    data = frame[columns]
    if metric == "mesh_mfpt":  # an infinite MFPT (never fails) is the longest: ranked last
        data = data.replace(np.inf, np.finfo(float).max)
    data = data.replace([np.inf, -np.inf], np.nan).dropna()
    y, x = data[f"fail_{dist}"].to_numpy(), data[metric].to_numpy()
    rho, p = spearman(x, y)
    low, high = bootstrap_rho(x, y)
    partial = (math.nan, math.nan)
    if metric != "return":
        partial = partial_spearman(x, y, data["return"].to_numpy())
    return dict(
        env=policies.env, disturbance=dist, metric=metric, subset=subset, n=len(data),
        rho=rho, rho_low=low, rho_high=high, p=p, partial_rho=partial[0], partial_p=partial[1],
    )  # fmt: skip


def per_policy_table(policies: Policies) -> pd.DataFrame:
    """One task's rows of ``per_policy.csv``: every (disturbance, metric, subset)."""
    records = [
        _record(policies, dist, metric, subset)
        for dist in policies.levels
        for metric in policies.metrics
        for subset in SUBSETS
    ]
    return pd.DataFrame.from_records(records, columns=CSV_COLUMNS)


def analyse(store: Store) -> PolicyAnalysis | None:
    """The per-policy analysis of every task with robustness rows, or None when the store has
    none (the report then has no per-policy section)."""
    found = [p for p in (task_policies(store, env) for env in store.envs) if p is not None]
    if not found:
        return None
    table = pd.concat([per_policy_table(p) for p in found], ignore_index=True)
    return PolicyAnalysis(found, table)


def degenerate_list(policies: Policies) -> pd.DataFrame:
    """The degenerate policies of one task: post, seed, reason, return and lower mesh dim."""
    frame = policies.frame[policies.degenerate]
    wanted = [c for c in ("degenerate", "return", "lower", "still") if c in frame]
    return frame[wanted].reset_index()


def revisit_summary(policies: Policies) -> pd.DataFrame | None:
    """Per arm: policies whose gait revisits its own states, and the mean lower mesh dimension
    of revisiting and of non-revisiting policies (None without ``revisit_scale``)."""
    frame = policies.frame
    if not policies.has_revisit or "lower" not in frame:
        return None
    rows = []
    for post, sub in frame.groupby(level="post", sort=False):
        revisits = sub["revisiting"].fillna(False).astype(bool)
        rows.append(
            dict(
                post=post,
                policies=len(sub),
                revisiting=int(revisits.sum()),
                lower_revisiting=_mean_or_nan(sub.loc[revisits, "lower"]),
                lower_other=_mean_or_nan(sub.loc[~revisits, "lower"]),
            )
        )
    return pd.DataFrame(rows)


def _mean_or_nan(values: pd.Series) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(values.mean()) if len(values) else math.nan


# --- Markdown -------------------------------------------------------------------------------


def _num(value: float, signed: bool = True) -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value:+.2f}" if signed else f"{value:.2f}"


def _p(value: float) -> str:
    if not math.isfinite(value):
        return "p n/a"
    return "p < 0.001" if value < 0.001 else f"p = {value:.3f}"


def _cell(row: pd.Series) -> str:
    if not math.isfinite(row["rho"]):
        return "n/a"
    return f"{_num(row['rho'])} [{_num(row['rho_low'])}, {_num(row['rho_high'])}]"


def _grid(policies: Policies, table: pd.DataFrame, subset: str) -> list[str]:
    """Rows metric, columns disturbance, cells ``rho [low, high]``."""
    dists = list(policies.levels)
    mine = table[(table["env"] == policies.env) & (table["subset"] == subset)]
    n = int(mine["n"].max()) if len(mine) else 0
    lines = [f"| {subset} (up to {n} policies) | " + " | ".join(dists) + " |"]
    lines.append("|---|" + "---|" * len(dists))
    for metric in policies.metrics:
        cells = []
        for dist in dists:
            row = mine[(mine["metric"] == metric) & (mine["disturbance"] == dist)]
            cells.append(_cell(row.iloc[0]) if len(row) else "n/a")
        lines.append(f"| {metric_label(policies, metric)} | " + " | ".join(cells) + " |")
    return lines


def metric_label(policies: Policies, metric: str) -> str:
    """The report's name of ``metric`` (mesh metrics with their box size)."""
    label = _label(metric)
    if metric in MESH_METRICS and policies.mesh_box is not None:
        label += f" (box {policies.mesh_box:g})"
    return label


VERDICT_KEY = (
    "*yes*: the interval lies above 0 (a lower value, fewer failures); *reverse*: below 0 "
    "(a lower value, more failures); *unresolved*: it includes 0. A verdict whose test "
    "disagrees at 0.05 is marked *(p disagrees)*."
)


def _verdict(row: pd.Series) -> str:
    """The answer to "does a lower dimension go with fewer failures?" for one correlation:
    decided by the interval, with the test's p beside it and any disagreement marked."""
    if not math.isfinite(row["rho"]):
        return f"n/a (under {MIN_OFF_MODE} policies off the most common failure rate or value)"
    low, high, p = row["rho_low"], row["rho_high"], row["p"]
    above, below = math.isfinite(low) and low > 0, math.isfinite(high) and high < 0
    answer = "yes" if above else "reverse" if below else "unresolved"
    disagrees = bool((above or below) == (p > 0.05))
    return f"{answer}{' (p disagrees)' * disagrees} ({_cell(row)}, {_p(p)})"


def _sentences(policies: Policies, table: pd.DataFrame) -> list[str]:
    mine = table[table["env"] == policies.env]
    lines = []
    for metric in (m for m in estimator_metrics() if m in policies.metrics):
        parts = []
        for dist in policies.levels:
            pick = mine[(mine["metric"] == metric) & (mine["disturbance"] == dist)]
            every = pick[pick["subset"] == "all"].iloc[0]
            kept = pick[pick["subset"] == "non-degenerate"].iloc[0]
            parts.append(
                f"{dist}: {_verdict(every)}, non-degenerate {_verdict(kept)}, "
                f"return partialled out {_num(every['partial_rho'])} ({_p(every['partial_p'])})"
            )
        lines.append(f"- **{_label(metric)}**: " + "; ".join(parts) + ".")
    return lines


def _degenerate_lines(policies: Policies) -> list[str]:
    found = degenerate_list(policies)
    lines = []
    if not policies.has_still:
        lines.append(
            "This store has no `still` metric (written before it existed): degenerate "
            "policies here are those that fell only."
        )
        lines.append("")
    if found.empty:
        return [*lines, "No degenerate policy (none fell undisturbed or stood still)."]
    lines += ["Degenerate policies (left out of the non-degenerate table):", ""]
    lines += ["| policy | reason | return | lower mesh dim. |", "|---|---|---:|---:|"]
    for _, r in found.iterrows():
        ret = f"{r['return']:.0f}" if "return" in r and math.isfinite(r["return"]) else "n/a"
        lower = _num(r["lower"], signed=False) if "lower" in r else "n/a"
        name = f"{markdown_safe(policies.env)}/{r['post']}/seed{r['seed']}"
        lines.append(f"| {name} | {r['degenerate']} | {ret} | {lower} |")
    return lines


def _revisit_lines(policies: Policies) -> list[str]:
    summary = revisit_summary(policies)
    if summary is None:
        return ["No `revisit_scale` metric in this store: converged gaits are not tested."]
    lines = [
        "Converged gaits (a policy revisits when at least half its undisturbed episodes come "
        "back to their own states, `revisit_scale > 0`): is a low lower mesh dimension that "
        "of an exact cycle?",
        "",
        "| post | revisiting policies | lower mesh dim., revisiting | lower mesh dim., others |",
        "|---|---:|---:|---:|",
    ]
    for _, r in summary.iterrows():
        lines.append(
            f"| {r['post']} | {r['revisiting']}/{r['policies']} | "
            f"{_num(r['lower_revisiting'], False)} | {_num(r['lower_other'], False)} |"
        )
    return lines


def _levels_line(policies: Policies) -> str:
    shown = ", ".join(f"{d} {lv:.3g} ({kind})" for d, (kind, lv) in policies.levels.items())
    return f"Failure rates at: {shown}; metrics: means over each policy's undisturbed episodes."


def markdown(analysis: PolicyAnalysis, figures: dict[str, str] | None = None) -> str:
    """The report's "Per-policy analysis" section (``figures``: env -> image file name)."""
    lines = [
        "## Per-policy analysis",
        "",
        "One point per policy (task, post-processor, seed; all arms pooled). Cells: Spearman's "
        "rho of the failure rate with the metric, and its 95% percentile-bootstrap interval "
        f"over policies ({N_RESAMPLES} resamples). Positive rho: a higher value, more "
        "failures. The CSV adds the p-value (`scipy.stats.spearmanr`) and the partial "
        "Spearman rho with the return partialled out (its p from a t-test on n - 3 degrees of "
        "freedom). Degenerate policies (fell undisturbed, or a mean `still` share above "
        f"{STILL_LIMIT:g}) read a low dimension because they stopped, not because of their "
        "gait; the second table leaves them out. n/a: fewer than "
        f"{MIN_OFF_MODE} policies off the most common failure rate (or metric value), where "
        "rho would be one or two policies' ranks.",
        "",
    ]
    for policies in analysis.policies:
        count = len(analysis.table[analysis.table["env"] == policies.env])
        env = markdown_safe(policies.env)  # a gym: id is the user's text
        lines += [f"### {env}", "", _levels_line(policies), ""]
        lines += [*_grid(policies, analysis.table, "all"), ""]
        lines += [*_grid(policies, analysis.table, "non-degenerate"), ""]
        lines += ["Does a lower dimension go with fewer failures? " + VERDICT_KEY, ""]
        lines += [*_sentences(policies, analysis.table), ""]
        lines.append(
            f"This task's table holds {count} correlations: at 0.05 about {count / 20:.0f} "
            "small p-values are expected by chance alone."
        )
        lines += ["", *_degenerate_lines(policies), "", *_revisit_lines(policies), ""]
        if figures and policies.env in figures:
            image = figures[policies.env]
            lines += [f"![{env} per-policy scatter]({image})", ""]
    lines.append("CSV: [per_policy.csv](per_policy.csv)")
    return "\n".join(lines) + "\n"

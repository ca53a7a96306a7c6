"""The paper's Tables 1-4 from ``results.csv``: one long DataFrame per table, then Markdown.

Every table is built the same way (pandas does the grouping): select the rows of one
disturbance (and level), group by ``(env, post, metric)``, summarise each group with
:func:`lowdim.report.stats.cell_stats`, compare each post-processor's per-seed means with the
task's baseline (:func:`~lowdim.report.stats.compare`) and put the paper's number beside it
(:mod:`lowdim.report.paper_numbers`). The long frame is what goes to CSV (one row per cell,
every number the Markdown shows and more); the Markdown has two parts per table: the paper's
layout (``ours (paper ...)`` per cell) and a statistics block (per-seed means, their
interquartile mean, the seed bootstrap interval, and against the baseline the difference of
seed means with its t interval and the p-value of the same t-test, paired by seed or Welch,
and that p-value Holm-adjusted across the comparisons of the table's task).

- Table 1 (``tab:mesh``, noiseless) and Table 2 (the same under the ``table2`` noise): lower
  and upper mesh dimension and return of each task's baseline and the mesh post-processors.
  The baseline is identity, and madogram on Hopper (the paper's footnote).
- Table 3 (``tab:dims``): variogram, madogram, lower mesh dimension and return of identity and
  the variational post-processors, against identity.
- Table 4 (``tab:robust``): failure rates under action noise, observation noise and pushes at
  the level the manifest's robustness study calibrated (baseline near 20% failures), and at
  the paper's level where the store has it.
- Table 5 (beyond the paper), from ``DIR/mesh_analysis`` instead of results.csv:
  per task, box size and post-processor (the baseline and lower-mesh), the cells of the
  reachable mesh under pushes and its MFPT, beside the Monte Carlo MFPT, with a t-test (paired
  by seed or Welch) of "lower-mesh needs fewer cells" and "lower-mesh survives longer" on the
  per-seed values.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from lowdim._text import markdown_safe
from lowdim.analysis.metastability import MIN_INFORMATIVE_CELLS
from lowdim.disturbance_registry import (
    DISTURBANCE_REGISTRY,
    PAPER_PUSH_RATE,
    REGISTERED_DISTURBANCES,
    ByDisturbance,
    paper_failure_rates,
    paper_level,
)
from lowdim.disturbance_registry import paper_level as registered_paper_level
from lowdim.postprocess import posts_in_table
from lowdim.report import paper_numbers as paper
from lowdim.report.reader import POSTS, MeshAnalysisRow, Store, read_mesh_analyses
from lowdim.report.stats import (
    PAIRED_METHOD,
    WELCH_METHOD,
    CellStats,
    Comparison,
    cell_stats,
    compare,
    format_p,
    holm,
)


class _MetricLabels(Mapping[str, str]):
    """Each metric's label: the return's, the failure rate's and every registered estimator's
    (:mod:`lowdim.dims.registry`, read at each use so a plugin's estimator has its label)."""

    def _all(self) -> dict[str, str]:
        from lowdim.dims.registry import estimators

        found = {name: e.label or name for name, e in estimators().items()}
        return {**found, "return": "Return", "failed": "Failure rate"}

    def __getitem__(self, name: str) -> str:
        return self._all()[name]

    def __iter__(self):
        return iter(self._all())

    def __len__(self) -> int:
        return len(self._all())


METRIC_LABELS: Mapping[str, str] = _MetricLabels()
DISTURBANCE_LABELS = ByDisturbance("label")
"""Table 4's label of each registered disturbance's level (:mod:`lowdim.disturbance_registry`)."""
ROBUSTNESS_DISTURBANCES = REGISTERED_DISTURBANCES
"""Table 4's disturbances, in its order: every registered one (a live view)."""

CSV_COLUMNS = [
    "table",
    "env",
    "post",
    "baseline",
    "metric",
    "disturbance",
    "level",
    "level_kind",
    "n_seeds",
    "n_values",
    "mean",
    "std",
    "ci_low",
    "ci_high",
    "ci_note",
    "seeds",
    "per_seed",
    "p_value",
    "t_statistic",
    "diff_vs_baseline",
    "test_note",
    "paper_mean",
    "paper_std",
    "paper_level",
    "diff_ci_low",
    "diff_ci_high",
    "iqm",
    "p_holm",  # p_value Holm-adjusted across the comparisons of the table's env (_with_holm)
    "test_method",  # stats.WELCH_METHOD or stats.PAIRED_METHOD
    "t_df",  # the t-test's (and interval's) degrees of freedom
]
HOLM_FAMILY = ("env",)
"""A Holm family: every comparison of one table on one task (posts x metrics x levels)."""


@dataclass
class Table:
    """One report table: its long frame (the CSV) and its Markdown."""

    key: str  # file stem: table1, table2, ...
    title: str
    frame: pd.DataFrame  # CSV_COLUMNS
    markdown: str


def baseline_post(env: str, posts: Sequence[str]) -> str:
    """The post-processor ``env``'s mesh post-processors are compared with (paper Table 1):
    identity, Hopper madogram; the first present one when that one is missing."""
    wanted = paper.BASELINE_POST.get(paper.task_of(env), "identity")  # the task registry's
    if wanted in posts:
        return wanted
    return "identity" if "identity" in posts else posts[0]


def fmt_value(metric: str, value: float | None) -> str:
    """Returns as whole numbers, dimensions and rates with two decimals (as the paper)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.0f}" if metric == "return" else f"{value:.2f}"


def fmt_cell(metric: str, mean: float, std: float | None) -> str:
    if std is None or (isinstance(std, float) and math.isnan(std)):
        return fmt_value(metric, mean)
    return f"{fmt_value(metric, mean)} ± {fmt_value(metric, std)}"


def fmt_ci(metric: str, cell: CellStats) -> str:
    if cell.ci_low is None or cell.ci_high is None:
        return cell.ci_note
    return f"[{fmt_value(metric, cell.ci_low)}, {fmt_value(metric, cell.ci_high)}]"


def _row(
    table: str,
    env: str,
    post: str,
    base: str,
    metric: str,
    disturbance: str,
    level: float | None,
    level_kind: str,
    cell: CellStats,
    test: Comparison | None,
    paper_cell: paper.Cell | None,
    paper_level: float | None = None,
) -> dict[str, object]:
    return {
        "table": table,
        "env": env,
        "post": post,
        "baseline": base,
        "metric": metric,
        "disturbance": disturbance,
        "level": level,
        "level_kind": level_kind,
        "n_seeds": len(cell.seeds),
        "n_values": cell.n_values,
        "mean": cell.mean,
        "std": cell.std,
        "ci_low": cell.ci_low,
        "ci_high": cell.ci_high,
        "ci_note": cell.ci_note,
        "seeds": " ".join(str(s) for s in cell.seeds),
        "per_seed": " ".join(repr(v) for v in cell.per_seed),
        "p_value": None if test is None else test.p_value,
        "t_statistic": None if test is None else test.statistic,
        "diff_vs_baseline": None if test is None else test.difference,
        "test_note": "baseline" if test is None else test.note,
        "paper_mean": None if paper_cell is None else paper_cell[0],
        "paper_std": None if paper_cell is None else paper_cell[1],
        "paper_level": paper_level,
        "diff_ci_low": None if test is None else test.diff_low,
        "diff_ci_high": None if test is None else test.diff_high,
        "iqm": cell.iqm,
        "p_holm": None,  # filled per family by _with_holm
        "test_method": "" if test is None else test.method,
        "t_df": None if test is None else test.df,
    }


def _with_holm(
    frame: pd.DataFrame,
    pairs: Sequence[tuple[str, str]] = (("p_value", "p_holm"),),
    family: Sequence[str] = HOLM_FAMILY,
) -> pd.DataFrame:
    """``frame`` with each ``(p column, adjusted column)`` pair's Holm-adjusted p-values, one
    family per ``family`` group (default :data:`HOLM_FAMILY`: every comparison of the table on
    one task; several p columns of one row, as Table 5's cells and MFPT tests, join the same
    family)."""
    frame = frame.copy()
    for column in {adjusted for _, adjusted in pairs}:
        frame[column] = pd.Series([None] * len(frame), index=frame.index, dtype=object)
    for _, group in frame.groupby(list(family), sort=False):
        slots = [(index, p_col, adj) for p_col, adj in pairs for index in group.index]
        raw = [
            None if _missing(frame.at[i, p_col]) else float(frame.at[i, p_col])
            for i, p_col, _ in slots
        ]
        for (index, _, adjusted), value in zip(slots, holm(raw), strict=True):
            frame.at[index, adjusted] = value
    for column in {adjusted for _, adjusted in pairs}:
        frame[column] = pd.to_numeric(frame[column])
    return frame


def _cells(rows: pd.DataFrame, metrics: Sequence[str]) -> dict[tuple[str, str, str], CellStats]:
    """``(env, post, metric) -> CellStats`` of ``rows`` (pandas groupby, one group per cell)."""
    rows = rows[rows["metric"].isin(metrics)]
    return {
        (str(env), str(post), str(metric)): cell_stats(group[["seed", "value"]])
        for (env, post, metric), group in rows.groupby(["env", "post", "metric"], sort=False)
    }


def _dims_table(
    store: Store,
    key: str,
    title: str,
    disturbance: str,
    metrics: Sequence[str],
    paper_table: paper.PaperTable,
    choose_posts: Callable[[str, list[str]], tuple[str, list[str]]],
    caption: str = "",
) -> Table:
    """Tables 1-3 and 6: per task, a baseline and the posts ``choose_posts`` picks, over
    ``metrics``; ``caption`` says how to read them (the estimators' known biases)."""
    rows = store.results[store.results["disturbance"] == disturbance]
    cells = _cells(rows, metrics)
    records: list[dict[str, object]] = []
    layout: list[tuple[str, str, str]] = []  # (env, post, baseline) in display order
    for env in store.envs:
        present = [p for p in POSTS if any((env, p, m) in cells for m in metrics)]
        if not present:
            continue
        base, posts = choose_posts(env, present)
        if base not in present:
            continue
        # one level per disturbance here (none: 0; table2: the action std)
        level = float(rows.loc[rows["env"] == env, "level"].iloc[0])
        for post in [base] + [p for p in posts if p != base and p in present]:
            layout.append((env, post, base))
            for metric in metrics:
                cell = cells.get((env, post, metric))
                if cell is None:
                    continue
                base_cell = cells.get((env, base, metric))
                test = None if post == base or base_cell is None else compare(base_cell, cell)
                records.append(
                    _row(
                        key,
                        env,
                        post,
                        base,
                        metric,
                        disturbance,
                        level,
                        "",
                        cell,
                        test,
                        paper.paper_cell(paper_table, env, post, metric),
                    )
                )
    frame = _with_holm(pd.DataFrame.from_records(records, columns=CSV_COLUMNS))
    show_paper = bool(paper_table)
    markdown = _dims_markdown(title, frame, layout, metrics, caption, show_paper)
    return Table(key, title, frame, markdown)


def _dims_markdown(
    title: str,
    frame: pd.DataFrame,
    layout: list[tuple[str, str, str]],
    metrics: Sequence[str],
    caption: str = "",
    show_paper: bool = True,
) -> str:
    if frame.empty:
        return f"### {title}\n\nNo rows for this table in results.csv.\n"
    by_cell = {(r.env, r.post, r.metric): r for r in frame.itertuples(index=False)}
    lines = [f"### {title}", ""] + ([caption, ""] if caption else [])
    head = ["Environment", "Post-processor"] + [METRIC_LABELS[m] for m in metrics]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for env, post, base in layout:
        cells = []
        for metric in metrics:
            r = by_cell.get((env, post, metric))
            if r is None:
                cells.append("")
                continue
            ours = fmt_cell(metric, r.mean, r.std)
            if not show_paper:
                cells.append(ours)
                continue
            theirs = (
                "paper -"
                if _missing(r.paper_mean)
                else "paper " + fmt_cell(metric, r.paper_mean, _none(r.paper_std))
            )
            cells.append(f"{ours} ({theirs})")
        label = f"{post} (baseline)" if post == base else post
        lines.append(f"| {env} | {label} | " + " | ".join(cells) + " |")
    lines += ["", f"Statistics over seeds (the unit of replication). {STATS_CAPTION}", ""]
    head = [
        "Environment",
        "Post-processor",
        "Metric",
        "Per-seed means",
        "IQM",
        "95% CI",
        "vs baseline",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for env, post, base in layout:
        for metric in metrics:
            r = by_cell.get((env, post, metric))
            if r is None:
                continue
            lines.append(
                f"| {env} | {post} | {METRIC_LABELS[metric]} | {_per_seed_text(metric, r)} | "
                f"{_iqm_text(metric, r)} | {_ci_text(metric, r)} | {_test_text(metric, r, base)} |"
            )
    return "\n".join(lines) + "\n"


def _finite(value: object) -> float | None:
    """A number from the manifest, or None when it is not a finite int or float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _missing(value: object) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _none(value: object) -> float | None:
    return None if _missing(value) else float(value)  # type: ignore[arg-type]


def _per_seed_text(metric: str, r: object) -> str:
    seeds = str(r.seeds).split()  # type: ignore[attr-defined]
    values = [float(v) for v in str(r.per_seed).split()]  # type: ignore[attr-defined]
    return ", ".join(f"s{s}: {fmt_value(metric, v)}" for s, v in zip(seeds, values, strict=True))


def _ci_text(metric: str, r: object) -> str:
    low, high = _none(r.ci_low), _none(r.ci_high)  # type: ignore[attr-defined]
    if low is None or high is None:
        return str(r.ci_note)  # type: ignore[attr-defined]
    return f"[{fmt_value(metric, low)}, {fmt_value(metric, high)}]"


def _iqm_text(metric: str, r: object) -> str:
    return fmt_value(metric, _none(getattr(r, "iqm", None)))


def _test_text(metric: str, r: object, base: str) -> str:
    """``-0.20 [-0.33, -0.08], paired p = 0.070, Holm p = 0.420``: the difference of seed
    means, its 95% t interval (left out when there is none), the p-value of the same t-test
    (paired or Welch; or why there is none) and that p-value Holm-adjusted over the table's
    comparisons on the task."""
    if r.post == base:  # type: ignore[attr-defined]
        return "(baseline)"
    diff = _none(r.diff_vs_baseline)  # type: ignore[attr-defined]
    sign = "+" if diff is not None and diff >= 0 else ""
    shown = "" if diff is None else f"{sign}{fmt_value(metric, diff)}"
    low = _none(getattr(r, "diff_ci_low", None))
    high = _none(getattr(r, "diff_ci_high", None))
    if shown and low is not None and high is not None:
        shown += f" [{fmt_value(metric, low)}, {fmt_value(metric, high)}]"
    shown += ", " if shown else ""
    p = _none(r.p_value)  # type: ignore[attr-defined]
    if p is None:
        return shown + format_p(None, str(r.test_note))  # type: ignore[attr-defined]
    kind = "paired " if getattr(r, "test_method", "") == PAIRED_METHOD else "Welch "
    shown += kind + format_p(p)
    adjusted = _none(getattr(r, "p_holm", None))
    return shown + ("" if adjusted is None else f", Holm {format_p(adjusted)}")


STATS_CAPTION = (
    "*IQM*: the interquartile mean of the per-seed means (the mean of their middle half). "
    "*vs baseline*: the difference of seed means from the baseline's, its 95% t interval and "
    "the p-value of the same two-sided t-test (*paired*: on the per-seed differences, when "
    "both have the same seeds; *Welch*: two independent groups), so the interval excludes 0 "
    "exactly when p < 0.05; *Holm*: that p-value adjusted (Holm 1979) over every comparison "
    "of this table on the task."
)


MESH_CAPTION = (
    "How to read the mesh dimensions (lowdim bench estimators, docs/estimators.md: sets of "
    "known dimension drawn like rollouts, 17 coordinates, ~10 samples per period): the lower "
    "mesh dimension is within 0.1 on attractors lying in a flat subspace (Henon, Lorenz, "
    "Rossler) but overestimates sets curved through many coordinates, by +0.27 on a limit "
    "cycle and +1.85 on a 2-torus at 800 states (+0.18 and +0.35 at 10,000), and 1% noise "
    "adds up to +0.6; compare it between policies, do not read it as a gait's dimension. The "
    "upper mesh dimension errs by +1.7 to +7.8 on every set: only the upper end of a bracket. "
    "Table 6, where present, has the correlation dimension, within 0.05 on the limit cycle, "
    "Henon, Lorenz and Sierpinski at every length (0.09 on Henon with 1% noise at 10,000)."
)
VARIATION_CAPTION = (
    "How to read the variation estimators (docs/estimators.md): the madogram and variogram "
    "measure the roughness of the time series (the graph's dimension; exact on fractional "
    "Brownian motion), not the dimension of the set of states. On smooth orbits sampled like "
    "rollouts they read 1.2-1.4 whatever the set's dimension (a 3-torus 1.21, a limit cycle "
    "1.38), so a lower value means a smoother trajectory, not fewer dimensions explored."
)
SET_CAPTION = (
    "Beyond the paper. The correlation dimension (Grassberger-Procaccia with a Theiler window) "
    "is the most accurate estimator of the validation suite (docs/estimators.md): within 0.05 "
    "on a limit cycle, Henon, Lorenz and Sierpinski at 800-10,000 states with or without 1% "
    "noise (+0.09 once), but +0.40 on a 2-torus at 800 states and +0.7 to +1.2 on a 3-torus. "
    "The MLE (Levina-Bickel, MacKay-Ghahramani correction) is nearly as close on clean data "
    "and 0.1-0.2 higher with noise. Both are dimensions of the set of states after the "
    "transient, like the mesh ones."
)


def table1(store: Store) -> Table:
    return _dims_table(
        store,
        "table1",
        "Table 1: mesh dimensions and returns after training (noiseless)",
        "none",
        ("lower", "upper", "return"),
        paper.TABLE1,
        lambda env, present: (baseline_post(env, present), list(posts_in_table("mesh"))),
        MESH_CAPTION,
    )


def table2(store: Store) -> Table:
    return _dims_table(
        store,
        "table2",
        "Table 2: mesh dimensions and returns under noise (action std 0.01, observation std 0.001)",
        "table2",
        ("lower", "upper", "return"),
        paper.TABLE2,
        lambda env, present: (baseline_post(env, present), list(posts_in_table("mesh"))),
        MESH_CAPTION,
    )


def table3(store: Store) -> Table:
    return _dims_table(
        store,
        "table3",
        "Table 3: variation dimensions, lower mesh dimension and return (noiseless)",
        "none",
        ("variogram", "madogram", "lower", "return"),
        paper.TABLE3,
        lambda env, present: ("identity", list(posts_in_table("variation"))),
        VARIATION_CAPTION,
    )


def table6(store: Store) -> Table | None:
    """Beyond the paper: the correlation and maximum-likelihood dimensions (closer to the
    truth at these lengths than the mesh dimensions, docs/estimators.md) of the baseline and
    the set-dimension posts; None for a store written before those metrics existed."""
    from lowdim.dims.registry import estimators

    set_metrics = [name for name, e in estimators().items() if e.group == "set"]
    if not store.results["metric"].isin(set_metrics).any():
        return None
    return _dims_table(
        store,
        "table6",
        "Table 6 (beyond the paper): correlation and maximum-likelihood dimensions (noiseless)",
        "none",
        (*set_metrics, "lower", "return"),
        {},
        lambda env, present: (baseline_post(env, present), list(posts_in_table("set"))),
        SET_CAPTION,
    )


def arm_dimensions(store: Store) -> Table:
    """Every arm against its task's baseline on the lower mesh, correlation and MLE dimensions
    (noiseless): whether each estimator sees an arm's policies as lower-dimensional (what
    ``lowdim findings`` reads). One Holm family per task and estimator: the arms' comparisons
    on one dimension."""
    from lowdim.dims.registry import estimators

    set_metrics = [name for name, e in estimators().items() if e.group == "set"]
    present = set(store.results["metric"])
    metrics = ("lower", *(m for m in set_metrics if m in present))
    table = _dims_table(
        store,
        "arm_dimensions",
        "Every arm's dimensions against the baseline (noiseless)",
        "none",
        metrics,
        {},
        lambda env, posts: (baseline_post(env, posts), posts),
    )
    table.frame = _with_holm(table.frame, family=(*HOLM_FAMILY, "metric"))
    return table


def _levels(store: Store, env: str, disturbance: str) -> list[tuple[str, float]]:
    """``(kind, level)`` rows of Table 4 for one task and disturbance: the manifest's
    calibrated level, then the paper's; every level in the store when neither is known."""
    rows = store.results
    rows = rows[(rows["env"] == env) & (rows["disturbance"] == disturbance)]
    present = np.unique(rows["level"].to_numpy())
    cal = store.robustness().get(env, {}).get(disturbance)
    wanted: list[tuple[str, float]] = []
    if cal is not None:
        wanted.append(("calibrated", float(cal["level"])))
    paper_level = None
    if cal is not None and isinstance(cal.get("paper_level"), int | float):
        paper_level = float(cal["paper_level"])
    if paper_level is None:
        paper_level = registered_paper_level(paper.task_of(env), disturbance)
    if paper_level is not None:
        wanted.append(("paper", paper_level))
    found = [
        (k, float(present[np.isclose(present, v)][0]))
        for k, v in wanted
        if np.isclose(present, v).any()
    ]
    if cal is None and not found:
        found = [("measured", float(v)) for v in present]
    # one row per level: a calibrated level equal to the paper's is listed once
    unique: list[tuple[str, float]] = []
    for kind, level in found:
        if not any(np.isclose(level, u) for _, u in unique):
            unique.append((kind, level))
    return unique


def _paper_failure_rate(env: str, disturbance: str, post: str, baseline: str) -> float | None:
    """The paper's Table 4 failure rate of ``post`` (the registry's,
    :mod:`lowdim.disturbance_registry`): its identity column for the ``baseline`` (Hopper's is
    madogram), its lower-mesh one for lower-mesh, else None."""
    rates = paper_failure_rates(paper.task_of(env), disturbance)
    if rates is None:
        return None
    if post == baseline:
        return float(rates[0])
    return float(rates[1]) if post == "lower-mesh" else None


def table4(store: Store) -> Table:
    key, title = "table4", "Table 4: failure rates under noise and pushes"
    rows = store.results[
        store.results["disturbance"].isin(list(ROBUSTNESS_DISTURBANCES))
        & (store.results["metric"] == "failed")
    ]
    records: list[dict[str, object]] = []
    for env in store.envs:
        for disturbance in ROBUSTNESS_DISTURBANCES:
            cal = store.robustness().get(env, {}).get(disturbance, {})
            for kind, level in _levels(store, env, disturbance):
                at = rows[
                    (rows["env"] == env)
                    & (rows["disturbance"] == disturbance)
                    & np.isclose(rows["level"], level)
                ]
                if at.empty:
                    continue
                cells = _cells(at, ("failed",))
                present = [p for p in POSTS if (env, p, "failed") in cells]
                base = str(cal.get("baseline_post", "")) or baseline_post(env, present)
                if base not in present:
                    base = baseline_post(env, present)
                for post in [base] + [p for p in present if p != base]:
                    cell = cells[(env, post, "failed")]
                    test = None if post == base else compare(cells[(env, base, "failed")], cell)
                    rate = _paper_failure_rate(env, disturbance, post, base)
                    records.append(
                        _row(
                            key,
                            env,
                            post,
                            base,
                            "failed",
                            disturbance,
                            level,
                            kind,
                            cell,
                            test,
                            None if rate is None else (rate, None),
                            paper_level(paper.task_of(env), disturbance),
                        )
                    )
    frame = _with_holm(pd.DataFrame.from_records(records, columns=CSV_COLUMNS))
    return Table(key, title, frame, _robust_markdown(title, frame, store))


def _robust_markdown(title: str, frame: pd.DataFrame, store: Store) -> str:
    lines = [f"### {title}", ""]
    if frame.empty:
        names = "/".join(ROBUSTNESS_DISTURBANCES)
        return "\n".join(lines) + f"No robustness rows ({names}) in results.csv.\n"
    lines.append(
        "Failure rate ± std over seeds x rollouts; *IQM*: the interquartile mean of the "
        "per-seed rates; the 95% CI is over per-seed rates; *vs baseline*: the difference of "
        "the mean per-seed rate from the baseline's, its 95% t interval and the p-value of the "
        "same t-test on the per-seed rates (*paired* by seed when both have the same seeds, "
        "else *Welch*): the interval excludes 0 exactly when p < 0.05; *Holm*: that p-value "
        "adjusted over every disturbance, level and post of the task. *calibrated*: the "
        "level where the baseline failed about 20% of the time in this store's robustness "
        "study; *paper*: the paper's level. The paper's number is its own failure rate at its "
        "own (calibrated) level."
    )
    lines.append("")
    head = [
        "Environment",
        "Disturbance",
        "Level",
        "Post-processor",
        "Failure rate",
        "Per-seed rates",
        "IQM",
        "95% CI",
        "vs baseline",
        "Paper",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in frame.itertuples(index=False):
        level = f"{r.level:g} ({r.level_kind})"
        paper_text = "-"
        if not _missing(r.paper_mean):
            paper_text = f"{r.paper_mean:.2f} at {r.paper_level:g}"
            if DISTURBANCE_REGISTRY[r.disturbance].needs_torso:
                paper_text += f" (rate {PAPER_PUSH_RATE:g})"
        post = f"{r.post} (baseline)" if r.post == r.baseline else r.post
        lines.append(
            f"| {r.env} | {DISTURBANCE_LABELS[r.disturbance]} | {level} | {post} | "
            f"{fmt_cell('failed', r.mean, r.std)} | {_per_seed_text('failed', r)} | "
            f"{_iqm_text('failed', r)} | {_ci_text('failed', r)} | "
            f"{_test_text('failed', r, r.baseline)} | {paper_text} |"
        )
    cal_lines = []
    # The manifest is the store's text: its env and disturbance keys are known names (checked by
    # Store.robustness), its numbers are shown only when finite, and a baseline that is not a
    # known post-processor is shown as escaped text.
    for env, by_dist in store.robustness().items():
        for dist, cal in by_dist.items():
            probes = cal.get("probes")
            n_probes = len(probes) if isinstance(probes, list) else "?"
            rate = _finite(cal.get("baseline_failure_rate"))
            rate_text = f"{rate:.2f}" if rate is not None else "?"
            conv = cal.get("converged")
            post = cal.get("baseline_post", "?")
            post_text = post if post in POSTS else markdown_safe(post, 40)
            target, tolerance = _finite(cal.get("target")), _finite(cal.get("tolerance"))
            cal_lines.append(
                f"- {env}, {dist}: level {float(cal['level']):g}, baseline "
                f"({post_text}) failure rate {rate_text} after {n_probes} probes (target "
                f"{'?' if target is None else f'{target:g}'} ± "
                f"{'?' if tolerance is None else f'{tolerance:g}'}"
                f"{'' if conv is not False else ', NOT converged'})"
            )
    if cal_lines:
        lines += ["", "Calibration (manifest `robustness`):", "", *cal_lines]
    return "\n".join(lines) + "\n"


TABLE5_COLUMNS = [
    "table",
    "env",
    "box_size",
    "post",
    "baseline",
    "pushes",
    "magnitude",
    "samples_per_cell",
    "section",
    "n_seeds",
    "seeds",
    "cells_mean",
    "cells_per_seed",
    "capped_seeds",
    "unresolved_seeds",
    "uninformative_seeds",  # fewer than MIN_INFORMATIVE_CELLS cells
    "mfpt_mesh_mean",
    "mfpt_mesh_per_seed",
    "mfpt_mc_mean",
    "mfpt_mc_per_seed",
    "mfpt_mc_ci_per_seed",
    "errors",
    "cells_diff_vs_baseline",
    "cells_p_value",
    "cells_test_note",
    "mfpt_diff_vs_baseline",
    "mfpt_p_value",
    "mfpt_test_note",
    "cells_p_holm",  # Holm over every cells and MFPT test of the task (_with_holm)
    "mfpt_p_holm",
]
TABLE5_HOLM = (("cells_p_value", "cells_p_holm"), ("mfpt_p_value", "mfpt_p_holm"))
MIN_SEEDS_TABLE5 = 3
"""Seeds each group needs before Table 5 tests a difference (as the other tables' intervals)."""


def _fmt_steps(value: float | None) -> str:
    if value is None:
        return "n/a"
    return "∞" if math.isinf(value) else f"{value:.3g}" if value < 100 else f"{value:.0f}"


def _seed_test(
    base: list[float],
    cand: list[float],
    base_seeds: Sequence[int] | None = None,
    cand_seeds: Sequence[int] | None = None,
) -> Comparison:
    """:func:`~lowdim.report.stats.compare` on per-seed values; n/a with fewer than
    :data:`MIN_SEEDS_TABLE5` seeds or an infinite value (a mesh from which no failure is
    reachable). ``base_seeds``/``cand_seeds`` (the seeds of the values, in order) pair the test
    and its interval by seed when they are the same; without them the groups are treated as
    independent (Welch)."""
    difference = float(np.mean(cand) - np.mean(base)) if base and cand else math.nan
    method = WELCH_METHOD
    if len(base) < MIN_SEEDS_TABLE5 or len(cand) < MIN_SEEDS_TABLE5:
        return Comparison(None, None, difference, method, "n/a (needs 3+ seeds in both)")
    if not all(math.isfinite(v) for v in base + cand):
        return Comparison(None, None, difference, method, "n/a (an infinite MFPT)")
    if (
        base_seeds is None
        or cand_seeds is None
        or len(set(base_seeds)) != len(base)
        or len(set(cand_seeds)) != len(cand)
    ):  # unknown (or repeated) seeds: never paired, every value its own seed
        base_seeds, cand_seeds = range(len(base)), range(len(base), len(base) + len(cand))
    stats = [
        cell_stats(pd.DataFrame({"seed": list(seeds), "value": v}))
        for seeds, v in ((base_seeds, base), (cand_seeds, cand))
    ]
    return compare(stats[0], stats[1])


def _claim(what: str, test: Comparison, wanted_sign: int, p_holm: float | None = None) -> str:
    """ "fewer cells: supported by the seeds (paired p = ..., Holm p = ...)" and its
    variants."""
    if test.p_value is None:
        return f"{what}: {test.note}"
    kind = "paired" if test.method == PAIRED_METHOD else "Welch"
    ps = f"{kind} {format_p(test.p_value)}"
    ps += "" if p_holm is None else f", Holm {format_p(p_holm)}"
    if math.isfinite(test.difference) and np.sign(test.difference) != wanted_sign:
        return f"{what}: no, the other way ({ps})"
    if test.p_value < 0.05:
        return f"{what}: supported by the seeds ({ps})"
    return f"{what}: not supported by the seeds ({ps})"


def table5(store: Store) -> Table | None:
    """Table 5 from the store's mesh-analysis files, or None (with a note in ``store.notes``)
    when the store has none."""
    rows = read_mesh_analyses(store)
    title = "Table 5 (beyond the paper): mesh-based metastability"
    if not rows:
        store.notes.append(
            f"{title}: the store has no mesh-analysis results (set [mesh_analysis] enabled = "
            "true in the config and run lowdim reproduce again with the same settings)"
        )
        return None
    envs = list(dict.fromkeys([*store.envs, *(r.env for r in rows)]))
    records: list[dict[str, object]] = []
    notes: list[str] = []
    for env in envs:
        mine = [r for r in rows if r.env == env]
        posts = [p for p in POSTS if any(r.post == p for r in mine)]
        if not posts:
            continue
        base = baseline_post(env, posts)
        for what, values in (
            ("push magnitudes (N)", {r.magnitude for r in mine}),
            ("samples per cell", {r.samples_per_cell for r in mine}),
            ("sections", {r.section for r in mine}),
        ):
            if len(values) > 1:  # e.g. a store resumed after a default changed
                known = sorted(v for v in values if v is not None)
                shown = ", ".join(v if isinstance(v, str) else f"{v:g}" for v in known)
                notes.append(f"{env}: the files mix {what} ({shown}); the rows pool them")
        errors = {p: [r for r in mine if r.post == p and r.error is not None] for p in posts}
        boxes = sorted({r.box_size for r in mine if r.box_size is not None})
        for box in boxes:
            groups: dict[str, list[MeshAnalysisRow]] = {
                p: sorted(
                    (r for r in mine if r.post == p and r.box_size == box), key=lambda r: r.seed
                )
                for p in posts
            }
            for post in [base] + [p for p in posts if p != base]:
                group = groups[post]
                if not group and not errors[post]:
                    continue
                cells = [float(r.cells) for r in group]  # type: ignore[arg-type]
                mfpt = [float(r.mfpt_mesh) for r in group]  # type: ignore[arg-type]
                mc = [r.mc_mean for r in group if r.mc_mean is not None]
                cells_test = mfpt_test = None
                if post != base:
                    base_group = groups.get(base, [])
                    seeds = ([r.seed for r in base_group], [r.seed for r in group])
                    cells_test = _seed_test([float(r.cells) for r in base_group], cells, *seeds)  # type: ignore[arg-type]
                    mfpt_test = _seed_test([float(r.mfpt_mesh) for r in base_group], mfpt, *seeds)  # type: ignore[arg-type]
                first = (group or errors[post])[0]
                records.append(
                    {
                        "table": "table5",
                        "env": env,
                        "box_size": box,
                        "post": post,
                        "baseline": base,
                        "pushes": first.pushes,
                        "magnitude": first.magnitude,
                        "samples_per_cell": first.samples_per_cell,
                        "section": first.section,
                        "n_seeds": len(group),
                        "seeds": " ".join(str(r.seed) for r in group),
                        "cells_mean": float(np.mean(cells)) if cells else None,
                        "cells_per_seed": " ".join(str(r.cells) for r in group),
                        "capped_seeds": " ".join(str(r.seed) for r in group if r.capped),
                        "unresolved_seeds": " ".join(str(r.seed) for r in group if not r.resolved),
                        "uninformative_seeds": " ".join(
                            str(r.seed) for r in group if (r.cells or 0) < MIN_INFORMATIVE_CELLS
                        ),
                        "mfpt_mesh_mean": float(np.mean(mfpt)) if mfpt else None,
                        "mfpt_mesh_per_seed": " ".join(repr(v) for v in mfpt),
                        "mfpt_mc_mean": float(np.mean(mc)) if mc else None,
                        "mfpt_mc_per_seed": " ".join(repr(v) for v in mc),
                        "mfpt_mc_ci_per_seed": " ".join(
                            f"{r.mc_low!r}:{r.mc_high!r}" for r in group if r.mc_mean is not None
                        ),
                        "errors": " | ".join(f"seed {r.seed}: {r.error}" for r in errors[post]),
                        "cells_diff_vs_baseline": None
                        if cells_test is None
                        else cells_test.difference,
                        "cells_p_value": None if cells_test is None else cells_test.p_value,
                        "cells_test_note": "baseline" if cells_test is None else cells_test.note,
                        "mfpt_diff_vs_baseline": None
                        if mfpt_test is None
                        else mfpt_test.difference,
                        "mfpt_p_value": None if mfpt_test is None else mfpt_test.p_value,
                        "mfpt_test_note": "baseline" if mfpt_test is None else mfpt_test.note,
                        "_group": group,
                        "_tests": (cells_test, mfpt_test),
                    }
                )
            for post in posts:
                for r in errors[post] if box == boxes[0] else []:
                    error = markdown_safe(r.error)  # the file's own text
                    notes.append(f"{env} {post} seed {r.seed}: not analysed ({error})")
    frame = pd.DataFrame.from_records(records, columns=[*TABLE5_COLUMNS, "_group", "_tests"])
    frame = _with_holm(frame, TABLE5_HOLM)
    markdown = _table5_markdown(title, frame, notes)
    return Table("table5", title, frame[TABLE5_COLUMNS], markdown)


def _table5_markdown(title: str, frame: pd.DataFrame, notes: list[str]) -> str:
    lines = [f"### {title}", ""]
    if frame.empty:
        return "\n".join([*lines, "No policy could be analysed:", "", *[f"- {n}" for n in notes]])
    first = frame.iloc[0]
    magnitude = "" if _missing(first["magnitude"]) else f" of {float(first['magnitude']):g} N"
    m = int(first["samples_per_cell"])
    section = str(first["section"])
    unit = "section steps"
    if section.startswith("time "):
        unit = f"section steps of {section.split()[1]} control steps (a time section)"
    samples = (
        ""
        if m == 1
        else f", each cell's transitions averaged over its states ({m} a cell on average), drawn "
        "by how often the chain itself visits them before failure and shared among the cells "
        "by how much each moves the MFPT"
    )
    lines.append(
        "From `mesh_analysis/` (`lowdim reproduce`'s optional stage; `lowdim.analysis`): each "
        "policy's reachable mesh of its Poincare section under "
        f"{int(first['pushes'])} pushes{magnitude}, with failure absorbing. *Cells*: the mesh "
        f"at the box size (normalised units){samples}; *mesh MFPT*: the chain's expected "
        f"{unit} to failure from the undisturbed run's cells (what Monte Carlo measures); "
        "*Monte Carlo*: the same pushed map run without the mesh, with its exact 95% "
        "interval. ≥: the mesh hit max_cells (its MFPT is a lower bound and its cells the "
        "cap). ?: unresolved, the mesh's rows cover fewer failures than min_failures (their "
        "transitions over the MFPT) within max_transitions (a policy that long-lived needs "
        "about min_failures x MFPT section steps), so its MFPT is a guess, mostly too long. "
        "Fewer cells at the same box size is the low-dimensional policy's promise; a mesh "
        "MFPT far above Monte Carlo says the boxes are still too coarse. ¹: fewer than "
        f"{MIN_INFORMATIVE_CELLS} cells, an uninformative mesh: with one cell its MFPT is a "
        "geometric survival time that agrees with Monte Carlo by construction (a smaller box "
        "size gives the mesh structure)."
    )
    lines.append("")
    head = [
        "Environment",
        "Box size",
        "Post-processor",
        "Cells (mean)",
        "Cells per seed",
        "Mesh MFPT (mean)",
        "Mesh MFPT per seed",
        "Monte Carlo MFPT per seed [95% CI]",
    ]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in frame.to_dict("records"):
        group: list[MeshAnalysisRow] = r["_group"]
        capped = any(g.capped for g in group)
        mark = "≥" if capped else ""
        cells = ", ".join(
            f"s{g.seed}: {'≥' if g.capped else ''}{g.cells}"
            f"{'¹' if (g.cells or 0) < MIN_INFORMATIVE_CELLS else ''}"
            for g in group
        )
        mfpts = ", ".join(
            f"s{g.seed}: {'≥' if g.capped else ''}{_fmt_steps(g.mfpt_mesh)}"
            f"{'' if g.resolved else '?'}"
            for g in group
        )
        mc = ", ".join(
            f"s{g.seed}: {_fmt_steps(g.mc_mean)} [{_fmt_steps(g.mc_low)}, {_fmt_steps(g.mc_high)}]"
            for g in group
            if g.mc_mean is not None
        )
        post = f"{r['post']} (baseline)" if r["post"] == r["baseline"] else r["post"]
        cells_mean = "n/a" if _missing(r["cells_mean"]) else f"{mark}{r['cells_mean']:.0f}"
        mfpt_mean = (
            "n/a" if _missing(r["mfpt_mesh_mean"]) else f"{mark}{_fmt_steps(r['mfpt_mesh_mean'])}"
        )
        lines.append(
            f"| {r['env']} | {r['box_size']:g} | {post} | {cells_mean} | {cells or '-'} | "
            f"{mfpt_mean} | {mfpts or '-'} | {mc or '-'} |"
        )
    claims = []
    for r in frame.to_dict("records"):
        cells_test, mfpt_test = r["_tests"]
        if cells_test is None:
            continue
        cells_claim = _claim("fewer cells", cells_test, -1, _none(r["cells_p_holm"]))
        mfpt_claim = _claim("longer mesh MFPT", mfpt_test, 1, _none(r["mfpt_p_holm"]))
        claims.append(
            f"- {r['env']}, box size {r['box_size']:g}, {r['post']} against {r['baseline']}: "
            f"{cells_claim}; {mfpt_claim} (t-tests on per-seed values; Holm over the task's "
            "tests)"
        )
    if claims:
        lines += ["", *claims]
    if notes:
        lines += ["", *[f"- {n}" for n in notes]]
    return "\n".join(lines) + "\n"


def all_tables(store: Store) -> list[Table]:
    """Tables 1-4 of ``store``, in the paper's order, then Table 5 when the store has the
    mesh-analysis stage and Table 6 when it has the correlation and MLE dimensions."""
    tables = [table1(store), table2(store), table3(store), table4(store)]
    return tables + [t for t in (table5(store), table6(store)) if t is not None]

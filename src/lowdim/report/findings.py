"""The study's answer on one page: ``lowdim findings STORE... --out docs/findings.md``.

The report of one store (:mod:`lowdim.report.writer`) holds every table of one task; this page
asks the paper's one question of all of them together -- *does a post-processor that lowers
the trajectory's fractional dimension make the policy fail less under noise and pushes?* -- and
answers it twice, from the committed files alone:

1. **By arm** (paper Table 4): each post-processor's failure rate against the baseline's
   (identity; Hopper: madogram) at the calibrated disturbance levels, as the difference of
   per-seed means with the t interval and test of one procedure and Holm's adjustment over the
   task's table (:mod:`lowdim.report.stats`); beside it, whether the arm lowered its lower mesh
   dimension at all (Table 1).
2. **By policy** (:mod:`lowdim.report.policies`): Spearman's rho of failure rate with each
   estimator over every policy of a task, with and without the degenerate ones.

Then what is not resolved and what would resolve it: for each unresolved arm comparison, the
seeds a paired t-test would need for 80% power at the difference and spread observed (the
noncentral t; Cohen 1988, ch. 2), which is the honest size of the next study.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats as sp_stats

from lowdim.report import policies as per_policy
from lowdim.report.reader import Store, load_store
from lowdim.report.tables import METRIC_LABELS, arm_dimensions, table4

COMMAND = (
    "lowdim findings docs/results/HalfCheetah docs/results/Hopper docs/results/Walker2d "
    "--out docs/findings.md"
)
"""The command that regenerates the committed page (``make findings``)."""
ALPHA = 0.05
POWER = 0.8
MAX_SEEDS = 1000
"""Seeds needed beyond this are reported as "more than 1000": no practical study."""
DISTURBANCES = ("action", "obs", "push")
DIMENSION_METRICS = {"lower": "lower mesh dim.", "correlation": "correlation dim.", "mle": "MLE"}
"""The dimensions each arm is compared on: the paper's, and the two that read a gait right."""
PAPER_CLAIM = (
    "The paper (Section 4, Table 4) reports that policies trained with the lower mesh "
    "dimension post-processor fail less often than the identity (Hopper: madogram) policies "
    "under action noise, observation noise and pushes, and concludes that the modified agents "
    '"are more robust to noise and push disturbances in general for the systems we examined".'
)


@dataclass
class TaskFindings:
    """One task's evidence: its arm comparisons and its per-policy analysis."""

    env: str
    store: Store
    arms: pd.DataFrame  # one row per (post, disturbance) at the calibrated level
    dimension: pd.DataFrame  # one row per (post, metric): lower mesh, correlation, MLE vs baseline
    policies: per_policy.Policies | None
    table: pd.DataFrame | None  # per_policy rows of this task


def seeds_for_power(
    differences: Sequence[float], alpha: float = ALPHA, power: float = POWER
) -> int | None:
    """The fewest seeds at which a two-sided paired t-test at ``alpha`` has ``power`` to
    resolve a true mean difference equal to the mean of ``differences`` with their spread
    (None when it cannot be estimated: fewer than 2 values or no spread; ``MAX_SEEDS + 1``
    past :data:`MAX_SEEDS`)."""
    d = np.asarray(differences, dtype=np.float64)
    if d.size < 2 or not np.all(np.isfinite(d)):
        return None
    sd = float(np.std(d, ddof=1))
    mean = float(np.mean(d))
    if not sd > 1e-12 * abs(mean) or mean == 0:  # constant up to rounding: no spread
        return None
    effect = abs(mean) / sd
    if effect > 50:  # two seeds resolve it; the noncentral t is not finite out there
        return 2
    for n in range(2, MAX_SEEDS + 1):
        df = n - 1
        crit = sp_stats.t.ppf(1 - alpha / 2, df)
        shift = effect * math.sqrt(n)
        achieved = sp_stats.nct.sf(crit, df, shift) + sp_stats.nct.cdf(-crit, df, shift)
        if achieved >= power:
            return n
    return MAX_SEEDS + 1


def _values(text: object) -> list[float]:
    return [float(v) for v in str(text).split()] if isinstance(text, str) else []


def _paired_differences(row: pd.Series, base: pd.Series) -> list[float]:
    """Per-seed candidate minus baseline over the seeds both have."""
    mine = dict(zip(_values(row["seeds"]), _values(row["per_seed"]), strict=False))
    theirs = dict(zip(_values(base["seeds"]), _values(base["per_seed"]), strict=False))
    return [mine[s] - theirs[s] for s in sorted(set(mine) & set(theirs))]


def _comparisons(frame: pd.DataFrame, metric: str) -> pd.DataFrame:
    """The candidate rows of ``frame`` (one table of one task) for ``metric`` with their
    baseline's mean and the seeds a next study would need."""
    rows = frame[(frame["metric"] == metric)]
    if "level_kind" in rows:
        rows = rows[rows["level_kind"] != "paper"]
    out = []
    for _, row in rows.iterrows():
        if row["post"] == row["baseline"]:
            continue
        base = rows[
            (rows["post"] == row["baseline"])
            & (rows["disturbance"] == row["disturbance"])
            & (rows["level"] == row["level"])
        ]
        if base.empty:
            continue
        b = base.iloc[0]
        need = seeds_for_power(_paired_differences(row, b))
        out.append({**row.to_dict(), "baseline_mean": b["mean"], "seeds_needed": need})
    return pd.DataFrame(out)


def task_findings(root: str | Path) -> list[TaskFindings]:
    """The evidence of every task of one store."""
    store = load_store(root)
    arms = _comparisons(table4(store).frame, "failed")
    frame = arm_dimensions(store).frame
    dims = pd.concat([_comparisons(frame, m) for m in DIMENSION_METRICS], ignore_index=True)
    analysis = per_policy.analyse(store)
    found = []
    for env in store.envs:
        mine = None if analysis is None else [p for p in analysis.policies if p.env == env]
        table = None if analysis is None else analysis.table[analysis.table["env"] == env]
        found.append(
            TaskFindings(
                env=env,
                store=store,
                arms=arms[arms["env"] == env] if not arms.empty else arms,
                dimension=dims[dims["env"] == env] if not dims.empty else dims,
                policies=mine[0] if mine else None,
                table=table,
            )
        )
    return found


# --- the page ---------------------------------------------------------------------------------


def _num(value: object, digits: int = 2) -> str:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return "n/a"
    return "n/a" if not math.isfinite(number) else f"{number:+.{digits}f}"


def _p(value: object) -> str:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return "n/a"
    if not math.isfinite(number):
        return "n/a"
    return "< 0.001" if number < 0.001 else f"{number:.3f}"


def _resolved(row: pd.Series) -> bool:
    p = row.get("p_holm")
    return isinstance(p, float) and math.isfinite(p) and p < ALPHA


def _arm_cell(row: pd.Series) -> str:
    if not math.isfinite(float(row.get("diff_vs_baseline", math.nan))):
        return "n/a"
    return (
        f"{_num(row['diff_vs_baseline'])} [{_num(row['diff_ci_low'])}, "
        f"{_num(row['diff_ci_high'])}], Holm p {_p(row['p_holm'])}"
        + (" **resolved**" if _resolved(row) else "")
    )


def _arms_table(task: TaskFindings) -> list[str]:
    arms = task.arms
    if arms.empty:
        return ["No arm comparison: the store has no robustness rows."]
    posts = list(dict.fromkeys(arms["post"]))
    head = "| arm (vs " + str(arms.iloc[0]["baseline"]) + ") |"
    head += "".join(f" {label} |" for label in DIMENSION_METRICS.values())
    head += "".join(f" {d} failure rate |" for d in DISTURBANCES)
    lines = [head, "|" + "---|" * (1 + len(DIMENSION_METRICS) + len(DISTURBANCES))]
    dims = task.dimension
    for post in posts:
        cells = []
        for metric in DIMENSION_METRICS:
            dim = dims[(dims["post"] == post) & (dims["metric"] == metric)] if len(dims) else dims
            cells.append(_arm_cell(dim.iloc[0]) if not dim.empty else "n/a")
        for dist in DISTURBANCES:
            row = arms[(arms["post"] == post) & (arms["disturbance"] == dist)]
            cells.append(_arm_cell(row.iloc[0]) if not row.empty else "n/a")
        lines.append(f"| {post} | " + " | ".join(cells) + " |")
    levels = arms.drop_duplicates("disturbance").set_index("disturbance")["level"]
    lines += [
        "",
        "Each cell: the arm's mean over seeds minus the baseline's, its 95% t interval and the "
        "Holm-adjusted p (one family per task and column: the arms' comparisons on one "
        "dimension, or on the failure rates of the table); "
        "dimensions of the undisturbed evaluation rollouts, failure rates at the calibrated "
        "levels (" + ", ".join(f"{d} {levels[d]:.3g}" for d in DISTURBANCES if d in levels) + ").",
    ]
    return lines


def _policy_table(task: TaskFindings) -> list[str]:
    table = task.table
    if table is None or table.empty or task.policies is None:
        return ["No per-policy analysis: the store has no robustness rows."]
    lines = [
        "| estimator | "
        + " | ".join(f"{d} (all) | {d} (non-degenerate)" for d in DISTURBANCES)
        + " |",
        "|---|" + "---|" * (2 * len(DISTURBANCES)),
    ]
    for metric in per_policy.estimator_metrics():
        mine = table[table["metric"] == metric]
        if mine.empty:
            continue
        cells = []
        for dist in DISTURBANCES:
            for subset in per_policy.SUBSETS:
                row = mine[(mine["disturbance"] == dist) & (mine["subset"] == subset)]
                cells.append(_rho_cell(row.iloc[0]) if not row.empty else "n/a")
        lines.append(f"| {METRIC_LABELS.get(metric, metric)} | " + " | ".join(cells) + " |")
    if not task.policies.has_revisit:
        lines += [
            "",
            "This store was evaluated before the gait-aware estimators (it has no "
            "`revisit_scale`): its correlation and MLE columns come from estimators that read "
            "a converged gait as near 0-dimensional; `make study` regenerates it.",
        ]
    degenerate = per_policy.degenerate_list(task.policies)
    names = ", ".join(
        f"{r['post']} seed {r['seed']} ({r['degenerate']})" for _, r in degenerate.iterrows()
    )
    lines += ["", f"Degenerate policies: {names or 'none'}."]
    if not task.policies.has_still:
        lines.append(
            "This store predates the `still` metric: a policy that stands still without "
            "falling is not flagged."
        )
    return lines


def _rho_cell(row: pd.Series) -> str:
    rho = float(row["rho"])
    if not math.isfinite(rho):
        return "n/a"
    low, high = float(row["rho_low"]), float(row["rho_high"])
    mark = " **+**" if low > 0 else " **-**" if high < 0 else ""
    return f"{rho:+.2f} [{low:+.2f}, {high:+.2f}]{mark}"


def _answer(tasks: list[TaskFindings]) -> str:
    """The one-sentence answer, built from the counts (never typed by hand)."""
    arms = pd.concat([t.arms for t in tasks if not t.arms.empty], ignore_index=True)
    lower = arms[arms["post"] == "lower-mesh"] if not arms.empty else arms
    fewer = int(sum(_resolved(r) and r["diff_vs_baseline"] < 0 for _, r in lower.iterrows()))
    more = int(sum(_resolved(r) and r["diff_vs_baseline"] > 0 for _, r in lower.iterrows()))
    verdicts = []
    for task in tasks:
        if task.table is None or task.table.empty:
            continue
        rows = task.table[(task.table["metric"] == "lower") & (task.table["subset"] == "all")]
        plus = [r["disturbance"] for _, r in rows.iterrows() if r["rho_low"] > 0]
        minus = [r["disturbance"] for _, r in rows.iterrows() if r["rho_high"] < 0]
        said = (
            ("lower goes with fewer failures under " + ", ".join(plus) if plus else "")
            + ("; " if plus and minus else "")
            + ("lower goes with more failures under " + ", ".join(minus) if minus else "")
        )
        verdicts.append(f"{task.env}: {said or 'no relation resolved'}")
    return (
        _dimension_answer(tasks) + " "
        f"Of the {len(lower)} comparisons (task x disturbance) of the lower-mesh arm's failure "
        f"rate with its baseline's, {fewer} resolved "
        f"fewer failures and {more} more after Holm's adjustment; across policies, the lower "
        f"mesh dimension ({'; '.join(verdicts)})."
    )


def _has_gait_estimators(task: TaskFindings) -> bool:
    """Whether the task's evaluation rows come from the gait-aware set estimators (they write
    ``revisit_scale`` beside the correlation and MLE dimensions)."""
    rows = task.store.results
    return bool(((rows["env"] == task.env) & (rows["metric"] == "revisit_scale")).any())


def _dimension_answer(tasks: list[TaskFindings]) -> str:
    """Whether the lower-mesh arm lowered each estimator's dimension: on how many tasks the
    difference from the baseline resolved (Holm), and which way."""
    parts = []
    prose = {"lower": "lower mesh dimension", "correlation": "correlation dimension"}
    for metric in DIMENSION_METRICS:
        label = prose.get(metric, f"{metric.upper()} dimension")
        rows = [
            r
            for t in tasks
            if len(t.dimension)
            for _, r in t.dimension[
                (t.dimension["post"] == "lower-mesh") & (t.dimension["metric"] == metric)
            ].iterrows()
        ]
        if not rows:
            continue
        lowered = sum(_resolved(r) and r["diff_vs_baseline"] < 0 for r in rows)
        raised = sum(_resolved(r) and r["diff_vs_baseline"] > 0 for r in rows)
        parts.append(f"the {label} on {lowered} of {len(rows)} tasks (raised on {raised})")
    if not parts:
        return ""
    return "The lower-mesh arm lowered " + "; ".join(parts) + ", after Holm's adjustment."


def _next_study(tasks: list[TaskFindings]) -> list[str]:
    lines = [
        "| task | arm | disturbance | observed difference | seeds for 80% power |",
        "|---|---|---|---|---|",
    ]
    for task in tasks:
        for _, row in task.arms.iterrows():
            if _resolved(row):
                continue
            need = row["seeds_needed"]
            shown = (
                "n/a (no spread or no difference)"
                if need is None or (isinstance(need, float) and not math.isfinite(need))
                else f"more than {MAX_SEEDS}"
                if need > MAX_SEEDS
                else str(int(need))
            )
            lines.append(
                f"| {task.env} | {row['post']} | {row['disturbance']} | "
                f"{_num(row['diff_vs_baseline'])} | {shown} |"
            )
    return lines


def _protocol(tasks: list[TaskFindings]) -> list[str]:
    manifest = tasks[0].store.manifest if tasks else {}
    config = manifest.get("config") or {}
    ars, train = config.get("ars") or {}, config.get("train") or {}
    rob, ev = config.get("robustness") or {}, config.get("evaluation") or {}
    cpu = manifest.get("cpu") or {}
    arms = {
        t.env: ", ".join(dict.fromkeys(t.store.results[t.store.results["env"] == t.env]["post"]))
        for t in tasks
    }
    return [
        "- Tasks and arms: " + "; ".join(f"{env}: {posts}" for env, posts in arms.items()) + ".",
        f"- Seeds: {len(config.get('seeds') or [])} per arm; each dimension arm continues its "
        f"seed's baseline policy for {train.get('mesh_epochs', 'n/a')} ARS epochs "
        f"(N = {ars.get('directions', 'n/a')} directions, b = {ars.get('top', 'n/a')}, "
        f"{ars.get('rollout_steps', 'n/a')}-step rollouts, "
        f"transient {ars.get('transient', 'n/a')}).",
        f"- Evaluation: {ev.get('episodes', 'n/a')} undisturbed episodes of "
        f"{ev.get('steps', 'n/a')} steps per policy (dimensions after the transient).",
        f"- Robustness: each disturbance calibrated on the baseline to a failure rate of "
        f"{rob.get('target', 'n/a')}, then {rob.get('episodes', 'n/a')} episodes of "
        f"{rob.get('steps', 'n/a')} steps per policy at that level; failure by the "
        f"{(config.get('profile') or {}).get('failure', 'n/a')} rule.",
        f"- Machine: {cpu.get('model', 'n/a')}, {cpu.get('cores', 'n/a')} cores; lowdim "
        f"{manifest.get('lowdim_version', 'n/a')}.",
    ]


def findings_markdown(roots: Sequence[str | Path]) -> str:
    """The whole page for the stores ``roots`` (one task each, or more)."""
    tasks = [t for root in roots for t in task_findings(root)]
    lines = [
        "# Findings: does a lower fractional dimension make a policy more robust?",
        "",
        f"Generated by `{COMMAND}` (`make findings`) from the committed results.csv and "
        "manifest.json of each task; nothing here is typed by hand.",
        "",
        "## The answer",
        "",
        _answer(tasks),
        "",
        "## What the paper claimed",
        "",
        PAPER_CLAIM,
        "",
        "## The protocol",
        "",
        *_protocol(tasks),
    ]
    for task in tasks:
        lines += ["", f"## {task.env}", ""]
        if not _has_gait_estimators(task):
            lines += [
                "This store predates the gait-aware estimators (its evaluation rows have no "
                "`revisit_scale`): its correlation and MLE dimensions read a converged gait near "
                "0 (docs/estimators.md, *Gaits*); re-run it to compare them.",
                "",
            ]
        lines += ["### By arm", "", *_arms_table(task)]
        lines += ["", "### By policy", "", *_policy_table(task)]
    lines += [
        "",
        "Per-policy cells: Spearman's rho of failure rate with the estimator over the task's "
        "policies and its 95% percentile-bootstrap interval (**+**: the interval lies above 0, "
        "a lower dimension goes with fewer failures; **-**: below 0, with more).",
        "",
        "## Not resolved, and what would resolve it",
        "",
        "The seeds a paired t-test at the 5% level would need for 80% power, if the true "
        "difference and spread were the ones observed (the noncentral t):",
        "",
        *_next_study(tasks),
        "",
    ]
    return "\n".join(lines)

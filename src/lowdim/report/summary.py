"""The report's prose: "what the numbers show", generated from the statistics, the method
paragraph that says how they were computed, and the facts of the run from the manifest.

Each sentence is one comparison the paper makes, stated with the numbers that decide it: the
direction and size of the change, and whether the seeds resolve it, by one procedure
(:func:`lowdim.report.stats.t_comparison`): the 95% t interval of the difference of seed means
(paired by seed where the runs are, Welch otherwise) excludes 0 exactly when the same t-test's
p < :data:`ALPHA`, and the sentence gives that p beside the interval and the p Holm-adjusted over
the comparisons of the table on the task, saying whether the difference survives it. A
difference whose interval includes 0 is said to be not resolved. Nothing here is hand-written
about a particular result, so the paragraph stays honest when the numbers change; where a
comparison cannot be made (a post missing, too few seeds, no spread) it is left out or says why.
"""

from __future__ import annotations

import math
from typing import Any

import pandas as pd

from lowdim._text import markdown_safe, terminal_safe
from lowdim.report.stats import ALPHA, PAIRED_METHOD, format_p
from lowdim.report.tables import METRIC_LABELS, Table, fmt_value


def method_paragraph() -> str:
    """The report's method paragraph (Markdown, one paragraph): the unit, the interval and the
    test, the multiplicity adjustment, and why, with references."""
    return (
        "**Method.** The unit of replication is the seed: each seed's rollouts are averaged "
        "into one per-seed mean, and every interval and test is over those means, never over "
        'the pooled rollouts (Colas et al. 2018, "How many random seeds?", on why the seed '
        "is the unit and how few seeds resolve how little). Each arm's 95% interval of its "
        "mean is a percentile bootstrap over seeds and its IQM the mean of the middle half of "
        'the seeds, as rliable reports them (Agarwal et al. 2021, "Deep RL at the edge of the '
        'statistical precipice"); they describe an arm. A post-processor is compared with '
        "its baseline by one procedure that gives both the interval of the difference of seed "
        "means and its p-value: the paired t interval and paired t-test on the per-seed "
        "differences when both arms have the same seeds (a mesh post-processor continues "
        "each seed's baseline policy), Welch's t interval and test otherwise (Welch 1947; "
        "Welch-Satterthwaite degrees of freedom). The interval therefore excludes 0 exactly "
        "when p < 0.05. A table makes many such comparisons on a task (every post-processor, "
        "metric and level), so beside each p-value stands the same p Holm-adjusted over those "
        "comparisons (Holm 1979), which keeps the chance of any false difference in the table "
        "at 5%. A difference whose interval includes 0 is not resolved: the seeds neither show "
        "it nor rule it out. Where a group has fewer than 2 seeds, or no spread, there is no "
        "interval and no test, and the report says so."
    )


def _reason(note: str) -> str:
    """``"n/a (needs 2+ seeds in both)"`` -> ``"needs 2+ seeds in both"``."""
    note = note.strip()
    if note.startswith("n/a (") and note.endswith(")"):
        return note[len("n/a (") : -1]
    return note.removeprefix("n/a").strip() or "undefined"


def _verdict(
    p: float | None,
    note: str,
    interval: tuple[float, float] | None = None,
    metric: str = "",
    *,
    p_holm: float | None = None,
    paired: bool = False,
    family: int | None = None,
) -> str:
    """Whether the seeds resolve the difference, by the t interval and the t-test of one
    procedure (so they agree: the interval excludes 0 exactly when p < ALPHA), with the
    p-value Holm-adjusted over the ``family`` comparisons of the table on the task."""
    kind = "paired" if paired else "Welch"
    if p is None:
        return f"no interval or test of the difference can be given: {_reason(note or 'n/a')}"
    test = f"{kind} {format_p(p)}"
    over = "the table's comparisons" if family is None else f"the table's {family} comparisons"
    if interval is None:  # a frame without the interval columns: the test alone
        if p < ALPHA:
            return f"the seeds support the difference ({test})"
        return f"the seeds do not resolve a difference ({test})"
    low, high = (_bound(metric, v) for v in interval)
    what = f"the 95% {kind} t interval of the difference of seed means, [{low}, {high}]"
    excludes = interval[0] > 0 or interval[1] < 0
    if excludes != (p < ALPHA):  # not from one procedure (never so from t_comparison)
        side = "excludes" if excludes else "includes"
        return (
            f"not resolved: {what}, {side} 0 but {test} disagrees, so the seeds are not read "
            "as settling it"
        )
    if p < ALPHA:
        text = f"the seeds resolve it: {what}, excludes 0 ({test})"
        if p_holm is None:
            return text
        if p_holm < ALPHA:
            return f"{text}, and it holds after Holm's adjustment over {over} ({format_p(p_holm)})"
        return (
            f"{text}, but not after Holm's adjustment over {over} ({format_p(p_holm)}): "
            "with this many tests it may be chance"
        )
    holm_text = "" if p_holm is None else f"; Holm-adjusted over {over}, {format_p(p_holm)}"
    return f"no difference is resolved: {what}, includes 0 ({test}{holm_text})"


def _bound(metric: str, value: float) -> str:
    """An interval bound as the table prints it, with more digits where that reads as 0 but is
    not (``[-0.20, 0.00], includes 0`` would hide which side of 0 the bound is)."""
    text = fmt_value(metric, value)
    if value != 0 and text.lstrip("-+").strip("0.") == "":
        return f"{value:.2g}"
    return text


def _family_size(frame: pd.DataFrame, env: str) -> int:
    """How many comparisons the Holm adjustment of ``env`` in this table ran over."""
    rows = frame[frame["env"] == env]
    return int(rows["p_value"].notna().sum())


def _sentence(
    frame: pd.DataFrame, env: str, post: str, metric: str, what: str, family: int | None = None
) -> str | None:
    """One comparison's sentence; ``family``: the Holm family's size (default: the comparisons
    of ``env`` in ``frame``)."""
    rows = frame[(frame["env"] == env) & (frame["metric"] == metric)]
    cand = rows[rows["post"] == post]
    if cand.empty:
        return None
    cand = cand.iloc[0]
    base = rows[rows["post"] == cand["baseline"]]
    if base.empty or cand["post"] == cand["baseline"]:
        return None
    base = base.iloc[0]
    # The numbers the table prints (mean over seeds x rollouts); the test is on seed means.
    b_text, c_text = fmt_value(metric, float(base["mean"])), fmt_value(metric, float(cand["mean"]))
    seeds = f"{int(base['n_seeds'])} and {int(cand['n_seeds'])} seeds"
    if "test_method" in cand and str(cand["test_method"]) == PAIRED_METHOD:
        seeds = f"the same {int(cand['n_seeds'])} seeds"
    p = None if pd.isna(cand["p_value"]) else float(cand["p_value"])
    interval = None
    if "diff_ci_low" in cand and not (
        pd.isna(cand["diff_ci_low"]) or pd.isna(cand["diff_ci_high"])
    ):
        interval = (float(cand["diff_ci_low"]), float(cand["diff_ci_high"]))
    p_holm = None
    if "p_holm" in cand and not pd.isna(cand["p_holm"]):
        p_holm = float(cand["p_holm"])
    paired = "test_method" in cand and str(cand["test_method"]) == PAIRED_METHOD
    if family is None:
        family = _family_size(frame, env)
    verdict = _verdict(
        p,
        str(cand["test_note"]),
        interval,
        metric,
        p_holm=p_holm,
        paired=paired,
        family=family,
    )
    if b_text == c_text:
        return (
            f"{post} leaves {env}'s {what} at {c_text} ({cand['baseline']}: {b_text}; {seeds}); "
            f"{verdict}."
        )
    verb = "lowers" if float(cand["mean"]) < float(base["mean"]) else "raises"
    return (
        f"{post} {verb} {env}'s {what} from {b_text} ({cand['baseline']}) to {c_text} "
        f"({seeds}); {verdict}."
    )


def findings(tables: list[Table]) -> list[str]:
    """One sentence per comparison the paper makes, from the tables' statistics."""
    by_key = {t.key: t.frame for t in tables}
    out: list[str] = []
    t1 = by_key.get("table1")
    if t1 is not None and not t1.empty:
        for env in dict.fromkeys(t1["env"]):
            for post, metric in (
                ("lower-mesh", "lower"),
                ("lower-mesh", "return"),
                ("upper-mesh", "upper"),
                ("upper-mesh", "return"),
            ):
                what = METRIC_LABELS[metric].lower().replace("dim.", "dimension")
                s = _sentence(t1, env, post, metric, what)
                if s:
                    out.append(s)
    t2 = by_key.get("table2")
    if t2 is not None and not t2.empty:
        for env in dict.fromkeys(t2["env"]):
            s = _sentence(t2, env, "lower-mesh", "lower", "lower mesh dimension under noise")
            if s:
                out.append(s)
    t3 = by_key.get("table3")
    if t3 is not None and not t3.empty:
        for env in dict.fromkeys(t3["env"]):
            for post in ("madogram", "variogram"):
                s = _sentence(t3, env, post, post, f"{post} dimension")
                if s:
                    out.append(s)
    t4 = by_key.get("table4")
    if t4 is not None and not t4.empty:
        cal = t4[t4["level_kind"] == "calibrated"]
        for (env, dist), group in cal.groupby(["env", "disturbance"], sort=False):
            s = _sentence(
                group,
                str(env),
                "lower-mesh",
                "failed",
                f"failure rate under {dist} disturbance",
                _family_size(t4, str(env)),  # Holm ran over every level of the task
            )
            if s:
                level = float(group["level"].iloc[0])
                out.append(s.replace("disturbance ", f"disturbance (level {level:g}) ", 1))
    return out


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _short(value: Any, limit: int = 80) -> str:
    """A manifest value shown in Markdown: literal text on one line, bounded (no heading, link,
    HTML or table break can come from the store)."""
    return markdown_safe(" ".join(str(value).split()), limit)


def manifest_facts(manifest: dict[str, Any]) -> list[str]:
    """Bullet lines: profile, versions, CPU, wall times and env-steps/s per stage."""
    lines: list[str] = []
    profile = manifest.get("profile")
    if isinstance(profile, dict):
        name = profile.get("name", "?")
        lines.append(f"profile: {_short(name)}")
    elif profile is not None:
        lines.append(f"profile: {_short(profile)}")
    lines.append(f"lowdim version: {_short(manifest.get('lowdim_version', 'unknown'))}")
    libraries = manifest.get("libraries")
    if isinstance(libraries, dict) and libraries:
        shown = ", ".join(
            f"{_short(k, 20)} {_short(v, 20)}" for k, v in list(libraries.items())[:12]
        )
        lines.append(f"libraries: {shown}")
    cpu = manifest.get("cpu")
    if isinstance(cpu, dict):
        lines.append(
            f"CPU: {_short(cpu.get('model', '?'))}, {_short(cpu.get('cores', '?'))} cores, "
            f"{_short(cpu.get('machine', '?'))}"
        )
    wall = manifest.get("wall_s") if isinstance(manifest.get("wall_s"), dict) else {}
    steps = manifest.get("env_steps") if isinstance(manifest.get("env_steps"), dict) else {}
    for stage, seconds in wall.items():
        s = _number(seconds)
        if s is None:
            continue
        text = f"wall time {_short(stage, 20)}: {s:.1f} s"
        n = _number(steps.get(stage))
        if n is not None and s > 0:
            text += f", {n:.3g} env-steps, {n / s:,.0f} env-steps/s"
        lines.append(text)
    total_steps = sum(v for v in (_number(x) for x in steps.values()) if v is not None)
    total_wall = _number(wall.get("total"))
    if total_steps and total_wall and "total" not in steps:
        lines.append(
            f"aggregate: {total_steps:.3g} env-steps in {total_wall:.1f} s, "
            f"{total_steps / total_wall:,.0f} env-steps/s"
        )
    complete = manifest.get("complete")
    if complete is False:
        lines.append(
            "**the reproduce is not complete**: some stages have not finished, so "
            "some cells are missing or rest on fewer seeds"
        )
    elif complete is True:
        lines.append("every stage finished")
    return lines


def main_effect(root: Any, *, post: str = "lower-mesh", metric: str = "lower") -> list[str]:
    """One line per task of the store at ``root``: what ``post`` did to ``metric`` against the
    task's baseline (Table 1's comparison, noiseless evaluation), as the seed means' change,
    its 95% t interval and p (:func:`lowdim.report.stats.compare`), and whether the seeds
    resolve it (the interval excludes 0). ``lowdim demo`` ends with these lines; a task
    without ``post`` or without a test (too few seeds) has no line or says why."""
    from lowdim.report.reader import load_store
    from lowdim.report.tables import table1

    frame = table1(load_store(root)).frame
    label = METRIC_LABELS[metric].lower().replace("dim.", "dimension")
    lines = []
    for env, rows in frame[frame["metric"] == metric].groupby("env", sort=False):
        found = rows[rows["post"] == post]
        if found.empty:
            continue
        row = found.iloc[0]
        base = rows[rows["post"] == row["baseline"]]
        if base.empty:
            continue
        before = _seed_mean(base.iloc[0]["per_seed"])
        after = _seed_mean(row["per_seed"])
        seeds = int(row["n_seeds"])

        def what(verb: str, env: object = env) -> str:
            return terminal_safe(f"{post} {verb} the {env} policies' {label}")

        p = row["p_value"]
        if pd.isna(p) or pd.isna(row["diff_ci_low"]):
            lines.append(
                what("changed")
                + f" from {fmt_value(metric, before)} to {fmt_value(metric, after)} on {seeds} "
                + terminal_safe(f"seeds, with no interval ({row['test_note']})")
            )
            continue
        diff, low, high = float(row["diff_vs_baseline"]), row["diff_ci_low"], row["diff_ci_high"]
        kind = "paired " if row["test_method"] == PAIRED_METHOD else ""
        numbers = (
            f"from {fmt_value(metric, before)} to {fmt_value(metric, after)} (difference "
            f"{diff:+.2f}, 95% CI [{low:.2f}, {high:.2f}], {kind}{format_p(float(p))}) on "
            f"{seeds} seeds"
        )
        if float(p) < ALPHA:
            verb = "lowered" if diff < 0 else "raised"
            lines.append(f"{what(verb)} {numbers}")
        else:
            lines.append(
                f"{what('changed')} {numbers}; the interval includes 0: these "
                "seeds do not resolve it"
            )
    return lines


def _seed_mean(per_seed: object) -> float:
    values = [float(v) for v in str(per_seed).split()]
    return math.fsum(values) / len(values) if values else math.nan

"""The report's prose: "what the numbers show", generated from the statistics, and the facts
of the run from the manifest.

Each sentence is one comparison the paper makes, stated with the numbers that decide it: the
direction and size of the change, and whether the seeds resolve it: its 95% bootstrap interval
over seeds (paired by seed where the runs are) excludes 0 or not, with the Welch test's p-value
beside it (alone, p < :data:`ALPHA`, where there is no interval: fewer than 3 seeds).
Nothing here is hand-written about a particular result, so the
paragraph stays honest when the numbers change; where a comparison cannot be made (a post
missing, too few seeds) it is left out or says "n/a".
"""

from __future__ import annotations

import math
from typing import Any

import pandas as pd

from lowdim._text import markdown_safe
from lowdim.report.stats import format_p
from lowdim.report.tables import METRIC_LABELS, Table, fmt_value

ALPHA = 0.05


def _verdict(
    p: float | None, note: str, interval: tuple[float, float] | None = None, metric: str = ""
) -> str:
    """Whether the seeds resolve the difference: by its 95% bootstrap interval over seeds when
    there is one (it excludes 0 or not), with the Welch test's p-value beside it."""
    if interval is not None:
        low, high = (fmt_value(metric, v) for v in interval)
        test = f"Welch {format_p(p, note)}"
        if interval[0] > 0 or interval[1] < 0:
            return (
                f"the seeds' 95% interval of the difference, [{low}, {high}], excludes 0 ({test})"
            )
        return (
            f"the seeds' 95% interval of the difference, [{low}, {high}], includes 0: no "
            f"difference is resolved ({test})"
        )
    if p is None:
        return f"the test is {note or 'n/a'}"
    if p < ALPHA:
        return f"the seeds support the difference ({format_p(p)})"
    return f"the seeds do not support a difference ({format_p(p)})"


def _sentence(frame: pd.DataFrame, env: str, post: str, metric: str, what: str) -> str | None:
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
    p = None if pd.isna(cand["p_value"]) else float(cand["p_value"])
    interval = None
    if "diff_ci_low" in cand and not (
        pd.isna(cand["diff_ci_low"]) or pd.isna(cand["diff_ci_high"])
    ):
        interval = (float(cand["diff_ci_low"]), float(cand["diff_ci_high"]))
    verdict = _verdict(p, str(cand["test_note"]), interval, metric)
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
                group, str(env), "lower-mesh", "failed", f"failure rate under {dist} disturbance"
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

"""The per-policy analysis of ``lowdim report`` (lowdim.report.policies) on hand-made stores
whose answers are known: a monotone relation gives rho 1, a shuffled one a rho near 0, the
partial correlation equals a case worked by hand, degenerate policies are named."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats as sp_stats

from lowdim.experiment.store import RESULT_COLUMNS
from lowdim.report import build_report
from lowdim.report.policies import analyse, partial_spearman, task_policies
from lowdim.report.reader import load_store

ENV = "HalfCheetah"
LEVEL = 0.05  # the calibrated action level
OTHER_LEVEL = 0.2  # another level in the store, which the analysis must not use
UNDISTURBED = ("return", "lower", "upper", "madogram", "variogram", "correlation", "mle")


def _policy(post: str, seed: int, metrics: dict[str, float], fails: list[int], **extra) -> dict:
    """One policy: constant undisturbed metric values over ``len(fails)`` episodes, its
    per-episode failures under action noise, and optional ``still``, ``revisit_scale`` and
    undisturbed ``failed`` (lists per episode)."""
    return dict(post=post, seed=seed, metrics=metrics, fails=fails, **extra)


def _rows(policy: dict) -> list[dict[str, object]]:
    base = dict(env=ENV, post=policy["post"], seed=policy["seed"])
    rows = []
    episodes = len(policy["fails"])
    fell = policy.get("fell", [0] * episodes)
    for episode in range(episodes):
        none = dict(base, episode=episode, disturbance="none", level=0.0)
        for metric, value in policy["metrics"].items():
            rows.append(dict(none, metric=metric, value=value))
        rows.append(dict(none, metric="failed", value=float(fell[episode])))
        for metric in ("still", "revisit_scale"):
            if metric in policy:
                rows.append(dict(none, metric=metric, value=policy[metric][episode]))
        action = dict(base, episode=episode, disturbance="action")
        rows.append(
            dict(action, level=LEVEL, metric="failed", value=float(policy["fails"][episode]))
        )
        # the opposite outcome at another level: the analysis must read the calibrated one
        rows.append(
            dict(action, level=OTHER_LEVEL, metric="failed", value=1.0 - policy["fails"][episode])
        )
    return rows


def make_store(root: Path, policies: list[dict], *, robustness: bool = True) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    rows = [r for p in policies for r in _rows(p)]
    if not robustness:
        rows = [r for r in rows if r["disturbance"] == "none"]
    with (root / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(RESULT_COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    calibration = {"level": LEVEL, "baseline_post": "identity", "paper_level": LEVEL}
    manifest = {"lowdim_version": "0.0-test", "robustness": {ENV: {"action": calibration}}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def _fails(k: int, episodes: int = 10) -> list[int]:
    return [1] * k + [0] * (episodes - k)


SHUFFLED = (3, 6, 0, 5, 2, 7, 1, 4)  # a permutation of 0..7 nearly uncorrelated with 0..7


def _graded(n: int = 8) -> list[dict]:
    """Policy i fails i+1 times in 10: lower = i (monotone), upper = SHUFFLED[i]."""
    out = []
    for i in range(n):
        metrics = {m: 1.0 + 0.1 * i for m in UNDISTURBED}
        metrics |= {"lower": float(i), "upper": float(SHUFFLED[i]), "return": 1000.0 - i}
        post = "identity" if i % 2 else "lower-mesh"
        out.append(_policy(post, i // 2, metrics, _fails(i + 1)))
    return out


def _row(table: pd.DataFrame, metric: str, subset: str = "all") -> pd.Series:
    pick = table[(table["metric"] == metric) & (table["subset"] == subset)]
    assert len(pick) == 1
    return pick.iloc[0]


def test_monotone_relation_gives_rho_one(tmp_path: Path) -> None:
    analysis = analyse(load_store(make_store(tmp_path / "s", _graded())))
    row = _row(analysis.table, "lower")
    assert row["n"] == 8 and row["disturbance"] == "action"
    assert row["rho"] == 1.0  # at the calibrated level; the other level would give -1
    assert (row["rho_low"], row["rho_high"]) == (1.0, 1.0)
    assert row["p"] < 1e-6


def test_shuffled_relation_gives_a_small_rho(tmp_path: Path) -> None:
    analysis = analyse(load_store(make_store(tmp_path / "s", _graded())))
    row = _row(analysis.table, "upper")
    expected = sp_stats.spearmanr(np.arange(8), SHUFFLED).statistic
    assert abs(row["rho"]) < 0.2 and math.isclose(row["rho"], expected)
    assert row["rho_low"] < 0 < row["rho_high"]
    assert row["p"] > 0.5


def test_partial_correlation_equals_a_hand_computed_case(tmp_path: Path) -> None:
    # Five policies; ranks x = (1 2 3 4 5) (metric), y = (2 1 4 3 5) (failure), z = (1 3 2 5 4)
    # (return). Spearman by sum of squared rank differences, 1 - 6 sum d^2 / (n (n^2 - 1)):
    # r_xy: d = (-1 1 -1 1 0), sum 4  -> 1 - 24/120 = 0.8
    # r_xz: d = (0 -1 1 -1 1), sum 4  -> 0.8
    # r_yz: d = (1 -2 2 -2 1), sum 14 -> 1 - 84/120 = 0.3
    # r_xy.z = (0.8 - 0.8 * 0.3) / sqrt((1 - 0.64)(1 - 0.09)) = 0.56 / sqrt(0.3276) = 0.97841
    by_hand = 0.56 / math.sqrt(0.3276)
    t = by_hand * math.sqrt(2 / (1 - by_hand**2))  # n - 3 = 2 degrees of freedom
    p_by_hand = 2 * sp_stats.t.sf(t, 2)
    x, y, z = [1, 2, 3, 4, 5], [2, 1, 4, 3, 5], [1, 3, 2, 5, 4]
    rho, p = partial_spearman(np.array(x) * 0.1, np.array(y) / 5, np.array(z) * 1000.0)
    assert math.isclose(rho, by_hand, rel_tol=1e-12) and math.isclose(p, p_by_hand, rel_tol=1e-9)
    # the same through a store: five policies, failure rate y/5, lower x, return z
    policies = [
        _policy("identity", s, {"lower": 0.1 * x[s], "return": 1000.0 * z[s]}, _fails(y[s], 5))
        for s in range(5)
    ]
    table = analyse(load_store(make_store(tmp_path / "s", policies))).table
    row = _row(table, "lower")
    assert math.isclose(row["partial_rho"], by_hand, rel_tol=1e-12)
    assert math.isclose(row["rho"], 0.8)
    assert math.isnan(_row(table, "return")["partial_rho"])  # the return given itself: none


def _with_degenerate() -> list[dict]:
    policies = _graded()
    for p in policies:
        p["still"] = [0.1] * 10
        p["revisit_scale"] = [0.0] * 10
    policies[1]["still"] = [0.9] * 10  # stands still
    policies[2]["fell"] = [0, 1] + [0] * 8  # one undisturbed episode terminated early
    policies[4]["revisit_scale"] = [0.02] * 10  # a converged gait
    return policies


def test_degenerate_policies_are_flagged_and_left_out(tmp_path: Path) -> None:
    store = load_store(make_store(tmp_path / "s", _with_degenerate()))
    policies = task_policies(store, ENV)
    assert policies is not None and policies.has_still and policies.has_revisit
    reasons = policies.frame["degenerate"]
    assert reasons[("identity", 0)] == "still"  # policy 1
    assert reasons[("lower-mesh", 1)] == "fell"  # policy 2
    assert (reasons != "").sum() == 2
    table = analyse(store).table
    assert _row(table, "lower", "non-degenerate")["n"] == 6
    assert _row(table, "lower", "all")["n"] == 8


def test_report_writes_the_per_policy_section(tmp_path: Path) -> None:
    root = make_store(tmp_path / "s", _with_degenerate())
    result = build_report(root, render=False)
    report = root / "report"
    frame = pd.read_csv(report / "per_policy.csv")
    assert list(frame.columns) == [
        "env", "disturbance", "metric", "subset", "n", "rho", "rho_low", "rho_high", "p",
        "partial_rho", "partial_p",
    ]  # fmt: skip
    assert set(frame["subset"]) == {"all", "non-degenerate"}
    assert (report / "policies_HalfCheetah.png") in result.figures
    index = (report / "index.md").read_text()
    assert "## Per-policy analysis" in index
    assert "| Lower mesh dim. | +1.00 [+1.00, +1.00] |" in index
    assert "**Lower mesh dim.**: action: yes (+1.00" in index
    assert "| HalfCheetah/identity/seed0 | still |" in index
    assert "| HalfCheetah/lower-mesh/seed1 | fell |" in index
    # the revisiting policy (lower-mesh seed 2, lower 4) against the other three lower-mesh
    assert "| lower-mesh | 1/4 | 4.00 | 2.67 |" in index


def test_an_older_store_without_still_or_revisit_still_reports(tmp_path: Path) -> None:
    policies = _graded()
    policies[3]["fell"] = [1] + [0] * 9
    root = make_store(tmp_path / "s", policies)
    build_report(root, render=False)
    index = (root / "report" / "index.md").read_text()
    assert "no `still` metric" in index and "those that fell only" in index
    assert "No `revisit_scale` metric" in index
    assert "| HalfCheetah/identity/seed1 | fell |" in index


def test_no_robustness_rows_no_section(tmp_path: Path) -> None:
    root = make_store(tmp_path / "s", _graded(), robustness=False)
    build_report(root, render=False)
    assert "Per-policy analysis" not in (root / "report" / "index.md").read_text()
    assert not (root / "report" / "per_policy.csv").exists()


def test_one_failing_policy_gives_no_correlation(tmp_path: Path) -> None:
    policies = _graded()
    for i, p in enumerate(policies):
        p["fails"] = _fails(3 if i == 5 else 0)  # 7 policies never fail, one does
    row = _row(analyse(load_store(make_store(tmp_path / "s", policies))).table, "lower")
    assert math.isnan(row["rho"]) and math.isnan(row["rho_low"]) and math.isnan(row["partial_rho"])

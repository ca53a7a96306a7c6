"""The study's findings page (lowdim.report.findings, ``lowdim findings``) on hand-made stores:
the seeds a next study needs against known power values, and the page's answer built from the
comparisons it shows."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.report.findings import MAX_SEEDS, findings_markdown, seeds_for_power
from test_report_policies import _fails, _policy, make_store

runner = CliRunner()


@pytest.mark.parametrize(
    ("effect", "seeds"),
    # one-sample (paired) t, two-sided 5%, power 0.8 (Cohen 1988, Table 2.4.1; by the
    # noncentral t: d = 1 needs 10 (power 0.803), d = 0.5 needs 34 (0.808))
    [(1.0, 10), (0.5, 34)],
)
def test_seeds_for_power_match_the_published_values(effect, seeds):
    differences = [effect - 1.0, effect + 1.0] * 5  # mean effect, sd sqrt(10/9)
    sd = (10 / 9) ** 0.5
    scaled = [effect * sd + (d - effect) for d in differences]  # mean effect*sd, sd sd
    assert seeds_for_power(scaled) == seeds


def test_seeds_for_power_says_when_it_cannot_tell():
    assert seeds_for_power([0.1]) is None  # one seed: no spread
    assert seeds_for_power([0.2, 0.2, 0.2]) is None  # no spread
    assert seeds_for_power([-1.0, 1.0]) is None  # no difference
    assert seeds_for_power([0.001, 1.0, -0.99]) == MAX_SEEDS + 1


def _arm(post: str, k: int, spread: int = 3) -> list[dict]:
    """Ten seeds of ``post``, seed s failing ``k + (s % spread)`` of 10 episodes under action
    noise."""
    return [
        _policy(
            post,
            s,
            {"return": 1000.0 + s, "lower": 1.0 + 0.1 * k + 0.01 * s},
            _fails(k + s % spread),
        )
        for s in range(10)
    ]


def test_the_page_answers_from_the_comparisons_it_shows(tmp_path):
    store = make_store(tmp_path / "store", _arm("identity", 6) + _arm("lower-mesh", 1, 2))
    page = findings_markdown([store])
    # lower-mesh fails about half as often on every seed: resolved, and the answer says so
    row = next(line for line in page.splitlines() if line.startswith("| lower-mesh |"))
    assert "**resolved**" in row and "Holm p < 0.001" in row
    assert "1 resolved fewer failures and 0 more" in page
    assert "## What the paper claimed" in page and "Table 4" in page
    assert "Degenerate policies: none." in page


def test_findings_command_writes_the_page_and_refuses_bad_outputs(tmp_path):
    store = make_store(tmp_path / "store", _arm("identity", 6) + _arm("lower-mesh", 4))
    out = tmp_path / "findings.md"
    done = runner.invoke(app, ["findings", str(store), "--out", str(out), "--json"])
    assert done.exit_code == 0, done.output
    assert json.loads(done.stdout)["out"] == str(out)
    assert out.read_text().startswith("# Findings")
    for bad in (tmp_path / "f.txt", tmp_path / "missing" / "f.md"):
        refused = runner.invoke(app, ["findings", str(store), "--out", str(bad)])
        assert refused.exit_code == 2 and not bad.exists()
    not_a_store = runner.invoke(app, ["findings", str(tmp_path), "--out", str(tmp_path / "x.md")])
    assert not_a_store.exit_code == 2 and not (tmp_path / "x.md").exists()


def test_the_page_says_which_estimators_see_the_arm_lowered(tmp_path):
    """Per arm, the lower mesh, correlation and MLE dimensions against the baseline: here the
    lower-mesh arm lowers the lower mesh dimension on every seed and raises the correlation
    dimension, and the MLE does not move; the answer counts each."""
    wobble = [0.03, -0.02, 0.01, 0.0, -0.03, 0.02, -0.01, 0.04, -0.04, 0.0]

    def arm(post, lower, correlation, k):
        sign = 1.0 if post == "identity" else -1.0  # the arms' seeds wobble apart
        return [
            _policy(
                post,
                s,
                {
                    "return": 1000.0 + s,
                    "lower": lower + 0.1 * s + sign * wobble[s],
                    "correlation": correlation + 0.1 * s - sign * wobble[s],
                    "mle": 2.0 + 0.1 * s + sign * wobble[s],
                },
                _fails(k + s % 3),
            )
            for s in range(10)
        ]

    store = make_store(
        tmp_path / "store", arm("identity", 2.0, 2.0, 4) + arm("lower-mesh", 1.0, 3.0, 4)
    )
    page = findings_markdown([store])
    head = next(line for line in page.splitlines() if line.startswith("| arm (vs identity)"))
    assert "lower mesh dim." in head and "correlation dim." in head and "MLE" in head
    row = next(line for line in page.splitlines() if line.startswith("| lower-mesh |"))
    lower_cell, corr_cell, mle_cell = row.split(" | ")[1:4]
    assert lower_cell.startswith("-1.00") and "**resolved**" in lower_cell
    assert corr_cell.startswith("+1.00") and "**resolved**" in corr_cell
    assert "**resolved**" not in mle_cell
    assert "lower mesh dimension on 1 of 1 tasks (raised on 0)" in page
    assert "correlation dimension on 0 of 1 tasks (raised on 1)" in page
    assert "MLE dimension on 0 of 1 tasks (raised on 0)" in page

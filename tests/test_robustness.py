"""The robustness study (lowdim.robustness, ``lowdim robustness``; paper Section 4, Table 4).

Real simulations are tiny (a few policies x 4 episodes x 60-300 steps); the search itself is
checked against a fake failure curve whose 20% level is known exactly.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import lowdim.robustness as rb
from lowdim.cli import app
from lowdim.commands.demo import embedded_policy_path
from lowdim.envs import Push
from lowdim.evaluate import evaluate_policy
from lowdim.policy import LinearPolicy, load_policy
from lowdim.profile import Profile

CHEETAH = embedded_policy_path()
FINAL_X = Profile("paper", failure="final-x")


def hopper_zero() -> LinearPolicy:
    """The zero policy: Hopper falls within ~140 steps undisturbed, sooner under noise."""
    return LinearPolicy.zeros(11, 3, "Hopper")


# --- tables and keyword arguments -------------------------------------------------------------


def test_paper_tables_are_table_4():
    envs = ("HalfCheetah", "Hopper", "Walker2d")
    assert set(rb.PAPER_LEVELS) == {(e, d) for e in envs for d in rb.DISTURBANCES}
    assert set(rb.PAPER_FAILURE_RATES) == set(rb.PAPER_LEVELS)
    assert [rb.PAPER_LEVELS[e, "action"] for e in envs] == [0.05, 0.05, 0.15]
    assert [rb.PAPER_LEVELS[e, "obs"] for e in envs] == [0.005, 0.02, 0.03]
    assert [rb.PAPER_LEVELS[e, "push"] for e in envs] == [3, 1, 1]
    assert rb.PAPER_FAILURE_RATES["Walker2d", "push"] == (0.20, 0.00)
    assert rb.paper_level("hopper-v4", "obs") == 0.02


def test_disturbance_kwargs():
    assert rb.disturbance_kwargs("action", 0.1) == {"action_std": 0.1}
    assert rb.disturbance_kwargs("obs", 0.02) == {"obs_std": 0.02}
    assert rb.disturbance_kwargs("push", 3, push_rate=0.5) == {"push": Push(3.0, 0.5, False)}
    held = rb.disturbance_kwargs("push", 3, profile="authors")["push"]
    assert held == Push(3.0, 0.2, hold=True)
    with pytest.raises(ValueError, match="disturbance must be one of action, obs, push, got 'wind"):
        rb.disturbance_kwargs("wind", 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        rb.disturbance_kwargs("action", -1.0)


# --- failures: the profile's rule, seed + i -----------------------------------------------------


@pytest.mark.jitter
def test_failures_are_terminations_under_the_paper_profile():
    policies = [hopper_zero(), hopper_zero(), hopper_zero()]
    policies[1].W[:] = 0.05  # three different policies
    policies[2].b[:] = -0.1
    got = rb.failures(policies, "Hopper", "action", 0.1, episodes=4, steps=60, seed=3)
    assert got.shape == (3, 4) and got.dtype == bool
    for i, policy in enumerate(policies):
        ev = evaluate_policy(policy, "Hopper", episodes=4, steps=60, seed=3 + i, action_std=0.1)
        np.testing.assert_array_equal(got[i], ev.terminated)
    assert 0 < got.sum() < got.size  # the case tells something


@pytest.mark.jitter
def test_failures_follow_the_authors_final_x_rule():
    policy = load_policy(CHEETAH)
    got = rb.failures(
        [policy, policy], "HalfCheetah", "push", 12.0, profile="authors", episodes=4, steps=300
    )
    finals = []
    for i in range(2):
        ev = evaluate_policy(
            policy,
            "HalfCheetah",
            episodes=4,
            steps=300,
            seed=i,
            push=Push(12.0, 0.2),
            profile="authors",
        )
        np.testing.assert_array_equal(got[i], ev.failed_authors)
        finals.append(ev.final_x)
    # policy i runs with seed i: different rollouts (final x differ), whatever fails
    assert not np.array_equal(finals[0], finals[1])
    # Paths are read with the safe reader.
    from_path = rb.failures(
        [CHEETAH, CHEETAH], "HalfCheetah", "push", 12.0, profile="authors", episodes=4, steps=300
    )
    np.testing.assert_array_equal(from_path, got)


# --- calibrate against a known curve ------------------------------------------------------------


class FakeCurve:
    """Failure rate ``curve(level)`` exactly, as fine-grained as 1000 episodes allow."""

    def __init__(self, curve):
        self.curve = curve
        self.levels: list[float] = []

    def __call__(self, policies, env, disturbance, level, *, episodes=10, **kwargs):
        self.levels.append(level)
        n = len(policies) * episodes
        failed = np.zeros(n, dtype=bool)
        failed[: round(self.curve(level) * n)] = True
        return failed.reshape(len(policies), episodes)


POLICIES = [hopper_zero(), hopper_zero()]


@pytest.mark.parametrize("disturbance", rb.DISTURBANCES)
def test_calibrate_finds_the_known_level(monkeypatch, disturbance):
    fake = FakeCurve(lambda level: min(1.0, level / 2))  # 20% at level 0.4 exactly
    monkeypatch.setattr(rb, "failures", fake)
    cal = rb.calibrate(POLICIES, "Hopper", disturbance, episodes=500, tolerance=0.01)
    assert cal.converged and cal.disturbance == disturbance
    assert abs(cal.failure_rate - 0.2) <= 0.01 + 1e-9
    # rate within tol <=> level within 2 tol, up to the rate's steps of 1/1000 episodes
    assert abs(cal.level - 0.4) <= 2 * (0.01 + 1 / 1000)
    assert [p[0] for p in cal.probes] == fake.levels  # every probe recorded, in order
    assert len(set(fake.levels)) == len(fake.levels)  # no level simulated twice
    assert cal.probes[-1] == (cal.level, cal.failure_rate)
    assert cal.failed.shape == (2, 500) and cal.failed.mean() == cal.failure_rate
    # The first probe is twice Table 4's level.
    assert cal.probes[0][0] == 2 * rb.PAPER_LEVELS["Hopper", disturbance]
    again = rb.calibrate(POLICIES, "Hopper", disturbance, episodes=500, tolerance=0.01)
    assert again.probes == cal.probes and again.level == cal.level  # deterministic


def test_calibrate_grows_the_bracket_and_reports_non_convergence(monkeypatch):
    fake = FakeCurve(lambda level: min(1.0, level / 200))  # 20% at 40: far above the start
    monkeypatch.setattr(rb, "failures", fake)
    cal = rb.calibrate(POLICIES, "Hopper", "push", episodes=500, tolerance=0.01, max_probes=30)
    assert cal.converged and abs(cal.level - 40) <= 2
    levels = [p[0] for p in cal.probes]
    assert levels[:6] == [2.0 * 2**k for k in range(6)]  # doubling until the rate passes 20%
    short = rb.calibrate(POLICIES, "Hopper", "push", episodes=500, tolerance=0.01, max_probes=3)
    assert not short.converged and len(short.probes) == 3
    # Not converged: the level is the probe closest to the target.
    assert short.level == min(short.probes, key=lambda p: abs(p[1] - 0.2))[0]


def test_calibrate_when_the_baseline_fails_even_undisturbed(monkeypatch):
    monkeypatch.setattr(rb, "failures", FakeCurve(lambda level: 1.0))
    cal = rb.calibrate(POLICIES, "Hopper", "action", episodes=10, max_probes=5)
    assert not cal.converged and cal.failure_rate == 1.0 and len(cal.probes) == 5


def test_calibrate_explicit_bracket(monkeypatch):
    fake = FakeCurve(lambda level: min(1.0, level / 2))
    monkeypatch.setattr(rb, "failures", fake)
    cal = rb.calibrate(POLICIES, "Hopper", "obs", episodes=500, lo=0.1, hi=1.0, tolerance=0.01)
    assert cal.probes[0][0] == 1.0 and cal.probes[1][0] == pytest.approx(np.sqrt(0.1))
    assert cal.converged


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"target": 0.0}, "target"),
        ({"target": 1.0}, "target"),
        ({"tolerance": 0.0}, "tolerance"),
        ({"max_probes": 0}, "max_probes"),
        ({"lo": 1.0, "hi": 0.5}, "hi > lo"),
        ({"push_rate": 0.0}, "push_rate"),
    ],
)
def test_calibrate_refuses_bad_options_before_simulating(monkeypatch, kwargs, message):
    monkeypatch.setattr(rb, "failures", _never)
    with pytest.raises(ValueError, match=message):
        rb.calibrate(POLICIES, "Hopper", "action", **kwargs)


def _never(*args, **kwargs):
    raise AssertionError("simulated although the input was refusable up front")


def test_halfcheetah_cannot_fail_by_termination(monkeypatch):
    monkeypatch.setattr(rb, "failures", _never)
    policy = load_policy(CHEETAH)
    with pytest.raises(ValueError, match=r"never terminates.*profile to authors.*final-x"):
        rb.calibrate([policy], "HalfCheetah", "action")
    assert not rb.can_fail("HalfCheetah", "paper")
    assert rb.can_fail("HalfCheetah", FINAL_X) and rb.can_fail("Hopper", "paper")


# --- a real calibration ------------------------------------------------------------------------


@pytest.mark.jitter
def test_real_calibration_halfcheetah_final_x():
    policy = load_policy(CHEETAH)
    options = dict(profile=FINAL_X, episodes=4, steps=300)
    cal = rb.calibrate([policy, policy], "HalfCheetah", "action", **options)
    # Whether a probe lands on 2 of 8 failures is decided by rounding (the rate is not
    # monotone in the level at this size), so convergence is asserted as what it means.
    within = [abs(rate - 0.2) <= 0.05 + 1e-12 for _, rate in cal.probes]
    assert cal.converged == any(within) == (abs(cal.failure_rate - 0.2) <= 0.05 + 1e-12)
    assert (cal.level, cal.failure_rate) in cal.probes
    assert len(cal.probes) == (within.index(True) + 1 if any(within) else 12)
    # The rate at the returned level is real: measured again, it is the same.
    again = rb.failures([policy, policy], "HalfCheetah", "action", cal.level, **options)
    assert again.mean() == cal.failure_rate
    np.testing.assert_array_equal(again, cal.failed)


# --- intervals --------------------------------------------------------------------------------


def test_summarize_failures():
    failed = np.array([[1, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0]], dtype=bool)
    s = rb.summarize_failures(failed)
    assert s.rate == 0.25 and s.failed == 3 and s.episodes == 12
    assert s.per_policy == [0.25, 0.0, 0.5]
    assert s.wilson[0] < 0.25 < s.wilson[1]
    assert 0.0 <= s.bootstrap[0] <= 0.25 <= s.bootstrap[1] <= 0.5
    assert s.interval == (min(s.wilson[0], s.bootstrap[0]), max(s.wilson[1], s.bootstrap[1]))
    assert rb.summarize_failures(failed) == s  # deterministic
    # Wilson at 0/n is not a point, and one policy has no between-policy bootstrap.
    none = rb.summarize_failures(np.zeros((1, 10), dtype=bool))
    assert none.interval[0] == 0.0 and 0.2 < none.interval[1] < 0.35
    assert none.bootstrap == (0.0, 0.0)
    # Textbook Wilson: 3 of 12 at 95% is [0.0889, 0.5323].
    assert rb.wilson_interval(3, 12) == pytest.approx((0.0889, 0.5323), abs=1e-4)


# --- the command --------------------------------------------------------------------------------

runner = CliRunner()


def run(*args):
    return runner.invoke(app, ["robustness", *map(str, args)])


def assert_one_line_error(result, *fragments):
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


@pytest.fixture
def hopper_files(tmp_path) -> list[Path]:
    paths = []
    for k in range(3):
        policy = hopper_zero()
        policy.b[:] = 0.01 * k
        paths.append(policy.save(tmp_path / f"hopper{k}.npz"))
    return paths


@pytest.mark.parametrize(
    "form",
    [
        ["--baseline", "{0}", "{1}", "--candidate", "{2}"],
        ["--baseline", "{0}", "--baseline", "{1}", "--candidate", "{2}"],
        ["--candidate", "{2}", "--baseline={0}", "{1}"],
        ["--baseline", "{0}", "--env", "Hopper", "--baseline", "{1}", "--candidate", "{2}"],
    ],
)
def test_cli_list_forms(monkeypatch, hopper_files, form):
    seen = []

    def fake(policies, env, disturbance, level, *, episodes=10, **kwargs):
        seen.append([float(p.b[0]) for p in policies])
        return np.zeros((len(policies), episodes), dtype=bool)

    monkeypatch.setattr(rb, "failures", fake)
    args = [a.format(*hopper_files) for a in form]
    r = run("--env", "Hopper", *args, "--disturbance", "obs", "--level", "0.01", "--json")
    assert r.exit_code == 0, r.output
    assert seen == [[0.0, 0.01], [0.02]]  # baseline = files 0 and 1, candidate = file 2
    out = json.loads(r.stdout)
    assert out["baseline"] == [str(p) for p in hopper_files[:2]]
    assert out["candidate"] == [str(hopper_files[2])]


@pytest.mark.jitter
def test_cli_json_keys_and_values():
    r = run(
        "--env", "HalfCheetah", "--profile", "authors", "--disturbance", "push",
        "--baseline", CHEETAH, CHEETAH, "--candidate", CHEETAH,
        "--episodes", 4, "--steps", 300, "--json", "--no-progress",
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    for key in ("level", "baseline_failure_rate", "candidate_failure_rate", "probes"):
        assert key in out
    for key in ("baseline_failure_rate_ci", "candidate_failure_rate_ci"):
        low, high = out[key]
        assert 0 <= low <= out[key.removesuffix("_ci")] <= high <= 1
    # Whether 8 episodes hit 0.2 +- 0.05 (only 2 of 8 does) within 12 probes is decided by
    # rounding (the rate is not monotone in the level): assert what calibrate promises instead.
    assert out["calibrated"] is True and 1 <= len(out["probes"]) <= 12
    within = [abs(rate - 0.2) <= 0.05 + 1e-12 for _, rate in out["probes"]]
    assert out["converged"] == any(within) and within[:-1] == [False] * (len(within) - 1)
    best = min(out["probes"], key=lambda p: (abs(p[1] - 0.2), p[0]))
    assert best == [out["level"], out["baseline_failure_rate"]]
    assert out["paper_level"] == 3.0 and out["paper_failure_rates"]["identity"] == 0.21
    assert out["results"]["push"]["level"] == out["level"]
    assert out["failure_rule"] == "final-x" and out["push_rate"] == 0.2
    # The same numbers as the library.
    policy = load_policy(CHEETAH)
    options = dict(profile="authors", episodes=4, steps=300)
    cal = rb.calibrate([policy, policy], "HalfCheetah", "push", **options)
    assert cal.level == out["level"] and [list(p) for p in cal.probes] == out["probes"]
    cand = rb.failures([policy], "HalfCheetah", "push", cal.level, **options)
    assert out["candidate_failure_rate"] == cand.mean()


def test_cli_all_disturbances_human_table(monkeypatch, hopper_files):
    monkeypatch.setattr(rb, "failures", FakeCurve(lambda level: min(1.0, level / 2)))
    r = run("--env", "Hopper", "--baseline", *hopper_files[:2], "--episodes", 50)
    assert r.exit_code == 0, r.output
    for name in ("action", "obs", "push", "converged", "0.19 / 0.10"):
        assert name in r.stdout
    assert r.stderr.count("probe 1:") == 3  # a progress line per probe, on stderr
    r = run("--env", "Hopper", "--baseline", *hopper_files[:2], "--episodes", 50, "--json")
    out = json.loads(r.stdout)
    assert set(out["results"]) == {"action", "obs", "push"} and "level" not in out


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--disturbance", "wind"], "--disturbance must be one of action, obs, push, got 'wind'"),
        (["--target", "0"], "target"),
        (["--target", "1.5"], "target"),
        (["--tolerance", "0"], "tolerance"),
        (["--tolerance", "-0.1"], "tolerance"),
        (["--level", "0.1"], "--level needs --disturbance"),
        (["--disturbance", "obs", "--level", "-1"], "--level"),
        (["--episodes", "0"], "episodes"),
        (["--push-rate", "0"], "--push-rate"),
        (["--env", "Reacher"], "unknown environment"),
        (["--profile", "nobody"], "unknown profile"),
    ],
)
def test_cli_bad_input(monkeypatch, hopper_files, args, fragment):
    monkeypatch.setattr(rb, "failures", _never)
    env = [] if "--env" in args else ["--env", "Hopper"]
    r = run(*env, "--baseline", hopper_files[0], *args)
    assert_one_line_error(r, fragment)


def test_cli_bad_groups(monkeypatch, hopper_files, tmp_path):
    monkeypatch.setattr(rb, "failures", _never)
    assert_one_line_error(run("--env", "Hopper"), "no --baseline")
    assert_one_line_error(
        run("--env", "HalfCheetah", "--profile", "authors", "--baseline", hopper_files[0]),
        "--baseline",
        "Hopper",
    )
    assert_one_line_error(
        run("--env", "Hopper", "--baseline", hopper_files[0], "--candidate", CHEETAH),
        "--candidate",
        "HalfCheetah",
    )
    assert_one_line_error(
        run("--env", "Hopper", "--baseline", tmp_path / "missing.npz"), "does not exist"
    )
    assert_one_line_error(
        run("--env", "HalfCheetah", "--baseline", CHEETAH), "--profile to authors", "final-x"
    )


class Payload:
    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_cli_pickle_payload_never_runs(monkeypatch, tmp_path, hopper_files):
    monkeypatch.setattr(rb, "failures", _never)
    marker = tmp_path / "PWNED"
    packed = np.empty(3, dtype=object)
    packed[:] = [Payload(marker), np.zeros(11), np.ones(11)]
    hostile = tmp_path / "lin_policy_plus.npz"
    np.savez(hostile, packed)
    with pytest.raises(FileNotFoundError):  # the payload is live: pickle would run it
        pickle.loads(pickle.dumps(Payload(tmp_path / "no" / "such" / "dir")))
    for group in ("--baseline", "--candidate"):
        files = [hostile] if group == "--baseline" else [hopper_files[0], "--candidate", hostile]
        r = run("--env", "Hopper", "--baseline", *files)
        assert_one_line_error(r, group)
        assert not marker.exists(), "the payload ran"

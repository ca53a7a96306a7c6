"""Every switch of ``--profile paper|authors`` (issue 8) against a small, hand-computed case.

The env-level switches (clipping, noise order, held pushes in ``xfrc_applied``, v4 models) are
tested in test_envs_authors.py and test_envs_v4.py; here: the ARS step, the normaliser merge,
what ``ars_epoch``/``train``/``evaluate_policy``/the CLI do with a profile, and that the paper
profile is the default bit for bit.
"""

from __future__ import annotations

import csv
import json
import math
import warnings
from dataclasses import replace
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim.ars import ARSConfig, ars_epoch, ars_step, epoch_rng
from lowdim.cli import app
from lowdim.commands.demo import embedded_policy_path
from lowdim.dims import madogram, mesh_dimension, variogram
from lowdim.envs import BatchEnv, Push, rollout
from lowdim.evaluate import evaluate_policy
from lowdim.policy import LinearPolicy, RunningStats, load_policy
from lowdim.postprocess import make_postprocessor
from lowdim.profile import Profile
from lowdim.run import LEGACY_METRIC_FIELDS, TIMING_FIELDS, RunFolder, TrainConfig, train

IDENTITY = make_postprocessor("identity")
EVAL = dict(episodes=2, steps=400, return_steps=300, transient=50, threads=1)


# --- 1. the ARS step ----------------------------------------------------------------------------

R_PLUS, R_MINUS = np.array([3.0, 1.0]), np.array([1.0, 2.0])
DELTAS = np.array([[[1.0, 2.0]], [[-1.0, 0.5]]])  # two directions of a (1 x 2) theta
ALPHA = 0.1


def test_ars_step_top_1_by_hand():
    # max(r+, r-) = [3, 2]: direction 0 is kept; its returns are 3 and 1.
    # population std of [3, 1] = 1; sample std = sqrt(((3-2)^2 + (1-2)^2) / 1) = sqrt(2).
    step, sigma, kept = ars_step(R_PLUS, R_MINUS, DELTAS, top=1, step_size=ALPHA, rule="paper")
    assert list(kept) == [0]
    assert sigma == pytest.approx(1.0, rel=1e-15)
    # alpha / (b sigma) * (3 - 1) * delta_0 = 0.1 / 1 * 2 * [1, 2]
    np.testing.assert_allclose(step, [[0.2, 0.4]], rtol=1e-14)

    step, sigma, kept = ars_step(R_PLUS, R_MINUS, DELTAS, top=1, step_size=ALPHA, rule="authors")
    assert list(kept) == [0]
    assert sigma == pytest.approx(math.sqrt(2.0), rel=1e-15)
    # alpha / (N sigma + 1e-6) with N = 2 directions (not b = 1)
    factor = 0.1 / (2 * math.sqrt(2.0) + 1e-6)
    np.testing.assert_allclose(step, [[factor * 2 * 1.0, factor * 2 * 2.0]], rtol=1e-14)


def test_ars_step_top_2_by_hand():
    # kept returns [3, 1, 1, 2]: mean 1.75, squared deviations 1.5625 + 0.5625 + 0.5625 + 0.0625
    # = 2.75; population variance 2.75 / 4, sample variance 2.75 / 3.
    # sum (r+ - r-) delta = 2 * [1, 2] + (1 - 2) * [-1, 0.5] = [3, 3.5]
    step, sigma, kept = ars_step(R_PLUS, R_MINUS, DELTAS, top=2, step_size=ALPHA, rule="paper")
    assert list(kept) == [0, 1]
    assert sigma == pytest.approx(math.sqrt(2.75 / 4), rel=1e-15)
    factor = 0.1 / (2 * math.sqrt(2.75 / 4))
    np.testing.assert_allclose(step, [[3.0 * factor, 3.5 * factor]], rtol=1e-14)

    step, sigma, kept = ars_step(R_PLUS, R_MINUS, DELTAS, top=2, step_size=ALPHA, rule="authors")
    assert sigma == pytest.approx(math.sqrt(2.75 / 3), rel=1e-15)
    factor = 0.1 / (2 * math.sqrt(2.75 / 3) + 1e-6)
    np.testing.assert_allclose(step, [[3.0 * factor, 3.5 * factor]], rtol=1e-14)


def test_equal_kept_returns_give_a_zero_paper_step():
    # direction 0 is kept (max 2 > 1) and both its returns are 2: no signal.
    r_plus, r_minus = np.array([2.0, 1.0]), np.array([2.0, 0.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division by zero
        step, sigma, kept = ars_step(r_plus, r_minus, DELTAS, top=1, step_size=ALPHA)
    assert list(kept) == [0] and sigma == 0.0
    assert step.shape == (1, 2) and np.all(step == 0.0)
    step, sigma, _ = ars_step(r_plus, r_minus, DELTAS, top=1, step_size=ALPHA, rule="authors")
    assert sigma == 0.0 and np.all(step == 0.0)  # (2 - 2) * alpha / 1e-6


def test_unknown_step_rule_is_refused():
    with pytest.raises(ValueError, match="rule"):
        ars_step(R_PLUS, R_MINUS, DELTAS, top=1, step_size=ALPHA, rule="chan")


# --- 2. the normaliser merge --------------------------------------------------------------------

# Old statistics from 4 states: column 0 is [0, 2, 0, 2] (mean 1, variance 1), column 1 is
# [8, 12, 8, 12] (mean 10, variance 4).
OLD_ROWS = np.array([[0.0, 8.0], [2.0, 12.0], [0.0, 8.0], [2.0, 12.0]])
# A batch of 2: column 0 is [3, 5] (mean 4, variance 1), column 1 is [7, 7] (variance 0 < 1e-6).
BATCH = np.array([[3.0, 7.0], [5.0, 7.0]])


def old_stats() -> RunningStats:
    stats = RunningStats(2)
    stats.update(OLD_ROWS)
    assert stats.count == 4
    np.testing.assert_allclose(stats.mean, [1.0, 10.0])
    np.testing.assert_allclose(stats.std, [1.0, 2.0])
    return stats


def test_authors_merge_by_hand():
    stats = old_stats()
    stats.update(BATCH, rule="authors")
    # mean = (n m_b + N m_o) / (n + N), n = 2, N = 4: (2*4 + 4*1)/6 = 2, (2*7 + 4*10)/6 = 9
    np.testing.assert_allclose(stats.mean, [2.0, 9.0], rtol=1e-15)
    # var = (n v_b + N v_o) / (n + N): (2*1 + 4*1)/6 = 1; column 1's batch variance is 0, so it
    # keeps its old variance 4 (std 2)
    np.testing.assert_allclose(stats.std, [1.0, 2.0], rtol=1e-15)
    assert stats.count == 6


def test_chan_merge_is_the_exact_pooled_std_and_differs_from_the_authors():
    stats = old_stats()
    stats.update(BATCH)  # rule="chan", the default
    both = np.concatenate([OLD_ROWS, BATCH])
    np.testing.assert_allclose(stats.mean, both.mean(axis=0), rtol=1e-14)
    np.testing.assert_allclose(stats.std, both.std(axis=0), rtol=1e-14)
    # by hand: column 0 is [0, 2, 0, 2, 3, 5], mean 2, variance (4+0+4+0+1+9)/6 = 3
    assert stats.std[0] == pytest.approx(math.sqrt(3.0), rel=1e-14)
    # The means (1 and 4) lie far apart: the authors' rule leaves that term out (std 1).
    authors = old_stats()
    authors.update(BATCH, rule="authors")
    assert stats.std[0] / authors.std[0] == pytest.approx(math.sqrt(3.0), rel=1e-14)
    # column 1: [8, 12, 8, 12, 7, 7], mean 9, variance (1+9+1+9+4+4)/6 = 28/6, against 4
    assert stats.std[1] == pytest.approx(math.sqrt(28 / 6), rel=1e-14)
    assert authors.std[1] == pytest.approx(2.0, rel=1e-15)


def test_authors_merge_with_old_weight_0_replaces_the_old_statistics():
    batch = np.array([[3.0, 6.0], [5.0, 9.0], [4.0, 0.0]])  # means 4, 5; variances 2/3, 14
    stats = old_stats()
    stats.update(batch, rule="authors", old_weight=0)
    np.testing.assert_allclose(stats.mean, [4.0, 5.0], rtol=1e-15)
    np.testing.assert_allclose(stats.std, [math.sqrt(2 / 3), math.sqrt(14.0)], rtol=1e-14)
    assert stats.count == 3
    # ... except for a column whose batch variance is below 1e-6: that keeps its old variance
    stats = old_stats()
    stats.update(BATCH, rule="authors", old_weight=0)
    np.testing.assert_allclose(stats.mean, [4.0, 7.0], rtol=1e-15)
    np.testing.assert_allclose(stats.std, [1.0, 2.0], rtol=1e-15)  # batch's 1, old 2
    assert stats.count == 2


def test_authors_merge_skips_nan_rows_and_an_all_nan_batch_changes_nothing():
    stats = old_stats()
    stats.update(np.vstack([BATCH, [np.nan, np.nan]]), rule="authors")
    reference = old_stats()
    reference.update(BATCH, rule="authors")
    np.testing.assert_array_equal(stats.mean, reference.mean)
    np.testing.assert_array_equal(stats.m2, reference.m2)
    stats = old_stats()
    stats.update(np.full((3, 2), np.nan), rule="authors", old_weight=0)
    np.testing.assert_array_equal(stats.mean, old_stats().mean)
    np.testing.assert_array_equal(stats.std, old_stats().std)
    with pytest.raises(ValueError, match="rule"):
        stats.update(BATCH, rule="paper")


# --- 3. ars_epoch with a fake rollout -----------------------------------------------------------


class FakeRollout:
    """Returns a known nonlinear function of the weights; records every call's kwargs/states."""

    def __init__(self, gradient, n_obs, steps=5):
        self.gradient, self.n_obs, self.steps, self.calls = gradient, n_obs, steps, []

    def __call__(self, env, W, b, mean, std, *, steps, rng, record_states=False, **kwargs):
        theta = np.concatenate([W, b[:, :, None]], axis=2)
        returns = np.einsum("pij,ij->p", theta, self.gradient) ** 3
        P = len(W)
        states = rng.normal(3.0, 2.0, (P, steps, self.n_obs))
        self.calls.append(SimpleNamespace(kwargs=kwargs, states=states, returns=returns))
        return SimpleNamespace(
            returns=returns,
            lengths=np.full(P, steps),
            terminated=np.zeros(P, bool),
            states=states,
            final_x=np.zeros(P),
            steps_taken=P * steps,
        )


N_ACT, N_OBS, N_DIRS, TOP = 2, 3, 4, 2
CONFIG = ARSConfig(step_size=0.1, noise=0.2, directions=N_DIRS, top=TOP, rollout_steps=5)


def loaded_policy() -> LinearPolicy:
    """A policy with a normaliser of its own (as if loaded with --init): mean 0, std ~1."""
    stats = RunningStats(N_OBS)
    stats.update(np.random.default_rng(1).normal(size=(50, N_OBS)))
    return LinearPolicy(np.ones((N_ACT, N_OBS)), np.full(N_ACT, 0.5), stats)


def run_epoch(profile, first_epoch=False):
    fake = FakeRollout(np.random.default_rng(9).normal(size=(N_ACT, N_OBS + 1)), N_OBS)
    policy = loaded_policy()
    new, metrics = ars_epoch(
        policy,
        None,
        IDENTITY,
        CONFIG,
        epoch_rng(4, 2),
        rollout_fn=fake,
        profile=profile,
        first_epoch=first_epoch,
    )
    assert len(fake.calls) == 1
    return policy, new, metrics, fake.calls[0]


def test_authors_epoch_steps_unclipped_and_uses_the_authors_step():
    policy, new, metrics, call = run_epoch("authors")
    assert call.kwargs.get("clip_actions") is False
    theta = np.concatenate([policy.W, policy.b[:, None]], axis=1)
    deltas = epoch_rng(4, 2).standard_normal((N_DIRS, *theta.shape))  # drawn first
    r_plus, r_minus = call.returns[:N_DIRS], call.returns[N_DIRS:]
    step, sigma, kept = ars_step(
        r_plus, r_minus, deltas, top=TOP, step_size=CONFIG.step_size, rule="authors"
    )
    np.testing.assert_allclose(new.W, (theta + step)[:, :N_OBS], rtol=1e-13)
    np.testing.assert_allclose(new.b, (theta + step)[:, N_OBS], rtol=1e-13)
    assert metrics["sigma_r"] == sigma
    paper_step = ars_step(r_plus, r_minus, deltas, top=TOP, step_size=CONFIG.step_size)[0]
    assert not np.allclose(step, paper_step)  # the rule made a difference
    # the authors' training curve: the mean of the 2b kept post-processed returns
    top_mean = (r_plus[kept].sum() + r_minus[kept].sum()) / (2 * TOP)
    assert metrics["post_return_top_mean"] == pytest.approx(top_mean, rel=1e-12)
    assert metrics["post_return_top_mean"] != pytest.approx(metrics["post_return_mean"])


def test_paper_epoch_clips_and_has_the_top_mean_metric():
    _, _, metrics, call = run_epoch(Profile("paper"))
    assert "clip_actions" not in call.kwargs
    r_plus, r_minus = call.returns[:N_DIRS], call.returns[N_DIRS:]
    kept = np.argsort(-np.maximum(r_plus, r_minus), kind="stable")[:TOP]
    assert metrics["post_return_top_mean"] == pytest.approx(
        np.mean([*r_plus[kept], *r_minus[kept]]), rel=1e-12
    )
    _, _, _, call = run_epoch(Profile("paper", train_clip_actions=False))
    assert call.kwargs.get("clip_actions") is False  # the switch alone


def test_authors_first_epoch_replaces_a_loaded_normaliser_later_epochs_merge():
    policy, new, _, call = run_epoch("authors", first_epoch=True)
    states = call.states.reshape(-1, N_OBS)
    np.testing.assert_allclose(new.stats.mean, states.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(new.stats.std, states.std(axis=0), rtol=1e-12)
    assert new.stats.count == len(states)

    policy, new, _, call = run_epoch("authors", first_epoch=False)
    states = call.states.reshape(-1, N_OBS)
    n, old = len(states), policy.stats.count
    expected_mean = (n * states.mean(axis=0) + old * policy.mean) / (n + old)
    expected_var = (n * states.var(axis=0) + old * policy.std**2) / (n + old)
    np.testing.assert_allclose(new.stats.mean, expected_mean, rtol=1e-12)
    np.testing.assert_allclose(new.stats.std**2, expected_var, rtol=1e-12)
    assert new.stats.count == n + old
    assert not np.allclose(new.stats.mean, states.mean(axis=0))

    # the paper profile's first epoch merges (Chan) whatever first_epoch says
    policy, new, _, call = run_epoch("paper", first_epoch=True)
    both = np.concatenate([np.random.default_rng(1).normal(size=(50, N_OBS)), states])
    np.testing.assert_allclose(new.stats.mean, both.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(new.stats.std, both.std(axis=0), rtol=1e-12)


def test_paper_profile_epoch_equals_the_default():
    results = [run_epoch(p)[1:3] for p in (None, "paper", Profile("paper"))]
    (base, base_metrics), *others = results
    for new, metrics in others:
        np.testing.assert_array_equal(new.W, base.W)
        np.testing.assert_array_equal(new.b, base.b)
        np.testing.assert_array_equal(new.stats.mean, base.stats.mean)
        np.testing.assert_array_equal(new.stats.m2, base.stats.m2)
        assert metrics == base_metrics


# --- 4. train on a real environment -------------------------------------------------------------


def tiny_config(epochs: int) -> TrainConfig:
    ars = ARSConfig(directions=2, top=1, rollout_steps=60)
    return TrainConfig(
        env="HalfCheetah", epochs=epochs, seed=3, ars=ars, profile=Profile("authors")
    )


def rows_without_timing(folder):
    with (folder / "metrics.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    return reader.fieldnames, [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in rows]


def assert_same_policy(a: LinearPolicy, b: LinearPolicy) -> None:
    np.testing.assert_array_equal(a.W, b.W)
    np.testing.assert_array_equal(a.b, b.b)
    np.testing.assert_array_equal(a.stats.mean, b.stats.mean)
    np.testing.assert_array_equal(a.stats.m2, b.stats.m2)
    assert a.stats.count == b.stats.count and a.env == b.env


@pytest.mark.jitter
def test_train_with_the_authors_profile_records_it_and_resumes_exactly(tmp_path):
    straight = train(tiny_config(2), tmp_path / "straight", threads=1)
    config = json.loads((tmp_path / "straight" / "config.json").read_text())
    assert config["profile"] == Profile("authors").to_dict()
    assert RunFolder(tmp_path / "straight").read_config() == tiny_config(2)
    assert straight.policy.env == "HalfCheetah-v4"
    assert load_policy(tmp_path / "straight" / "policy.npz").env == "HalfCheetah-v4"
    # The run is the authors' epochs on HalfCheetah-v4: epoch 0 replaces the (empty)
    # normaliser, epoch 1 merges into it; every rollout stepped with unclipped actions.
    env = BatchEnv("HalfCheetah-v4", 4, nthread=1)
    calls = []

    def recording(*args, **kwargs):
        calls.append(kwargs)
        return rollout(*args, **kwargs)

    replay = LinearPolicy.zeros(17, 6, "HalfCheetah-v4")
    for epoch in range(2):
        replay, _ = ars_epoch(
            replay,
            env,
            IDENTITY,
            tiny_config(2).ars,
            epoch_rng(3, epoch),
            rollout_fn=recording,
            profile="authors",
            first_epoch=epoch == 0,
            threads=1,
        )
    assert_same_policy(replay, straight.policy)
    assert [c.get("clip_actions") for c in calls] == [False, False]
    assert straight.policy.stats.count == 2 * 4 * 60  # both epochs' states (never terminates)
    paper = LinearPolicy.zeros(17, 6, "HalfCheetah-v4")
    paper, _ = ars_epoch(paper, env, IDENTITY, tiny_config(2).ars, epoch_rng(3, 0), threads=1)
    replay = LinearPolicy.zeros(17, 6, "HalfCheetah-v4")
    replay, _ = ars_epoch(
        replay,
        env,
        IDENTITY,
        tiny_config(2).ars,
        epoch_rng(3, 0),
        profile="authors",
        first_epoch=True,
        threads=1,
    )
    assert not np.allclose(paper.W, replay.W)  # the profile makes a difference

    header, rows = rows_without_timing(tmp_path / "straight")
    assert "post_return_top_mean" in header and len(rows) == 2
    assert all(math.isfinite(float(r["post_return_top_mean"])) for r in rows)
    # top 1 of 2 directions: the kept pair's mean is at least the mean of all four
    assert all(float(r["post_return_top_mean"]) >= float(r["post_return_mean"]) for r in rows)

    train(tiny_config(1), tmp_path / "split", threads=1)
    resumed = train(tiny_config(2), tmp_path / "split", resume=True, threads=1)
    assert_same_policy(resumed.policy, straight.policy)
    assert rows_without_timing(tmp_path / "split") == (header, rows)

    # A run written before post_return_top_mean (legacy header) still resumes, exactly.
    train(tiny_config(1), tmp_path / "legacy", threads=1)
    metrics = tmp_path / "legacy" / "metrics.csv"
    with metrics.open(newline="") as f:
        old_rows = list(csv.DictReader(f))
    with metrics.open("w", newline="") as f:
        writer = csv.DictWriter(f, LEGACY_METRIC_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(old_rows)
    resumed = train(tiny_config(2), tmp_path / "legacy", resume=True, threads=1)
    assert_same_policy(resumed.policy, straight.policy)
    header, legacy_rows = rows_without_timing(tmp_path / "legacy")
    assert "post_return_top_mean" in header
    assert legacy_rows[0]["post_return_top_mean"] == ""  # not known for the old epoch
    assert legacy_rows[1] == rows[1]


# --- 5. evaluate_policy -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cheetah(shipped_cheetah) -> LinearPolicy:
    return shipped_cheetah


def normalized_trajectories(policy, evaluation):
    return [policy.normalize(s)[EVAL["transient"] :] for s in evaluation.states]


@pytest.mark.jitter
def test_mesh_d0_follows_the_profile_and_the_override(cheetah):
    authors = evaluate_policy(cheetah, "HalfCheetah", profile="authors", keep_states=True, **EVAL)
    paper = evaluate_policy(cheetah, "HalfCheetah", profile="paper", keep_states=True, **EVAL)
    assert authors.env == "HalfCheetah-v4" and paper.env == "HalfCheetah"
    for evaluation, d0 in ((authors, 1e-6), (paper, 1e-2)):
        for i, states in enumerate(normalized_trajectories(cheetah, evaluation)):
            mesh = mesh_dimension(states, d0=d0)
            assert evaluation.lower[i] == float(mesh.lower)
            assert evaluation.upper[i] == float(mesh.upper)
    # d0 overrides the profile's: the authors' states measured from 1e-2
    coarse = evaluate_policy(cheetah, "HalfCheetah", profile="authors", d0=1e-2, **EVAL)
    states = normalized_trajectories(cheetah, authors)
    assert list(coarse.lower) == [float(mesh_dimension(s, d0=1e-2).lower) for s in states]
    assert not np.array_equal(coarse.upper, authors.upper)


@pytest.mark.jitter
def test_record_noisy_obs_measures_the_noisy_observations(cheetah):
    obs_std = 0.05
    runs = {
        switch: evaluate_policy(
            cheetah,
            "HalfCheetah",
            profile=Profile("authors", record_noisy_obs=switch),
            obs_std=obs_std,
            keep_states=True,
            seed=2,
            **EVAL,
        )
        for switch in (True, False)
    }
    noisy, clean = runs[True], runs[False]
    # the same motion (the switch draws no random numbers) ...
    np.testing.assert_array_equal(noisy.returns, clean.returns)
    np.testing.assert_array_equal(noisy.final_x, clean.final_x)
    # ... recorded differently: by exactly the observation noise
    difference = noisy.states - clean.states
    assert np.std(difference) == pytest.approx(obs_std, rel=0.05)
    assert abs(np.mean(difference)) < 0.05 * obs_std
    assert np.all(noisy.madogram > clean.madogram)
    # the presets: authors' recorded states are the noisy ones, paper's the clean ones
    authors = evaluate_policy(
        cheetah, "HalfCheetah", profile="authors", obs_std=obs_std, seed=2, keep_states=True, **EVAL
    )
    np.testing.assert_array_equal(authors.states, noisy.states)
    paper = evaluate_policy(
        cheetah, "HalfCheetah", obs_std=obs_std, seed=2, keep_states=True, **EVAL
    )
    paper_noisy = evaluate_policy(
        cheetah,
        "HalfCheetah",
        obs_std=obs_std,
        seed=2,
        profile=Profile("paper", record_noisy_obs=True),
        keep_states=True,
        **EVAL,
    )
    np.testing.assert_array_equal(paper.returns, paper_noisy.returns)
    assert np.std(paper_noisy.states - paper.states) == pytest.approx(obs_std, rel=0.05)


@pytest.mark.jitter
def test_push_hold_switch_equals_a_held_push(cheetah):
    kw = dict(seed=1, keep_states=True, **EVAL)
    switched = evaluate_policy(
        cheetah, "HalfCheetah", push=Push(50.0, 0.2), profile=Profile("paper", push_hold=True), **kw
    )
    held = evaluate_policy(cheetah, "HalfCheetah", push=Push(50.0, 0.2, hold=True), **kw)
    unheld = evaluate_policy(cheetah, "HalfCheetah", push=Push(50.0, 0.2), **kw)
    np.testing.assert_array_equal(switched.states, held.states)
    np.testing.assert_array_equal(switched.returns, held.returns)
    assert not np.array_equal(held.final_x, unheld.final_x)
    assert not np.array_equal(held.states, unheld.states)


@pytest.mark.jitter
def test_failure_rule_follows_the_profile_under_a_disturbance(cheetah):
    """Both profiles judge the same rollouts. The final-x rule is checked as a relation on
    those rollouts at every level, and pinned only where the margin is wide: a 1 mN push
    (final x a few % off the undisturbed runs', far above 0.85 of it) fails nothing, 500 N on
    half the steps (the cheetah tumbles: under half of it) fails everything. Which of two
    moderately (50 N) pushed cheetahs ends below 0.85 is chaos decided by the last bits of
    floating point, so that case asserts the relation only."""
    undisturbed = evaluate_policy(cheetah, "HalfCheetah", **EVAL)
    cases = ((Push(1e-3, 0.2), False), (Push(50.0, 0.2), None), (Push(500.0, 0.5), True))
    for push, all_fail in cases:
        kw = dict(push=push, **EVAL)
        paper = evaluate_policy(cheetah, "HalfCheetah", **kw)
        final_x = evaluate_policy(
            cheetah, "HalfCheetah", profile=Profile("paper", failure="final-x"), **kw
        )
        # the same rollouts, two rules; none terminates (HalfCheetah cannot)
        np.testing.assert_array_equal(paper.final_x, final_x.final_x)
        assert paper.failure_rate == paper.summary()["failure_rate_termination"] == 0.0
        # the reference: the undisturbed runs' mean final x, from the same starts
        assert final_x.reference_final_x == float(np.mean(undisturbed.final_x))
        failed = final_x.final_x < 0.85 * final_x.reference_final_x
        np.testing.assert_array_equal(final_x.failed_authors, failed)
        assert final_x.failure_rate == final_x.summary()["failure_rate_authors"] == failed.mean()
        assert paper.summary()["failure_rate_authors"] == failed.mean()  # reported beside
        ratio = final_x.final_x / final_x.reference_final_x
        if all_fail is True:
            assert (ratio < 0.5).all() and final_x.failure_rate == 1.0, ratio
        elif all_fail is False:
            assert (ratio > 0.9).all() and final_x.failure_rate == 0.0, ratio
    authors = evaluate_policy(cheetah, "HalfCheetah", profile="authors", **kw)
    assert authors.summary()["failure_rule"] == "final-x"
    assert authors.failure_rate == authors.summary()["failure_rate_authors"]
    assert authors.failure_rate == np.mean(authors.final_x < 0.85 * authors.reference_final_x)


def toppling_hopper() -> LinearPolicy:
    policy = LinearPolicy.zeros(11, 3, "Hopper")
    policy.b[:] = [1.0, -1.0, 1.0]  # a constant action that throws it over in a few steps
    return policy


def hopper_start(episodes: int):
    rng = np.random.default_rng(11)
    qpos = np.array([0.0, 1.25, 0, 0, 0, 0]) + rng.uniform(-5e-3, 5e-3, (episodes, 6))
    qvel = rng.uniform(-5e-3, 5e-3, (episodes, 6))
    return qpos, qvel


@pytest.mark.jitter
def test_undisturbed_failure_is_termination_in_both_profiles():
    policy = toppling_hopper()
    for profile in ("paper", "authors"):
        evaluation = evaluate_policy(policy, "Hopper", profile=profile, **EVAL)
        assert evaluation.failed_authors is None and not evaluation.disturbed
        assert evaluation.failure_rate == evaluation.termination_rate == 1.0


@pytest.mark.jitter
def test_returns_past_termination_sum_every_return_step():
    policy = toppling_hopper()
    qpos, qvel = hopper_start(EVAL["episodes"])
    kw = dict(init_qpos=qpos, init_qvel=qvel, **EVAL)
    authors = evaluate_policy(policy, "Hopper", profile="authors", **kw)
    gymnasium_rule = evaluate_policy(
        policy, "Hopper", profile=Profile("authors", returns_past_termination=False), **kw
    )
    assert authors.terminated.all() and (authors.lengths < 50).all()
    # Hand sums over Gymnasium's own Hopper-v4, which keeps stepping when told to.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "Hopper-v4 is out of date"
        env = gym.make("Hopper-v4").unwrapped
    env.reset(seed=0)
    action = np.clip(policy.b, -1, 1)
    for i in range(EVAL["episodes"]):
        env.set_state(qpos[i], qvel[i])
        every, until_done, done = 0.0, 0.0, False
        for _ in range(EVAL["return_steps"]):
            _, reward, terminated, _, _ = env.step(action)
            every += reward
            until_done += 0.0 if done else reward
            done = done or terminated
        assert done
        assert authors.returns[i] == pytest.approx(every, rel=1e-9, abs=1e-9)
        assert gymnasium_rule.returns[i] == pytest.approx(until_done, rel=1e-9, abs=1e-9)
    env.close()
    # v4 pays the healthy reward (1 a step) whatever the state: about 290 more
    assert np.all(authors.returns > gymnasium_rule.returns + 200)
    paper = evaluate_policy(policy, "Hopper-v4", **kw)
    np.testing.assert_array_equal(paper.returns, gymnasium_rule.returns)
    # without continuing past termination there is nothing to sum
    stopped = evaluate_policy(
        policy, "Hopper", profile="authors", continue_after_termination=False, **kw
    )
    np.testing.assert_array_equal(stopped.returns, gymnasium_rule.returns)


@pytest.mark.jitter
def test_variation_norm_follows_the_profile(cheetah):
    kw = dict(keep_states=True, **EVAL)
    authors = evaluate_policy(cheetah, "HalfCheetah", profile="authors", **kw)
    euclid = evaluate_policy(
        cheetah, "HalfCheetah", profile=Profile("authors", variation_norm="euclidean"), **kw
    )
    np.testing.assert_array_equal(authors.states, euclid.states)
    assert np.all(authors.variogram > euclid.variogram)
    for i, states in enumerate(normalized_trajectories(cheetah, authors)):
        assert authors.variogram[i] == variogram(states, norm="authors")
        assert authors.madogram[i] == madogram(states, norm="authors")
        assert euclid.variogram[i] == variogram(states)
        assert euclid.madogram[i] == madogram(states)


@pytest.mark.jitter
def test_paper_profile_evaluation_equals_the_default(cheetah):
    kw = dict(action_std=0.05, push=Push(3.0, 0.2), keep_states=True, **EVAL)
    runs = [evaluate_policy(cheetah, "HalfCheetah", profile=p, **kw) for p in (None, "paper")]
    runs.append(evaluate_policy(cheetah, "HalfCheetah", profile=Profile("paper"), **kw))
    base, *others = runs
    for other in others:
        np.testing.assert_array_equal(other.states, base.states)
        assert json.dumps(other.summary()) == json.dumps(base.summary())


# --- 6. the CLI ---------------------------------------------------------------------------------

CLI_ARGS = ["--episodes", "2", "--steps", "400", "--return-steps", "300", "--threads", "1"]


def cli_json(*args):
    r = CliRunner().invoke(app, ["evaluate", str(embedded_policy_path()), *CLI_ARGS, *args])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.jitter
def test_cli_profile_push_hold_and_d0(cheetah):
    authors = cli_json("--profile", "authors", "--json")
    assert authors["profile"] == "authors" and authors["env"] == "HalfCheetah-v4"
    assert authors["failure_rule"] == "final-x"
    api = evaluate_policy(
        cheetah,
        "HalfCheetah",
        profile="authors",
        episodes=2,
        steps=400,
        return_steps=300,
        threads=1,
    )
    assert authors["returns"] == api.summary()["returns"]
    assert authors["lower_mean"] == api.summary()["lower_mean"]

    push = ("--push-magnitude", "50", "--push-rate", "0.2")
    held = cli_json("--json", "--push-hold", *push)
    unheld = cli_json("--json", *push)
    assert held["profile"] == "paper"
    api = evaluate_policy(
        cheetah,
        "HalfCheetah",
        push=Push(50.0, 0.2, hold=True),
        episodes=2,
        steps=400,
        return_steps=300,
        threads=1,
    )
    assert held["returns"] == api.summary()["returns"]
    assert held["returns"] != unheld["returns"]
    unheld_authors = cli_json("--json", "--profile", "authors", "--no-push-hold", *push)
    api = evaluate_policy(
        cheetah,
        "HalfCheetah",
        push=Push(50.0, 0.2),
        episodes=2,
        steps=400,
        return_steps=300,
        threads=1,
        profile=Profile("authors", push_hold=False),
    )
    assert unheld_authors["returns"] == api.summary()["returns"]

    fine = cli_json("--json", "--d0", "1e-6")
    api = evaluate_policy(
        cheetah, "HalfCheetah", d0=1e-6, episodes=2, steps=400, return_steps=300, threads=1
    )
    assert fine["lower_mean"] == api.summary()["lower_mean"]
    assert fine["upper_mean"] == api.summary()["upper_mean"]


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--profile", "nope"], "unknown profile"), (["--d0", "0"], "--d0"), (["--d0", "-1"], "--d0")],
)
def test_cli_bad_profile_or_d0_exit_2_in_one_line(args, message):
    r = CliRunner().invoke(app, ["evaluate", str(embedded_policy_path()), *CLI_ARGS, *args])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in r.output


def test_replace_keeps_a_profile_valid():
    # what the CLI does for --push-hold: a replaced switch is still checked
    assert replace(Profile("authors"), push_hold=False).push_hold is False
    with pytest.raises(ValueError, match="push_hold"):
        replace(Profile("paper"), push_hold="yes")

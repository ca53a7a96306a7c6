"""Instability is failure, never survival (issue 17, item 2).

MuJoCo resets a simulation whose state turns NaN, infinite or huge (``mj_resetData`` after
"Nan, Inf or huge value in QACC"), so a policy blown up by an absurd push looks as if it had
restarted, healthy. Every consumer must count such a run as failed: the rollout, evaluation,
robustness, Monte Carlo and the mesh; the commands report how many, in one note.

The pushes here (1e7 N and 1e12 N on a 14 kg HalfCheetah, 1e12 N on a Hopper) blow up every
simulation they hit by many orders of magnitude; no assertion depends on the step at which
MuJoCo gives up, only on that it does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lowdim.analysis.mesh import StepOutcome
from lowdim.analysis.montecarlo import monte_carlo
from lowdim.envs import BatchEnv, Push, rollout
from lowdim.evaluate import evaluate_policy
from lowdim.experiment.stages import shipped_policy
from lowdim.policy import LinearPolicy, load_policy
from test_hostile_cli import lowdim_process as lowdim  # python -m lowdim.cli in a child


@pytest.fixture(scope="module")
def cheetah_path() -> Path:
    return Path(shipped_policy("HalfCheetah", 0))


@pytest.mark.jitter
def test_batch_env_marks_the_blown_up_simulation_and_leaves_termination_alone():
    env = BatchEnv("Hopper", 3, nthread=1)
    env.reset(np.random.default_rng(0))
    env.xfrc_applied[1, env.torso_id, 0] = 1e12
    zeros = np.zeros((3, env.act_dim))
    env.step(zeros, stop_terminated=False)  # Gymnasium's unwrapped semantics: all keep going
    assert env.unstable.tolist() == [False, True, False]
    assert env.active.all()
    env.xfrc_applied[...] = 0.0
    _, _, terminated = env.step(zeros)  # with stop_terminated, the blown-up one stops
    assert not terminated[1]  # MuJoCo's reset state is healthy: no Gymnasium termination
    assert env.unstable.tolist() == [False, True, False]
    assert env.active.tolist() == [True, False, True]
    env.reset(np.random.default_rng(0))
    assert not env.unstable.any() and env.active.all()


@pytest.mark.jitter
@pytest.mark.parametrize("keep_stepping", [False, True])
def test_a_rollout_stops_a_blown_up_simulation_there(keep_stepping):
    env = BatchEnv("Hopper", 2, nthread=1)
    zero = LinearPolicy.zeros(11, 3, "Hopper")
    args = (zero.W, zero.b, zero.mean, zero.std)
    res = rollout(
        env,
        *args,
        steps=50,
        rng=np.random.default_rng(0),
        record_states=True,
        push=Push(1e12, 1.0),
        continue_after_termination=keep_stepping,
    )
    assert res.unstable is not None and res.unstable.all()
    assert not res.terminated.any()  # Gymnasium's flag: the reset state looks healthy
    assert np.isnan(res.final_x).all() and np.isfinite(res.returns).all()
    assert (res.lengths < 50).all() and res.steps_taken == res.lengths.sum()
    for p in range(2):
        assert np.isfinite(res.states[p, : res.lengths[p]]).all()
        assert np.isnan(res.states[p, res.lengths[p] :]).all()
    calm = rollout(env, *args, steps=50, rng=np.random.default_rng(0))
    assert calm.unstable is None  # reset clears it; nothing blew up


@pytest.mark.jitter
@pytest.mark.parametrize("profile", ["paper", "authors"])
def test_evaluate_counts_every_blown_up_episode_failed(cheetah_path, profile):
    policy = load_policy(cheetah_path)
    ev = evaluate_policy(
        policy, "HalfCheetah", episodes=3, steps=100, push=Push(1e12, 0.2), profile=profile
    )
    assert ev.unstable_episodes == 3 and ev.failed.all()
    assert ev.failure_rate == 1.0 and ev.termination_rate == 1.0
    assert ev.failed_authors is not None and ev.failed_authors.all()
    assert not ev.terminated.any()  # HalfCheetah never terminates: it failed by blowing up
    summary = ev.summary()
    assert summary["unstable_episodes"] == 3 and summary["failure_rate"] == 1.0
    assert summary["failure_rate_termination"] == summary["failure_rate_authors"] == 1.0


def test_monte_carlo_counts_unstable_failures():
    class Blowup:
        n_disturbances = 2

        def __call__(self, states, disturbance):
            failed = disturbance == 1
            return StepOutcome(states, states, failed, failed & (states[:, 0] > 0))

    mc = monte_carlo(
        Blowup(), np.array([[1.0], [-1.0]]), episodes=20, max_steps=100,
        rng=np.random.default_rng(0),
    )  # fmt: skip
    assert mc.failed.all()
    assert mc.unstable_episodes == 10 and not mc.unstable[1::2].any()


@pytest.mark.jitter
def test_mesh_analysis_of_a_huge_push_is_failure_with_one_note(tmp_path, cheetah_path):
    # Was exit 0 with an infinite mesh MFPT, 17 of 20 Monte Carlo episodes "surviving" and
    # 891 MuJoCo warning lines on stderr.
    r = lowdim("mesh-analysis", cheetah_path, "--magnitude", "1e7", "--mc-episodes", 10,
               "--mc-max-steps", 50, "--box-size", 4, "--pushes", 2, "--no-progress", "--json",
               cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["mc_episodes"] == 10 and out["mc_censored"] == 0  # every episode failed
    assert out["mesh_failures"] == out["mesh_transitions"] > 0
    assert 0 <= out["mfpt_mesh"] < 5 and 0 < out["mfpt_monte_carlo"] < 5
    assert out["unstable"] == out["mesh_unstable"] + out["mc_unstable"] > 0
    lines = r.stderr.splitlines()
    assert len(lines) <= 2 and "Traceback" not in r.stderr
    assert any("unstable" in line and "outside the model's range" in line for line in lines)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.jitter
def test_robustness_at_a_huge_push_fails_every_episode_with_a_note(tmp_path, cheetah_path):
    # Was a failure rate of 0.0 with exit 0 and no note.
    p = cheetah_path
    r = lowdim("robustness", "--env", "HalfCheetah", "--profile", "authors", "--disturbance",
               "push", "--level", "1e12", "--baseline", p, p, "--candidate", p, "--episodes", 2,
               "--steps", 100, "--no-progress", "--json", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["baseline_failure_rate"] == 1.0 and out["candidate_failure_rate"] == 1.0
    assert out["baseline_unstable"] == 4 and out["candidate_unstable"] == 2
    assert out["unstable"] == 6
    lines = r.stderr.splitlines()
    assert len(lines) == 1, r.stderr
    assert "6 of 6 episodes unstable" in lines[0] and "outside the model's range" in lines[0]
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.jitter
def test_evaluate_reports_unstable_episodes(tmp_path, cheetah_path):
    r = lowdim("evaluate", cheetah_path, "--episodes", 2, "--steps", 100, "--push-magnitude",
               "1e12", "--push-rate", "0.2", "--json", cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["unstable_episodes"] == 2 and out["failure_rate"] == 1.0
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("lowdim: note: MuJoCo found 2 of 2 episodes")
    assert "outside the model's range" in lines[0]

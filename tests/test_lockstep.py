"""Lockstep training (lowdim.lockstep): runs that share one rollout per epoch are bit for bit the
runs trained alone, in their states and in their run folders; resume, divergence, refusals."""

from __future__ import annotations

import csv
import dataclasses
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from lowdim.ars import ARSConfig, TrainingDiverged
from lowdim.envs import BatchEnv, rollout
from lowdim.envs.batch_env import reset_states
from lowdim.lockstep import LockstepDiverged, split_rollout, train_lockstep
from lowdim.profile import Profile
from lowdim.run import TIMING_FIELDS, RunFolder, TrainConfig, TrainingInterrupted, train


def config(seed, post="identity", directions=2, top=1, epochs=3, env="Hopper", **ars):
    ars = ARSConfig(
        directions=directions, top=top, rollout_steps=ars.pop("rollout_steps", 50), transient=20,
        **ars,
    )  # fmt: skip
    return TrainConfig(env=env, post=post, epochs=epochs, seed=seed, ars=ars, checkpoint_every=2)


# Hopper falls within 50 steps now and then, so rollouts end at different lengths; two seeds,
# two post-processors (lower-mesh measures the states after the transient), N 2 and 3.
CONFIGS = [config(0), config(1, post="lower-mesh", directions=3, top=2)]


SHORT = {"directions": 2, "top": 1, "rollout_steps": 50}


def reproducible(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in rows]


def read_rows(path: Path) -> list[dict[str, str]]:
    with (path / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def assert_same_state(a, b) -> None:
    for name in ("W", "b"):
        np.testing.assert_array_equal(getattr(a.policy, name), getattr(b.policy, name), name)
    for name in ("mean", "m2", "std"):
        np.testing.assert_array_equal(getattr(a.policy.stats, name), getattr(b.policy.stats, name))
    assert a.policy.stats.count == b.policy.stats.count
    assert (a.epoch, a.timesteps) == (b.epoch, b.timesteps)
    assert reproducible(a.metrics) == reproducible(b.metrics)


def assert_same_folder(a: Path, b: Path) -> None:
    assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
    assert (a / "config.json").read_text() == (b / "config.json").read_text()
    assert reproducible(read_rows(a)) == reproducible(read_rows(b))
    with np.load(a / "policy.npz") as pa, np.load(b / "policy.npz") as pb:
        assert set(pa.files) == set(pb.files)
        for key in pa.files:
            np.testing.assert_array_equal(pa[key], pb[key], err_msg=key)
    assert_same_state(RunFolder(a).load_checkpoint(), RunFolder(b).load_checkpoint())


@pytest.fixture
def alone(tmp_path_factory):
    """Each of CONFIGS trained alone with run.train: ``(folders, states)``. Made for each test
    (a second or so): under ``--fp-jitter`` a module's fixture would be made before the
    perturbation is installed, and a test's lockstep runs after."""
    root = tmp_path_factory.mktemp("alone")
    folders = [root / f"run{i}" for i in range(len(CONFIGS))]
    states = [train(c, out, threads=1) for c, out in zip(CONFIGS, folders, strict=True)]
    return folders, states


@pytest.mark.jitter
def test_reset_states_draws_what_reset_draws():
    # to 1e-9: reset() starts the simulator, which --fp-jitter perturbs by ~1e-12 (in every
    # xdist worker); a draw out of order or of another law would be off by ~0.1
    for name in ("Hopper", "HalfCheetah"):  # uniform and normal qvel noise
        env = BatchEnv(name, 3, 1)
        rng, again = np.random.default_rng(5), np.random.default_rng(5)
        env.reset(rng)
        qpos, qvel = reset_states(env.spec, env._init_qpos, env._init_qvel, 3, again)
        np.testing.assert_allclose(env.qpos, qpos, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(env.qvel, qvel, rtol=1e-9, atol=1e-9)
        assert rng.random() == again.random()  # the same number of draws


@pytest.mark.jitter
def test_a_training_rollout_steps_each_simulation_its_length_and_splits_exactly():
    # steps_taken of a run alone is its lengths summed (split_rollout relies on it)
    env = BatchEnv("Hopper", 6, 1)
    rng = np.random.default_rng(2)
    W = 0.05 * rng.standard_normal((6, env.act_dim, env.obs_dim))  # some fall, some not
    b, mean, std = np.zeros((6, env.act_dim)), np.zeros(env.obs_dim), np.ones(env.obs_dim)
    whole = rollout(env, W, b, mean, std, steps=60, rng=np.random.default_rng(3))
    assert whole.terminated.any() and not whole.terminated.all()
    assert whole.steps_taken == whole.lengths.sum()
    qpos, qvel = reset_states(env.spec, env._init_qpos, env._init_qvel, 6, np.random.default_rng(3))
    alone = rollout(BatchEnv("Hopper", 2, 1), W[4:], b[4:], mean, std, steps=60,
                    rng=np.random.default_rng(0), init_qpos=qpos[4:], init_qvel=qvel[4:],
                    record_states=True)  # fmt: skip
    full = rollout(env, W, b, mean, std, steps=60, rng=np.random.default_rng(3),
                   record_states=True)  # fmt: skip
    part = split_rollout(full, 4, 6)
    for field in ("returns", "lengths", "terminated", "states", "final_x"):
        np.testing.assert_array_equal(getattr(part, field), getattr(alone, field), field)
    assert part.steps_taken == alone.steps_taken and part.unstable is alone.unstable is None


@pytest.mark.jitter
def test_lockstep_runs_equal_the_runs_trained_alone(tmp_path, alone):
    folders, states = alone
    outs = [tmp_path / f"run{i}" for i in range(len(CONFIGS))]
    seen = []
    together = train_lockstep(
        CONFIGS, outs, threads=1, on_epoch=lambda i, state, row: seen.append((i, state.epoch))
    )
    assert seen == [(0, 1), (1, 1), (0, 2), (1, 2), (0, 3), (1, 3)]
    assert any(float(row["terminated_frac"]) > 0 for s in states for row in s.metrics)
    for mine, theirs, out, folder in zip(together, states, outs, folders, strict=True):
        assert_same_state(mine, theirs)
        assert_same_folder(out, folder)


@pytest.mark.jitter
def test_runs_without_folders_and_a_run_repeated(alone):
    # the same config twice (same seed: the same random numbers) and no folders
    _, states = alone
    together = train_lockstep([CONFIGS[1], CONFIGS[0], CONFIGS[1]], [None] * 3, threads=1)
    for mine, theirs in zip(together, [states[1], states[0], states[1]], strict=True):
        assert_same_state(mine, theirs)


@pytest.mark.jitter
def test_the_authors_profile_unclipped_actions_and_normaliser_equal_alone():
    authors = [dataclasses.replace(c, profile=Profile("authors"), epochs=2) for c in CONFIGS]
    together = train_lockstep(authors, [None, None], threads=1)
    for mine, c in zip(together, authors, strict=True):
        assert_same_state(mine, train(c, None, threads=1))


@pytest.mark.jitter
def test_resume_from_other_epochs_equals_uninterrupted(tmp_path, alone):
    folders, states = alone
    outs = [tmp_path / "a", tmp_path / "b"]
    short = [dataclasses.replace(CONFIGS[0], epochs=2), dataclasses.replace(CONFIGS[1], epochs=1)]
    train_lockstep(short, outs, threads=1)  # run 1 stops after 1 epoch, run 0 goes on alone
    assert [RunFolder(o).load_checkpoint().epoch for o in outs] == [2, 1]
    resumed = train_lockstep(CONFIGS, outs, resume=True, threads=1)
    for mine, theirs, out, folder in zip(resumed, states, outs, folders, strict=True):
        assert_same_state(mine, theirs)
        assert_same_folder(out, folder)
    again = train_lockstep(CONFIGS, outs, resume=True, threads=1)  # all done: nothing runs
    for mine, theirs in zip(again, states, strict=True):
        assert_same_state(mine, theirs)


@pytest.mark.jitter
def test_a_signal_checkpoints_every_run_and_resume_is_exact(tmp_path, alone):
    folders, states = alone
    outs = [tmp_path / "a", tmp_path / "b"]

    def interrupt(i, state, row):
        if state.epoch == 1 and i == 0:
            os.kill(os.getpid(), signal.SIGINT)  # noticed once this epoch is written

    with pytest.raises(TrainingInterrupted, match="run 0 after epoch 1 of 3") as caught:
        train_lockstep(CONFIGS, outs, threads=1, on_epoch=interrupt)
    assert caught.value.signum == signal.SIGINT
    assert [RunFolder(o).load_checkpoint().epoch for o in outs] == [1, 1]
    assert [len(read_rows(o)) for o in outs] == [1, 1]
    resumed = train_lockstep(CONFIGS, outs, resume=True, threads=1)
    for mine, theirs, out, folder in zip(resumed, states, outs, folders, strict=True):
        assert_same_state(mine, theirs)
        assert_same_folder(out, folder)


@pytest.mark.jitter
def test_a_diverging_run_is_checkpointed_and_dropped_while_the_others_train(tmp_path, alone):
    _, states = alone
    absurd = config(0, epochs=3, step_size=1e300)  # its first step is divergence
    with pytest.raises(TrainingDiverged) as by_itself:
        train(absurd, tmp_path / "alone", threads=1)
    outs = [tmp_path / "bad", tmp_path / "good"]
    with pytest.raises(LockstepDiverged, match="1 of 2 lockstep runs diverged") as caught:
        train_lockstep([absurd, CONFIGS[1]], outs, threads=1)
    assert list(caught.value.diverged) == [0]
    expected = str(by_itself.value).replace(str(tmp_path / "alone"), str(outs[0]))
    assert caught.value.diverged[0] == expected
    assert RunFolder(outs[0]).load_checkpoint().epoch == 0
    assert_same_state(caught.value.states[1], states[1])


@pytest.mark.parametrize(
    ("other", "message"),
    [
        (config(1, env="HalfCheetah"), "same environment: run 0 has 'Hopper', run 1 has"),
        (config(1, rollout_steps=40), "same rollout steps: run 0 has 50, run 1 has 40"),
        (config(1, post="box-count"), "run 1: unknown post-processor"),
        (
            dataclasses.replace(config(1), profile=Profile("paper", train_clip_actions=False)),
            r"same training action clipping \(profile train_clip_actions\): run 0 has True",
        ),
        (
            TrainConfig(env="Hopper", post="lower-mesh", ars=ARSConfig(transient=49, **SHORT)),
            "run 1: the lower-mesh post-processor leaves out the first 49 states",
        ),
    ],
)
def test_runs_that_cannot_share_an_env_are_refused_before_anything_is_written(
    tmp_path, other, message
):
    outs = [tmp_path / "a", tmp_path / "b"]
    with pytest.raises(ValueError, match=message):
        train_lockstep([CONFIGS[0], other], outs, threads=1)
    assert not any(o.exists() for o in outs)


def test_refusals_of_folders_and_lists(tmp_path):
    with pytest.raises(ValueError, match="same run folder"):
        train_lockstep(CONFIGS, [tmp_path / "a", tmp_path / "a"], threads=1)
    with pytest.raises(ValueError, match="2 configs but 1 run folders"):
        train_lockstep(CONFIGS, [tmp_path / "a"], threads=1)
    with pytest.raises(ValueError, match="at least one run"):
        train_lockstep([], [], threads=1)
    assert not (tmp_path / "a").exists()


def test_lockstep_refuses_a_post_that_trains_under_noise(tmp_path):
    """One batched rollout would draw every run's noise together, so no run would be the one
    it is alone: refused before anything is written."""
    from lowdim.lockstep import train_lockstep
    from lowdim.run import TrainConfig

    configs = [
        TrainConfig(env="HalfCheetah", post=p, seed=0) for p in ("lower-mesh", "lower-mesh-noisy")
    ]
    outs = [tmp_path / "a", tmp_path / "b"]
    with pytest.raises(
        ValueError, match="run 1's post-processor 'lower-mesh-noisy' trains under noise"
    ):
        train_lockstep(configs, outs)
    assert not any(o.exists() for o in outs)

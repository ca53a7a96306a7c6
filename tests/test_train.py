"""``lowdim train``: run folders, determinism, exact resume after a real signal, bad inputs."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim.ars import ARSConfig, TrainingDiverged
from lowdim.cli import app
from lowdim.policy import LinearPolicy, load_policy
from lowdim.profile import Profile
from lowdim.run import TIMING_FIELDS, RunFolder, TrainConfig, train
from test_ars_fakes import LinearQuadratic, lq_rollout

TINY = ["--directions", "3", "--top", "2", "--rollout-steps", "250", "--transient", "50"]
LOWDIM = str(Path(sys.executable).with_name("lowdim"))


def run_cli(*args: str):
    return CliRunner().invoke(app, [*map(str, args)])


def read_rows(path: Path) -> list[dict[str, str]]:
    with (path / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def reproducible(rows):
    return [{k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in rows]


def assert_same_policy(a: Path, b: Path) -> None:
    with np.load(a / "policy.npz") as pa, np.load(b / "policy.npz") as pb:
        assert set(pa.files) == set(pb.files)
        for key in pa.files:
            np.testing.assert_array_equal(pa[key], pb[key], err_msg=key)


def train_args(out, *extra, epochs=4, post="lower-mesh"):
    return ["train", "--env", "HalfCheetah", "--post", post, "--epochs", epochs, "--seed", 7,
            "--out", out, *TINY, "--no-progress", *extra]  # fmt: skip


@pytest.mark.jitter
def test_run_folder_and_same_seed_is_identical_across_runs_and_thread_counts(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = run_cli(*train_args(one, "--threads", "1", "--json"))
    assert r1.exit_code == 0, r1.output
    r2 = run_cli(*train_args(two, "--threads", "2"))
    assert r2.exit_code == 0, r2.output
    assert {p.name for p in one.iterdir()} >= {
        "config.json",
        "metrics.csv",
        "policy.npz",
        "checkpoint.npz",
    }
    rows = read_rows(one)
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    assert int(rows[-1]["timesteps"]) == 4 * 6 * 250  # HalfCheetah never terminates
    for key in ("return_mean", "return_max", "post_return_mean", "dim_mean", "wall_s"):
        assert np.isfinite(float(rows[-1][key]))
    assert 1.0 <= float(rows[-1]["dim_mean"]) <= 17 / 2
    assert reproducible(rows) == reproducible(read_rows(two))
    assert_same_policy(one, two)
    config = json.loads((one / "config.json").read_text())
    assert config["env"] == "HalfCheetah" and config["post"] == "lower-mesh"
    assert config["ars"]["directions"] == 3 and config["seed"] == 7
    summary = json.loads(r1.stdout.strip().splitlines()[-1])
    assert summary["epochs"] == 4
    assert load_policy(one / "policy.npz", env="HalfCheetah").stats.count == 4 * 6 * 250


@pytest.mark.jitter
@pytest.mark.parametrize("post", ["correlation", "mle"])
def test_the_set_dimension_posts_train_and_divide_by_their_clipped_dimension(tmp_path, post):
    """correlation and mle plug into training like the mesh posts: each epoch's dim_mean is a
    clipped dimension in [1, n_obs / 2]."""
    out = tmp_path / post
    r = run_cli(*train_args(out, "--threads", "1", epochs=2, post=post))
    assert r.exit_code == 0, r.output
    for row in read_rows(out):
        dim = float(row["dim_mean"])
        assert 1.0 <= dim <= 17 / 2
    assert json.loads((out / "config.json").read_text())["post"] == post


QUICK = ["--directions", "2", "--top", "1", "--rollout-steps", "60", "--checkpoint-every", "1000",
         "--threads", "1"]  # fmt: skip


def quick_args(out, epochs):
    return ["train", "--env", "HalfCheetah", "--epochs", epochs, "--seed", 3, "--out", out,
            *QUICK, "--no-progress"]  # fmt: skip


@pytest.mark.jitter
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_interrupt_with_a_real_signal_then_resume_is_bit_identical(tmp_path, signum):
    epochs = 60
    reference, interrupted = tmp_path / "reference", tmp_path / "interrupted"
    proc = subprocess.Popen(
        [LOWDIM, *map(str, quick_args(interrupted, epochs))],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        while not (interrupted / "metrics.csv").exists() or len(read_rows(interrupted)) < 2:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.01)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signum, err
    assert "--resume" in err
    stopped = RunFolder(interrupted).load_checkpoint().epoch
    assert 2 <= stopped < epochs  # the signal's checkpoint, not a periodic one
    assert len(read_rows(interrupted)) == stopped

    resumed = run_cli("train", "--resume", "--out", interrupted, "--no-progress")
    assert resumed.exit_code == 0, resumed.output
    full = run_cli(*quick_args(reference, epochs))
    assert full.exit_code == 0, full.output
    assert_same_policy(reference, interrupted)
    assert reproducible(read_rows(reference)) == reproducible(read_rows(interrupted))


@pytest.mark.jitter
def test_init_from_a_run_folder_continues_its_policy(tmp_path):
    base, cont = tmp_path / "base", tmp_path / "cont"
    assert run_cli(*train_args(base, epochs=2, post="identity")).exit_code == 0
    r = run_cli(*train_args(cont, "--init", base, epochs=1))
    assert r.exit_code == 0, r.output
    start = load_policy(base / "policy.npz")
    after = load_policy(cont / "policy.npz")
    assert after.stats.count == start.stats.count + 6 * 250  # the normaliser continued
    assert not np.array_equal(after.W, start.W)
    assert np.linalg.norm(after.W - start.W) < 1.0  # one step from the init, not from zero
    LinearPolicy.zeros(11, 3, "Hopper").save(tmp_path / "hopper.npz")
    bad = run_cli(*train_args(tmp_path / "x", "--init", tmp_path / "hopper.npz", epochs=1))
    assert bad.exit_code == 2 and "Hopper" in bad.output


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--env", "Reacher"], "HalfCheetah"),
        (["--post", "box-count"], "unknown post-processor"),
        (["--directions", "4", "--top", "5"], "b=5"),
        (["--step-size", "-0.1"], "--step-size must be a finite number > 0"),
        (["--noise", "-1"], "--noise"),
        (["--rollout-steps", "100", "--transient", "200"], "fewer than 2"),
    ],
)
def test_bad_inputs_exit_2_with_a_clear_message(tmp_path, args, message):
    base = ["train", "--env", "HalfCheetah", "--post", "lower-mesh", "--epochs", "1", "--out",
            tmp_path / "run", "--no-progress"]  # fmt: skip
    r = run_cli(*base, *args)
    assert r.exit_code == 2, r.output
    assert message in r.output and "lowdim: error:" in r.output


@pytest.mark.jitter
def test_existing_runs_and_resume_mismatches_are_refused(tmp_path):
    out = tmp_path / "run"
    assert run_cli(*train_args(out, epochs=1, post="identity")).exit_code == 0
    again = run_cli(*train_args(out, epochs=1, post="identity"))
    assert again.exit_code == 2 and "--resume" in again.output
    other = run_cli("train", "--resume", "--out", out, "--post", "madogram", "--no-progress")
    assert other.exit_code == 2 and "post" in other.output
    nothing = run_cli("train", "--resume", "--out", tmp_path / "none", "--no-progress")
    assert nothing.exit_code == 2 and "holds no run" in nothing.output
    init = run_cli("train", "--resume", "--out", out, "--init", tmp_path, "--no-progress")
    assert init.exit_code == 2 and "init" in init.output  # was silently ignored
    longer = run_cli("train", "--resume", "--out", out, "--epochs", "2", "--no-progress",
                     "--checkpoint-every", "7")  # fmt: skip
    assert longer.exit_code == 0 and len(read_rows(out)) == 2
    assert RunFolder(out).read_config().checkpoint_every == 7
    shorter = run_cli("train", "--resume", "--out", out, "--epochs", "1", "--no-progress")
    assert shorter.exit_code == 2 and "already has 2 epochs" in shorter.output
    assert RunFolder(out).read_config().epochs == 2  # was rewritten to 1 while doing nothing


def test_divergence_stops_with_a_message_and_keeps_the_last_good_checkpoint(tmp_path):
    # Rewards turn NaN once a weight exceeds 0.05: a few large steps get there.
    env = LinearQuadratic(nsim=8, nan_after_norm=0.05)
    ars = ARSConfig(step_size=0.02, noise=0.02, directions=4, top=2, rollout_steps=10)
    config = TrainConfig(env="LQ", epochs=50, seed=0, ars=ars, checkpoint_every=1000)
    with pytest.raises(TrainingDiverged, match=r"diverged in epoch (\d+).*last good checkpoint"):
        train(config, tmp_path, env=env, rollout_fn=lq_rollout)
    folder = RunFolder(tmp_path)
    state = folder.load_checkpoint()
    assert 1 <= state.epoch < 50
    assert len(read_rows(tmp_path)) == state.epoch
    assert np.all(np.isfinite(state.policy.W))
    assert np.array_equal(load_policy(tmp_path / "policy.npz").W, state.policy.W)


def test_lowdim_subprocess_environment_is_importable():
    # The interrupt test runs the console script; it must be the one of this interpreter.
    assert os.access(LOWDIM, os.X_OK)


@pytest.mark.jitter
def test_unusable_out_folders_exit_2_without_a_traceback(tmp_path):
    # Found in review: these raised FileExistsError, JSONDecodeError and ValueError tracebacks.
    (tmp_path / "file").write_text("not a folder")
    r = run_cli(*quick_args(tmp_path / "file", 1))
    assert r.exit_code == 2 and "is a file" in r.output
    out = tmp_path / "run"
    assert run_cli(*quick_args(out, 2)).exit_code == 0
    rows = (out / "metrics.csv").read_text().splitlines()
    (out / "metrics.csv").write_text("\n".join(rows[:2]) + "\n")  # one row, checkpoint at 2
    r = run_cli("train", "--resume", "--out", out, "--no-progress")
    assert r.exit_code == 2 and "damaged" in r.output, r.output
    (out / "config.json").write_text("{not json")
    r = run_cli("train", "--resume", "--out", out, "--no-progress")
    assert r.exit_code == 2 and "config.json is damaged" in r.output, r.output


def test_progress_bar_starts_no_thread():
    # A refresh thread would make forking the dimension workers unsafe (lowdim.postprocess).
    import threading

    from lowdim.commands._common import EpochProgress
    from lowdim.commands.refine import REFINE_KEYS

    before = set(threading.enumerate())
    with EpochProgress(3, 0, True):
        assert set(threading.enumerate()) == before
    with EpochProgress(3, 0, True, task="refine", keys=REFINE_KEYS):
        assert set(threading.enumerate()) == before


class Crash(BaseException):
    """Stands for SIGKILL or a power cut in the middle of saving."""


@pytest.mark.parametrize("crash_at", range(4, 13))
def test_a_crash_between_any_two_writes_still_resumes_exactly(tmp_path, monkeypatch, crash_at):
    # Found in review: the checkpoint was written before metrics.csv, so a crash between the
    # two left a checkpoint at epoch k beside k-1 rows, which --resume refused as damaged.
    import lowdim.policy
    import lowdim.run

    env = LinearQuadratic(nsim=4)
    ars = ARSConfig(directions=2, top=1, rollout_steps=5)
    config = TrainConfig(env="LQ", epochs=4, seed=1, ars=ars, checkpoint_every=1)
    reference = train(config, tmp_path / "reference", env=env, rollout_fn=lq_rollout)

    writes = {"n": 0}

    def counted(write):
        def wrapper(*args, **kwargs):
            writes["n"] += 1
            if writes["n"] == crash_at:
                raise Crash
            return write(*args, **kwargs)

        return wrapper

    with monkeypatch.context() as patch:
        writers = [
            (lowdim.run, "atomic_save_npz"),
            (lowdim.run, "atomic_write_csv"),
            (lowdim.run, "atomic_write_json"),
            (lowdim.policy, "atomic_save_npz"),
        ]
        for module, name in writers:
            patch.setattr(module, name, counted(getattr(module, name)))
        with pytest.raises(Crash):
            train(config, tmp_path / "run", env=env, rollout_fn=lq_rollout)
    resumed = train(config, tmp_path / "run", resume=True, env=env, rollout_fn=lq_rollout)
    np.testing.assert_array_equal(resumed.policy.W, reference.policy.W)
    np.testing.assert_array_equal(resumed.policy.stats.m2, reference.policy.stats.m2)
    assert reproducible(read_rows(tmp_path / "run")) == reproducible(
        read_rows(tmp_path / "reference")
    )


@pytest.mark.jitter
def test_profile_authors_trains_madogram_variogram_in_the_authors_norm(tmp_path):
    paper, authors = tmp_path / "paper", tmp_path / "authors"
    assert run_cli(*train_args(paper, epochs=1, post="variogram")).exit_code == 0
    r = run_cli(*train_args(authors, "--profile", "authors", epochs=1, post="variogram"))
    assert r.exit_code == 0, r.output
    config = RunFolder(authors).read_config()
    assert config.profile.name == "authors" and config.profile.variation_norm == "authors"
    assert RunFolder(paper).read_config().profile == Profile("paper")
    paper_dim = float(read_rows(paper)[0]["dim_mean"])
    authors_dim = float(read_rows(authors)[0]["dim_mean"])
    # The authors' order-2 estimate 2 - H/2 sits above the paper's 2 - H.
    assert authors_dim > paper_dim
    # --directions given explicitly wins over the profile's N (60).
    assert config.ars.directions == 3

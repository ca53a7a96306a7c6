"""Faults of the machine, not of the input: a full disk (EFBIG under ``ulimit -f``, the way a
test can make one: ``RLIMIT_FSIZE`` in the child, SIGXFSZ ignored, so a write past the limit
fails with EFBIG as one past a full disk fails with ENOSPC) during training and the report
leaves every earlier file intact and exits with one line, and a rerun once there is room
resumes to the same files; a read-only store is refused before work; a second reproduce on a
store that another holds refuses in one line and changes nothing."""

from __future__ import annotations

import csv
import errno
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lowdim.experiment import store
from lowdim.run import TIMING_FIELDS

TRAIN = ["train", "--env", "gym:Pendulum-v1", "--directions", "2", "--top", "1",
         "--rollout-steps", "20", "--seed", "3", "--no-progress",
         "--checkpoint-every", "100"]  # fmt: skip


def _lowdim(*args, cwd: Path, file_limit: int | None = None) -> subprocess.CompletedProcess:
    """``lowdim *args`` in a child process; ``file_limit``: no file it writes may grow past
    that many bytes (EFBIG, as a full disk gives ENOSPC)."""

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a killed process
        resource.setrlimit(resource.RLIMIT_FSIZE, (file_limit, file_limit))

    return subprocess.run(
        [sys.executable, "-m", "lowdim.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
        env={"PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg"},
        preexec_fn=None if file_limit is None else limit,
    )


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _one_line(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("lowdim: error: ")
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in result.stderr, result.stderr


def _metrics(folder: Path) -> list[dict[str, str]]:
    with (folder / "metrics.csv").open(newline="") as f:
        return [
            {k: v for k, v in row.items() if k not in TIMING_FIELDS} for row in csv.DictReader(f)
        ]


def test_a_full_disk_during_training_keeps_the_files_and_resumes_to_the_same_run(tmp_path):
    straight = _lowdim(*TRAIN, "--epochs", 30, "--out", "straight", cwd=tmp_path)
    assert straight.returncode == 0, straight.stderr
    started = _lowdim(*TRAIN, "--epochs", 2, "--out", "r", cwd=tmp_path)
    assert started.returncode == 0, started.stderr
    run = tmp_path / "r"
    # Room for every file as it is, not for metrics.csv grown by a dozen epochs or so.
    room = max(p.stat().st_size for p in run.iterdir())
    full = _lowdim(*TRAIN, "--epochs", 30, "--resume", "--out", "r", cwd=tmp_path, file_limit=room)
    _one_line(full, "cannot write", "metrics.csv", "File too large")
    left = _files(run)
    assert set(left) == {"config.json", "metrics.csv", "policy.npz", "checkpoint.npz"}  # no .tmp
    rows = _metrics(run)
    assert 2 < len(rows) < 30 and rows == _metrics(tmp_path / "straight")[: len(rows)]
    assert int(np.load(run / "checkpoint.npz")["epoch"]) == 2  # the last one saved, whole
    resumed = _lowdim(*TRAIN, "--epochs", 30, "--resume", "--out", "r", cwd=tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert _metrics(run) == _metrics(tmp_path / "straight")
    for key in ("W", "b", "mean", "std"):
        np.testing.assert_array_equal(
            np.load(run / "policy.npz")[key], np.load(tmp_path / "straight" / "policy.npz")[key]
        )


TINY_GYM = """
envs = ["gym:Pendulum-v1"]
posts = ["identity"]
seeds = [0]
[profile]
name = "paper"
failure = "termination"
[ars]
directions = 2
top = 1
rollout_steps = 40
transient = 10
[train]
scratch_epochs = 2
checkpoint_every = 1
[evaluation]
episodes = 2
steps = 400
return_steps = 150
transient = 20
[robustness]
disturbances = ["action"]
episodes = 2
steps = 150
tolerance = 0.1
max_probes = 2
"""


@pytest.mark.slow
def test_a_full_disk_during_the_evaluation_stage_keeps_the_training_and_resumes(tmp_path):
    (tmp_path / "tiny.toml").write_text(TINY_GYM)
    args = ["reproduce", "--config", "tiny.toml", "--no-progress", "--no-report", "--json"]
    straight = _lowdim(*args, "--out", "straight", cwd=tmp_path)
    assert straight.returncode == 0, straight.stderr
    runs = tmp_path / "straight" / "runs"
    room = max(p.stat().st_size for p in runs.rglob("*") if p.is_file())
    evals = tmp_path / "straight" / "evals"
    assert min(p.stat().st_size for p in evals.rglob("*.json")) > room  # what must not fit
    full = _lowdim(*args, "--out", "s", cwd=tmp_path, file_limit=room)
    assert full.returncode in (1, 2) and full.stderr.count("\n") == 1, full.stderr
    assert "Traceback" not in full.stderr and "File too large" in full.stderr
    assert "evals" in full.stderr and "what finished is kept" in full.stderr
    trained = tmp_path / "s" / "runs"
    assert _files(trained).keys() == _files(runs).keys()  # the training, whole
    assert not list((tmp_path / "s").rglob("*.tmp"))
    again = _lowdim(*args, "--out", "s", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    for name in ("results.csv",):
        assert (tmp_path / "s" / name).read_bytes() == (tmp_path / "straight" / name).read_bytes()


@pytest.mark.slow
def test_a_full_disk_during_the_report_keeps_the_earlier_report(tmp_path):
    from test_report import make_store

    out = make_store(tmp_path / "store")
    first = _lowdim("report", out, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    before = _files(out)
    biggest = max(len(v) for k, v in before.items() if k.startswith("report/"))
    full = _lowdim("report", out, cwd=tmp_path, file_limit=biggest // 2)
    _one_line(full, "cannot write", "File too large")
    after = _files(out)
    assert set(after) == set(before)  # no temporary left, nothing removed
    for name, content in after.items():  # each file whole: its old content or the new one
        assert content == before[name], name
    again = _lowdim("report", out, cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    assert _files(out) == before


def test_a_read_only_store_is_refused_before_any_work(cli, no_simulation, tmp_path, monkeypatch):
    """Root ignores permission bits, so the read-only file system is the probe's answer."""
    import tempfile

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "mkstemp", read_only)
    out = tmp_path / "store"
    result = cli("reproduce", "--preset", "smoke", "--out", out, "--no-progress")
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert "read-only" in result.output and not out.exists()


def test_a_second_reproduce_on_a_held_store_refuses_and_changes_nothing(tmp_path):
    """The first holds the store (claimed and locked here, as its pass does); the second, a
    real process with the same config, refuses in one line and writes nothing."""
    from lowdim.experiment.config import load_config, preset_text

    config = tmp_path / "smoke.toml"
    config.write_text(preset_text("smoke"))
    out = tmp_path / "store"
    held = store.claim_and_lock(out, load_config(config).to_dict())  # the first reproduce
    try:
        before = _files(out)
        second = _lowdim("reproduce", "--config", config, "--out", out, "--no-progress",
                         cwd=tmp_path)  # fmt: skip
        _one_line(second, "another lowdim reproduce is writing")
        assert _files(out) == before
    finally:
        held.close()

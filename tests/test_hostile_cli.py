"""Hostile and careless inputs to train, evaluate, bench learn and demo (issue 7).

Every refusal must be one line ``lowdim: error: ...`` on stderr with exit status 2 (1 for
divergence, 128 + signal for SIGINT/SIGTERM), never a traceback, and must leave the disk as it
found it: no half-made run folder, no user file removed, no payload run. The hostile files are
built here, in ``tmp_path``; none is committed.

The commands run in this process (:func:`lowdim`, Typer's runner: an exception that escapes the
command reads as a traceback on its stderr); the few whose point is the process itself (a signal,
warnings that C code or numpy write to the real stderr, MuJoCo's log file) run as a child
(:func:`lowdim_process`).
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import traceback
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim._io import WriteError, atomic_write_text
from lowdim.cli import app
from lowdim.experiment.store import MARKER_NAME as MARKER
from lowdim.policy import LinearPolicy
from lowdim.run import RunFolder

TINY = ["--directions", "2", "--top", "1", "--rollout-steps", "50", "--no-progress"]


@dataclass(frozen=True)
class Ran:
    """What a command did: its exit status and what it wrote (subprocess.CompletedProcess's
    names, so :func:`assert_refused` reads either)."""

    returncode: int
    stdout: str
    stderr: str


def lowdim(*args: object, cwd: Path) -> Ran:
    """``lowdim *args`` run in ``cwd``, in this process. An exception that escapes the command
    (a child process would print its traceback and exit 1) is appended to stderr as one."""
    with contextlib.chdir(cwd):
        r = CliRunner().invoke(app, [str(a) for a in args])
    stderr = r.stderr
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        stderr += "".join(traceback.format_exception(r.exception))
    return Ran(r.exit_code, r.stdout, stderr)


def lowdim_process(*args: object, cwd: Path) -> subprocess.CompletedProcess[str]:
    """``lowdim *args`` in a child process (``python -m lowdim.cli``)."""
    return subprocess.run(
        [sys.executable, "-m", "lowdim.cli", *map(str, args)],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=600,
    )


def assert_refused(
    r: Ran | subprocess.CompletedProcess[str], *fragments: str, code: int = 2
) -> None:
    """Exit ``code`` with exactly one stderr line, ``lowdim: error: ...``, naming ``fragments``."""
    lines = r.stderr.splitlines()
    assert r.returncode == code, r.stderr
    assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (relative name -> content), hidden ones included."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory) -> Path:
    """A finished one-epoch HalfCheetah run (tiny sizes), copied by the tests that damage it."""
    base = tmp_path_factory.mktemp("run")
    r = lowdim("train", "--env", "HalfCheetah", "--epochs", 1, "--out", "run", *TINY, cwd=base)
    assert r.returncode == 0, r.stderr
    return base / "run"


@pytest.fixture
def run_copy(run_folder, tmp_path) -> Path:
    return Path(shutil.copytree(run_folder, tmp_path / "run"))


# --- train: refused starts create nothing ---------------------------------------------------


@pytest.mark.jitter
def test_a_refused_start_creates_no_folder_and_the_retry_works(tmp_path):
    r = lowdim("train", "--env", "HalfCheetah", "--seed", -1, "--out", "r", *TINY, cwd=tmp_path)
    assert_refused(r, "--seed", "-1")
    assert not (tmp_path / "r").exists()  # was a config.json that blocked the retry
    again = lowdim("train", "--env", "HalfCheetah", "--seed", 1, "--epochs", 1, "--out", "r",
                   *TINY, cwd=tmp_path)  # fmt: skip
    assert again.returncode == 0, again.stderr
    assert RunFolder(tmp_path / "r").read_config().seed == 1


@pytest.mark.parametrize(
    ("args", "fragments"),
    [
        (["--step-size", "nan"], ["--step-size"]),
        (["--step-size", "inf"], ["--step-size"]),
        (["--noise", "inf"], ["--noise"]),
        (["--epochs", "-1"], ["--epochs"]),
        (["--threads", "0"], ["--threads"]),
        (["--checkpoint-every", "0"], ["--checkpoint-every"]),
        (["--post", "lower-mesh", "--transient", "100"], ["fewer than 2"]),
        (["--directions", "1000000000", "--top", "1"], ["--directions", "at most"]),
        (["--directions", "90000", "--rollout-steps", "1000000"], ["GiB", "fewer directions"]),
    ],
)
def test_bad_train_options_are_refused_before_anything_is_written(tmp_path, args, fragments):
    r = lowdim("train", "--env", "HalfCheetah", "--out", "r", *TINY, *args, cwd=tmp_path)
    assert_refused(r, *fragments)
    assert list(tmp_path.iterdir()) == []


def test_out_under_a_file_is_refused_and_the_file_untouched(tmp_path):
    (tmp_path / "file").write_text("mine")
    r = lowdim("train", "--env", "HalfCheetah", "--out", "file/run", *TINY, cwd=tmp_path)
    assert_refused(r, "--out", "under the file")  # was a NotADirectoryError traceback
    assert snapshot(tmp_path) == {"file": b"mine"}


@pytest.mark.parametrize("place", ["/proc/lowdim-test/run", "/sys/lowdim-test/run"])
def test_out_in_an_unwritable_place_is_refused(tmp_path, place):
    try:
        os.makedirs(place)
    except OSError:
        pass  # unwritable, as the test needs
    else:
        os.removedirs(place)
        pytest.skip(f"{place} is writable here")
    r = lowdim("train", "--env", "HalfCheetah", "--out", place, *TINY, cwd=tmp_path)
    assert_refused(r, "--out", "cannot write")
    assert not os.path.exists(place)


def test_init_of_another_environment_names_both(tmp_path):
    LinearPolicy.zeros(17, 6, "HalfCheetah").save(tmp_path / "cheetah.npz")
    r = lowdim("train", "--env", "Hopper", "--init", "cheetah.npz", "--out", "r", *TINY,
               cwd=tmp_path)  # fmt: skip
    # Was "the environment HalfCheetah needs (3, 11)": Hopper needs that, not HalfCheetah.
    assert_refused(r, "trained on HalfCheetah, not Hopper", "--env HalfCheetah")
    assert not (tmp_path / "r").exists()
    LinearPolicy.zeros(5, 2).save(tmp_path / "small.npz")  # no environment saved
    r = lowdim("train", "--env", "Hopper", "--init", "small.npz", "--out", "r", *TINY,
               cwd=tmp_path)  # fmt: skip
    assert_refused(r, "(2, 5)", "Hopper needs (3, 11)")


# --- train --resume: config.json and checkpoint are untrusted --------------------------------


@pytest.mark.parametrize(
    ("config", "fragment"),
    [
        ([1, 2], "expected a JSON object"),
        ({"env": "HalfCheetah", "epochs": "ten"}, "epochs must be an integer"),
        ({"env": "HalfCheetah", "seed": 1.5}, "seed must be an integer"),
        ({"env": "HalfCheetah", "seed": -3}, "seed must be >= 0"),
        ({"env": "HalfCheetah", "ars": "fast"}, "ars must be an object"),
        ({"env": "HalfCheetah", "ars": {"directions": "2"}}, "directions must be an integer"),
        ({"env": "HalfCheetah", "ars": {"bias": "yes"}}, "bias must be true or false"),
        ({"env": "HalfCheetah", "ars": {"step_size": True}}, "step_size must be a number"),
        ({"env": "HalfCheetah", "ars": {"momentum": 0.9}}, "unknown ARS hyper-parameters"),
        ({"env": "HalfCheetah", "checkpoint_every": 0}, "checkpoint_every must be >= 1"),
        ({"env": "HalfCheetah", "init": 7}, "init must be"),
        ({"env": "HalfCheetah", "authors_variation": "no"}, "--profile authors"),
        ({"env": "HalfCheetah", "profile": "mine"}, "unknown profile"),
        ({"env": "HalfCheetah", "profile": {"name": "paper", "push_hold": 1}}, "push_hold"),
        ({"env": "Reacher"}, "unknown environment"),
        ({"env": ["HalfCheetah"]}, "env must be"),
        ({"post": "identity"}, "no env"),
        ("[" * 100_000, "damaged"),  # deep nesting: RecursionError in json
        ("\udcff", "damaged"),  # not UTF-8
    ],
)
def test_resume_with_a_damaged_config_is_refused_and_changes_nothing(run_copy, config, fragment):
    path = run_copy / "config.json"
    if isinstance(config, str):
        path.write_bytes(config.encode("utf-8", "surrogateescape"))
    else:
        path.write_text(json.dumps(config))
    before = snapshot(run_copy)
    r = lowdim("train", "--resume", "--out", run_copy, "--epochs", 2, "--no-progress",
               cwd=run_copy.parent)  # fmt: skip
    assert_refused(r, "config.json is damaged", fragment)
    assert snapshot(run_copy) == before


class Payload:
    """Unpickling this creates ``marker``: the proof that a file ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def _npy_header_only(shape: tuple[int, ...]) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    return buf.getvalue()  # no data: a reader must refuse before allocating 8 * prod(shape)


def _checkpoint_arrays(run: Path) -> dict[str, np.ndarray]:
    with np.load(run / "checkpoint.npz") as data:
        return {k: data[k] for k in data.files}


def _damage(run: Path, how: str, marker: Path) -> None:
    arrays = _checkpoint_arrays(run)
    path = run / "checkpoint.npz"
    if how == "not a zip":
        path.write_bytes(b"PK\x03\x04 not really")
        return
    if how == "huge W header":
        with zipfile.ZipFile(path, "w") as z:
            for key, value in arrays.items():
                if key == "W":
                    z.writestr("W.npy", _npy_header_only((10**8, 10**8)))
                else:
                    buf = io.BytesIO()
                    np.save(buf, value)
                    z.writestr(f"{key}.npy", buf.getvalue())
        return
    changes = {
        "W 1-D": {"W": arrays["W"].ravel()},
        "W text": {"W": arrays["W"].astype(str)},
        "W NaN": {"W": np.full_like(arrays["W"], np.nan)},
        "b wrong shape": {"b": np.zeros(7)},
        "mean wrong shape": {"mean": np.zeros(3)},
        "m2 negative": {"m2": -np.ones_like(arrays["m2"])},
        "epoch float": {"epoch": np.array(1.5)},
        "epoch array": {"epoch": np.array([1, 2])},
        "count array": {"count": np.ones(3)},
        "env number": {"env": np.array(3)},
        "env Hopper": {"env": np.array("Hopper")},
        "W pickle": {"W": np.array([Payload(marker)], dtype=object)},
        "env pickle": {"env": np.array([Payload(marker)], dtype=object)},
    }
    if how == "missing b":
        del arrays["b"]
    else:
        arrays.update(changes[how])
    np.savez(path, **arrays)  # object arrays are pickled into the file, as an attacker would


@pytest.mark.parametrize(
    ("how", "fragment"),
    [
        ("not a zip", "not a readable checkpoint"),
        ("huge W header", "not a readable checkpoint"),
        ("W 1-D", "W is a 1-D array"),
        ("W text", "expected a 2-D array of numbers"),
        ("W NaN", "NaN or infinity"),
        ("b wrong shape", "b has shape (7,)"),
        ("mean wrong shape", "mean has shape (3,)"),
        ("m2 negative", "must be >= 0"),
        ("epoch float", "epoch is a 0-D array of float64"),
        ("epoch array", "epoch is a 1-D array"),
        ("count array", "count is a 1-D array"),
        ("env number", "env is a 0-D array of int64"),
        ("env Hopper", "policy for 'Hopper' but config.json says 'HalfCheetah'"),
        ("W pickle", "not a readable checkpoint"),
        ("env pickle", "not a readable checkpoint"),
        ("missing b", "lacks b"),
    ],
)
def test_resume_with_a_damaged_checkpoint_is_refused(run_copy, tmp_path, how, fragment):
    marker = tmp_path / "PWNED"
    _damage(run_copy, how, marker)
    before = snapshot(run_copy)
    r = lowdim("train", "--resume", "--out", run_copy, "--epochs", 2, "--no-progress",
               cwd=tmp_path)  # fmt: skip
    assert_refused(r, "--resume", fragment)
    assert not marker.exists()  # nothing was unpickled
    assert snapshot(run_copy) == before


@pytest.mark.jitter
def test_resume_removes_only_its_own_stale_temporaries(run_copy):
    stale = [".checkpoint.npz.ab_9XYZ1.tmp", ".metrics.csv.k2j3h4g5.tmp"]  # mkstemp's pattern
    kept = [".checkpoint.npz.mine.tmp", ".notes.txt.abcdefgh.tmp", "notes.txt"]
    for name in stale + kept:
        (run_copy / name).write_text("x")
    r = lowdim("train", "--resume", "--out", run_copy, "--epochs", 2, "--no-progress",
               cwd=run_copy.parent)  # fmt: skip
    assert r.returncode == 0, r.stderr
    names = {p.name for p in run_copy.iterdir()}
    assert not names & set(stale)
    assert set(kept) <= names
    assert RunFolder(run_copy).load_checkpoint().epoch == 2


def test_a_write_error_during_training_is_one_line(tmp_path):
    (tmp_path / "r" / "policy.npz").mkdir(parents=True)  # the policy cannot replace a folder
    r = lowdim("train", "--env", "HalfCheetah", "--epochs", 1, "--out", "r", *TINY, cwd=tmp_path)
    assert_refused(r, "policy.npz", "a folder")
    assert not [p for p in (tmp_path / "r").iterdir() if p.name.endswith(".tmp")]


# --- divergence ------------------------------------------------------------------------------


@pytest.mark.jitter
def test_an_absurd_step_size_diverges_and_keeps_the_last_good_checkpoint(tmp_path):
    r = lowdim("train", "--env", "HalfCheetah", "--epochs", 3, "--step-size", "1e300",
               "--out", "r", *TINY, cwd=tmp_path)  # fmt: skip
    # Was exit 0 with weights of 1e301 and step_norm = inf in metrics.csv.
    assert_refused(r, "diverged in epoch 1", "last good checkpoint (epoch 0)", code=1)
    state = RunFolder(tmp_path / "r").load_checkpoint()
    assert state.epoch == 0 and not np.any(state.policy.W)  # the zero policy it started from
    assert (tmp_path / "r" / "metrics.csv").read_text().count("\n") == 1  # header only


# --- evaluate --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def zero_policy(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("policy") / "zero.npz"
    LinearPolicy.zeros(17, 6, "HalfCheetah").save(path)
    return path


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--push-magnitude", "nan", "--push-rate", "0.1"], "--push-magnitude"),
        (["--push-magnitude", "inf", "--push-rate", "0.1"], "--push-magnitude"),
        (["--push-magnitude", "-1", "--push-rate", "0.1"], "--push-magnitude"),
        (["--push-magnitude", "10", "--push-rate", "1.5"], "--push-rate"),
        (["--push-magnitude", "10", "--push-rate", "nan"], "--push-rate"),
        (["--push-magnitude", "10", "--push-rate", "-0.1"], "--push-rate"),
        (["--push-magnitude", "10"], "go together"),
        (["--action-std", "nan"], "--action-std"),
        (["--obs-std", "inf"], "--obs-std"),
        (["--seed", "-1"], "--seed"),
        (["--threads", "0"], "--threads"),
        (["--episodes", "0"], "--episodes"),
        (["--steps", str(10**12)], "at most"),
        (["--steps", str(10**7), "--episodes", str(10**5)], "GiB"),
    ],
)
def test_bad_evaluate_options_exit_2(tmp_path, zero_policy, args, fragment):
    r = lowdim("evaluate", zero_policy, "--steps", 300, "--episodes", 1, *args, cwd=tmp_path)
    assert_refused(r, fragment)


@pytest.mark.jitter
def test_a_disturbance_that_blows_up_the_simulation_is_an_error_not_null_results(
    tmp_path, zero_policy
):
    # Was exit 0 with return_mean null, and numpy/MuJoCo warnings on stderr (a child: the
    # warnings would reach the real stderr, which this process's runner does not capture).
    r = lowdim_process("evaluate", zero_policy, "--steps", 250, "--episodes", 2,
                       "--obs-std", "1e308", "--json", cwd=tmp_path)  # fmt: skip
    assert_refused(r, "NaN or infinity", "--obs-std")


@pytest.mark.jitter
def test_an_unstable_simulation_is_one_note_not_a_warning_per_step(tmp_path):
    LinearPolicy.zeros(11, 3, "Hopper").save(tmp_path / "hopper.npz")
    # a child: MuJoCo's warning handler and log file belong to the process
    r = lowdim_process("evaluate", "hopper.npz", "--steps", 250, "--episodes", 2,
                       "--push-magnitude", "1e300", "--push-rate", 1, "--json",
                       cwd=tmp_path)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("lowdim: note: MuJoCo")
    assert json.loads(r.stdout)["unstable_warnings"] > 0
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()  # MuJoCo's own handler appends there


# --- bench rollout: a count that cannot be allocated is refused, not a std::bad_alloc -----


@pytest.mark.parametrize("policy", ["linear", "mlp"])
def test_bench_rollout_refuses_more_simulations_than_memory_holds(tmp_path, policy):
    r = lowdim("bench", "rollout", "--policies", 10**8, "--policy", policy, cwd=tmp_path)
    assert_refused(r, "--policies", "GiB")


# --- bench learn: refused before the training, not after it ---------------------------------


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--threads", "0"], "--threads"),
        (["--rollout-steps", "10"], "lower-mesh"),  # failed after all the training
        (["--directions", "1000000000"], "at most"),  # was std::bad_alloc
        (["--directions", "90000", "--rollout-steps", "1000000"], "GiB"),
        (["--save", "file/policies"], "under the file"),
        (["--save", "/sys/lowdim-test"], "cannot write"),
    ],
)
def test_bench_learn_refuses_bad_options_before_training(tmp_path, args, fragment):
    (tmp_path / "file").write_text("mine")
    r = lowdim("bench", "learn", "--epochs", 1, "--seeds", 1, "--directions", 2, "--top", 1,
               *args, cwd=tmp_path)  # fmt: skip
    # One line only: a trained seed would have printed "seed 0: final return ..." first.
    assert_refused(r, fragment)
    assert snapshot(tmp_path) == {"file": b"mine"}


# --- demo (= reproduce --preset demo): never deletes what it did not write ----------------------


@pytest.mark.parametrize("marker", [None, "not json", '{"written_by": "someone else"}'])
def test_demo_refuses_a_folder_it_did_not_make(tmp_path, marker):
    out = tmp_path / "mine"
    (out / "runs" / "lower-mesh").mkdir(parents=True)
    (out / "runs" / "lower-mesh" / "config.json").write_text("my own run")  # was rmtree'd
    (out / "report.md").write_text("my report")
    if marker is not None:
        (out / MARKER).write_text(marker)
    before = snapshot(out)
    r = lowdim("demo", "--out", out, cwd=tmp_path)
    assert_refused(r, "not empty", MARKER)
    assert snapshot(out) == before


def test_demo_refuses_an_out_that_is_a_file(tmp_path):
    (tmp_path / "file").write_text("mine")
    assert_refused(lowdim("demo", "--out", "file", cwd=tmp_path), "not a folder")
    assert snapshot(tmp_path) == {"file": b"mine"}


@pytest.mark.jitter
@pytest.mark.slow  # a real process, trained until its first epoch, twice
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_during_demo_is_one_line_and_leaves_whole_files(tmp_path, signum):
    out = tmp_path / "demo"
    run = out / "runs" / "HalfCheetah" / "lower-mesh" / "seed0"
    proc = subprocess.Popen(
        [sys.executable, "-m", "lowdim.cli", "demo", "--out", str(out), "--no-progress"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:  # wait until training runs (one epoch finished), then stop it
        while (
            not (run / "metrics.csv").is_file() or (run / "metrics.csv").read_text().count("\n") < 2
        ):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.02)
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err
    ours = [line for line in err.splitlines() if line.startswith("lowdim:")]
    assert ours == [err.splitlines()[-1]], err
    assert f"{signal.Signals(signum).name} received" in ours[0] and "again" in ours[0]
    time.sleep(1.0)  # the training children checkpoint on the SIGTERM the kernel sends them
    assert not list(out.rglob("*.tmp"))  # nothing half-written
    assert RunFolder(run).load_checkpoint().epoch >= 0  # the run's files are whole


# --- lowdim._io -------------------------------------------------------------------------------


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_keep_the_umasks_mode(tmp_path, umask, mode):
    previous = os.umask(umask)
    try:
        path = atomic_write_text(tmp_path / "f.txt", "x")  # mkstemp alone gives 0600
    finally:
        os.umask(previous)
    assert path.stat().st_mode & 0o777 == mode


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES, errno.EROFS])
def test_a_failed_atomic_write_keeps_the_old_file_and_no_temporary(tmp_path, monkeypatch, code):
    target = tmp_path / "f.txt"
    target.write_text("old")

    def failing_fsync(fd: int) -> None:
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(WriteError, match=r"cannot write .*f\.txt") as info:
        atomic_write_text(target, "new")
    assert info.value.errno == code
    assert "Errno" not in str(info.value)  # a message for people, not errno's repr
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


# --- reproduce configs: refused before any work -------------------------------------------


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("x = " + "[" * 50_000 + "]" * 50_000, "too deeply"),
        (
            'envs = ["HalfCheetah"]\nposts = ["identity"]\nseeds = [0]\n'
            "[ars]\ndirections = 100000000\ntop = 1\n",
            "ars.directions must be at most",
        ),
        (
            'envs = ["HalfCheetah"]\nposts = ["identity"]\nseeds = [0]\n'
            "[ars]\ndirections = 90000\ntop = 1\nrollout_steps = 1000000\n",
            "memory",
        ),
        (
            'envs = ["HalfCheetah"]\nposts = ["identity"]\nseeds = [0]\n'
            "[evaluation]\nsteps = 10000000\nepisodes = 1000\n",
            "memory",
        ),
    ],
)
def test_reproduce_refuses_a_hostile_config_before_writing_anything(tmp_path, text, fragment):
    (tmp_path / "c.toml").write_text(text)
    r = lowdim("reproduce", "--config", "c.toml", "--out", "out", cwd=tmp_path)
    assert_refused(r, fragment)
    assert not (tmp_path / "out").exists()

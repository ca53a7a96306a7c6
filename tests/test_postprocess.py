"""Post-processors (paper Section 3.1): clipping rules, ordering by dimension, the registry."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from lowdim.dims import (
    correlation_dimension,
    madogram,
    mesh_dimension,
    mle_dimension,
    variogram,
)
from lowdim.postprocess import (
    _PROCESS_POOLS,
    POSTPROCESSORS,
    PostProcessor,
    _process_pool,
    make_postprocessor,
    postprocessor_names,
    register,
    start_workers,
)

N_OBS = 6
T = 1000


def circle(n=T, phase=0.0):
    """A closed curve (dimension 1) in N_OBS dimensions."""
    t = np.linspace(0, 8 * np.pi, n) + phase
    out = np.zeros((n, N_OBS))
    out[:, 0], out[:, 1] = np.cos(t), np.sin(t)
    return out


def noise(n=T, seed=0):
    """Scattered points: a high mesh dimension (clipped to N_OBS / 2)."""
    return np.random.default_rng(seed).uniform(-1, 1, (n, N_OBS))


def batch(*trajectories):
    return np.stack(trajectories)


def test_identity_leaves_returns_unchanged():
    post = make_postprocessor("identity")
    returns = np.array([1234.5, -17.25, 0.0])
    out = post(returns, None, np.full(3, T), np.array([False, True, False]))
    np.testing.assert_array_equal(out.returns, returns)
    np.testing.assert_array_equal(out.dims, np.ones(3))


@pytest.mark.parametrize("name", ["lower-mesh", "upper-mesh", "correlation", "mle"])
def test_terminated_rollout_gets_half_the_topological_dimension(name):
    post = make_postprocessor(name)
    states = batch(circle(), circle())
    out = post(np.array([100.0, 100.0]), states, np.array([T, 600]), np.array([False, True]))
    assert out.dims[1] == N_OBS / 2
    assert out.returns[1] == 100.0 / (N_OBS / 2)
    assert out.dims[0] < N_OBS / 2


@pytest.mark.parametrize(
    "name", ["lower-mesh", "upper-mesh", "madogram", "variogram", "correlation", "mle"]
)
def test_lower_dimension_gets_larger_post_processed_return(name):
    post = make_postprocessor(name)
    returns = np.array([500.0, 500.0])
    out = post(returns, batch(circle(), noise()), np.full(2, T), np.zeros(2, bool))
    assert out.dims[0] < out.dims[1]
    assert out.returns[0] > out.returns[1]


def test_mesh_dimension_is_clipped_and_skips_the_transient():
    post = make_postprocessor("lower-mesh")
    still = np.zeros((T, N_OBS))
    wild_start = circle()
    wild_start[:200] = noise(200)  # the transient must not count
    out = post(np.ones(3), batch(still, noise(), wild_start), np.full(3, T), np.zeros(3, bool))
    assert out.dims[0] == 1.0  # dimension 0 clipped up to 1
    assert out.dims[1] == N_OBS / 2  # noise in 6-D clipped down to 3
    expected = np.clip(mesh_dimension(circle()[200:]).lower, 1, N_OBS / 2)
    assert out.dims[2] == expected


@pytest.mark.parametrize(
    ("name", "estimator"), [("correlation", correlation_dimension), ("mle", mle_dimension)]
)
def test_set_dimensions_are_clipped_and_skip_the_transient(name, estimator):
    post = make_postprocessor(name)
    still = np.zeros((T, N_OBS))
    wild_start = circle(phase=0.2) + 0.001 * noise(seed=3)
    wild_start[:200] = noise(200)  # the transient must not count
    out = post(np.ones(3), batch(still, noise(), wild_start), np.full(3, T), np.zeros(3, bool))
    assert out.dims[0] == 1.0  # a trajectory standing still: 0, clipped up to 1
    assert out.dims[1] == N_OBS / 2  # noise in 6-D: about 6, clipped down to 3
    assert out.dims[2] == np.clip(estimator(wild_start[200:]), 1, N_OBS / 2)
    assert 1.0 <= out.dims[2] < 1.5  # a circle, not the noisy transient
    short = post(np.ones(1), still[None, :202], np.array([202]), np.zeros(1, bool))
    assert short.dims[0] == N_OBS / 2  # 2 states after the transient: too few to measure


def test_upper_mesh_uses_the_upper_bound():
    states = circle(phase=0.3) + 0.01 * noise(seed=4)
    out = make_postprocessor("upper-mesh")(
        np.ones(1), states[None], np.array([T]), np.zeros(1, bool)
    )
    assert out.dims[0] == np.clip(mesh_dimension(states[200:]).upper, 1, N_OBS / 2)


def test_variational_ones_measure_the_whole_rollout_until_termination():
    states = circle() + 0.05 * noise(seed=1)
    lengths = np.array([T, 400, 2])
    terminated = np.array([False, True, True])
    out = make_postprocessor("madogram")(
        np.ones(3), batch(states, states, states), lengths, terminated
    )
    assert out.dims[0] == madogram(states)
    assert out.dims[1] == madogram(states[:400])
    assert out.dims[2] == N_OBS / 2  # too short to measure
    paper = make_postprocessor("variogram")
    authors = make_postprocessor("variogram", authors=True)
    assert paper.dimension(states, False) == variogram(states)
    assert authors.dimension(states, False) == variogram(states, norm="authors")


def test_result_does_not_depend_on_thread_count():
    post = make_postprocessor("lower-mesh")
    states = batch(*(circle(phase=k) + 0.02 * k * noise(seed=k) for k in range(6)))
    args = (np.arange(6.0), states, np.full(6, T), np.zeros(6, bool))
    one, four = post(*args, threads=1), post(*args, threads=4)  # worker processes
    np.testing.assert_array_equal(one.dims, four.dims)
    np.testing.assert_array_equal(one.returns, four.returns)

    class Local(type(post)):  # cannot be pickled: measured on threads instead
        name = "local"

    np.testing.assert_array_equal(Local()(*args, threads=3).dims, one.dims)


def test_registry_plugs_in_new_post_processors_and_rejects_unknown_names():
    class Length(PostProcessor):
        name = "test-length"

        def dimension(self, states, terminated):
            return float(len(states))

    register(Length)
    try:
        post = make_postprocessor("test-length")
        out = post(np.array([10.0]), circle()[None], np.array([5]), np.zeros(1, bool))
        assert out.dims[0] == 5.0 and out.returns[0] == 2.0
    finally:
        POSTPROCESSORS.pop("test-length")
    assert set(postprocessor_names()) >= {
        "identity",
        "madogram",
        "variogram",
        "lower-mesh",
        "upper-mesh",
    }
    with pytest.raises(ValueError, match=r"unknown post-processor 'box'.*lower-mesh"):
        make_postprocessor("box")


def _jobs(k):
    states = batch(*(circle(phase=j) + 0.02 * j * noise(seed=j) for j in range(k)))
    return np.arange(float(k)), states, np.full(k, T), np.zeros(k, bool)


def test_fewer_rollouts_than_workers_reuse_the_started_pool():
    # Found in review: 3 rollouts with threads=4 forked a second pool of 3 mid-training
    # (after MuJoCo's threads and the SIGTERM handler existed) instead of using the 4 started.
    rollouts = next(k for k in itertools.count(2) if k not in _PROCESS_POOLS)  # no such pool
    if max(_PROCESS_POOLS, default=0) <= rollouts:
        start_workers(rollouts + 1)
    pools = dict(_PROCESS_POOLS)
    post = make_postprocessor("lower-mesh")
    out = post(*_jobs(rollouts), threads=max(_PROCESS_POOLS))
    assert _PROCESS_POOLS == pools
    np.testing.assert_array_equal(out.dims, post(*_jobs(rollouts), threads=1).dims)


def test_no_fork_while_another_python_thread_runs():
    size = 1 + max(_PROCESS_POOLS, default=1)  # bigger than every started pool
    post = make_postprocessor("lower-mesh")
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)  # e.g. a progress bar's refresh thread
    other.start()
    try:
        pools = dict(_PROCESS_POOLS)
        out = post(*_jobs(size), threads=size)
        assert _PROCESS_POOLS == pools  # measured on threads
    finally:
        stop.set()
        other.join()
    np.testing.assert_array_equal(out.dims, post(*_jobs(size), threads=1).dims)


def test_workers_forked_under_a_sigterm_handler_die_on_sigterm():
    size = 1 + max(_PROCESS_POOLS, default=1)
    previous = signal.signal(signal.SIGTERM, lambda *_: None)  # like the training loop's guard
    try:
        pool = _process_pool(size)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert pool is not None
    assert pool.submit(signal.getsignal, signal.SIGTERM).result() == signal.SIG_DFL
    assert pool.submit(signal.getsignal, signal.SIGINT).result() == signal.SIG_IGN


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs /proc")
def test_workers_exit_when_their_parent_is_killed(tmp_path):
    # Found in review: after SIGKILL of a training process its workers waited for work for ever.
    script = (
        "import sys, time\n"
        "from lowdim.postprocess import _PROCESS_POOLS, start_workers\n"
        "start_workers(2)\n"
        "print(*_PROCESS_POOLS[2]._processes, flush=True)\n"
        "time.sleep(600)\n"
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert len(workers) == 2 and all(_alive(p) for p in workers)
    finally:
        parent.kill()
        parent.wait()
    for _ in range(600):  # they poll their parent once a second
        if not any(_alive(p) for p in workers):
            break
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers)


WORKER_INHERITS_GARBAGE = """
import gc, sys
import numpy as np
from lowdim import postprocess
from lowdim.envs import BatchEnv

class Collecting(postprocess.PostProcessor):
    name = "collecting"

    def dimension(self, states, terminated):
        gc.collect()  # what any allocation in a worker may trigger
        return 1.0

env = BatchEnv("HalfCheetah", 8, nthread=2)  # owns MuJoCo's thread pool
env.reset(np.random.default_rng(0))
env.step(np.zeros((8, 6)))
env.cycle = env  # garbage that only the cyclic collector frees
del env
states = np.zeros((4, 300, 17))
out = Collecting()(np.ones(4), states, np.full(4, 300), np.zeros(4, bool), threads=2)
assert list(out.dims) == [1.0] * 4
pool = postprocess._PROCESS_POOLS[2]
assert list(pool.map(abs, range(8))) == list(range(8))  # BrokenProcessPool if a worker died
print("workers alive")
"""


@pytest.mark.jitter
def test_a_worker_never_frees_a_native_thread_pool_it_inherited(tmp_path):
    # A forked dimension worker that collected a dropped BatchEnv ran MuJoCo's pool destructor
    # on threads that do not exist in the child: it aborted ("thread::join failed") or hung the
    # whole training (seen once in a full test run). Run in a child with a timeout: a hang fails.
    import subprocess
    import sys

    script = tmp_path / "inherit.py"
    script.write_text(WORKER_INHERITS_GARBAGE)
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0 and "workers alive" in done.stdout, done.stderr[-2000:]
    assert "libc++abi" not in done.stderr, done.stderr[-2000:]

"""How fast are batched rollouts? Three closed loops on one scenario, timed in one process.

Scenario: ``policies`` linear policies with ``W`` entries drawn from N(0, 0.1^2) (seed 0),
``b = 0``, ``mean = 0``, ``std = 1``, ``steps`` control steps from Gymnasium's reset noise (seed
1); terminated simulations stop. The loops:

(a) ``rollout``: the project's closed loop with all its bookkeeping (observations, rewards,
    health, termination, returns, lengths);
(b) raw: ``mujoco.batch`` stepping plus one numpy expression for the actions, reading the
    observation straight from the state rows, on the same simulations and threads, stepping at
    each control step exactly the simulations that (a) stepped: the physics bound of the API.
    For Ant and Humanoid the state rows hold only the observation's first part (qpos[2:],
    qvel), which the raw policy reads (the first columns of each ``W``); what (a) adds beyond it
    (``cfrc_ext`` by ``mj_rnePostConstraint``, the derived fields) is part of what the ratio
    (a)/(b) measures. Both run on the env's batch (persistent for Ant and Humanoid);
(c) Gymnasium: ``gym.make(spec.gymnasium_id)`` (``"<Env>-v5"``, or ``-v4``) and a plain
    ``step`` loop with the same policies (the first ``gym_policies`` of them), one episode each.

Rates are env-steps (control steps of one simulation) per second of wall time.
"""

from __future__ import annotations

import os
import time
import warnings
from typing import Any

import numpy as np

from lowdim.envs.batch_env import BatchEnv
from lowdim.envs.rollout import rollout
from lowdim.envs.specs import EnvSpec, env_spec, known_mujoco_warnings_dropped


def benchmark_policies(spec: EnvSpec, n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    """The benchmark's policies: ``W ~ N(0, 0.1^2)`` by ``seed``, ``b = 0``, ``mean = 0``,
    ``std = 1``; shapes ``(n, act, obs)``, ``(n, act)``, ``(n, obs)``, ``(n, obs)``."""
    W = 0.1 * np.random.default_rng(seed).standard_normal((n, spec.act_dim, spec.obs_dim))
    return W, np.zeros((n, spec.act_dim)), np.zeros((n, spec.obs_dim)), np.ones((n, spec.obs_dim))


class Timer:
    """Wall and process CPU seconds (all threads) of a ``with`` block: ``cpu / wall`` is the
    number of cores the process actually got, which shows a busy machine."""

    def __enter__(self) -> Timer:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._wall
        self.cpu = time.process_time() - self._cpu


def time_rollout(env: BatchEnv, policy: tuple[np.ndarray, ...], steps: int) -> tuple[Timer, Any]:
    """(a): timing of one :func:`rollout` call, and its result."""
    with Timer() as timer:
        result = rollout(env, *policy, steps=steps, rng=np.random.default_rng(1))
    return timer, result


def time_raw(env: BatchEnv, W: np.ndarray, lengths: np.ndarray) -> Timer:
    """(b): timing of the minimal loop, stepping sim ``p`` for its first ``lengths[p]`` steps."""
    schedule = _active_schedule(lengths)
    env.reset(np.random.default_rng(1))  # the same initial states as (a)
    batch, nstep = env.batch, env.spec.frame_skip
    obs = raw_observation(env)
    W = np.ascontiguousarray(W[:, :, : obs.shape[1]])  # all of W but for Ant and Humanoid
    ctrl, actions = batch.bind("ctrl"), np.zeros((env.nsim, env.act_dim))
    with Timer() as timer:
        for ids in schedule:
            np.clip(np.einsum("pao,po->pa", W, obs, out=actions), -1.0, 1.0, out=ctrl)
            batch.step(ids, nstep=nstep)
    return timer


def raw_observation(env: BatchEnv) -> np.ndarray:
    """A view of the state rows that is the unclipped observation's state part: ``qpos[1:]``
    (Swimmer, Ant, Humanoid: ``qpos[2:]``) then ``qvel`` are adjacent in each ``mujoco.batch``
    state row (Ant's and Humanoid's observations go on with fields the rows do not hold)."""
    state = env.batch.state
    qpos_at = (env.batch.bind("qpos").ctypes.data - state.ctypes.data) // state.itemsize
    skip = env.spec.obs_skip_qpos
    return state[:, qpos_at + skip : qpos_at + env.model.nq + env.model.nv]


def _active_schedule(lengths: np.ndarray) -> list[np.ndarray | None]:
    """Per control step, the ids of the simulations still running (None: all of them)."""
    schedule: list[np.ndarray | None] = []
    ids: np.ndarray | None = None
    for t in range(int(lengths.max())):
        running = lengths > t
        if running.all():
            ids = None
        elif ids is None or len(ids) != running.sum():
            ids = np.flatnonzero(running).astype(np.int32)
        schedule.append(ids)
    return schedule


def time_gymnasium(spec: EnvSpec, policy: tuple[np.ndarray, ...], steps: int) -> tuple[Timer, int]:
    """(c): timing and env-steps of a plain Gymnasium loop (v5, or v4), one episode per policy."""
    import gymnasium as gym

    W, b, mean, std = policy
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with known_mujoco_warnings_dropped():
            env = gym.make(spec.gymnasium_id, max_episode_steps=steps)
        n_steps = 0
        with Timer() as timer:
            for p in range(len(W)):
                obs, _ = env.reset(seed=p)
                for _ in range(steps):
                    action = np.clip(W[p] @ ((obs - mean[p]) / std[p]) + b[p], -1.0, 1.0)
                    obs, _, terminated, truncated, _ = env.step(action)
                    n_steps += 1
                    if terminated or truncated:
                        break
        env.close()
    return timer, n_steps


def bench_rollout(
    env_name: str,
    policies: int = 100,
    steps: int = 1000,
    threads: int | None = None,
    gym_policies: int = 10,
    repeats: int = 1,
) -> dict[str, Any]:
    """Time (a), (b) and (c); best of ``repeats`` for each. Returns the numbers and ratios."""
    spec = env_spec(env_name)
    env = BatchEnv(spec.name, policies, threads)
    policy = benchmark_policies(spec, policies)
    load_before = os.getloadavg()[0]
    runs: dict[str, list[Timer]] = {"rollout": [], "raw": [], "gymnasium": []}
    for _ in range(repeats):
        timer, result = time_rollout(env, policy, steps)
        runs["rollout"].append(timer)
        runs["raw"].append(time_raw(env, policy[0], result.lengths))
        timer, gym_steps = time_gymnasium(
            spec, tuple(part[:gym_policies] for part in policy), steps
        )
        runs["gymnasium"].append(timer)
    best = {name: min(timers, key=lambda t: t.wall) for name, timers in runs.items()}
    rollout_rate = result.steps_taken / best["rollout"].wall
    raw_rate = result.steps_taken / best["raw"].wall
    gym_rate = gym_steps / best["gymnasium"].wall
    return {
        "env": spec.name,
        "policies": policies,
        "steps": steps,
        "threads": env.nthread,
        "env_steps": result.steps_taken,
        "gymnasium_env_steps": gym_steps,
        "rollout_steps_per_s": rollout_rate,
        "raw_steps_per_s": raw_rate,
        "gymnasium_steps_per_s": gym_rate,
        "rollout_over_raw": rollout_rate / raw_rate,
        "rollout_over_gymnasium": rollout_rate / gym_rate,
        # cores the process got during the best runs: below `threads` means a busy machine
        "rollout_cores_used": best["rollout"].cpu / best["rollout"].wall,
        "raw_cores_used": best["raw"].cpu / best["raw"].wall,
        "rollout_steps_per_cpu_s": result.steps_taken / max(best["rollout"].cpu, 1e-9),
        "gymnasium_steps_per_cpu_s": gym_steps / max(best["gymnasium"].cpu, 1e-9),
        "repeats": repeats,
        "cpu_count": os.cpu_count(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg()[0],
    }


SWEPT_WORLDS = (128, 1024, 4096, 16384)
"""``lowdim bench rollout --physics NAME``'s default sweep of world counts."""


def bench_physics(
    env_name: str,
    physics: str,
    worlds: tuple[int, ...] = SWEPT_WORLDS,
    steps: int = 100,
    threads: int | None = None,
    device: str = "cpu",
    repeats: int = 1,
) -> dict[str, Any]:
    """(a) on the back end ``physics`` (:mod:`lowdim.envs.physics`, e.g. MuJoCo Warp) at
    each world count, beside (a) on the default back end (``mujoco.batch``) with the same
    simulations on this machine's cores (``threads``); best of ``repeats`` each. A back end's
    own compilation (Warp's kernels, compiled or loaded from its cache) is done by an untimed
    one-step rollout first. Keys ``<physics>_steps_per_s``, ``<default>_steps_per_s``,
    ``<physics>_over_<default>``."""
    from lowdim.envs.physics import DEFAULT_PHYSICS

    spec = env_spec(env_name)
    load_before = os.getloadavg()[0]
    rows = []
    for n in worlds:
        policy = benchmark_policies(spec, n)
        swept = BatchEnv(spec.name, n, threads, physics=physics, device=device)
        rollout(swept, *policy, steps=1, rng=np.random.default_rng(1))  # compile, untimed
        reference = BatchEnv(spec.name, n, threads, physics=DEFAULT_PHYSICS)
        best: dict[str, float] = {}
        for label, env in ((physics, swept), (DEFAULT_PHYSICS, reference)):
            for _ in range(repeats):
                timer, result = time_rollout(env, policy, steps)
                rate = result.steps_taken / timer.wall
                best[label] = max(best.get(label, 0.0), rate)
        rows.append(
            {
                "worlds": n,
                f"{physics}_steps_per_s": best[physics],
                f"{DEFAULT_PHYSICS}_steps_per_s": best[DEFAULT_PHYSICS],
                f"{physics}_over_{DEFAULT_PHYSICS}": best[physics] / best[DEFAULT_PHYSICS],
            }
        )
    return {
        "env": spec.name,
        "physics": physics,
        "device": device,
        "steps": steps,
        "threads": BatchEnv(spec.name, 1, threads).nthread,
        "sweep": rows,
        "repeats": repeats,
        "cpu_count": os.cpu_count(),
        "load_average_before": load_before,
        "load_average_after": os.getloadavg()[0],
    }

"""A training run on disk: config, per-epoch metrics, policy, checkpoint and exact resume.

A run folder holds (DESIGN.md "Files")::

    config.json      what was asked for (env, post-processor, seed, hyper-parameters, init)
    metrics.csv      one row per finished epoch (METRIC_FIELDS)
    policy.npz       the latest policy (lowdim.policy format)
    checkpoint.npz   policy + normaliser + epoch counters, written every few epochs, on
                     SIGINT/SIGTERM and before stopping on divergence

Every file is written atomically (lowdim._io), so a crash leaves the previous version. Resume is
exact because an epoch depends only on the policy it starts from and on ``epoch_rng(seed,
epoch)``: reloading the checkpoint of epoch k and running epochs k, k+1, ... recomputes what an
uninterrupted run computes, bit for bit. Metric rows past the checkpoint (a run killed with
SIGKILL) are dropped and recomputed.

Signals: the first SIGINT/SIGTERM abandons the epoch in flight, writes the checkpoint of the last
finished epoch and stops with :class:`TrainingInterrupted`.
"""

from __future__ import annotations

import csv
import json
import math
import signal
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from lowdim._io import atomic_save_npz, atomic_write_csv, atomic_write_json
from lowdim.ars import (
    ARSConfig,
    RolloutFn,
    TrainingDiverged,
    _default_rollout,
    ars_epoch,
    epoch_rng,
    prepare_postprocessor,
)
from lowdim.policy import LinearPolicy, RunningStats, load_policy
from lowdim.postprocess import PostProcessor, Variation, make_postprocessor, start_workers

METRIC_FIELDS = [
    "epoch",
    "timesteps",
    "wall_s",
    "return_mean",
    "return_max",
    "return_std",
    "post_return_mean",
    "dim_mean",
    "terminated_frac",
    "sigma_r",
    "step_norm",
    "steps_per_s",
]
TIMING_FIELDS = ("wall_s", "steps_per_s")
"""Metrics that measure the machine, not the run (everything else is reproducible)."""

CHECKPOINT_EVERY = 10


class TrainingInterrupted(RuntimeError):
    """Stopped by SIGINT/SIGTERM after writing a checkpoint; ``signum`` says which."""

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.signum = signum


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a run's result (threads do not, so they are not here)."""

    env: str
    post: str = "identity"
    epochs: int = 100
    seed: int = 0
    init: str | None = None
    ars: ARSConfig = field(default_factory=ARSConfig)
    checkpoint_every: int = CHECKPOINT_EVERY
    # madogram/variogram as the authors' released code computed them (L1, not raised to p)
    authors_variation: bool = False

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "ars"}
        out["ars"] = self.ars.to_dict()
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name for f in fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in known and k != "ars"}
        return cls(ars=ARSConfig(**data.get("ars", {})), **kwargs)


@dataclass
class TrainState:
    """Where a run stands after ``epoch`` finished epochs."""

    policy: LinearPolicy
    epoch: int = 0
    timesteps: int = 0
    wall_s: float = 0.0
    metrics: list[dict[str, Any]] = field(default_factory=list)


class RunFolder:
    """The files of one run (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    config_path = property(lambda self: self.path / "config.json")
    metrics_path = property(lambda self: self.path / "metrics.csv")
    policy_path = property(lambda self: self.path / "policy.npz")
    checkpoint_path = property(lambda self: self.path / "checkpoint.npz")

    def exists(self) -> bool:
        return self.config_path.is_file()

    def write_config(self, config: TrainConfig) -> None:
        atomic_write_json(self.config_path, config.to_dict())

    def read_config(self) -> TrainConfig:
        return TrainConfig.from_dict(json.loads(self.config_path.read_text()))

    def write_metrics(self, rows: list[dict[str, Any]]) -> None:
        atomic_write_csv(self.metrics_path, METRIC_FIELDS, rows)

    def read_metrics(self) -> list[dict[str, Any]]:
        if not self.metrics_path.is_file():
            return []
        with self.metrics_path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        return [{k: _number(v) for k, v in row.items()} for row in rows]

    def save_checkpoint(self, state: TrainState) -> None:
        # Metrics first: a crash before the checkpoint is replaced leaves rows past the old
        # checkpoint, which loading drops; the other order would leave a row missing.
        self.write_metrics(state.metrics[: state.epoch])
        p = state.policy
        atomic_save_npz(
            self.checkpoint_path,
            W=p.W,
            b=p.b,
            env=np.array(p.env),
            count=np.array(p.stats.count),
            mean=p.stats.mean,
            m2=p.stats.m2,
            std_floor=np.array(p.stats.std_floor),
            epoch=np.array(state.epoch),
            timesteps=np.array(state.timesteps),
            wall_s=np.array(state.wall_s),
        )
        p.save(self.policy_path)

    def load_checkpoint(self) -> TrainState:
        with np.load(self.checkpoint_path) as data:
            W = data["W"]
            stats = RunningStats(
                W.shape[1], float(data["std_floor"]), float(data["count"]), data["mean"], data["m2"]
            )
            policy = LinearPolicy(W, data["b"], stats, str(data["env"]))
            epoch = int(data["epoch"])
            state = TrainState(policy, epoch, int(data["timesteps"]), float(data["wall_s"]))
        state.metrics = self.read_metrics()[:epoch]
        if len(state.metrics) != epoch:
            raise ValueError(
                f"{self.metrics_path} has {len(state.metrics)} rows but the checkpoint is at "
                f"epoch {epoch}; the run folder is damaged"
            )
        return state


def _number(text: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def resolve_policy_path(init: str | Path) -> Path:
    """``--init`` accepts a run folder (its ``policy.npz``) or a policy file."""
    path = Path(init)
    if path.is_dir():
        if not (path / "policy.npz").is_file():
            raise ValueError(f"--init folder {str(path)!r} holds no policy.npz")
        return path / "policy.npz"
    return path


def initial_policy(config: TrainConfig, n_obs: int, n_act: int) -> LinearPolicy:
    """The zero policy, or the ``--init`` policy (its normaliser continues too)."""
    if config.init is None:
        return LinearPolicy.zeros(n_obs, n_act, config.env)
    policy = load_policy(resolve_policy_path(config.init), env=None, shape=(n_act, n_obs))
    if policy.env and policy.env != config.env:
        raise ValueError(
            f"--init policy {config.init!r} was trained on {policy.env}, not {config.env}"
        )
    policy.env = config.env
    return policy


class _SignalGuard:
    """Turns SIGINT/SIGTERM into a clean stop: abort the epoch in flight, keep finished ones."""

    class Abort(Exception):
        pass

    def __init__(self) -> None:
        self.signum: int | None = None
        self.abortable = False

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:  # a second signal: stop now
            raise KeyboardInterrupt
        self.signum = signum
        if self.abortable:
            raise self.Abort

    @contextmanager
    def installed(self):
        try:
            previous = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        except ValueError:  # not the main thread: signals stay as they are
            previous = {}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


EnvFactory = Callable[[str, int, int | None], Any]


def _default_env_factory(name: str, nsim: int, nthread: int | None) -> Any:
    from lowdim.envs import BatchEnv

    return BatchEnv(name, nsim, nthread=nthread)


def env_dims(env: Any) -> tuple[int, int]:
    return int(env.obs_dim), int(env.act_dim)


def configured_postprocessor(config: TrainConfig) -> PostProcessor:
    """The post-processor ``config`` names, with the authors' variation variant if asked."""
    post = make_postprocessor(config.post)
    if config.authors_variation:
        if not isinstance(post, Variation):
            raise ValueError(
                "the authors' variation variant applies to madogram and variogram, "
                f"not {config.post}"
            )
        post = make_postprocessor(config.post, authors=True)
    return post


def train(
    config: TrainConfig,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    threads: int | None = None,
    on_epoch: Callable[[TrainState, dict[str, Any]], None] | None = None,
    env: Any = None,
    env_factory: EnvFactory = _default_env_factory,
    rollout_fn: RolloutFn = _default_rollout,
) -> TrainState:
    """Run ARS epochs until ``config.epochs`` are done; returns the final state.

    ``out`` is the run folder (None: nothing is written, e.g. benchmarks). ``resume`` continues
    the run saved there. ``env`` (a batch of ``2 * directions`` sims) is made by ``env_factory``
    unless given. Raises :class:`TrainingDiverged` (after checkpointing the last good epoch) and
    :class:`TrainingInterrupted` (after checkpointing on SIGINT/SIGTERM).
    """
    config.ars.validate()
    if config.epochs < 0:
        raise ValueError(f"epochs must be >= 0, got {config.epochs}")
    if config.checkpoint_every < 1:
        raise ValueError(f"checkpoint_every must be >= 1, got {config.checkpoint_every}")
    post = prepare_postprocessor(configured_postprocessor(config), config.ars)
    folder = RunFolder(out) if out is not None else None
    from lowdim.envs.batch_env import available_cores

    post_threads = threads if threads is not None else available_cores()
    if post.needs_states:
        # Fork the dimension workers before simulation threads; no more than rollouts per epoch.
        start_workers(min(post_threads, 2 * config.ars.directions))
    if env is None:
        env = env_factory(config.env, 2 * config.ars.directions, threads)
    n_obs, n_act = env_dims(env)

    if resume and folder is not None and folder.checkpoint_path.is_file():
        state = folder.load_checkpoint()
    else:
        state = TrainState(initial_policy(config, n_obs, n_act))
    if folder is not None:
        folder.write_config(config)
        folder.save_checkpoint(state)

    guard = _SignalGuard()
    with guard.installed():
        while state.epoch < config.epochs and guard.signum is None:
            started = time.perf_counter()
            try:
                guard.abortable = True
                new_policy, row = ars_epoch(
                    state.policy,
                    env,
                    post,
                    config.ars,
                    epoch_rng(config.seed, state.epoch),
                    rollout_fn=rollout_fn,
                    threads=post_threads,
                )
                guard.abortable = False
            except guard.Abort:
                break
            except TrainingDiverged as exc:
                guard.abortable = False
                where = ""
                if folder is not None:
                    folder.save_checkpoint(state)
                    where = f"; the last good checkpoint (epoch {state.epoch}) is in {folder.path}"
                raise TrainingDiverged(
                    f"training diverged in epoch {state.epoch + 1}: {exc}{where}; "
                    "try a smaller step size or exploration noise"
                ) from exc
            finally:
                guard.abortable = False
            seconds = time.perf_counter() - started
            state = _advance(state, new_policy, row, seconds)
            if folder is not None:
                if state.epoch % config.checkpoint_every == 0 or state.epoch == config.epochs:
                    folder.save_checkpoint(state)
                else:
                    folder.write_metrics(state.metrics)
            if on_epoch is not None:
                on_epoch(state, row)
        if guard.signum is not None:
            if folder is not None:
                folder.save_checkpoint(state)
            name = signal.Signals(guard.signum).name
            message = f"{name} received: stopped after epoch {state.epoch} of {config.epochs}"
            if folder is not None:
                message += f"; checkpoint saved, continue with --resume --out {folder.path}"
            raise TrainingInterrupted(message, guard.signum)
    return state


def _advance(
    state: TrainState, policy: LinearPolicy, row: dict[str, Any], seconds: float
) -> TrainState:
    epoch_steps = int(row["timesteps"])
    new = TrainState(
        policy,
        state.epoch + 1,
        state.timesteps + epoch_steps,
        state.wall_s + seconds,
        state.metrics,
    )
    full = {
        **row,
        "epoch": new.epoch,
        "timesteps": new.timesteps,
        "wall_s": round(new.wall_s, 4),
        "steps_per_s": round(epoch_steps / seconds, 1) if seconds > 0 else math.inf,
    }
    row.clear()
    row.update(full)
    new.metrics = [*state.metrics, full]
    return new

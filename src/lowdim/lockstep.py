"""Lockstep training: many ARS runs whose epochs share one batched rollout.

An ARS epoch is a plan (draw N directions, perturb the policy both ways: 2N policies), one
batched rollout of those 2N policies, and a finish (post-process, step, update the normaliser);
:func:`lowdim.ars.ars_epoch` is exactly these three. The rollout is where the time goes, and 2N
simulations (100 for the paper's N) are far too few to fill a GPU. So here several runs (other
seeds, post-processors, hyper-parameters; the same task and rollout length) plan their epochs
side by side, their 2N_1 + 2N_2 + ... policies are rolled out on ONE env of that many simulations,
and each run finishes its epoch with its own rows of the result::

    for every run:  plan = plan_epoch(policy, ars, rng := epoch_rng(seed, epoch))
                    qpos, qvel = reset_states(spec, ..., 2N, rng)   # what env.reset(rng) draws
    rollout(env of sum 2N, concatenated W, b, mean, std, init_qpos, init_qvel)
    for every run:  policy, metrics = finish_epoch(plan, its rows of the rollout, post)

Simulations never interact, and a run's reset noise comes from its own generator in the order
``BatchEnv.reset`` draws it, so every run's policies, metrics (but the timing fields) and run
folder are bit for bit those of training it alone with :func:`lowdim.run.train`.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lowdim._io import check_writable_folder, remove_stale_temporaries, simulation_warnings_counted
from lowdim.ars import (
    EpochPlan,
    TrainingDiverged,
    epoch_rng,
    finish_epoch,
    plan_epoch,
    prepare_postprocessor,
)
from lowdim.params import ParamError
from lowdim.postprocess import PostProcessor, start_workers
from lowdim.run import (
    RUN_FILES,
    EnvFactory,
    RunFolder,
    TrainConfig,
    TrainingInterrupted,
    TrainState,
    _advance,
    _default_env_factory,
    _SignalGuard,
    configured_postprocessor,
    env_dims,
    epoch_bytes,
    initial_policy,
)

OnEpoch = Callable[[int, TrainState, dict[str, Any]], None]
"""``on_epoch(run, state, row)``: run ``run`` (its index in the configs) finished an epoch."""


class LockstepDiverged(TrainingDiverged):
    """Some lockstep runs diverged; the others trained to the end.

    Raised after every run stopped. Each diverged run was checkpointed at its last good epoch
    and dropped when it diverged, as :func:`lowdim.run.train` does it alone. ``states`` holds
    every run's final state (a diverged run's: its last good epoch), ``diverged`` maps each
    diverged run's index to the message ``train`` would have raised for it."""

    def __init__(self, message: str, states: list[TrainState], diverged: dict[int, str]) -> None:
        super().__init__(message)
        self.states = states
        self.diverged = diverged


@dataclass
class _Run:
    index: int
    config: TrainConfig
    post: PostProcessor
    folder: RunFolder | None
    state: TrainState
    diverged: str | None = None  # train's message, once the run diverged

    @property
    def going(self) -> bool:
        return self.diverged is None and self.state.epoch < self.config.epochs


def train_lockstep(
    configs: Sequence[TrainConfig],
    outs: Sequence[str | Path | None],
    *,
    resume: bool = False,
    threads: int | None = None,
    env_factory: EnvFactory = _default_env_factory,
    on_epoch: OnEpoch | None = None,
    device: str = "cpu",
) -> list[TrainState]:
    """Train every run of ``configs`` (run ``i`` in folder ``outs[i]``, None: nothing written)
    in lockstep: each epoch, one rollout of all runs' perturbed policies on one env of
    ``sum(2 * directions)`` simulations (module docstring). Returns each run's final state,
    which equals :func:`lowdim.run.train`'s for that config alone, as do its run folder's files
    (but the timing values ``wall_s``, ``steps_per_s``: a lockstep epoch's wall time is given to
    every run in it).

    The runs must share the environment (``env_id``), ``ars.rollout_steps``, the profile's
    ``train_clip_actions`` and the physics; anything else may differ (``ValueError`` naming
    what differs, before anything is written). ``resume``: each run continues from its own
    checkpoint, as ``train(resume=True)``; runs at other epochs, or with fewer epochs, drop out
    when done, and the env is then made again (``env_factory(env_id, nsim, threads)``) for the
    runs still going. A run that diverges is checkpointed at its last good epoch and dropped;
    the others go on, and at the end :class:`LockstepDiverged` names those that diverged.
    SIGINT/SIGTERM abandon the epoch in flight, checkpoint every run still going and raise
    :class:`~lowdim.run.TrainingInterrupted`. ``on_epoch(i, state, row)`` after each run's epoch.
    The default env is on the runs' ``physics`` (for ``warp``: on ``device``), where a GPU
    sees all the runs' worlds at once.
    """
    configs, outs = list(configs), list(outs)
    default_env = env_factory is _default_env_factory
    _check_lockstep(configs, outs, default_env)
    posts = []
    for i, c in enumerate(configs):
        with _naming_run(i):
            posts.append(prepare_postprocessor(configured_postprocessor(c), c.ars))
    folders = [RunFolder(out) if out is not None else None for out in outs]
    for folder in folders:
        if folder is not None:
            check_writable_folder(folder.path, "the run folder")
    if default_env:
        _check_memory(configs, threads)
        env_factory = _physics_factory(configs[0], device)
    from lowdim.envs.batch_env import available_cores

    post_threads = threads if threads is not None else available_cores()
    needing = [2 * c.ars.directions for c, p in zip(configs, posts, strict=True) if p.needs_states]
    if needing:  # fork the dimension workers before simulation threads, as train does
        start_workers(min(post_threads, max(needing)))

    # Which runs are going decides the env's size; the policies' shapes come from the env.
    loaded: list[TrainState | None] = []
    for config, folder in zip(configs, folders, strict=True):
        state = None
        if resume and folder is not None:
            remove_stale_temporaries(folder.path, RUN_FILES)  # of writes killed with SIGKILL
            if folder.checkpoint_path.is_file():
                state = folder.load_checkpoint(env=config.env)
        loaded.append(state)
    epochs_done = [0 if state is None else state.epoch for state in loaded]
    first = [i for i, c in enumerate(configs) if epochs_done[i] < c.epochs]
    members = tuple(first) if first else (0,)
    env = _make_env(env_factory, configs, members, threads)
    n_obs, n_act = env_dims(env)
    runs = []
    for i, (config, post, folder, state) in enumerate(
        zip(configs, posts, folders, loaded, strict=True)
    ):
        if state is not None:
            state = folder.load_checkpoint(env=config.env, shape=(n_act, n_obs))
        else:
            state = TrainState(initial_policy(config, n_obs, n_act))
        runs.append(_Run(i, config, post, folder, state))
    for run in runs:
        if run.folder is not None:
            run.folder.write_config(run.config)
            run.folder.save_checkpoint(run.state)

    guard = _SignalGuard()
    with guard.installed():
        while guard.signum is None:
            going = [run for run in runs if run.going]
            if not going:
                break
            if tuple(run.index for run in going) != members:
                env = None  # free the larger batch first
                members = tuple(run.index for run in going)
                env = _make_env(env_factory, configs, members, threads)
                if env_dims(env) != (n_obs, n_act):
                    raise RuntimeError(f"env_factory made an env of other shapes {env_dims(env)}")
            started = time.perf_counter()
            try:
                guard.abortable = True
                outcomes = _lockstep_epoch(going, env, post_threads)
                guard.abortable = False
            except guard.Abort:
                break
            finally:
                guard.abortable = False
            seconds = time.perf_counter() - started
            for run, outcome in zip(going, outcomes, strict=True):
                if isinstance(outcome, TrainingDiverged):
                    _diverged(run, outcome)
                    continue
                new_policy, row = outcome
                run.state = _advance(run.state, new_policy, row, seconds)
                folder, config = run.folder, run.config
                if folder is not None:
                    if run.state.epoch % config.checkpoint_every == 0 or (
                        run.state.epoch == config.epochs
                    ):
                        folder.save_checkpoint(run.state)
                    else:
                        folder.write_metrics(run.state.metrics)
                if on_epoch is not None:
                    on_epoch(run.index, run.state, row)
        if guard.signum is not None:
            stopped = [run for run in runs if run.going]
            for run in stopped:
                if run.folder is not None:
                    run.folder.save_checkpoint(run.state)
            name = signal.Signals(guard.signum).name
            where = ", ".join(
                f"run {r.index} after epoch {r.state.epoch} of {r.config.epochs}" for r in stopped
            )
            message = f"{name} received: stopped {where}" if where else f"{name} received"
            if any(run.folder is not None for run in stopped):
                message += "; checkpoints saved, continue them with resume"
            message += _diverged_note(runs)
            raise TrainingInterrupted(message, guard.signum)
    states = [run.state for run in runs]
    diverged = {run.index: run.diverged for run in runs if run.diverged is not None}
    if diverged:
        parts = "; ".join(f"run {i}: {message}" for i, message in diverged.items())
        raise LockstepDiverged(
            f"{len(diverged)} of {len(runs)} lockstep runs diverged (the others trained to the "
            f"end): {parts}",
            states,
            diverged,
        )
    return states


def _check_lockstep(configs: list[TrainConfig], outs: list[Any], env_names: bool) -> None:
    """``ValueError`` unless the configs can share one env and each is valid."""
    if not configs:
        raise ValueError("lockstep training needs at least one run")
    if len(outs) != len(configs):
        raise ValueError(f"{len(configs)} configs but {len(outs)} run folders; give one per run")
    for i, config in enumerate(configs):
        if not isinstance(config, TrainConfig):
            raise ValueError(f"run {i}: expected a TrainConfig, got {type(config).__name__}")
        with _naming_run(i):
            config.validate(env_names=env_names)
    shared = (
        ("environment", lambda c: c.env_id),
        ("rollout steps", lambda c: c.ars.rollout_steps),
        ("training action clipping (profile train_clip_actions)", _clips),
        ("physics", lambda c: c.physics),
    )
    for what, value in shared:
        values = [value(c) for c in configs]
        other = next((i for i, v in enumerate(values) if v != values[0]), None)
        if other is not None:
            raise ValueError(
                f"lockstep runs share one env, so they must have the same {what}: run 0 has "
                f"{values[0]!r}, run {other} has {values[other]!r}; train them in separate groups"
            )
    noisy = next(
        (i for i, c in enumerate(configs) if configured_postprocessor(c).training_noise()), None
    )
    if noisy is not None:  # one rollout draws every run's noise: not what each run draws alone
        raise ValueError(
            f"run {noisy}'s post-processor {configs[noisy].post!r} trains under noise, which "
            "lockstep training cannot give each run as it would alone; train it on its own "
            "(reproduce: [train] lockstep = false)"
        )
    from lowdim.envs.gym_env import is_gym_name

    if is_gym_name(configs[0].env_id):
        raise ValueError(
            f"lockstep training runs lowdim's own batched tasks, not {configs[0].env_id} "
            "(Gymnasium's envs cannot start at given states with their reset noise)"
        )
    paths = [Path(out).resolve() for out in outs if out is not None]
    if len(set(paths)) != len(paths):
        twice = next(p for p in paths if paths.count(p) > 1)
        raise ValueError(f"two lockstep runs have the same run folder {str(twice)!r}")


@contextmanager
def _naming_run(i: int) -> Iterator[None]:
    """A ``ValueError`` (a :class:`~lowdim.params.ParamError` stays one) says it is run ``i``'s."""
    try:
        yield
    except ParamError as exc:
        raise ParamError(
            f"run {i}: {exc.template}", exc.params, exc.names, rule=exc.rule, value=exc.value
        ) from exc
    except ValueError as exc:
        raise ValueError(f"run {i}: {exc}") from exc


def _clips(config: TrainConfig) -> bool:
    return bool(config.profile.train_clip_actions)


def _check_memory(configs: list[TrainConfig], threads: int | None) -> None:
    """:class:`lowdim.params.ParamError` when one lockstep epoch cannot fit in memory."""
    from lowdim.params import check_memory

    total = sum(2 * c.ars.directions for c in configs)
    check_memory(
        sum(epoch_bytes(c.env, c.ars, threads) for c in configs),
        f"a lockstep epoch of {len(configs)} runs, {total} rollouts of "
        f"{configs[0].ars.rollout_steps} steps",
        "train fewer runs at once, or use fewer directions ({directions}) or rollout steps "
        "({rollout_steps})",
        ("directions", "rollout_steps"),
    )


def _physics_factory(config: TrainConfig, device: str) -> EnvFactory:
    """The default env factory on ``config``'s physics back end."""
    from lowdim.run import make_physics_env

    def factory(env_id: str, nsim: int, threads: int | None) -> Any:
        return make_physics_env(config, nsim, threads, device)

    return factory


def _make_env(
    env_factory: EnvFactory, configs: list[TrainConfig], members: tuple[int, ...], threads: Any
) -> Any:
    """One env of the simulations of runs ``members``, checked to start at given states."""
    total = sum(2 * configs[i].ars.directions for i in members)
    env = env_factory(configs[0].env_id, total, threads)
    for needed in ("set_state", "spec", "_init_qpos", "_init_qvel"):
        if not hasattr(env, needed):
            raise ValueError(
                f"lockstep training needs a lowdim.envs.BatchEnv (one with {needed}), "
                f"got {type(env).__name__}"
            )
    if env.nsim != total:
        raise ValueError(f"env_factory made {env.nsim} simulations, not the {total} asked for")
    return env


def _lockstep_epoch(
    going: list[_Run], env: Any, post_threads: int
) -> list[tuple[Any, dict[str, Any]] | TrainingDiverged]:
    """One epoch of every run in ``going``: ``(policy, metrics)`` or the run's divergence."""
    from lowdim.envs import rollout
    from lowdim.envs.batch_env import reset_states

    plans: list[EpochPlan] = []
    qpos, qvel = [], []
    for run in going:
        rng = epoch_rng(run.config.seed, run.state.epoch)
        plan = plan_epoch(run.state.policy, run.config.ars, rng, run.config.profile)
        # what BatchEnv.reset(rng) of the run's own 2N simulations would draw, after the deltas
        q, v = reset_states(env.spec, env._init_qpos, env._init_qvel, plan.rollouts, rng)
        plans.append(plan)
        qpos.append(q)
        qvel.append(v)
    n_obs = env.obs_dim
    W = np.concatenate([p.weights for p in plans])
    b = np.concatenate([p.biases for p in plans])
    mean = np.concatenate([np.broadcast_to(p.mean, (p.rollouts, n_obs)) for p in plans])
    std = np.concatenate([np.broadcast_to(p.std, (p.rollouts, n_obs)) for p in plans])
    clip = {} if plans[0].clip_actions else {"clip_actions": False}
    with simulation_warnings_counted():  # as ars_epoch: counted, not printed
        result = rollout(
            env,
            W,
            b,
            mean,
            std,
            steps=going[0].config.ars.rollout_steps,
            # started at given states, a training rollout (no disturbances) draws nothing
            rng=np.random.default_rng(0),
            record_states=True,
            init_qpos=np.concatenate(qpos),
            init_qvel=np.concatenate(qvel),
            **clip,
        )
    outcomes: list[tuple[Any, dict[str, Any]] | TrainingDiverged] = []
    start = 0
    for run, plan in zip(going, plans, strict=True):
        part = split_rollout(result, start, start + plan.rollouts)
        start += plan.rollouts
        try:
            outcomes.append(
                finish_epoch(
                    plan,
                    part,
                    run.post,
                    threads=post_threads,
                    first_epoch=run.state.epoch == 0,
                )
            )
        except TrainingDiverged as exc:
            outcomes.append(exc)
    return outcomes


def split_rollout(result: Any, start: int, stop: int) -> Any:
    """Simulations ``start:stop`` of a training rollout as the :class:`~lowdim.envs.Rollout`
    of rolling out only them (views of ``result``'s arrays).

    ``steps_taken`` is their ``lengths`` summed: a training rollout stops a simulation when it
    terminates or blows up, and ``lengths`` counts its steps up to then, so each simulation was
    stepped exactly ``lengths`` times (the rollout counts the simulations stepped per step).
    ``unstable`` is None when none of them blew up, as alone."""
    from lowdim.envs.rollout import Rollout

    part = slice(start, stop)
    unstable = result.unstable
    if unstable is not None and not unstable[part].any():
        unstable = None
    return Rollout(
        returns=result.returns[part],
        lengths=result.lengths[part],
        terminated=result.terminated[part],
        states=None if result.states is None else result.states[part],
        final_x=result.final_x[part],
        steps_taken=int(result.lengths[part].sum()),
        unstable=None if unstable is None else unstable[part],
    )


def _diverged(run: _Run, exc: TrainingDiverged) -> None:
    """Checkpoint a diverged run at its last good epoch and drop it (train's message)."""
    where = ""
    if run.folder is not None:
        run.folder.save_checkpoint(run.state)
        where = f"; the last good checkpoint (epoch {run.state.epoch}) is in {run.folder.path}"
    run.diverged = (
        f"training diverged in epoch {run.state.epoch + 1}: {exc}{where}; "
        "try a smaller step size or exploration noise"
    )


def _diverged_note(runs: list[_Run]) -> str:
    gone = [run.index for run in runs if run.diverged is not None]
    if not gone:
        return ""
    return f"; runs {gone} had diverged (checkpointed at their last good epoch)"


__all__ = ["LockstepDiverged", "split_rollout", "train_lockstep"]

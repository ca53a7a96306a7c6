"""Random-search refinement of a network policy: ARS V2-t over an MLP's parameters.

The algorithm is :mod:`lowdim.ars`'s (the one ``lowdim train`` runs on linear policies), with
theta the flattened parameters of the network (every layer's ``W`` and ``b`` in order, or the
last layer's only: ``params="last-layer"``)::

    deltas ~ N(0, 1)^(N x n_params)
    one batch of 2N + 1 worlds: theta + sigma*delta_k, theta - sigma*delta_k, and theta itself
    R+_k, R-_k = post-processed returns (lowdim.postprocess), as in training
    theta <- theta + alpha / (b * sigma_R) * sum_top-b (R+_k - R-_k) delta_k   (ars_step)

The rollouts are deterministic: the network's deterministic action (no exploration noise),
reset noise from ``epoch_rng(seed, epoch)`` as in training, and every perturbed copy runs in
one ``mujoco.batch`` environment, one product per layer across the worlds
(:class:`lowdim.deep.MLPBatch`, :func:`lowdim.envs.rollout.rollout_network`). World ``2N``
runs the unperturbed network, so every epoch logs the return (and post-processed return and
dimension) of the policy being refined, at 1/(2N) of the epoch's cost.

The network's observation normalisation stays fixed: no running statistics are merged, unlike
ARS V2's linear policies. A network's first layer is fitted to the coordinates its normaliser
(VecNormalize's statistics, frozen when it was saved) gives; moving them would change what every
layer computes, not just perturb it, and a network saved without a normaliser has none to move.
The post-processors measure the states in those same fixed coordinates (the normalised ones, or
the raw observations of a network without a normaliser), so dimensions compare across epochs.

A refine folder is a run folder of its own (:class:`RefineFolder`: ``config.json``,
``metrics.csv``, ``policy.npz``, ``checkpoint.npz``, each written atomically), resumed exactly
as :func:`lowdim.run.train` resumes: an epoch depends only on the network it starts from and on
``epoch_rng(seed, epoch)``, so a run stopped by SIGINT/SIGTERM and resumed gives the network an
uninterrupted one gives, bit for bit. ``policy.npz`` is lowdim's MLP ``.npz``
(:meth:`lowdim.deep.MLPPolicy.save`), which ``lowdim evaluate`` and ``robustness`` read;
``lowdim refine`` also writes ``policy.zip`` for SB3 (:mod:`lowdim.sb3_write`) when it started
from an SB3 model and torch is installed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from lowdim._io import (
    atomic_save_npz,
    atomic_write_csv,
    atomic_write_json,
    check_inside,
    check_writable_folder,
    remove_stale_temporaries,
    simulation_warnings_counted,
)
from lowdim.ars import (
    WEIGHT_GROWTH_LIMIT,
    ARSConfig,
    TrainingDiverged,
    ars_step,
    epoch_rng,
    prepare_postprocessor,
)
from lowdim.deep import MAX_LAYERS, MAX_PARAMETERS, MLPBatch, MLPPolicy, mlp_from_members
from lowdim.postprocess import PostProcessor, make_postprocessor, start_workers
from lowdim.run import (
    CHECKPOINT_EVERY,
    _SignalGuard,
    diverged,
    epoch_done,
    read_config_json,
    read_metrics_csv,
    stop_if_signalled,
)

PARAM_SETS = ("all", "last-layer")
"""Which parameters random search moves: every layer's, or the last layer's ``W`` and ``b``."""

METRIC_FIELDS = [
    "epoch",
    "timesteps",
    "wall_s",
    "policy_return",
    "policy_post_return",
    "policy_dim",
    "return_mean",
    "return_max",
    "return_std",
    "post_return_mean",
    "post_return_top_mean",
    "dim_mean",
    "terminated_frac",
    "sigma_r",
    "step_norm",
    "steps_per_s",
]
"""``policy_*``: the unperturbed network of the epoch's start (world 2N); the rest as in
:data:`lowdim.run.METRIC_FIELDS`, over the 2N perturbed copies."""

RUN_FILES = ("config.json", "metrics.csv", "policy.npz", "checkpoint.npz", "policy.zip")
COUNTERS = ("epoch", "timesteps", "wall_s")
"""What a checkpoint holds beside the network's MLP ``.npz`` members."""
ARS_FIELDS = tuple(f.name for f in fields(ARSConfig) if f.name != "bias")
"""The ARS hyper-parameters of a refinement (a network's biases are parameters like any)."""


@dataclass(frozen=True)
class RefineConfig:
    """Everything that determines a refinement's result (threads do not)."""

    policy: str  # the network it started from (a path, for the record: the checkpoint has it)
    env: str
    post: str = "identity"
    epochs: int = 100
    seed: int = 0
    params: str = "all"
    ars: ARSConfig = field(default_factory=ARSConfig)
    checkpoint_every: int = CHECKPOINT_EVERY
    obs_rms: str | None = None  # VecNormalize statistics applied to the starting network

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "ars"}
        out["ars"] = {k: v for k, v in asdict(self.ars).items() if k in ARS_FIELDS}
        return out

    def validate(self) -> RefineConfig:
        """This config, or ``ValueError`` naming the first field of the wrong type or range
        (:class:`lowdim.params.ParamError` for the ARS hyper-parameters)."""
        from lowdim.envs import canonical_env_name
        from lowdim.limits import CHECKPOINT_EVERY as EVERY
        from lowdim.limits import EPOCHS, SEED

        for name in ("policy", "env", "post"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValueError(f"{name} must be a non-empty string, got {value!r}")
        if self.obs_rms is not None and (not isinstance(self.obs_rms, str) or not self.obs_rms):
            raise ValueError(f"obs_rms must be a file name, got {self.obs_rms!r}")
        if self.params not in PARAM_SETS:
            raise ValueError(f"params must be one of {', '.join(PARAM_SETS)}, got {self.params!r}")
        EPOCHS.check(self.epochs)
        SEED.check(self.seed)
        EVERY.check(self.checkpoint_every)
        if not isinstance(self.ars, ARSConfig):
            raise ValueError(f"ars must hold the ARS hyper-parameters, got {self.ars!r}")
        checked = replace(self, env=canonical_env_name(self.env), ars=self.ars.validate())
        make_postprocessor(self.post)  # ValueError naming the registered ones
        return checked

    @classmethod
    def from_dict(cls, data: Any) -> RefineConfig:
        """The config a ``config.json`` holds; ``ValueError`` for anything else."""
        if not isinstance(data, dict):
            raise ValueError(f"expected a JSON object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown or not {"policy", "env"} <= set(data):
            raise ValueError(f"not a refine config (keys {sorted(data)[:12]})")
        ars = data.get("ars", {})
        if not isinstance(ars, dict) or set(ars) - set(ARS_FIELDS):
            raise ValueError(f"ars must be an object of {', '.join(ARS_FIELDS)}")
        ars = dict(ars)
        for name in ("step_size", "noise"):  # JSON writes 1.0 as 1
            if isinstance(ars.get(name), int) and not isinstance(ars.get(name), bool):
                ars[name] = float(ars[name])
        kwargs = {k: v for k, v in data.items() if k != "ars"}
        return cls(ars=ARSConfig(**ars), **kwargs).validate()


@dataclass
class RefineState:
    """Where a refinement stands after ``epoch`` finished epochs."""

    policy: MLPPolicy
    epoch: int = 0
    timesteps: int = 0
    wall_s: float = 0.0
    metrics: list[dict[str, Any]] = field(default_factory=list)


# ------------------------------------------------------------------------------------ params


def refined_layers(policy: MLPPolicy, params: str) -> tuple[int, ...]:
    """The layers whose ``W`` and ``b`` random search moves."""
    n = len(policy.weights)
    if params == "all":
        return tuple(range(n))
    if params == "last-layer":
        return (n - 1,)
    raise ValueError(f"params must be one of {', '.join(PARAM_SETS)}, got {params!r}")


def flatten(policy: MLPPolicy, layers: tuple[int, ...]) -> np.ndarray:
    """theta: ``W_i`` (row-major) then ``b_i`` of each layer in ``layers``, in order."""
    parts = []
    for i in layers:
        parts += [policy.weights[i].ravel(), policy.biases[i]]
    return np.concatenate(parts)


def _split(policy: MLPPolicy, layers: tuple[int, ...], thetas: np.ndarray):
    """``thetas`` ``(..., n_params)`` cut into each refined layer's ``(..., out, in)`` weights
    and ``(..., out)`` biases: ``{layer: (W, b)}``."""
    lead, at, out = thetas.shape[:-1], 0, {}
    for i in layers:
        w, b = policy.weights[i], policy.biases[i]
        W = thetas[..., at : at + w.size].reshape(*lead, *w.shape)
        at += w.size
        out[i] = (W, thetas[..., at : at + b.size])
        at += b.size
    return out


def unflatten(policy: MLPPolicy, layers: tuple[int, ...], theta: np.ndarray) -> MLPPolicy:
    """``policy`` with the parameters of ``layers`` taken from ``theta`` (:func:`flatten`)."""
    weights, biases = list(policy.weights), list(policy.biases)
    for i, (W, b) in _split(policy, layers, theta).items():
        weights[i], biases[i] = W.copy(), b.copy()
    return replace(policy, weights=tuple(weights), biases=tuple(biases))


def perturbed_batch(policy: MLPPolicy, layers: tuple[int, ...], thetas: np.ndarray) -> MLPBatch:
    """One world per row of ``thetas``: the refined layers batched, the others shared."""
    weights, biases = list(policy.weights), list(policy.biases)
    for i, (W, b) in _split(policy, layers, thetas).items():
        weights[i], biases[i] = W, b
    return MLPBatch(policy, len(thetas), weights, biases)


# ------------------------------------------------------------------------------------- epoch


def refine_epoch(
    policy: MLPPolicy,
    layers: tuple[int, ...],
    env: Any,
    post: PostProcessor,
    config: ARSConfig,
    rng: np.random.Generator,
    *,
    threads: int = 1,
) -> tuple[MLPPolicy, dict[str, float]]:
    """One epoch (module docstring) on ``env``, a batch of ``2 * directions + 1`` worlds;
    returns the new network and the epoch's metrics. :class:`TrainingDiverged` for NaN or
    infinite returns or parameters, or an update beyond :data:`lowdim.ars.WEIGHT_GROWTH_LIMIT`."""
    from lowdim.envs.rollout import rollout_network

    n_dirs = config.directions
    theta = flatten(policy, layers)
    deltas = rng.standard_normal((n_dirs, theta.size))  # first draws; the reset noise next
    thetas = np.concatenate([theta + config.noise * deltas, theta - config.noise * deltas])
    batch = perturbed_batch(policy, layers, np.concatenate([thetas, theta[None]]))
    with simulation_warnings_counted():
        result = rollout_network(
            env,
            batch.forward_into,
            steps=config.rollout_steps,
            rng=rng,
            record_states=post.needs_states,
            **post.training_noise(),
        )
    returns = np.asarray(result.returns, dtype=np.float64)
    if not np.all(np.isfinite(returns)):
        bad = int(np.sum(~np.isfinite(returns)))
        raise TrainingDiverged(f"{bad} of {len(returns)} rollouts returned NaN or infinity")
    states = None if result.states is None else policy.normalize(result.states)
    unstable = result.unstable
    ended = result.terminated if unstable is None else result.terminated | unstable
    processed = post(returns, states, result.lengths, ended, threads=threads)
    if not np.all(np.isfinite(processed.returns)):
        raise TrainingDiverged(f"the {post.name} post-processor gave NaN or infinite returns")
    r_plus, r_minus = processed.returns[:n_dirs], processed.returns[n_dirs : 2 * n_dirs]
    with np.errstate(over="ignore", invalid="ignore"):
        step, sigma_r, kept = ars_step(
            r_plus, r_minus, deltas, top=config.top, step_size=config.step_size
        )
        new_theta = theta + step
    if not np.all(np.isfinite(new_theta)):
        raise TrainingDiverged("the parameter update is NaN or infinite")
    scale = max(float(np.max(np.abs(theta), initial=0.0)), 1.0)
    largest = float(np.max(np.abs(new_theta), initial=0.0))
    if largest > WEIGHT_GROWTH_LIMIT * scale:
        raise TrainingDiverged(
            f"the update made a parameter of {largest:.3g}, more than "
            f"{WEIGHT_GROWTH_LIMIT:.0e} times the epoch's starting scale {scale:.3g}"
        )
    perturbed = slice(0, 2 * n_dirs)
    kept_returns = np.concatenate([r_plus[kept], r_minus[kept]])
    metrics = {
        "timesteps": int(result.steps_taken),
        "policy_return": float(returns[-1]),
        "policy_post_return": float(processed.returns[-1]),
        "policy_dim": float(processed.dims[-1]),
        "return_mean": float(returns[perturbed].mean()),
        "return_max": float(returns[perturbed].max()),
        "return_std": float(returns[perturbed].std()),
        "post_return_mean": float(processed.returns[perturbed].mean()),
        "post_return_top_mean": float(kept_returns.mean()),
        "dim_mean": float(processed.dims[perturbed].mean()),
        "terminated_frac": float(np.mean(result.terminated[perturbed])),
        "sigma_r": sigma_r,
        "step_norm": float(np.linalg.norm(step)),
    }
    return unflatten(policy, layers, new_theta), metrics


# ------------------------------------------------------------------------------------ folder


class RefineFolder:
    """The files of one refinement (module docstring); like :class:`lowdim.run.RunFolder`, a
    link or special file in place of one is refused, never read or written through."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    config_path = property(lambda self: self.path / "config.json")
    metrics_path = property(lambda self: self.path / "metrics.csv")
    policy_path = property(lambda self: self.path / "policy.npz")
    checkpoint_path = property(lambda self: self.path / "checkpoint.npz")

    def exists(self) -> bool:
        return self.config_path.is_file()

    def _own(self, path: Path) -> Path:
        return check_inside(self.path, path)

    def write_config(self, config: RefineConfig) -> None:
        atomic_write_json(self.config_path, config.to_dict(), root=self.path)

    def read_config(self) -> RefineConfig:
        """The refinement's config; ``ValueError`` when config.json is not one."""
        self._own(self.config_path)
        return read_config_json(self.config_path, RefineConfig.from_dict, "a refine config")

    def write_metrics(self, rows: list[dict[str, Any]]) -> None:
        atomic_write_csv(self.metrics_path, METRIC_FIELDS, rows, root=self.path)

    def read_metrics(self) -> list[dict[str, Any]]:
        if not self._own(self.metrics_path).is_file():
            return []
        return read_metrics_csv(self.metrics_path, METRIC_FIELDS)

    def save_checkpoint(self, state: RefineState) -> None:
        # metrics first: rows past the checkpoint are dropped on loading, none can be missing
        self.write_metrics(state.metrics[: state.epoch])
        atomic_save_npz(
            self.checkpoint_path,
            root=self.path,
            **state.policy.members(),
            epoch=np.array(state.epoch),
            timesteps=np.array(state.timesteps),
            wall_s=np.array(state.wall_s),
        )
        state.policy.save(self.policy_path, root=self.path)

    def load_checkpoint(self) -> RefineState:
        """The checkpoint: the network (read as an MLP ``.npz``, never unpickled) and the
        counters, each checked; ``ValueError`` says what is wrong."""
        from lowdim._npz import NpzLimits, read_npz

        path = self._own(self.checkpoint_path)
        where = str(path)
        limits = NpzLimits(max_elements=MAX_PARAMETERS, max_members=2 * MAX_LAYERS + 24)
        try:
            data = read_npz(path, limits)
        except ValueError as exc:
            raise ValueError(f"{where} is not a readable checkpoint ({exc})") from None
        counters = {}
        for key in COUNTERS:
            value = data.pop(key, None)
            kinds = "fiu" if key == "wall_s" else "iu"
            if value is None or value.ndim or value.dtype.kind not in kinds:
                raise ValueError(f"{where}: {key} is missing or not one number")
            number = float(value) if key == "wall_s" else int(value)
            if not (math.isfinite(number) and number >= 0):
                raise ValueError(f"{where}: {key} must be a finite number >= 0")
            counters[key] = number
        policy = mlp_from_members(data, path)
        state = RefineState(policy, counters["epoch"], counters["timesteps"], counters["wall_s"])
        state.metrics = self.read_metrics()[: state.epoch]
        if len(state.metrics) != state.epoch:
            raise ValueError(
                f"{self.metrics_path} has {len(state.metrics)} rows but the checkpoint is at "
                f"epoch {state.epoch}; the refine folder is damaged"
            )
        return state


# ------------------------------------------------------------------------------------- runs


def starting_policy(config: RefineConfig) -> MLPPolicy:
    """The network ``config`` starts from, for its environment (``ValueError`` for a file
    that is not a network or does not fit)."""
    from lowdim.policies import load_any_policy

    policy = load_any_policy(config.policy, env=config.env, obs_rms=config.obs_rms)
    if not isinstance(policy, MLPPolicy):
        raise ValueError(
            f"{config.policy!r} is a linear policy; refine takes a network (an SB3 .zip or an "
            "MLP .npz): continue a linear policy with lowdim train --init"
        )
    return policy


def check_refine(config: RefineConfig, policy: MLPPolicy, threads: int | None = None) -> None:
    """``ValueError`` (a :class:`lowdim.params.ParamError` naming the options) before anything
    is built: rollouts too short for the post, or an epoch beyond the memory there is."""
    from lowdim.envs.memory import simulation_bytes
    from lowdim.params import check_memory

    prepare_postprocessor(make_postprocessor(config.post), config.ars)
    ars = config.ars
    worlds, n_obs = 2 * ars.directions + 1, policy.n_obs
    n_params = flatten(policy, refined_layers(policy, config.params)).size
    width = max(policy.sizes)
    nbytes = 8 * (
        2 * worlds * (ars.rollout_steps + 1) * n_obs  # states, recorded and normalised
        + 4 * worlds * n_params  # deltas, perturbed copies, the batch's own
        + 2 * worlds * width * len(policy.sizes)  # the forward's buffers
    ) + simulation_bytes(config.env, worlds, threads)
    check_memory(
        nbytes,
        f"an epoch of {worlds} rollouts of {ars.rollout_steps} steps of a network with "
        f"{n_params:,} refined parameters",
        "use fewer directions ({directions}) or rollout steps ({rollout_steps})",
        ("directions", "rollout_steps"),
    )


def refine(
    config: RefineConfig,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    threads: int | None = None,
    on_epoch: Callable[[RefineState, dict[str, Any]], None] | None = None,
) -> RefineState:
    """Run refinement epochs until ``config.epochs`` are done; returns the final state.

    ``out`` is the refine folder (None: nothing is written); ``resume`` continues the one saved
    there from its checkpoint. Raises :class:`TrainingDiverged` (after checkpointing the last
    good epoch) and :class:`lowdim.run.TrainingInterrupted` (after checkpointing on
    SIGINT/SIGTERM), as :func:`lowdim.run.train` does."""
    from lowdim.deep import check_action_bounds
    from lowdim.envs.batch_env import available_cores
    from lowdim.envs.make import make_env

    config = config.validate()
    folder = RefineFolder(out) if out is not None else None
    if folder is not None:
        check_writable_folder(folder.path, "the refine folder")
        if resume:
            remove_stale_temporaries(folder.path, RUN_FILES)
    if resume and folder is not None and folder.checkpoint_path.is_file():
        state = folder.load_checkpoint()
        from lowdim.policies import check_for_env

        state.policy = check_for_env(state.policy, config.env, folder.checkpoint_path)
    else:
        state = RefineState(starting_policy(config))
    check_refine(config, state.policy, threads)
    post = prepare_postprocessor(make_postprocessor(config.post), config.ars)
    layers = refined_layers(state.policy, config.params)
    worlds = 2 * config.ars.directions + 1
    post_threads = threads if threads is not None else available_cores()
    if post.needs_states:  # fork the dimension workers before the simulation threads
        start_workers(min(post_threads, worlds))
    env = make_env(config.env, worlds, threads)
    check_action_bounds(state.policy, env)
    if folder is not None:
        folder.write_config(config)
        folder.save_checkpoint(state)

    guard = _SignalGuard()
    with guard.installed():
        while state.epoch < config.epochs and guard.signum is None:
            started = time.perf_counter()
            try:
                guard.abortable = True
                policy, row = refine_epoch(
                    state.policy,
                    layers,
                    env,
                    post,
                    config.ars,
                    epoch_rng(config.seed, state.epoch),
                    threads=post_threads,
                )
                guard.abortable = False
            except guard.Abort:
                break
            except TrainingDiverged as exc:
                guard.abortable = False
                raise diverged(exc, "refinement", state, folder) from exc
            finally:
                guard.abortable = False
            state = _advance(state, policy, row, time.perf_counter() - started)
            epoch_done(state, row, folder, config, on_epoch)
        stop_if_signalled(guard.signum, state, folder, config.epochs)
    return state


def _advance(
    state: RefineState, policy: MLPPolicy, row: dict[str, Any], seconds: float
) -> RefineState:
    epoch_steps = int(row["timesteps"])
    new = RefineState(
        policy, state.epoch + 1, state.timesteps + epoch_steps, state.wall_s + seconds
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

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

import contextlib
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

from lowdim._io import (
    atomic_save_npz,
    atomic_write_csv,
    atomic_write_json,
    check_inside,
    check_writable_folder,
    remove_stale_temporaries,
)
from lowdim.ars import (
    ARSConfig,
    RolloutFn,
    TrainingDiverged,
    _default_rollout,
    ars_epoch,
    epoch_rng,
    prepare_postprocessor,
)
from lowdim.envs.gym_env import GymEnvError
from lowdim.envs.physics import DEFAULT_PHYSICS
from lowdim.policy import LinearPolicy, RunningStats, load_policy
from lowdim.postprocess import PostProcessor, Variation, make_postprocessor, start_workers
from lowdim.profile import Profile

METRIC_FIELDS = [
    "epoch",
    "timesteps",
    "wall_s",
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
LEGACY_METRIC_FIELDS = [f for f in METRIC_FIELDS if f != "post_return_top_mean"]
"""The columns of runs written before ``post_return_top_mean`` (still read and resumed)."""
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
    # paper or authors (lowdim.profile): step rule, normaliser, clipping, env version, norms
    profile: Profile = field(default_factory=Profile)
    # the physics back end (lowdim.envs.physics): float32 MuJoCo Warp trains other runs
    physics: str = DEFAULT_PHYSICS

    def to_dict(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in NESTED}
        out["ars"] = self.ars.to_dict()
        out["profile"] = self.profile.to_dict()
        if self.physics == DEFAULT_PHYSICS:  # config.json as before there were back ends
            del out["physics"]
        return out

    @property
    def env_id(self) -> str:
        """The environment the run steps, e.g. ``"Walker2d-v4"`` under the authors' profile."""
        return self.profile.env_id(self.env)

    def validate(self, *, env_names: bool = True) -> TrainConfig:
        """Raise ``ValueError`` naming the first field of the wrong type or out of range.

        ``env_names``: also require a known environment and post-processor name (off for the
        test doubles that train on toy environments).
        """
        if not isinstance(self.env, str) or not self.env:
            raise ValueError(f"env must be an environment name, got {self.env!r}")
        if not isinstance(self.post, str):
            raise ValueError(f"post must be a post-processor name, got {self.post!r}")
        from lowdim.limits import MAX_EPOCHS, MAX_SEED, short_int

        for name, low, high in (
            ("epochs", 0, MAX_EPOCHS),
            ("seed", 0, MAX_SEED),
            ("checkpoint_every", 1, MAX_EPOCHS),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{name} must be an integer, got {value!r}")
            if value < low:
                why = " (numpy seeds are non-negative)" if name == "seed" else ""
                raise ValueError(f"{name} must be >= {low}{why}, got {value}")
            if value > high:
                why = " (results.csv and the report keep int32 seeds)" if name == "seed" else ""
                raise ValueError(f"{name} must be at most {high}{why}, got {short_int(value)}")
        if self.init is not None and (not isinstance(self.init, str) or not self.init):
            raise ValueError(f"init must be a policy file or run folder, got {self.init!r}")
        if not isinstance(self.profile, Profile):
            raise ValueError(f"profile must be a lowdim.profile.Profile, got {self.profile!r}")
        from lowdim.envs.physics import get_physics

        backend = get_physics(self.physics)  # ValueError naming the registered back ends
        if not isinstance(self.ars, ARSConfig):
            raise ValueError(f"ars must hold the ARS hyper-parameters, got {self.ars!r}")
        self.ars.validate()
        if env_names:
            from lowdim.envs import canonical_env_name

            canonical_env_name(self.env)
            configured_postprocessor(self)
            backend.check_task(self.env_id)
        return self

    @classmethod
    def from_dict(cls, data: Any) -> TrainConfig:
        """The config a ``config.json`` holds; ``ValueError`` for anything but an object with
        fields of the right types (the file is untrusted: hand-edited, damaged or crafted)."""
        if not isinstance(data, dict):
            raise ValueError(f"expected a JSON object, got {type(data).__name__}")
        if "env" not in data:
            raise ValueError("it has no env")
        ars = data.get("ars", {})
        if not isinstance(ars, dict):
            raise ValueError(f"ars must be an object of hyper-parameters, got {ars!r}")
        ars_names = {f.name for f in fields(ARSConfig)}
        unknown = sorted(set(ars) - ars_names)
        if unknown:
            raise ValueError(f"unknown ARS hyper-parameters {unknown}")
        ars = dict(ars)
        for name in ("step_size", "noise"):  # JSON writes 1.0 as 1
            if isinstance(ars.get(name), int) and not isinstance(ars.get(name), bool):
                ars[name] = float(ars[name])
        if data.get("authors_variation", False) is not False:
            raise ValueError(
                "it was written with --authors-variation, which is now one switch of "
                "--profile authors (variation_norm); train it again with --profile"
            )
        profile = Profile.from_dict(data.get("profile", "paper"))
        known = {f.name for f in fields(cls)}
        kwargs = {k: v for k, v in data.items() if k in known and k not in NESTED}
        return cls(ars=ARSConfig(**ars), profile=profile, **kwargs).validate()


@dataclass
class TrainState:
    """Where a run stands after ``epoch`` finished epochs."""

    policy: LinearPolicy
    epoch: int = 0
    timesteps: int = 0
    wall_s: float = 0.0
    metrics: list[dict[str, Any]] = field(default_factory=list)


class RunFolder:
    """The files of one run (see the module docstring). Each is lowdim's own: a link or special
    file in place of one is refused (``ValueError`` naming it), never read or written through."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)

    config_path = property(lambda self: self.path / "config.json")
    metrics_path = property(lambda self: self.path / "metrics.csv")
    policy_path = property(lambda self: self.path / "policy.npz")
    checkpoint_path = property(lambda self: self.path / "checkpoint.npz")

    def exists(self) -> bool:
        return self.config_path.is_file()

    def _own(self, path: Path) -> Path:
        """``path`` unless it is a link, FIFO, device or socket (:func:`lowdim._io.check_inside`
        with the run folder as root: only the file itself is checked)."""
        return check_inside(self.path, path)

    def write_config(self, config: TrainConfig) -> None:
        from lowdim.plugins import REPLACED_BUILTINS

        payload = config.to_dict()
        if REPLACED_BUILTINS:  # a plugin's task or post under a built-in's name (not read back)
            payload["replaced_builtins"] = list(REPLACED_BUILTINS)
        atomic_write_json(self.config_path, payload, root=self.path)

    def read_config(self) -> TrainConfig:
        """The run's config; ``ValueError`` when config.json is unreadable, too large to be
        one, or holds anything but a valid config."""
        self._own(self.config_path)
        return read_config_json(self.config_path, TrainConfig.from_dict, "a run's config")

    def write_metrics(self, rows: list[dict[str, Any]]) -> None:
        atomic_write_csv(self.metrics_path, METRIC_FIELDS, rows, root=self.path)

    def read_metrics(self) -> list[dict[str, Any]]:
        """The metric rows; ``ValueError`` when the file is not this module's table."""
        if not self._own(self.metrics_path).is_file():
            return []
        rows = read_metrics_csv(self.metrics_path, METRIC_FIELDS, LEGACY_METRIC_FIELDS)
        for values in rows:
            values.setdefault("post_return_top_mean", "")
        return rows

    def save_checkpoint(self, state: TrainState) -> None:
        # Metrics first: a crash before the checkpoint is replaced leaves rows past the old
        # checkpoint, which loading drops; the other order would leave a row missing.
        self.write_metrics(state.metrics[: state.epoch])
        p = state.policy
        atomic_save_npz(
            self.checkpoint_path,
            root=self.path,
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
        p.save(self.policy_path, root=self.path)

    def load_checkpoint(
        self, *, env: str | None = None, shape: tuple[int, int] | None = None
    ) -> TrainState:
        """The checkpoint, every field type-, shape- and range-checked; ``env`` and ``shape``
        (n_act, n_obs), when given, must match. ``ValueError`` says what is wrong."""
        data = _read_checkpoint(self._own(self.checkpoint_path))
        W = data["W"]
        n_act, n_obs = W.shape
        where = str(self.checkpoint_path)
        for key, want in (("b", (n_act,)), ("mean", (n_obs,)), ("m2", (n_obs,))):
            if data[key].shape != want:
                raise ValueError(
                    f"{where}: {key} has shape {data[key].shape} but W {W.shape} needs {want}"
                )
        if np.any(data["m2"] < 0) or data["count"] < 0 or data["wall_s"] < 0:
            raise ValueError(f"{where}: m2, count and wall_s must be >= 0")
        if not data["std_floor"] > 0:
            raise ValueError(f"{where}: std_floor must be positive, got {data['std_floor']}")
        if data["epoch"] < 0 or data["timesteps"] < 0:
            raise ValueError(f"{where}: epoch and timesteps must be >= 0")
        saved_env = str(data["env"])
        if env is not None and not _same_env(saved_env, env):
            raise ValueError(
                f"{where} is a policy for {saved_env!r} but config.json says {env!r}; "
                "the run folder is damaged"
            )
        if shape is not None and W.shape != tuple(shape):
            raise ValueError(
                f"{where}: W has shape {W.shape} but {env or 'the environment'} needs "
                f"{tuple(shape)} (n_act, n_obs); the run folder is damaged"
            )
        stats = RunningStats(
            n_obs, float(data["std_floor"]), float(data["count"]), data["mean"], data["m2"]
        )
        policy = LinearPolicy(W, data["b"], stats, saved_env)
        epoch = int(data["epoch"])
        state = TrainState(policy, epoch, int(data["timesteps"]), float(data["wall_s"]))
        state.metrics = self.read_metrics()[:epoch]
        if len(state.metrics) != epoch:
            raise ValueError(
                f"{self.metrics_path} has {len(state.metrics)} rows but the checkpoint is at "
                f"epoch {epoch}; the run folder is damaged"
            )
        return state


NESTED = ("ars", "profile")
"""TrainConfig fields that are objects of their own in config.json."""

CONFIG_MAX_BYTES = 1 << 20
"""A config.json larger than this is not one of ours (ours are about 500 bytes)."""

RUN_FILES = ("config.json", "metrics.csv", "policy.npz", "checkpoint.npz")
"""The files a run folder holds; only their temporaries are ever removed from it."""

# key -> (rank, dtype kinds accepted: f float, i/u integers, U text)
_CHECKPOINT_FIELDS: dict[str, tuple[int, str]] = {
    "W": (2, "fiu"),
    "b": (1, "fiu"),
    "mean": (1, "fiu"),
    "m2": (1, "fiu"),
    "env": (0, "U"),
    "count": (0, "fiu"),
    "std_floor": (0, "fiu"),
    "epoch": (0, "iu"),
    "timesteps": (0, "iu"),
    "wall_s": (0, "fiu"),
}


def _read_checkpoint(path: Path) -> dict[str, np.ndarray]:
    """The checkpoint's arrays, each checked for rank, dtype and finiteness. The file is read
    with :func:`lowdim._npz.read_npz`: never unpickled, each header checked against policy-sized
    limits before anything is allocated. ``ValueError`` names the first bad field."""
    from lowdim._npz import read_npz

    where = str(path)
    try:
        data = read_npz(path)
    except ValueError as exc:
        raise ValueError(f"{where} is not a readable checkpoint ({exc})") from None
    missing = sorted(k for k in _CHECKPOINT_FIELDS if k not in data)
    if missing:
        raise ValueError(f"{where} lacks {', '.join(missing)}; the run folder is damaged")
    checked = {}
    for key, (rank, kinds) in _CHECKPOINT_FIELDS.items():
        array = data[key]
        if array.dtype.kind not in kinds or array.ndim != rank:
            raise ValueError(
                f"{where}: {key} is a {array.ndim}-D array of {array.dtype}, expected a "
                f"{rank}-D array of {'text' if kinds == 'U' else 'numbers'}"
            )
        if kinds != "U" and not np.all(np.isfinite(array)):
            raise ValueError(f"{where}: {key} holds NaN or infinity; the run folder is damaged")
        checked[key] = array
    return checked


def _same_env(a: str, b: str) -> bool:
    """Whether two names are the same task (v4 and v5 share the shapes and the policy)."""
    from lowdim.envs import env_spec

    try:
        return env_spec(a).task == env_spec(b).task
    except ValueError:
        return a == b


def read_config_json(path: Path, from_dict: Callable[[Any], Any], what: str) -> Any:
    """``from_dict`` of the JSON in ``path`` (a run's or a refinement's config.json);
    ``ValueError`` when it is unreadable, larger than :data:`CONFIG_MAX_BYTES` or not one."""
    try:
        size = path.stat().st_size
        if size > CONFIG_MAX_BYTES:
            raise ValueError(f"it has {size} bytes; {what} has well under 1 kB")
        return from_dict(json.loads(path.read_text()))
    except (OSError, UnicodeDecodeError, RecursionError, TypeError) as exc:
        raise ValueError(str(exc)) from None


def read_metrics_csv(path: Path, fields: list[str], *older: list[str]) -> list[dict[str, Any]]:
    """The rows of a metrics.csv whose columns are ``fields`` (or one of the ``older``
    layouts), numbers parsed and epochs 1, 2, ... in order; ``ValueError`` saying how the file
    is damaged."""
    damaged = f"{path} is damaged"
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
            header = reader.fieldnames or []
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ValueError(f"{damaged} ({exc})") from None
    if rows and list(header) not in (fields, *older):
        raise ValueError(f"{damaged}: its columns are {header}, expected {fields}")
    parsed = []
    for i, row in enumerate(rows, start=1):
        if None in row or None in row.values():  # too many or too few values
            raise ValueError(f"{damaged}: row {i} does not have {len(fields)} values")
        values = {k: _number(v) for k, v in row.items()}
        if values["epoch"] != i:
            raise ValueError(f"{damaged}: row {i} is epoch {values['epoch']!r}")
        parsed.append(values)
    return parsed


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
        return LinearPolicy.zeros(n_obs, n_act, config.env_id)
    path = resolve_policy_path(config.init)
    # Read it without an environment first, so a policy of another environment is reported as
    # that (naming both), not as a shape that "the environment" needs.
    policy = load_policy(path)
    if policy.env and not _same_env(policy.env, config.env):
        raise ValueError(
            f"--init policy {config.init!r} was trained on {policy.env}, not {config.env}; "
            f"pass --env {policy.env} or an --init policy trained on {config.env}"
        )
    if policy.W.shape != (n_act, n_obs):
        raise ValueError(
            f"--init policy {config.init!r} has W of shape {policy.W.shape} (n_act, n_obs) but "
            f"{config.env} needs {(n_act, n_obs)}; pass a policy trained on {config.env}"
        )
    policy.env = config.env_id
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
    from lowdim.envs.make import make_env

    return make_env(name, nsim, nthread)  # BatchEnv, or GymEnv for gym:<id>


def make_physics_env(config: TrainConfig, nsim: int, threads: int | None, device: str) -> Any:
    """The run's batch of ``nsim`` simulations on its physics back end
    (:mod:`lowdim.envs.physics`), on ``device``."""
    from lowdim.envs.make import make_env

    return make_env(config.env_id, nsim, threads, physics=config.physics, device=device)


def env_dims(env: Any) -> tuple[int, int]:
    return int(env.obs_dim), int(env.act_dim)


def configured_postprocessor(config: TrainConfig) -> PostProcessor:
    """The post-processor ``config`` names; madogram/variogram in the profile's norm."""
    post = make_postprocessor(config.post)
    if isinstance(post, Variation) and config.profile.variation_norm == "authors":
        post = make_postprocessor(config.post, authors=True)
    return post


def epoch_bytes(env: str, ars: ARSConfig, threads: int | None = None) -> float:
    """Memory one ARS epoch of ``ars`` on ``env`` takes: its states (recorded, normalised,
    merged: about three float64 copies), the perturbed weights (deltas, +/- copies) and the
    simulations themselves (:func:`lowdim.envs.memory.simulation_bytes`: MuJoCo's state rows
    and per-thread ``MjData``)."""
    from lowdim.envs import env_spec
    from lowdim.envs.memory import simulation_bytes

    spec = env_spec(env)
    n_sims, n_obs, n_act = 2 * ars.directions, spec.obs_dim, spec.act_dim
    states = 3 * 8 * n_sims * (ars.rollout_steps + 1) * n_obs
    weights = 3 * 8 * n_sims * n_act * (n_obs + 1)
    return states + weights + simulation_bytes(env, n_sims, threads)


def check_epoch_fits_in_memory(env: str, ars: ARSConfig, threads: int | None = None) -> None:
    """:class:`lowdim.params.ParamError` before anything is built when one epoch cannot fit
    in memory (``directions`` or ``rollout_steps`` typed with a few zeros too many); it names
    them so that the CLI shows its options and a config its keys."""
    from lowdim.params import check_memory

    check_memory(
        epoch_bytes(env, ars, threads),
        f"an epoch of {2 * ars.directions} rollouts of {ars.rollout_steps} steps",
        "use fewer directions ({directions}) or rollout steps ({rollout_steps})",
        ("directions", "rollout_steps"),
    )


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
    device: str = "cpu",
) -> TrainState:
    """Run ARS epochs until ``config.epochs`` are done; returns the final state.

    ``out`` is the run folder (None: nothing is written, e.g. benchmarks). ``resume`` continues
    the run saved there. ``env`` (a batch of ``2 * directions`` sims) is made by ``env_factory``
    unless given (by default on ``config.physics``, on ``device`` for the warp back end).
    Raises :class:`TrainingDiverged` (after checkpointing the last good epoch) and
    :class:`TrainingInterrupted` (after checkpointing on SIGINT/SIGTERM).
    """
    # Everything that can be refused is checked before anything is forked, built or written,
    # so a refused start leaves no folder behind and the corrected command just works.
    default_env = env is None and env_factory is _default_env_factory
    config.validate(env_names=default_env)
    post = prepare_postprocessor(configured_postprocessor(config), config.ars)
    folder = RunFolder(out) if out is not None else None
    if folder is not None:
        check_writable_folder(folder.path, "the run folder")
    if default_env:
        check_epoch_fits_in_memory(config.env, config.ars, threads)
    from lowdim.envs.batch_env import available_cores

    post_threads = threads if threads is not None else available_cores()
    if post.needs_states:
        # Fork the dimension workers before simulation threads; no more than rollouts per epoch.
        start_workers(min(post_threads, 2 * config.ars.directions))
    if env is None and default_env:
        env = make_physics_env(config, 2 * config.ars.directions, threads, device)
    elif env is None:
        env = env_factory(config.env_id, 2 * config.ars.directions, threads)
    n_obs, n_act = env_dims(env)

    if resume and folder is not None:
        remove_stale_temporaries(folder.path, RUN_FILES)  # of writes killed with SIGKILL
    if resume and folder is not None and folder.checkpoint_path.is_file():
        state = folder.load_checkpoint(env=config.env, shape=(n_act, n_obs))
    else:
        state = TrainState(initial_policy(config, n_obs, n_act))
    # the folders this call creates (a fresh run that a broken env stops at once leaves none)
    made = None if folder is None or resume else _missing_folders(folder.path)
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
                    profile=config.profile,
                    first_epoch=state.epoch == 0,
                )
                guard.abortable = False
            except guard.Abort:
                break
            except GymEnvError as exc:  # a foreign environment broke its contract
                guard.abortable = False
                raise _env_failed(exc, config, state, folder, made) from None
            except TrainingDiverged as exc:
                guard.abortable = False
                raise diverged(exc, "training", state, folder) from exc
            finally:
                guard.abortable = False
            seconds = time.perf_counter() - started
            state = _advance(state, new_policy, row, seconds)
            epoch_done(state, row, folder, config, on_epoch)
        stop_if_signalled(guard.signum, state, folder, config.epochs)
    return state


def diverged(exc: TrainingDiverged, what: str, state: Any, folder: Any) -> TrainingDiverged:
    """The error of a ``what`` ("training", "refinement") that diverged in the epoch after
    ``state``'s, once the last good epoch is checkpointed in ``folder`` (None: no files)."""
    where = ""
    if folder is not None:
        folder.save_checkpoint(state)
        where = f"; the last good checkpoint (epoch {state.epoch}) is in {folder.path}"
    return TrainingDiverged(
        f"{what} diverged in epoch {state.epoch + 1}: {exc}{where}; "
        "try a smaller step size or exploration noise"
    )


def epoch_done(state: Any, row: dict[str, Any], folder: Any, config: Any, on_epoch: Any) -> None:
    """After an epoch: the checkpoint every ``config.checkpoint_every`` epochs and at the end,
    else the metrics alone; then the caller's ``on_epoch``."""
    if folder is not None:
        if state.epoch % config.checkpoint_every == 0 or state.epoch == config.epochs:
            folder.save_checkpoint(state)
        else:
            folder.write_metrics(state.metrics)
    if on_epoch is not None:
        on_epoch(state, row)


def stop_if_signalled(signum: int | None, state: Any, folder: Any, epochs: int) -> None:
    """Raise :class:`TrainingInterrupted` after a checkpoint when SIGINT or SIGTERM stopped the
    epochs (``signum``), saying how to continue."""
    if signum is None:
        return
    if folder is not None:
        folder.save_checkpoint(state)
    name = signal.Signals(signum).name
    message = f"{name} received: stopped after epoch {state.epoch} of {epochs}"
    if folder is not None:
        message += f"; checkpoint saved, continue with --resume --out {folder.path}"
    raise TrainingInterrupted(message, signum)


def _missing_folders(path: Path) -> list[Path]:
    """``path`` and those of its ancestors that do not exist yet, deepest first."""
    missing = []
    while not path.exists() and path != path.parent:
        missing.append(path)
        path = path.parent
    return missing


def _env_failed(
    exc: GymEnvError,
    config: TrainConfig,
    state: TrainState,
    folder: RunFolder | None,
    made: list[Path] | None,
) -> GymEnvError:
    """The error of an environment that broke in epoch ``state.epoch + 1``, after what it
    leaves on disk: a fresh run (``made``: the folders it created) stopped in its first epoch
    takes back its files and those folders (nothing was learnt; the same command works once
    the environment is fixed); a later epoch keeps the checkpoint of the last good one
    (resumable), as a divergence does."""
    where = ""
    if folder is not None and state.epoch == 0 and made is not None:
        for name in RUN_FILES:
            (folder.path / name).unlink(missing_ok=True)
        for path in made:
            with contextlib.suppress(OSError):  # not empty: something else is in it
                path.rmdir()
        where = "; nothing was written"
    elif folder is not None:
        folder.save_checkpoint(state)
        where = f"; the last good checkpoint (epoch {state.epoch}) is in {folder.path}"
    return GymEnvError(f"training epoch {state.epoch + 1} of {config.epochs}: {exc}{where}")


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

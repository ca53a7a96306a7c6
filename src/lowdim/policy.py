"""Linear policies with a running observation normaliser (ARS V2-t, paper Section 3.3).

ARS (Mania et al. 2018) acts with a static linear map of the *normalised* observation::

    action = clip(W @ ((obs - mean) / std) + b, -1, 1)

where ``mean`` and ``std`` are running statistics over every state seen in training ("V2": with
normalisation; "-t": only the top directions update). The same statistics normalise the states
handed to the dimension estimators (paper Appendix, "Implementation Details"), so they are saved
with the policy.

The running statistics are kept as (count, mean, M2 = sum of squared deviations) and batches are
merged with the pairwise formula of Chan, Golub & LeVeque (1979), which stays accurate where the
naive sum of squares cancels catastrophically::

    n = na + nb,  delta = mean_b - mean_a
    mean = mean_a + delta * nb / n
    M2 = M2_a + M2_b + delta**2 * na * nb / n

``std = max(sqrt(M2 / n), std_floor)`` (the population std, so merged statistics equal
``np.std`` over the concatenated data); the floor keeps a state that never moved from being
divided by zero.

File format (DESIGN.md "Files"): an ``.npz`` with ``W`` (n_act x n_obs), ``b`` (n_act), ``mean``,
``std`` (n_obs) and ``env`` (str); we add ``count`` and ``m2`` so training can continue the
normaliser exactly. :func:`load_policy` also reads the reference ARS implementation's
``lin_policy_plus.npz`` (one object array ``[M, mean, std]``, no bias).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lowdim._io import atomic_save_npz

DEFAULT_STD_FLOOR = 1e-8
"""Smallest std the normaliser divides by (ARS adds 1e-8 to its std for the same reason)."""


AUTHORS_MIN_BATCH_VARIANCE = 1e-6
"""The authors' normaliser keeps a column's old variance when its batch variance is below this."""


@dataclass
class RunningStats:
    """Running mean and population std of vectors, merged with Chan et al.'s stable formula."""

    dim: int
    std_floor: float = DEFAULT_STD_FLOOR
    count: float = 0.0
    mean: np.ndarray = field(default=None)  # type: ignore[assignment]
    m2: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.mean is None:
            self.mean = np.zeros(self.dim)
        if self.m2 is None:
            self.m2 = np.zeros(self.dim)
        self.mean = np.asarray(self.mean, dtype=np.float64).copy()
        self.m2 = np.asarray(self.m2, dtype=np.float64).copy()
        if self.mean.shape != (self.dim,) or self.m2.shape != (self.dim,):
            raise ValueError(
                f"RunningStats of dimension {self.dim} got mean of shape {self.mean.shape} and "
                f"m2 of shape {self.m2.shape}; both must be ({self.dim},)"
            )
        if self.std_floor <= 0:
            raise ValueError(f"std_floor must be positive, got {self.std_floor}")

    @property
    def std(self) -> np.ndarray:
        """Population std with the floor applied; all ones before any data was seen."""
        if self.count <= 0:
            return np.ones(self.dim)
        return np.maximum(np.sqrt(np.maximum(self.m2, 0.0) / self.count), self.std_floor)

    def merge(self, count: float, mean: np.ndarray, m2: np.ndarray) -> None:
        """Merge the statistics (count, mean, M2) of another batch into these (Chan et al.)."""
        if count <= 0:
            return
        total = self.count + count
        delta = mean - self.mean
        self.mean = self.mean + delta * (count / total)
        self.m2 = self.m2 + m2 + delta**2 * (self.count * count / total)
        self.count = total

    def update(
        self, states: np.ndarray, *, rule: str = "chan", old_weight: float | None = None
    ) -> None:
        """Add the rows of ``states`` (n, dim); rows holding NaN (after termination) are skipped.

        ``rule="chan"``: the exact merge (module docstring). ``rule="authors"``: the authors'
        released code (``--profile authors``), with N the old statistics' weight (``old_weight``,
        default their count) and n the batch's::

            mean = (n m_batch + N m_old) / (n + N),  var = (n v_batch + N v_old) / (n + N)

        which leaves out the term for the means moving apart; a column whose batch variance is
        below 1e-6 keeps its old variance. They start every run at N = 0, so the first epoch
        replaces the statistics a policy was loaded with (``old_weight=0``).
        """
        if rule not in ("chan", "authors"):
            raise ValueError(f"normaliser rule must be 'chan' or 'authors', got {rule!r}")
        states = np.asarray(states, dtype=np.float64).reshape(-1, self.dim)
        states = states[np.isfinite(states).all(axis=1)]
        if len(states) == 0:
            return
        batch_mean = states.mean(axis=0)
        batch_m2 = ((states - batch_mean) ** 2).sum(axis=0)
        if rule == "chan":
            self.merge(float(len(states)), batch_mean, batch_m2)
            return
        n = float(len(states))
        old = self.count if old_weight is None else float(old_weight)
        old_var = self.std**2  # ones before any data, as the policy acted with
        batch_var = batch_m2 / n
        var = (n * batch_var + old * old_var) / (n + old)
        var = np.where(batch_var < AUTHORS_MIN_BATCH_VARIANCE, old_var, var)
        self.mean = (n * batch_mean + old * self.mean) / (n + old)
        self.count = n + old
        self.m2 = var * self.count

    def copy(self) -> RunningStats:
        return RunningStats(self.dim, self.std_floor, self.count, self.mean.copy(), self.m2.copy())


@dataclass
class LinearPolicy:
    """``action = clip(W @ ((obs - mean) / std) + b, -1, 1)`` with running statistics ``stats``."""

    W: np.ndarray
    b: np.ndarray
    stats: RunningStats
    env: str = ""

    def __post_init__(self) -> None:
        self.W = np.asarray(self.W, dtype=np.float64)
        self.b = np.asarray(self.b, dtype=np.float64)
        if self.W.ndim != 2:
            raise ValueError(f"W must be a matrix (n_act, n_obs), got shape {self.W.shape}")
        n_act, n_obs = self.W.shape
        if self.b.shape != (n_act,):
            raise ValueError(f"b has shape {self.b.shape} but W {self.W.shape} needs ({n_act},)")
        if self.stats.dim != n_obs:
            raise ValueError(
                f"normaliser has dimension {self.stats.dim} but W {self.W.shape} needs {n_obs}"
            )

    @classmethod
    def zeros(
        cls, n_obs: int, n_act: int, env: str = "", std_floor: float = DEFAULT_STD_FLOOR
    ) -> LinearPolicy:
        """The zero policy ARS starts from, with an empty normaliser."""
        return cls(np.zeros((n_act, n_obs)), np.zeros(n_act), RunningStats(n_obs, std_floor), env)

    @property
    def n_obs(self) -> int:
        return self.W.shape[1]

    @property
    def n_act(self) -> int:
        return self.W.shape[0]

    @property
    def mean(self) -> np.ndarray:
        return self.stats.mean

    @property
    def std(self) -> np.ndarray:
        return self.stats.std

    def normalize(self, states: np.ndarray) -> np.ndarray:
        """States normalised with the policy's statistics (what the dimension estimators see)."""
        return (np.asarray(states, dtype=np.float64) - self.mean) / self.std

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions for observations ``obs`` of shape (n_obs,) or (n, n_obs)."""
        z = self.normalize(obs)
        # einsum as in lowdim.envs.rollout: the same summation order gives bit-identical actions,
        # which matters because the locomotion tasks amplify a 1-ulp difference within steps.
        return np.clip(np.einsum("ao,...o->...a", self.W, z) + self.b, -1.0, 1.0)

    def copy(self) -> LinearPolicy:
        return LinearPolicy(self.W.copy(), self.b.copy(), self.stats.copy(), self.env)

    def save(
        self, path: str | os.PathLike[str], *, root: str | os.PathLike[str] | None = None
    ) -> Path:
        """Write the DESIGN.md ``.npz`` (plus ``count``/``m2``/``std_floor``) atomically;
        ``root``: the folder lowdim owns that ``path`` lies in
        (:func:`lowdim._io.atomic_write_bytes`)."""
        return atomic_save_npz(
            path,
            root=root,
            W=self.W,
            b=self.b,
            mean=self.mean,
            std=self.std,
            env=np.array(self.env),
            count=np.array(self.stats.count),
            m2=self.stats.m2,
            std_floor=np.array(self.stats.std_floor),
        )


Act = Callable[[np.ndarray], Any]
"""Any policy as a function: ``act(obs) -> actions``, observations ``(n, n_obs)``
float64 as the environment gives them (not normalised) to actions ``(n, n_act)``; e.g. a
Stable-Baselines3 model's ``lambda obs: model.predict(obs, deterministic=True)[0]``. See
:func:`lowdim.envs.rollout.rollout_callable` for what lowdim checks and does with them."""

Policy = LinearPolicy | Act
"""What :func:`lowdim.evaluate.evaluate_policy` and :mod:`lowdim.robustness` measure."""


IMPORTED_STATE_COUNT = 1e7
"""How many states a file's (mean, std) are taken to summarise when it does not say (the
reference ``lin_policy_plus.npz``): a finished ARS run's worth (100 epochs of 2 x 50 rollouts of
1000 steps), so that continuing to train (``--init``, the paper's mesh protocol) moves the
normaliser slowly, as the reference's own would, instead of replacing it with one epoch's states
under weights that were tuned for it."""


def _stats_from_mean_std(mean: np.ndarray, std: np.ndarray, count: float) -> RunningStats:
    """Statistics that reproduce a saved (mean, std) exactly, for policies without ``m2``."""
    mean = np.asarray(mean, dtype=np.float64).ravel()
    std = np.asarray(std, dtype=np.float64).ravel()
    if mean.shape != std.shape:
        raise ValueError(f"mean has shape {mean.shape} but std has shape {std.shape}")
    if not (np.all(np.isfinite(std)) and np.all(std > 0)):
        raise ValueError("the policy's std must be finite and positive")
    floor = min(DEFAULT_STD_FLOOR, float(std.min()))
    count = max(float(count), 1.0)
    with np.errstate(over="ignore"):
        m2 = std**2 * count
    if not np.isfinite(m2).all():
        raise ValueError(
            "the policy's std is too large to continue its normaliser (std**2 overflows)"
        )
    return RunningStats(mean.size, floor, count, mean, m2)


def _weights(value: object, path: Path) -> np.ndarray:
    """The policy matrix ``W`` of a file, or an error saying why it cannot be one."""
    W = _numeric(value, path, "W", "a matrix (n_act, n_obs) of numbers")
    if W.ndim != 2:
        raise ValueError(f"policy {str(path)!r}: W must be a matrix (n_act, n_obs), got {W.shape}")
    if 0 in W.shape:
        raise ValueError(f"policy {str(path)!r}: W of shape {W.shape} has no weights")
    return W


def _numeric(value: object, path: Path, name: str, expected: str) -> np.ndarray:
    """``value`` as float64 when it is an int/float array (never bool, strings, objects)."""
    kind = getattr(getattr(value, "dtype", None), "kind", None)
    if kind not in ("i", "u", "f"):
        what = f"dtype {value.dtype}" if kind is not None else type(value).__name__  # type: ignore[attr-defined]
        raise ValueError(
            f"policy {str(path)!r}: {name} is not a numeric array ({what}); expected {expected}"
        )
    return np.asarray(value, dtype=np.float64)


def _vector(data: dict[str, np.ndarray], name: str, n: int, path: Path) -> np.ndarray:
    """Member ``name`` as a finite float vector of length ``n``."""
    v = _numeric(data[name], path, name, f"a vector of {n} numbers")
    if v.shape != (n,):
        raise ValueError(f"policy {str(path)!r}: {name} has shape {v.shape} but W needs ({n},)")
    if not np.isfinite(v).all():
        raise ValueError(f"policy {str(path)!r} holds NaN or infinite values in {name}")
    return v


def _scalar(data: dict[str, np.ndarray], name: str, path: Path, *, positive: bool) -> float:
    """Member ``name`` as a finite number, ``> 0`` (``positive``) or ``>= 0``."""
    need = "a positive number" if positive else "a number >= 0"
    v = _numeric(data[name], path, name, need)
    if v.shape not in ((), (1,)):
        raise ValueError(
            f"policy {str(path)!r}: {name} has shape {v.shape}; expected a single number ({need})"
        )
    x = float(v.reshape(()))
    if not (np.isfinite(x) and (x > 0 if positive else x >= 0)):
        raise ValueError(f"policy {str(path)!r}: {name} is {x!r}; expected {need}")
    return x


_MAX_ENV_NAME = 64


def _env_name(data: dict[str, np.ndarray], path: Path) -> str:
    """The saved environment name: one short printable string (it ends up in messages)."""
    value = data["env"]
    if value.dtype.kind != "U" or value.shape not in ((), (1,)):
        raise ValueError(
            f"policy {str(path)!r}: env must be one string (an environment name), got "
            f"{value.dtype} of shape {value.shape}"
        )
    name = str(value.reshape(()))
    if len(name) > _MAX_ENV_NAME or not name.isprintable():
        raise ValueError(
            f"policy {str(path)!r}: env is not an environment name ({name[:_MAX_ENV_NAME]!r})"
        )
    return name


def _read_members(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a policy file, read without unpickling (lowdim._npz)."""
    from lowdim._npz import read_npz

    if not path.exists():
        raise ValueError(f"policy file {str(path)!r} does not exist")
    if not path.is_file():  # a folder, a FIFO (reading would block), a device
        raise ValueError(f"policy {str(path)!r} is not a regular file")
    try:
        # Only the reference ARS layout (one member arr_0) may hold an object array, and then
        # only plain numeric arrays inside it.
        return read_npz(path, object_members=("arr_0",))
    except ValueError as exc:
        raise ValueError(
            f"{exc}; a policy is an .npz written by lowdim or the reference ARS code"
        ) from None


def load_policy(
    path: str | os.PathLike[str],
    *,
    env: str | None = None,
    shape: tuple[int, int] | None = None,
) -> LinearPolicy:
    """Read a policy ``.npz`` (DESIGN.md format or ARS ``lin_policy_plus.npz``).

    ``env``: the environment it will run in; a policy saved for another environment is an error.
    ``shape``: the expected ``(n_act, n_obs)`` (default: the environment's); a mismatch is an
    error naming both shapes.
    A ``lin_policy_plus.npz`` carries no environment name; it takes ``env``.

    The file is untrusted: it is read by :func:`lowdim._npz.read_npz` (no unpickling, sizes
    checked before allocating), and every field is checked for type, shape and range, so any
    defect is a ``ValueError`` that names the field and what it should be.
    """
    path = Path(path)
    data = _read_members(path)
    keys = set(data)
    if {"W", "mean", "std"} <= keys:
        W = _weights(data["W"], path)
        n_act, n_obs = W.shape
        b = _vector(data, "b", n_act, path) if "b" in keys else np.zeros(n_act)
        saved_env = _env_name(data, path) if "env" in keys else ""
        mean = _vector(data, "mean", n_obs, path)
        std = _vector(data, "std", n_obs, path)
        # Every known member is checked whether or not it is used: a malformed one means the
        # file is not what it claims to be.
        floor = (
            _scalar(data, "std_floor", path, positive=True)
            if "std_floor" in keys
            else DEFAULT_STD_FLOOR
        )
        count = _scalar(data, "count", path, positive=False) if "count" in keys else None
        m2 = _vector(data, "m2", n_obs, path) if "m2" in keys else None
        if m2 is not None and (m2 < 0).any():
            raise ValueError(f"policy {str(path)!r}: m2 (sums of squares) must be >= 0")
        if m2 is not None and count is not None:
            stats = RunningStats(n_obs, floor, count, mean, m2)
        else:
            stats = _stats_from_mean_std(mean, std, IMPORTED_STATE_COUNT)
    elif keys == {"arr_0"}:
        # Reference ARS: np.savez(path, np.asarray([M, mean, std], dtype=object)), read by the
        # restricted interpreter of lowdim._npz (never by pickle).
        packed = data["arr_0"]
        if packed.dtype != object or packed.shape != (3,):
            raise ValueError(
                f"{str(path)!r} holds one array of shape {packed.shape}; a lin_policy_plus.npz "
                "holds an object array [M, mean, std]"
            )
        W = _weights(packed[0], path)
        n_act, n_obs = W.shape
        parts = {"mean": packed[1].ravel(), "std": packed[2].ravel()}
        stats = _stats_from_mean_std(
            _vector(parts, "mean", n_obs, path),
            _vector(parts, "std", n_obs, path),
            IMPORTED_STATE_COUNT,
        )
        b = np.zeros(n_act)
        saved_env = ""
    else:
        raise ValueError(
            f"{str(path)!r} has arrays {sorted(keys)}; a policy needs W, b, mean, std, env "
            "(or is a reference ARS lin_policy_plus.npz)"
        )
    if env is not None:
        from lowdim.envs import canonical_env_name, env_spec

        wanted = canonical_env_name(env)
        if shape is None:
            spec = env_spec(wanted)
            shape = (spec.act_dim, spec.obs_dim)
        # The same task in another version (v4/v5: same shapes) is the same policy, and so is
        # the task's Gymnasium model on the general path (gym:Hopper-v5 for Hopper).
        if saved_env and _task_of(saved_env) != _task_of(wanted):
            raise ValueError(
                f"policy {str(path)!r} was made for {saved_env} but is used on {wanted}; "
                f"pass --env {saved_env} or a policy trained on {wanted}"
            )
        saved_env = wanted
    if not np.isfinite(W).all():
        raise ValueError(f"policy {str(path)!r} holds NaN or infinite weights or mean")
    if not np.isfinite(stats.std).all():
        raise ValueError(f"policy {str(path)!r}: its normaliser's std is not finite")
    if shape is not None and tuple(W.shape) != tuple(shape):
        raise ValueError(
            f"policy {str(path)!r} has W of shape {W.shape} (n_act, n_obs) but the environment "
            f"{saved_env or ''} needs {tuple(shape)}"
        )
    return LinearPolicy(W, b, stats, saved_env)


def _task_of(env: str) -> str:
    """The task a policy for ``env`` is for: a ``gym:`` id of a registered task's Gymnasium
    model is that task (:func:`lowdim.envs.gym_env.task_twin`)."""
    from lowdim.envs import env_spec
    from lowdim.envs.gym_env import task_twin

    return env_spec(task_twin(env) or env).task

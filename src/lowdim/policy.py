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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lowdim._io import atomic_save_npz

DEFAULT_STD_FLOOR = 1e-8
"""Smallest std the normaliser divides by (ARS adds 1e-8 to its std for the same reason)."""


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

    def update(self, states: np.ndarray) -> None:
        """Add the rows of ``states`` (n, dim); rows holding NaN (after termination) are skipped."""
        states = np.asarray(states, dtype=np.float64).reshape(-1, self.dim)
        states = states[np.isfinite(states).all(axis=1)]
        if len(states) == 0:
            return
        batch_mean = states.mean(axis=0)
        batch_m2 = ((states - batch_mean) ** 2).sum(axis=0)
        self.merge(float(len(states)), batch_mean, batch_m2)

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

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the DESIGN.md ``.npz`` (plus ``count``/``m2``/``std_floor``) atomically."""
        return atomic_save_npz(
            path,
            W=self.W,
            b=self.b,
            mean=self.mean,
            std=self.std,
            env=np.array(self.env),
            count=np.array(self.stats.count),
            m2=self.stats.m2,
            std_floor=np.array(self.stats.std_floor),
        )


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
    return RunningStats(mean.size, floor, count, mean, std**2 * count)


def _weights(value: object, path: Path) -> np.ndarray:
    """The policy matrix ``W`` of a file, or an error saying why it cannot be one."""
    try:
        W = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"policy {str(path)!r}: W is not a numeric array") from None
    if W.ndim != 2:
        raise ValueError(f"policy {str(path)!r}: W must be a matrix (n_act, n_obs), got {W.shape}")
    return W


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
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"policy file {str(path)!r} does not exist")
    try:
        data = np.load(path, allow_pickle=False)
        keys = set(data.files)
    except Exception as exc:
        raise ValueError(f"{str(path)!r} is not a readable .npz policy file ({exc})") from exc
    if {"W", "mean", "std"} <= keys:
        W = _weights(data["W"], path)
        b = np.asarray(data["b"], dtype=np.float64) if "b" in keys else np.zeros(W.shape[0])
        saved_env = str(data["env"]) if "env" in keys else ""
        if "m2" in keys and "count" in keys:
            floor = float(data["std_floor"]) if "std_floor" in keys else DEFAULT_STD_FLOOR
            stats = RunningStats(W.shape[1], floor, float(data["count"]), data["mean"], data["m2"])
        else:
            stats = _stats_from_mean_std(data["mean"], data["std"], IMPORTED_STATE_COUNT)
    elif keys == {"arr_0"}:
        # Reference ARS: np.savez(path, np.asarray([M, mean, std], dtype=object)).
        data = np.load(path, allow_pickle=True)
        packed = data["arr_0"]
        if packed.dtype != object or packed.shape != (3,):
            raise ValueError(
                f"{str(path)!r} holds one array of shape {packed.shape}; a lin_policy_plus.npz "
                "holds an object array [M, mean, std]"
            )
        W = _weights(packed[0], path)
        b = np.zeros(W.shape[0])
        stats = _stats_from_mean_std(packed[1], packed[2], IMPORTED_STATE_COUNT)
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
        if saved_env and canonical_env_name(saved_env) != wanted:
            raise ValueError(
                f"policy {str(path)!r} was made for {saved_env} but is used on {wanted}; "
                f"pass --env {saved_env} or a policy trained on {wanted}"
            )
        saved_env = wanted
    if stats.dim != W.shape[1]:
        raise ValueError(
            f"policy {str(path)!r}: W has shape {W.shape} but mean/std have {stats.dim} entries"
        )
    if not (np.isfinite(W).all() and np.isfinite(b).all() and np.isfinite(stats.mean).all()):
        raise ValueError(f"policy {str(path)!r} holds NaN or infinite weights or mean")
    if shape is not None and tuple(W.shape) != tuple(shape):
        raise ValueError(
            f"policy {str(path)!r} has W of shape {W.shape} (n_act, n_obs) but the environment "
            f"{saved_env or ''} needs {tuple(shape)}"
        )
    return LinearPolicy(W, b, stats, saved_env)

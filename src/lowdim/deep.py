"""Deep (MLP) policies: a small frozen network, read safely, run batched on the fast path.

An :class:`MLPPolicy` is what a Stable-Baselines3 actor or a plain PyTorch MLP computes at
test time, as plain numpy arrays::

    x = obs                                    (n, n_obs) float64, as the env gives it
    x = clip((x - obs_mean) / sqrt(obs_var + obs_eps), -obs_clip, obs_clip)   (VecNormalize)
    x = float32(x)                             when float32_input (SB3 feeds float32 tensors)
    x = act_i(W_i x + b_i)                     hidden layers, act_i in ACTIVATIONS
    a = out(W_L x + b_L)                       out: identity or tanh
    a = clip(a, low, high)                     action "clip" (SB3 PPO/A2C predict)
      | low + (a + 1) (high - low) / 2         action "rescale" (SB3 SAC/TD3: tanh output)
      | a                                      action "none"

The math runs in float64 on the float32 weights, so it matches torch's float32 to ~1e-7.
Sources (never a pickle): a Stable-Baselines3 ``.zip`` (:mod:`lowdim.sb3`) and lowdim's own
MLP ``.npz`` (:func:`load_mlp_npz`, format below), both read with the whitelist discipline of
:mod:`lowdim._npz`.

MLP ``.npz`` format (what :meth:`MLPPolicy.save` writes)::

    W0, b0, ..., W{L-1}, b{L-1}  layer weights (out, in) and biases (out), numbers
    activation                   one name for every hidden layer (or activations: L-1 names)
    output                       "identity" or "tanh"           [identity]
    action                       "clip", "rescale" or "none"    [clip]
    low, high                    (n_act) action bounds           [-1, 1]
    obs_mean, obs_var            (n_obs) VecNormalize statistics  [none]
    obs_clip, obs_eps            numbers                         [10, 1e-8]
    float32_input                bool                            [false]
    env                          environment name                [""]

Batched forward (:class:`MLPBatch`): P networks of one architecture (the perturbed copies of
random search, or one network shared by every episode of an evaluation) stacked into
``(P, out, in)`` arrays, evaluated per control step with one product per layer across all
worlds into preallocated buffers (``np.matmul`` on the stack, or one matrix product when the
weights are shared); :func:`rollout_mlp` runs it in the rollout loop of every policy
(:func:`lowdim.envs.rollout.rollout_callable`).
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lowdim._io import atomic_save_npz

ACTIVATIONS = ("identity", "tanh", "relu", "elu", "leaky_relu", "sigmoid", "silu")
"""The hidden activations an MLP may use (torch's defaults: ELU alpha 1, LeakyReLU 0.01)."""

OUTPUTS = ("identity", "tanh")
ACTION_TRANSFORMS = ("clip", "rescale", "none")

MAX_LAYERS = 16
MAX_WIDTH = 8192
MAX_PARAMETERS = 4 * 10**6
"""Largest network read (layers, units per layer, numbers): far above any locomotion policy."""


def _apply(name: str, x: np.ndarray) -> None:
    """Activation ``name`` in place on ``x``."""
    if name == "tanh":
        np.tanh(x, out=x)
    elif name == "relu":
        np.maximum(x, 0.0, out=x)
    elif name == "elu":
        np.copyto(x, np.expm1(np.minimum(x, 0.0)), where=x < 0)
    elif name == "leaky_relu":
        np.copyto(x, 0.01 * x, where=x < 0)
    elif name == "sigmoid":  # 1 / (1 + exp(-x)), as tanh to stay finite
        np.multiply(x, 0.5, out=x)
        np.tanh(x, out=x)
        x += 1.0
        x *= 0.5
    elif name == "silu":
        x *= 0.5 * (1.0 + np.tanh(0.5 * x))
    elif name != "identity":
        raise ValueError(f"unknown activation {name!r}; one of {', '.join(ACTIVATIONS)}")


@dataclass(frozen=True)
class MLPPolicy:
    """A frozen MLP policy (see the module docstring for the computation)."""

    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activations: tuple[str, ...]
    output: str = "identity"
    action: str = "clip"
    low: np.ndarray = field(default=None)  # type: ignore[assignment]
    high: np.ndarray = field(default=None)  # type: ignore[assignment]
    obs_mean: np.ndarray | None = None
    obs_var: np.ndarray | None = None
    obs_clip: float = 10.0
    obs_eps: float = 1e-8
    float32_input: bool = False
    env: str = ""
    source: str = ""
    """Where it came from, for messages: ``"sb3:PPO"``, ``"npz"``."""

    def __post_init__(self) -> None:
        weights = tuple(np.array(w, dtype=np.float64) for w in self.weights)
        biases = tuple(np.array(b, dtype=np.float64) for b in self.biases)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "biases", biases)
        object.__setattr__(self, "activations", tuple(self.activations))
        n = len(weights)
        if not 1 <= n <= MAX_LAYERS or len(biases) != n:
            raise ValueError(
                f"an MLP needs 1 to {MAX_LAYERS} layers with a bias each, got {n} weights and "
                f"{len(biases)} biases"
            )
        if len(self.activations) != n - 1:
            raise ValueError(
                f"{n} layers need {n - 1} hidden activations, got {len(self.activations)}"
            )
        for a in self.activations:
            if a not in ACTIVATIONS:
                raise ValueError(f"unknown activation {a!r}; one of {', '.join(ACTIVATIONS)}")
        if self.output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {self.output!r}")
        if self.action not in ACTION_TRANSFORMS:
            raise ValueError(f"action must be one of {ACTION_TRANSFORMS}, got {self.action!r}")
        width = weights[0].shape[1] if weights[0].ndim == 2 else -1
        total = 0
        for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
            if w.ndim != 2 or w.shape[1] != width or 0 in w.shape:
                raise ValueError(
                    f"layer {i}: weights of shape {w.shape}; expected (out, {width}) from the "
                    "layer before"
                )
            if max(w.shape) > MAX_WIDTH:
                raise ValueError(f"layer {i}: {w.shape} is wider than {MAX_WIDTH} units")
            if b.shape != (w.shape[0],):
                raise ValueError(f"layer {i}: bias of shape {b.shape}; expected ({w.shape[0]},)")
            if not (np.isfinite(w).all() and np.isfinite(b).all()):
                raise ValueError(f"layer {i} holds NaN or infinite numbers")
            total += w.size + b.size
            width = w.shape[0]
        if total > MAX_PARAMETERS:
            raise ValueError(f"{total:,} parameters; at most {MAX_PARAMETERS:,} are read")
        n_act = width
        low = -np.ones(n_act) if self.low is None else np.array(self.low, dtype=np.float64)
        high = np.ones(n_act) if self.high is None else np.array(self.high, dtype=np.float64)
        for what, v in (("low", low), ("high", high)):
            if v.shape != (n_act,):
                raise ValueError(f"{what} has shape {v.shape}; the network's {n_act} actions")
        if self.action != "none" and not (
            np.isfinite(low).all() and np.isfinite(high).all() and (low <= high).all()
        ):
            raise ValueError("action bounds must be finite with low <= high")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)
        if (self.obs_mean is None) != (self.obs_var is None):
            raise ValueError("give obs_mean and obs_var together, or neither")
        if self.obs_mean is not None:
            mean = np.array(self.obs_mean, dtype=np.float64)
            var = np.array(self.obs_var, dtype=np.float64)
            for what, v in (("obs_mean", mean), ("obs_var", var)):
                if v.shape != (self.n_obs,) or not np.isfinite(v).all():
                    raise ValueError(
                        f"{what} must be {self.n_obs} finite numbers (the network's inputs), "
                        f"got shape {v.shape}"
                    )
            if (var < 0).any():
                raise ValueError("obs_var must be >= 0")
            object.__setattr__(self, "obs_mean", mean)
            object.__setattr__(self, "obs_var", var)
        if not (self.obs_clip > 0 and self.obs_eps > 0 and np.isfinite(self.obs_eps)):
            raise ValueError("obs_clip and obs_eps must be > 0")
        if self.obs_mean is not None and not (self.obs_var + self.obs_eps > 0).all():
            raise ValueError("obs_var + obs_eps must be > 0")

    @property
    def n_obs(self) -> int:
        return self.weights[0].shape[1]

    @property
    def n_act(self) -> int:
        return self.weights[-1].shape[0]

    @property
    def sizes(self) -> tuple[int, ...]:
        """``(n_obs, hidden..., n_act)``."""
        return (self.n_obs, *(w.shape[0] for w in self.weights))

    @property
    def obs_scale(self) -> np.ndarray | None:
        """``sqrt(obs_var + obs_eps)``: what VecNormalize divides by (None: no normaliser)."""
        return None if self.obs_var is None else np.sqrt(self.obs_var + self.obs_eps)

    def normalize(self, states: np.ndarray) -> np.ndarray:
        """States as the network's normaliser sees them, unclipped (what the dimensions
        measure); unchanged without one."""
        states = np.asarray(states, dtype=np.float64)
        if self.obs_mean is None:
            return states
        return (states - self.obs_mean) / self.obs_scale

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions for observations ``(n_obs,)`` or ``(n, n_obs)``."""
        obs = np.asarray(obs, dtype=np.float64)
        flat = obs.reshape(-1, obs.shape[-1]) if obs.ndim else obs
        if flat.ndim != 2 or flat.shape[1] != self.n_obs:
            raise ValueError(
                f"observations of shape {obs.shape}; the network takes {self.n_obs} numbers"
            )
        out = np.zeros((len(flat), self.n_act))
        MLPBatch.of(self, len(flat)).forward_into(flat, out)
        return out.reshape(*obs.shape[:-1], self.n_act)

    __call__ = act

    def with_env(self, env: str) -> MLPPolicy:
        from dataclasses import replace

        return replace(self, env=env)

    def save(
        self, path: str | os.PathLike[str], *, root: str | os.PathLike[str] | None = None
    ) -> Path:
        """Write the MLP ``.npz`` (module docstring) atomically."""
        return atomic_save_npz(path, root=root, **self.members())

    def members(self) -> dict[str, np.ndarray]:
        """The arrays of its MLP ``.npz``, by member name (what :meth:`save` writes)."""
        members: dict[str, np.ndarray] = {}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            members[f"W{i}"], members[f"b{i}"] = w, b
        members["activations"] = np.array(self.activations or ("identity",), dtype=str)
        if not self.activations:
            members["activations"] = np.array([], dtype="<U8")
        members.update(
            output=np.array(self.output),
            action=np.array(self.action),
            low=self.low,
            high=self.high,
            obs_clip=np.array(self.obs_clip),
            obs_eps=np.array(self.obs_eps),
            float32_input=np.array(self.float32_input),
            env=np.array(self.env),
        )
        if self.obs_mean is not None:
            members["obs_mean"], members["obs_var"] = self.obs_mean, self.obs_var
        return members


class MLPBatch:
    """``P`` networks of one architecture evaluated together, one product per layer.

    ``weights[i]`` is ``(P, out, in)`` (each world its own copy: random search's perturbed
    networks) or ``(out, in)`` (one network for every world: an evaluation); likewise
    ``biases[i]`` ``(P, out)`` or ``(out,)``. The buffers for ``P`` worlds are allocated once;
    :meth:`forward_into` allocates nothing when every layer is batched or every layer shared.
    """

    def __init__(
        self,
        policy: MLPPolicy,
        worlds: int,
        weights: Sequence[np.ndarray] | None = None,
        biases: Sequence[np.ndarray] | None = None,
    ) -> None:
        self.policy = policy
        self.worlds = int(worlds)
        P = self.worlds
        weights = policy.weights if weights is None else weights
        biases = policy.biases if biases is None else biases
        self.weights: list[np.ndarray] = []
        self.biases: list[np.ndarray] = []
        for i, (w, b, w0) in enumerate(zip(weights, biases, policy.weights, strict=True)):
            w = np.asarray(w, dtype=np.float64)
            b = np.asarray(b, dtype=np.float64)
            if w.shape not in (w0.shape, (P, *w0.shape)) or b.shape not in (
                w0.shape[:1],
                (P, w0.shape[0]),
            ):
                raise ValueError(
                    f"layer {i}: weights {w.shape} and bias {b.shape}; expected {w0.shape} "
                    f"and {w0.shape[:1]}, or with a leading axis of {P} worlds"
                )
            if w.ndim == 2:
                self.weights.append(np.ascontiguousarray(w.T))  # x @ W.T, one GEMM
            else:
                self.weights.append(np.ascontiguousarray(w))
            self.biases.append(np.ascontiguousarray(b))
        self._x = np.zeros((P, policy.n_obs))
        self._h = [np.zeros((P, w.shape[0])) for w in policy.weights]
        self._hv = [h[:, :, None] for h in self._h]  # matmul's (P, out, 1) views
        if policy.obs_mean is not None:
            self._mean, self._scale = policy.obs_mean, policy.obs_scale
        self._x32 = np.zeros((P, policy.n_obs), dtype=np.float32) if policy.float32_input else None
        self._half_span = 0.5 * (policy.high - policy.low)
        self._out = np.zeros((P, policy.n_act))

    @classmethod
    def of(cls, policy: MLPPolicy, worlds: int) -> MLPBatch:
        """One network shared by ``worlds`` worlds."""
        return cls(policy, worlds)

    @classmethod
    def perturbed(cls, policy: MLPPolicy, deltas: Sequence[np.ndarray]) -> MLPBatch:
        """``P = len(deltas[0])`` copies, copy ``p``'s parameters ``policy``'s plus
        ``deltas[2i][p]`` (weights of layer i) and ``deltas[2i + 1][p]`` (its bias)."""
        P = len(deltas[0])
        ws = [w + d for w, d in zip(policy.weights, deltas[0::2], strict=True)]
        bs = [b + d for b, d in zip(policy.biases, deltas[1::2], strict=True)]
        return cls(policy, P, ws, bs)

    def forward_into(self, obs: np.ndarray, actions: np.ndarray) -> None:
        """The actions of every world's network for ``obs`` ``(P, n_obs)`` into ``actions``."""
        p = self.policy
        x = self._x
        if p.obs_mean is not None:
            np.subtract(obs, self._mean, out=x)
            np.divide(x, self._scale, out=x)
            np.clip(x, -p.obs_clip, p.obs_clip, out=x)
        else:
            np.copyto(x, obs)
        if self._x32 is not None:
            np.copyto(self._x32, x, casting="same_kind")
            np.copyto(x, self._x32)
        last = len(self.weights) - 1
        for i, (w, b, h) in enumerate(zip(self.weights, self.biases, self._h, strict=True)):
            if w.ndim == 2:
                np.matmul(x, w, out=h)
            else:
                np.matmul(w, x[:, :, None], out=self._hv[i])
            h += b
            _apply(p.activations[i] if i < last else p.output, h)
            x = h
        if p.action == "clip":
            np.clip(x, p.low, p.high, out=actions)
        elif p.action == "rescale":  # low + (a + 1) (high - low) / 2
            np.add(x, 1.0, out=actions)
            actions *= self._half_span
            actions += p.low
        else:
            np.copyto(actions, x)

    def forward(self, obs: np.ndarray) -> np.ndarray:
        """:meth:`forward_into` a buffer of its own, returned (overwritten by the next call)."""
        self.forward_into(obs, self._out)
        return self._out


def rollout_mlp(env: Any, batch: MLPBatch | MLPPolicy, **options: Any) -> Any:
    """:func:`lowdim.envs.rollout.rollout` with world ``p`` driven by network ``p`` of
    ``batch`` (an :class:`MLPPolicy`: the same network in every world), through
    :func:`lowdim.envs.rollout.rollout_callable`: ``options`` are rollout's keyword arguments,
    with the same meaning and random numbers. Each control step is one :meth:`MLPBatch.forward`
    (one product per layer across all worlds, into preallocated buffers); the callable loop
    adds its per-step checks (a copy and a finiteness test of small arrays)."""
    from lowdim.envs.rollout import rollout_callable

    if isinstance(batch, MLPPolicy):
        batch = MLPBatch.of(batch, env.nsim)
    p = batch.policy
    if batch.worlds != env.nsim or (p.n_act, p.n_obs) != (env.act_dim, env.obs_dim):
        raise ValueError(
            f"{batch.worlds} networks of {p.n_obs} inputs and {p.n_act} outputs cannot drive "
            f"{env.nsim} simulations of {env.spec.name} (obs_dim {env.obs_dim}, act_dim "
            f"{env.act_dim})"
        )
    check_action_bounds(p, env)
    return rollout_callable(env, batch.forward, **options)


def check_action_bounds(policy: MLPPolicy, env: Any) -> None:
    """``ValueError`` unless an SB3 model's action bounds (read from text) are ``env``'s."""
    from lowdim.envs.rollout_common import action_bounds

    p = policy
    if p.source.startswith("sb3:"):  # its bounds came from text: they must be the env's
        low, high = (np.broadcast_to(v, (p.n_act,)) for v in action_bounds(env))
        f32 = np.float32
        if not (np.allclose(low.astype(f32), p.low) and np.allclose(high.astype(f32), p.high)):
            raise ValueError(
                f"the model's action bounds [{p.low.tolist()}, {p.high.tolist()}] are not "
                f"{env.spec.name}'s [{low.tolist()}, {high.tolist()}]; is it a model for it?"
            )


# --------------------------------------------------------------------------------------------
# Reading


def _strings(value: np.ndarray, path: Path, name: str) -> tuple[str, ...]:
    if value.dtype.kind != "U" or value.ndim > 1 or value.size > MAX_LAYERS:
        raise ValueError(f"MLP {str(path)!r}: {name} must be up to {MAX_LAYERS} strings")
    return tuple(str(s) for s in value.reshape(-1))


def _number(value: np.ndarray, path: Path, name: str) -> float:
    if value.dtype.kind not in "iuf" or value.size != 1:
        raise ValueError(f"MLP {str(path)!r}: {name} must be one number")
    x = float(value.reshape(()))
    if not np.isfinite(x):
        raise ValueError(f"MLP {str(path)!r}: {name} is not finite")
    return x


def _vector(value: np.ndarray, path: Path, name: str) -> np.ndarray:
    if value.dtype.kind not in "iuf" or value.ndim != 1:
        raise ValueError(f"MLP {str(path)!r}: {name} must be a vector of numbers")
    return value.astype(np.float64)


_MLP_MEMBERS = {"activation", "activations", "output", "action", "low", "high", "obs_mean"}
_MLP_MEMBERS |= {"obs_var", "obs_clip", "obs_eps", "float32_input", "env"}


def is_mlp_npz(members: Sequence[str]) -> bool:
    """Whether an ``.npz``'s member names are an MLP's (``W0`` and ``b0``, no linear ``W``)."""
    return "W0" in members and "b0" in members and "W" not in members


def mlp_from_members(data: dict[str, np.ndarray], path: Path) -> MLPPolicy:
    """An :class:`MLPPolicy` from the members of an MLP ``.npz`` (module docstring)."""
    n = 0
    while f"W{n}" in data and n <= MAX_LAYERS:
        n += 1
    layers = {f"W{i}" for i in range(n)} | {f"b{i}" for i in range(n)}
    unknown = sorted(set(data) - layers - _MLP_MEMBERS)
    if unknown:
        raise ValueError(
            f"MLP {str(path)!r} has members {unknown[:5]} that an MLP .npz does not hold "
            f"(layers W0..W{n - 1}, b0..b{n - 1}; {', '.join(sorted(_MLP_MEMBERS))})"
        )
    missing = sorted(layers - set(data))
    if missing:
        raise ValueError(f"MLP {str(path)!r} lacks {missing[:5]}")
    weights, biases = [], []
    for i in range(n):
        for name, out in ((f"W{i}", weights), (f"b{i}", biases)):
            v = data[name]
            if v.dtype.kind not in "iuf":
                raise ValueError(f"MLP {str(path)!r}: {name} is not numeric ({v.dtype})")
            out.append(v)
    if "activations" in data:
        acts = _strings(data["activations"], path, "activations")
    elif "activation" in data:
        one = _strings(data["activation"], path, "activation")
        if len(one) != 1:
            raise ValueError(f"MLP {str(path)!r}: activation must be one name")
        acts = one * (n - 1)
    elif n == 1:
        acts = ()
    else:
        raise ValueError(f"MLP {str(path)!r} does not say its activation (activation: tanh, ...)")
    options: dict[str, Any] = {}
    for name in ("output", "action", "env"):
        if name in data:
            values = _strings(data[name], path, name)
            if len(values) != 1:
                raise ValueError(f"MLP {str(path)!r}: {name} must be one string")
            options[name] = values[0]
    for name in ("low", "high", "obs_mean", "obs_var"):
        if name in data:
            options[name] = _vector(data[name], path, name)
    for name in ("obs_clip", "obs_eps"):
        if name in data:
            options[name] = _number(data[name], path, name)
    if "float32_input" in data:
        flag = data["float32_input"]
        if flag.dtype.kind != "b" or flag.size != 1:
            raise ValueError(f"MLP {str(path)!r}: float32_input must be one bool")
        options["float32_input"] = bool(flag.reshape(()))
    try:
        return MLPPolicy(tuple(weights), tuple(biases), acts, source="npz", **options)
    except ValueError as exc:
        raise ValueError(f"MLP {str(path)!r}: {exc}") from None


def load_mlp_npz(path: str | os.PathLike[str]) -> MLPPolicy:
    """Read an MLP ``.npz`` (no unpickling: :func:`lowdim._npz.read_npz`)."""
    from lowdim._npz import NpzLimits, read_npz

    path = Path(path)
    limits = NpzLimits(max_elements=MAX_PARAMETERS, max_members=2 * MAX_LAYERS + 16)
    return mlp_from_members(read_npz(path, limits), path)


def bench_mlp_rollout(
    env_name: str,
    policies: int = 100,
    steps: int = 1000,
    hidden: Sequence[int] = (64, 64),
    threads: int | None = None,
    repeats: int = 1,
) -> dict[str, Any]:
    """``lowdim bench rollout --policy mlp``: env-steps/s of ``policies`` perturbed copies of
    an MLP (``n_obs, *hidden, n_act``, tanh; layer ``i``'s weights ``N(0, 1/fan_in)`` by seed
    0, each world's copy plus ``N(0, 0.025^2)``: random search's perturbations), one per
    simulation, beside the linear policies of ``lowdim bench rollout`` (same sizes of input
    and output, same simulations, threads and initial states); best of ``repeats``, the two
    interleaved. ``mlp_over_linear`` is the ratio of the rates."""
    import os

    from lowdim.envs.batch_env import BatchEnv
    from lowdim.envs.bench import Timer, benchmark_policies, time_rollout
    from lowdim.envs.specs import env_spec

    spec = env_spec(env_name)
    env = BatchEnv(spec.name, policies, threads)
    linear = benchmark_policies(spec, policies)
    sizes = (spec.obs_dim, *(int(h) for h in hidden), spec.act_dim)
    rng = np.random.default_rng(0)
    ws = [rng.standard_normal((o, i)) / np.sqrt(i) for i, o in itertools.pairwise(sizes)]
    base = MLPPolicy(tuple(ws), tuple(np.zeros(w.shape[0]) for w in ws), ("tanh",) * len(hidden))
    deltas = []
    for w in ws:
        deltas += [0.025 * rng.standard_normal((policies, *w.shape))]
        deltas += [0.025 * rng.standard_normal((policies, w.shape[0]))]
    batch = MLPBatch.perturbed(base, deltas)
    best = {"linear": float("inf"), "mlp": float("inf")}
    taken = {"linear": 0, "mlp": 0}
    for _ in range(repeats):
        timer, result = time_rollout(env, linear, steps)
        best["linear"] = min(best["linear"], timer.wall)
        taken["linear"] = result.steps_taken
        with Timer() as timer:
            result = rollout_mlp(env, batch, steps=steps, rng=np.random.default_rng(1))
        best["mlp"] = min(best["mlp"], timer.wall)
        taken["mlp"] = result.steps_taken
    rates = {k: taken[k] / best[k] for k in best}
    # The policies' own cost per control step, apart from the physics (whose cost depends on
    # the states the policies drive the simulations to).
    obs = np.random.default_rng(2).standard_normal((policies, spec.obs_dim))
    W, b, out = linear[0], linear[1], np.zeros((policies, spec.act_dim))
    with Timer() as lin_t:
        for _ in range(200):
            np.einsum("pao,po->pa", W, obs, out=out)
            out += b
    with Timer() as mlp_t:
        for _ in range(200):
            batch.forward_into(obs, out)
    return {
        "env": spec.name,
        "policies": policies,
        "steps": steps,
        "threads": env.nthread,
        "mlp_sizes": list(sizes),
        "mlp_parameters": int(sum(w.size + w.shape[0] for w in ws)),
        "linear_parameters": spec.obs_dim * spec.act_dim + spec.act_dim,
        "linear_env_steps": taken["linear"],
        "mlp_env_steps": taken["mlp"],
        "linear_steps_per_s": rates["linear"],
        "mlp_steps_per_s": rates["mlp"],
        "mlp_over_linear": rates["mlp"] / rates["linear"],
        "linear_forward_us_per_step": lin_t.wall / 200 * 1e6,
        "mlp_forward_us_per_step": mlp_t.wall / 200 * 1e6,
        "repeats": repeats,
        "cpu_count": os.cpu_count(),
        "load_average": os.getloadavg()[0],
    }

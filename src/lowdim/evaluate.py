"""Evaluate a policy: returns, long-rollout dimensions, and robustness to noise and pushes.

The paper's protocol (Section 3.4, DESIGN.md): every episode of an evaluation runs in one batch.

- The *return* is Gymnasium's episode return over the first ``return_steps = 1000`` steps:
  rewards summed until termination or step 1000, whichever comes first.
- The *dimensions* (lower and upper mesh dimension, madogram, variogram; with
  ``set_dimensions`` also the correlation and maximum-likelihood dimensions, beyond the paper)
  are measured over the whole long rollout (``steps = 10,000``) after its first
  ``transient = 200`` states, on the states normalised with the policy's own running mean/std.
- The authors' long rollouts kept stepping after a termination; so do we by default
  (``continue_after_termination``), and ``failure_rate`` is the share of episodes that
  terminated early (the paper's failure).
- Under a disturbance (action noise, observation noise or pushes) the authors' code counted an
  episode as failed when its final x position fell below 85% of the undisturbed episodes' mean
  final x; that criterion (``failure_rate_authors``) also works for HalfCheetah, which never
  terminates. The undisturbed reference runs from the same seed, hence the same initial states.
- An episode whose simulation blew up (``unstable``: MuJoCo found a NaN, infinite or huge state
  and reset it, :mod:`lowdim.envs.batch_env`) failed, under either rule: it stops there, and
  its reset state is no survival.

Any policy, from Python: the policy is a :class:`~lowdim.policy.LinearPolicy` (the
batched ``einsum`` of :func:`lowdim.envs.rollout.rollout`) or any callable ``act(obs) ->
actions`` (:data:`lowdim.policy.Act`, run by :func:`lowdim.envs.rollout.rollout_callable`), so a
Stable-Baselines3 or PyTorch policy is measured with the same protocol, seeds and disturbances.
``act`` sees the raw (under observation noise: noisy) observations, ``(episodes, obs_dim)``
float64, once per step; its actions are clipped and disturbed as a linear policy's are. A
callable has no running statistics of its own, so its states are normalised for the dimensions
with ``state_mean``/``state_std`` when given (e.g. a ``VecNormalize``'s), else each episode's
states with their own per-coordinate mean and std (floored at 1e-8): a result of that episode
alone, like the linear path's. ``state_mean``/``state_std`` also replace a linear policy's own.

Any environment: ``env`` may be ``gym:<id>``, any Gymnasium environment with
1-D Box spaces (:mod:`lowdim.envs.gym_env`), measured the same way on its observations. Pushes
on it need ``push_body`` (``--push-body``), a body of a ``MujocoEnv``'s model, pushed as a task's
torso is; initial states are for lowdim's tasks; outside MuJoCo there is no final x, so the
authors' failure rule is not computed (``failure_rate_authors`` is None).
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lowdim._io import SimulationWarnings, simulation_warnings_counted
from lowdim.envs.physics import DEFAULT_PHYSICS, get_physics
from lowdim.envs.rollout_common import RolloutOptions
from lowdim.limits import MAX_EPISODES, MAX_STEPS
from lowdim.params import ParamError, Rule, check_memory, escape
from lowdim.policy import DEFAULT_STD_FLOOR, LinearPolicy, Policy
from lowdim.postprocess import TRANSIENT_STEPS
from lowdim.profile import Profile, get_profile

AUTHORS_FAILURE_FRACTION = 0.85
"""An episode fails (authors' criterion) when final x < 0.85 * mean undisturbed final x."""

# The rules of an evaluation's sizes (lowdim.params), for every caller: lowdim evaluate and
# lowdim robustness, the calibration, and the [evaluation] and [robustness] tables of a config.
EPISODES = Rule(
    "episodes", int, low=1, limit=MAX_EPISODES, meaning="rollouts, simulated as one batch"
)
STEPS = Rule("steps", int, low=1, limit=MAX_STEPS, meaning="control steps of each rollout")
RETURN_STEPS = Rule(
    "return_steps", int, low=1, limit=MAX_STEPS, meaning="returns sum the first K steps' rewards"
)
TRANSIENT = Rule(
    "transient",
    int,
    low=0,
    limit=MAX_STEPS + 1,
    meaning="states left out at the start of each rollout before dimensions are measured",
)


@dataclass
class Evaluation:
    """Per-episode results of :func:`evaluate_policy` (arrays of length ``episodes``)."""

    env: str
    steps: int
    returns: np.ndarray
    lengths: np.ndarray
    terminated: np.ndarray
    final_x: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    madogram: np.ndarray
    variogram: np.ndarray
    disturbed: bool
    failed_authors: np.ndarray | None = None
    reference_final_x: float | None = None
    states: np.ndarray | None = None
    unstable_warnings: int = 0
    profile: Profile = field(default_factory=Profile)
    unstable: np.ndarray | None = None  # (episodes,) bool: blew up (failed); None: none did
    correlation: np.ndarray | None = None  # (episodes,) with set_dimensions, else None
    mle: np.ndarray | None = None
    # (episodes,) with set_dimensions: the scale (normalised units) within which each episode's
    # trajectory comes back to its own states (0: it does not); lowdim.dims.SetDimensions
    revisit_scale: np.ndarray | None = None
    # (episodes,): the share of each episode's steps (after the transient) that move the
    # normalised state by at most STILL_STEP: near 1 for a policy that stands or lies still
    still: np.ndarray | None = None
    # (episodes,) per estimator registered beyond the built-ins (lowdim.dims.registry), by name
    extra_dimensions: dict[str, np.ndarray] = field(default_factory=dict)

    def dimension(self, name: str) -> np.ndarray | None:
        """The per-episode values of the estimator called ``name`` (None: not measured)."""
        if name in self.extra_dimensions:
            return self.extra_dimensions[name]
        value = getattr(self, name, None) if name in _BUILTIN_FIELDS else None
        return None if value is None else np.asarray(value)

    @property
    def unstable_mask(self) -> np.ndarray:
        """``(episodes,)`` bool: the episodes whose simulation blew up."""
        if self.unstable is None:
            return np.zeros(self.episodes, dtype=bool)
        return np.asarray(self.unstable, dtype=bool)

    @property
    def unstable_episodes(self) -> int:
        return int(self.unstable_mask.sum())

    @property
    def failed(self) -> np.ndarray:
        """``(episodes,)`` bool by the profile's rule (see :attr:`failure_rate`); an unstable
        episode failed under either rule."""
        if self.profile.failure == "final-x" and self.failed_authors is not None:
            return np.asarray(self.failed_authors, dtype=bool) | self.unstable_mask
        return np.asarray(self.terminated, dtype=bool) | self.unstable_mask

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def failure_rate(self) -> float:
        """The profile's failure: early termination (paper), or under a
        disturbance the authors' final-x rule (``failure_rate_authors``); instability counts
        as failure under both."""
        return float(np.mean(self.failed))

    @property
    def termination_rate(self) -> float:
        """The share of episodes that terminated early or blew up (the paper's failure)."""
        return float(np.mean(np.asarray(self.terminated, dtype=bool) | self.unstable_mask))

    def summary(self) -> dict[str, Any]:
        """The ``lowdim evaluate --json`` object (DESIGN.md keys first)."""
        out: dict[str, Any] = {
            "return_mean": float(np.mean(self.returns)),
            "return_std": float(np.std(self.returns)),
            "lower_mean": _nanmean(self.lower),
            "upper_mean": _nanmean(self.upper),
            "madogram_mean": _nanmean(self.madogram),
            "variogram_mean": _nanmean(self.variogram),
            **(
                {
                    "correlation_mean": _nanmean(self.correlation),
                    "mle_mean": _nanmean(self.mle),
                    "revisiting_episodes": int(np.sum(self.revisit_scale > 0)),
                    "revisit_scale_max": _nanmean(np.nanmax(self.revisit_scale, keepdims=True))
                    if np.isfinite(self.revisit_scale).any()
                    else float("nan"),
                }
                if self.correlation is not None
                and self.mle is not None
                and self.revisit_scale is not None
                else {}
            ),
            "still_mean": _nanmean(self.still) if self.still is not None else float("nan"),
            "failure_rate": self.failure_rate,
            "episodes": self.episodes,
            "env": self.env,
            "steps": self.steps,
            "terminated": int(np.sum(self.terminated)),
            "failure_rate_termination": self.termination_rate,
            "failure_rate_authors": (
                float(np.mean(np.asarray(self.failed_authors, dtype=bool) | self.unstable_mask))
                if self.failed_authors is not None
                else None
            ),
            "final_x_mean": _nanmean(self.final_x),  # unstable episodes have none
            "reference_final_x_mean": self.reference_final_x,
            "returns": [float(r) for r in self.returns],
            # MuJoCo's "simulation is unstable" warnings (it resets such a simulation): > 0
            # means the disturbance or policy is beyond what the model can integrate.
            "unstable_warnings": self.unstable_warnings,
            # episodes whose simulation blew up: counted as failed by either rule
            "unstable_episodes": self.unstable_episodes,
            "profile": self.profile.name,
            "failure_rule": self.profile.failure,
        }
        return out


def _nanmean(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else float("nan")


def check_evaluation_options(
    *,
    episodes: int,
    steps: int,
    return_steps: int,
    seed: int = 0,
    action_std: float = 0.0,
    obs_std: float = 0.0,
    push_magnitude: float | None = None,
    push_rate: float | None = None,
    threads: int | None = None,
    transient: int = TRANSIENT_STEPS,
    n_obs: int | None = None,
    env: str | None = None,
    d0: float | None = None,
    push_body: str | None = None,
) -> None:
    """Raise :class:`~lowdim.params.ParamError` naming the first argument that cannot work,
    before any simulation: counts within their rules (:data:`EPISODES`, ...), noise and push
    by :mod:`lowdim.envs.disturbances`' rules (a push rate in (0, 1]; no push is None for both
    ``push_magnitude`` and ``push_rate``), and the recorded states (``episodes x steps x
    n_obs``) with, given ``env``, the simulations themselves must fit in memory. Pushes on a
    ``gym:<id>`` need ``push_body``, a body of its MuJoCo model; a task pushes its torso."""
    from lowdim.envs.disturbances import NOISE_STD, PUSH_MAGNITUDE, PUSH_RATE
    from lowdim.limits import D0, SEED, THREADS

    EPISODES.check(episodes)
    STEPS.check(steps)
    RETURN_STEPS.check(return_steps)
    SEED.check(seed)
    TRANSIENT.check(transient)
    if threads is not None:
        THREADS.check(threads)
    if d0 is not None:
        D0.check(d0)
    NOISE_STD.check(action_std, "action_std")
    NOISE_STD.check(obs_std, "obs_std")
    if push_magnitude is not None:
        PUSH_MAGNITUDE.check(push_magnitude)
    if push_rate is not None:
        PUSH_RATE.check(push_rate)
    if (push_magnitude is None) != (push_rate is None):
        raise ParamError(
            "{push_magnitude} and {push_rate} go together; give both (a push) or neither",
            ("push_magnitude", "push_rate"),
        )
    if push_body is not None and push_magnitude is None:
        raise ParamError(
            "{push_body} names the body pushes act on; give {push_magnitude} and {push_rate} "
            "too, or leave it out",
            ("push_body", "push_magnitude", "push_rate"),
        )
    if env is not None and push_magnitude is not None:
        from lowdim.envs.gym_env import is_gym_name, push_body_id
        from lowdim.envs.make import check_task_push_body

        if is_gym_name(env) and push_body is None:
            raise ParamError(
                escape(f"pushes on {env} (the general path) need the body to push: ")
                + "give {push_body} (a body of its MuJoCo model, e.g. torso), or leave out "
                "{push_magnitude} and {push_rate}",
                ("push_body", "push_magnitude", "push_rate"),
            )
        try:
            if is_gym_name(env):
                push_body_id(env, push_body)  # type: ignore[arg-type]
            elif push_body is not None:
                check_task_push_body(env, push_body)
        except ValueError as exc:
            raise ParamError(escape(str(exc)), ("push_body",)) from None
    if n_obs is not None or env is not None:
        nbytes = 0.0
        if n_obs is not None:  # recorded states, their normalised copy, the reference run's
            nbytes += 3 * 8 * episodes * (steps + 1) * n_obs
        if env is not None:
            from lowdim.envs.memory import simulation_bytes

            nbytes += simulation_bytes(env, episodes, threads)
        check_memory(
            nbytes,
            f"{episodes} episodes of {steps} steps",
            "use fewer {episodes} or {steps}",
            ("episodes", "steps"),
        )


_BUILTIN_FIELDS = ("lower", "upper", "madogram", "variogram", "correlation", "mle")
"""The built-in estimators (lowdim.dims.registry.BUILTINS) held as fields of an Evaluation."""

STILL_STEP = 1e-3
"""A step that moves the normalised state (about unit spread per coordinate) by at most this
(Euclidean) is standing still: a gait's steps are hundreds of times longer."""


def still_share(states: np.ndarray) -> float:
    """The share of the steps of ``states`` (time, coordinates) that move by at most
    :data:`STILL_STEP`; NaN for fewer than two states. A policy that stands, or falls and
    lies still, reads near 1: its low dimension is that of a point, not of a gait."""
    states = np.asarray(states, dtype=np.float64)
    if len(states) < 2 or not np.all(np.isfinite(states)):
        return float("nan")
    steps = np.linalg.norm(np.diff(states, axis=0), axis=1)
    return float(np.mean(steps <= STILL_STEP))


def trajectory_dimensions(
    states: np.ndarray,
    *,
    d0: float = 1e-2,
    variation_norm: str = "euclidean",
    set_dimensions: bool = False,
) -> dict[str, float]:
    """Every registered estimator's value on one normalised trajectory
    (:mod:`lowdim.dims.registry`, name -> value; NaN if too short): the mesh and variation
    ones always, the set ones (correlation, MLE and any plugin's) and ``revisit_scale`` with
    ``set_dimensions``.

    ``d0`` starts Algorithm 2's box sizes (the authors' mesh tables used 1e-6);
    ``variation_norm`` is ``"euclidean"`` (the paper) or ``"authors"`` (their code)."""
    from lowdim.dims.registry import estimators, measure

    names = tuple(name for name, e in estimators().items() if set_dimensions or e.group != "set")
    if len(states) < 3 or not np.all(np.isfinite(states)):
        nothing = dict.fromkeys(names, float("nan"))
        return {**nothing, "revisit_scale": float("nan")} if set_dimensions else nothing
    values, shared = measure(states, {"d0": d0, "variation_norm": variation_norm}, names)
    if set_dimensions:
        found = next((r for r in shared.values() if hasattr(r, "revisit_scale")), None)
        values["revisit_scale"] = float("nan") if found is None else float(found.revisit_scale)
    return values


EVALUATION_ROLLOUT = RolloutOptions(
    steps=10_000, return_steps=1000, continue_after_termination=True
)
"""The rollout options of an evaluation unless told otherwise (Section 3.4: 10,000 steps, the
return over the first 1,000, terminated simulations keep stepping)."""


def evaluate_policy(
    policy: Policy,
    env: str,
    options: RolloutOptions | None = None,
    *,
    episodes: int = 5,
    seed: int = 0,
    transient: int = TRANSIENT_STEPS,
    profile: Profile | str | None = None,
    d0: float | None = None,
    threads: int | None = None,
    keep_states: bool = False,
    set_dimensions: bool = False,
    state_mean: np.ndarray | None = None,
    state_std: np.ndarray | None = None,
    push_body: str | None = None,
    physics: str = DEFAULT_PHYSICS,
    device: str = "cpu",
    **changes: Any,
) -> Evaluation:
    """Run ``episodes`` rollouts in one batch and measure them (paper Section 3.4, robustness
    Section 4; see the module docstring).

    The rollout is :data:`EVALUATION_ROLLOUT` (10,000 steps, returns over the first 1,000,
    terminated simulations continue), or ``options``, changed by any
    :class:`~lowdim.envs.rollout_common.RolloutOptions` field given by name (``steps``,
    ``return_steps``, ``action_std``, ``obs_std``, ``push``, ``continue_after_termination``,
    ``init_qpos``/``init_qvel``); the profile sets the switches that reproduce the authors' code
    (the order of noise and clipping, which states are recorded under observation noise,
    returns past termination), and the evaluation records the states itself.

    ``policy`` is a :class:`~lowdim.policy.LinearPolicy` or a callable ``act(obs) -> actions``
    (``(episodes, obs_dim)`` float64 in, ``(episodes, act_dim)`` out; checked every step, see
    :func:`lowdim.envs.rollout.rollout_callable`). ``profile`` (default paper,
    :mod:`lowdim.profile`) also sets the environment version, held pushes, the failure rule, the
    mesh ``d0`` (``d0`` overrides it) and the variation norm. ``set_dimensions``: also the
    correlation and maximum-likelihood dimensions of each episode (``lowdim evaluate`` and the
    reproduce evaluation stage; the robustness probes need none of them).
    ``state_mean``/``state_std`` (``(obs_dim,)``, both or neither) normalise the recorded states
    before their dimensions are measured; by default a linear policy's own statistics, and for a
    callable each episode's own mean and std. Raises ``TypeError`` for a policy that is neither,
    ``ValueError`` for a policy whose shapes do not fit ``env`` or a callable that fails or
    returns wrong, non-finite actions (:func:`~lowdim.envs.rollout.rollout_callable`).
    ``push_body``: the body a ``gym:<id>`` MujocoEnv is pushed on (pushes there need it; a task
    is pushed on its torso, which is the only body it accepts). ``physics``/``device``: the
    registered back end that simulates (:mod:`lowdim.envs.physics`; default ``mujoco.batch``).
    """
    from lowdim.envs import env_spec
    from lowdim.envs.gym_env import is_gym_name
    from lowdim.envs.make import make_env

    linear = _check_policy(policy)
    profile = get_profile(profile)
    name = profile.env_id(env)
    options = _evaluation_rollout(
        RolloutOptions.of(options or EVALUATION_ROLLOUT, **changes), profile
    )
    if is_gym_name(name) and (options.init_qpos is not None or options.init_qvel is not None):
        raise ValueError(f"{name} starts from its own reset; initial states are for lowdim's tasks")
    d0 = profile.mesh_d0 if d0 is None else d0
    n_obs = policy.W.shape[1] if linear else env_spec(name).obs_dim
    given = _state_stats(state_mean, state_std, n_obs)
    push = options.push
    check_evaluation_options(
        episodes=episodes,
        steps=options.steps,
        return_steps=options.return_steps,
        seed=seed,
        action_std=options.action_std,
        obs_std=options.obs_std,
        push_magnitude=None if push is None else push.magnitude,
        push_rate=None if push is None else push.rate,
        threads=threads,
        transient=transient,
        n_obs=n_obs,
        env=name,
        d0=d0,
        push_body=push_body,
    )
    options = dataclasses.replace(options, return_steps=min(options.return_steps, options.steps))
    # BatchEnv; GymEnv for gym:<id> (pushed on push_body, only when there are pushes)
    asked = {"action": options.action_std, "obs": options.obs_std, "push": push}
    get_physics(physics).check_disturbances({kind for kind, on in asked.items() if on})
    batch = make_env(
        name, episodes, threads, push_body=push_body if push else None, physics=physics,
        device=device,
    )  # fmt: skip
    if linear and (batch.act_dim, batch.obs_dim) != policy.W.shape:
        raise ValueError(
            f"the policy's W has shape {policy.W.shape} but {name} needs "
            f"({batch.act_dim}, {batch.obs_dim}) (n_act, n_obs)"
        )
    with simulation_warnings_counted() as warned:
        result = _rollout(batch, policy, options, rng=np.random.default_rng(seed))
    disturbed = bool(options.action_std > 0 or options.obs_std > 0 or push is not None)
    _check_finite_returns(result.returns, warned, "disturbed " if disturbed else "")
    trajectories = _trajectories(result, policy, linear, given, transient, episodes)
    dims = _measured(trajectories, float(d0), profile, set_dimensions, episodes, threads)
    failed_authors = reference_x = None
    # the authors' rule reads the torso's final x, which only a MuJoCo environment has
    if disturbed and (not is_gym_name(name) or bool(env_spec(name).mujoco)):
        reference_x, failed_authors = _authors_failures(batch, policy, options, seed, result)
    return Evaluation(
        env=name,
        steps=options.steps,
        returns=np.asarray(result.returns, dtype=np.float64),
        lengths=np.asarray(result.lengths),
        terminated=np.asarray(result.terminated, dtype=bool),
        final_x=np.asarray(result.final_x, dtype=np.float64),
        lower=dims.pop("lower"),
        upper=dims.pop("upper"),
        madogram=dims.pop("madogram"),
        variogram=dims.pop("variogram"),
        correlation=dims.pop("correlation", None),
        mle=dims.pop("mle", None),
        revisit_scale=dims.pop("revisit_scale", None),
        extra_dimensions=dims,  # a plugin's estimators, by name
        still=np.array([still_share(states) for states in trajectories]),
        disturbed=disturbed,
        failed_authors=failed_authors,
        reference_final_x=reference_x,
        states=np.asarray(result.states) if keep_states else None,
        unstable_warnings=warned.count,
        profile=profile,
        unstable=None if result.unstable is None else np.asarray(result.unstable, dtype=bool),
    )


def _evaluation_rollout(options: RolloutOptions, profile: Profile) -> RolloutOptions:
    """The evaluation's rollout: the states recorded, actions clipped, pushes held as the
    profile says, and the profile's switches of the authors' code."""
    from lowdim.envs import Push

    push = options.push
    if push is not None and profile.push_hold and not push.hold:
        push = Push(push.magnitude, push.rate, hold=True)
    return dataclasses.replace(
        options,
        push=push,
        record_states=True,
        clip_actions=True,
        record_noisy_obs=profile.record_noisy_obs,
        action_noise_before_clip=profile.action_noise_before_clip,
        returns_past_termination=(
            profile.returns_past_termination and options.continue_after_termination
        ),
    )


def _trajectories(
    result: Any, policy: Policy, linear: bool, given: Any, transient: int, episodes: int
) -> list[np.ndarray]:
    """Each episode's normalised states past the transient, up to its end."""
    if given is not None:  # as LinearPolicy.normalize, with the given statistics
        normalized = (np.asarray(result.states, dtype=np.float64) - given[0]) / given[1]
    elif linear:
        normalized = policy.normalize(result.states)
    else:
        normalized = result.states  # standardised below, episode by episode
    trajectories = [normalized[i, transient : int(_valid(result, i))] for i in range(episodes)]
    if given is None and not linear:
        trajectories = [_standardized(states) for states in trajectories]
    return trajectories


def _measured(
    trajectories: list[np.ndarray],
    d0: float,
    profile: Profile,
    set_dimensions: bool,
    episodes: int,
    threads: int | None,
) -> dict[str, np.ndarray]:
    """Every estimator's value per episode (name -> array), the episodes measured in threads."""
    from lowdim.envs.batch_env import available_cores

    workers = max(1, min(episodes, threads or available_cores()))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        measured = list(
            pool.map(
                lambda s: trajectory_dimensions(
                    s, d0=d0, variation_norm=profile.variation_norm, set_dimensions=set_dimensions
                ),
                trajectories,
            )
        )
    return {name: np.array([m[name] for m in measured]) for name in measured[0]}


def _authors_failures(
    batch: Any, policy: Policy, options: RolloutOptions, seed: int, result: Any
) -> tuple[float, np.ndarray]:
    """The undisturbed reference rollout's mean final x and the authors' failures: a disturbed
    episode that ends short of :data:`AUTHORS_FAILURE_FRACTION` of it, or blew up."""
    undisturbed = dataclasses.replace(
        options, action_std=0.0, obs_std=0.0, push=None, record_states=False,
        record_noisy_obs=False,
    )  # fmt: skip
    with simulation_warnings_counted() as reference_warned:
        reference = _rollout(batch, policy, undisturbed, rng=np.random.default_rng(seed))
    _check_finite_returns(reference.returns, reference_warned, "undisturbed ")
    reference_x = _nanmean(np.asarray(reference.final_x))  # NaN: unstable undisturbed
    failed = np.asarray(result.final_x) < AUTHORS_FAILURE_FRACTION * reference_x
    if result.unstable is not None:
        failed |= result.unstable
    return reference_x, failed


def _check_policy(policy: Any) -> bool:
    """Whether ``policy`` is a :class:`LinearPolicy` (else a callable), or a ``TypeError``."""
    if isinstance(policy, LinearPolicy):
        return True
    if callable(policy):
        return False
    hint = (
        " (a policy file: lowdim.policy.load_policy(path, env=...))"
        if isinstance(policy, str | os.PathLike)
        else ""
    )
    raise TypeError(
        f"policy must be a LinearPolicy or a callable act(obs) -> actions, got "
        f"{type(policy).__name__}{hint}"
    )


def _rollout(batch: Any, policy: Policy, options: RolloutOptions, *, rng: Any) -> Any:
    """The linear path (:func:`~lowdim.envs.rollout.rollout`) for a :class:`LinearPolicy`,
    :func:`~lowdim.envs.rollout.rollout_callable` for a callable."""
    from lowdim.envs.rollout import rollout, rollout_callable

    if isinstance(policy, LinearPolicy):
        return rollout(batch, policy.W, policy.b, policy.mean, policy.std, options, rng=rng)
    return rollout_callable(batch, policy, options, rng=rng)


def _state_stats(
    mean: np.ndarray | None, std: np.ndarray | None, n_obs: int
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(state_mean, state_std)`` checked: both or neither, ``(n_obs,)``, finite, std > 0."""
    if mean is None and std is None:
        return None
    if mean is None or std is None:
        raise ValueError("give state_mean and state_std together, or neither")
    out = []
    for what, value in (("state_mean", mean), ("state_std", std)):
        try:
            array = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{what} must be a vector of {n_obs} numbers") from None
        if array.shape != (n_obs,):
            raise ValueError(
                f"{what} has shape {array.shape}; the environment's observations need ({n_obs},)"
            )
        if not np.isfinite(array).all():
            raise ValueError(f"{what} contains NaN or inf")
        out.append(array)
    if not (out[1] > 0).all():
        raise ValueError("state_std must be > 0 everywhere (it divides the states)")
    return out[0], out[1]


def _standardized(states: np.ndarray) -> np.ndarray:
    """One episode's states, each coordinate by its own mean and std (floored at 1e-8)."""
    if len(states) == 0:
        return states
    std = np.maximum(states.std(axis=0), DEFAULT_STD_FLOOR)
    return (states - states.mean(axis=0)) / std


def _check_finite_returns(returns: Any, warned: SimulationWarnings, which: str) -> None:
    """A NaN or infinite return is a simulation that blew up, not a result to report."""
    returns = np.asarray(returns, dtype=np.float64)
    bad = int(np.sum(~np.isfinite(returns)))
    if bad:
        mujoco = f" (MuJoCo: {warned.first})" if warned.first else ""
        raise ParamError(
            escape(
                f"{bad} of {len(returns)} {which}episodes returned NaN or infinity: the "
                f"simulation blew up{mujoco}"
            )
            + "; use a smaller {action_std}, {obs_std} or {push_magnitude}, or check the policy",
            ("action_std", "obs_std", "push_magnitude"),
        )


def _valid(result: Any, i: int) -> int:
    """Rows of episode ``i`` that hold states (all of them when it kept stepping)."""
    states = result.states[i]
    finite = np.isfinite(states).all(axis=1)
    return len(states) if finite.all() else int(np.argmin(finite))


def mean_return(
    policy: Policy, env: str, *, episodes: int = 5, steps: int = 1000, seed: int = 0
) -> float:
    """Mean Gymnasium return of ``episodes`` noiseless ``steps``-step rollouts (no dimensions)
    of a :class:`LinearPolicy` or a callable ``act(obs) -> actions``."""
    from lowdim.envs.make import make_env

    _check_policy(policy)
    batch = make_env(env, episodes)
    res = _rollout(batch, policy, RolloutOptions(steps=steps), rng=np.random.default_rng(seed))
    return float(np.mean(res.returns))

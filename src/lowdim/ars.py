"""Augmented Random Search, version V2-t (Mania et al. 2018; paper Section 3.3).

One epoch, in one screen (:func:`ars_epoch`)::

    deltas ~ N(0, 1)^(N x n_act x (n_obs + 1))          # N random directions in (W | b)
    run 2N rollouts in ONE batch: theta + sigma*delta_k, theta - sigma*delta_k
    R+_k, R-_k = post-processed returns (lowdim.postprocess)
    keep the top b directions by max(R+_k, R-_k)
    sigma_R = std of the 2b kept returns
    theta <- theta + alpha / (b * sigma_R) * sum_kept (R+_k - R-_k) delta_k
    merge every state of the 2N rollouts into the running mean/std

``Profile("authors")`` (lowdim.profile) swaps in what the authors' released code did: the step
``alpha / (N * sigma_R + 1e-6)`` with the sample std of the kept returns (:func:`ars_step`), their
normaliser merge (:meth:`lowdim.policy.RunningStats.update`) and unclipped actions in training.

"V2" is the state normalisation: all 2N rollouts act with the statistics from *before* the
epoch, and the states they visit update the statistics afterwards (the reference implementation
lets each worker drift within an epoch; a fixed snapshot is what makes a batched epoch exactly
reproducible). "-t" is the top-b selection. The post-processor sees the states normalised with the
same snapshot, so the dimension is measured in the coordinates the policy acts in.

Randomness: an epoch draws everything (directions, then reset noise) from the one
``numpy.random.Generator`` it is given; :func:`epoch_rng` derives it from ``(seed, epoch)``, so
any epoch can be recomputed from a checkpoint without saving generator state.

An epoch is two halves around its rollouts: :func:`plan_epoch` (draw the directions, perturb)
and :func:`finish_epoch` (post-process, step, update the normaliser); :func:`ars_epoch` runs
plan, rollouts, finish, and :mod:`lowdim.lockstep` shares one rollout among many runs' plans.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from lowdim._io import simulation_warnings_counted
from lowdim.limits import MAX_ARS_NOISE, MAX_DIRECTIONS, MAX_ROLLOUT_STEPS
from lowdim.params import ParamError, Rule, check_field, ruled
from lowdim.policy import LinearPolicy
from lowdim.postprocess import TRANSIENT_STEPS, AfterTransient, PostProcessor
from lowdim.profile import Profile, get_profile

STEP_SIZE = Rule(
    "step_size",
    float,
    low=0.0,
    low_open=True,
    # no upper bound: an absurd step diverges in its first epoch, which training reports as
    # such (naming the epoch) and keeps the last good checkpoint
    meaning="ARS step size alpha [paper 0.02]",
)
NOISE = Rule(
    "noise",
    float,
    low=0.0,
    low_open=True,
    limit=MAX_ARS_NOISE,
    meaning="ARS exploration noise sigma: std of the noise on the weights [0.025]",
)
DIRECTIONS = Rule(
    "directions",
    int,
    low=1,
    limit=MAX_DIRECTIONS,
    meaning="ARS directions N, 2N rollouts an epoch [paper 50, authors 60]",
)
TOP = Rule(
    "top",
    int,
    low=1,
    limit=MAX_DIRECTIONS,
    meaning="ARS top directions b that update the weights, at most N [20]",
)
ROLLOUT_STEPS = Rule(
    "rollout_steps",
    int,
    low=1,
    limit=MAX_ROLLOUT_STEPS,
    meaning="steps of each training rollout [1000]",
)
BIAS = Rule("bias", bool, meaning="the policy has a bias term [true]")
TRANSIENT = Rule(
    "transient",
    int,
    low=0,
    limit=MAX_ROLLOUT_STEPS,
    meaning="Tr: states the mesh post-processors leave out of each rollout [200]",
)


@dataclass(frozen=True)
class ARSConfig:
    """Hyper-parameters of ARS V2-t; the defaults are the paper's (Appendix). Each field's rule
    (:mod:`lowdim.params`) is in its metadata: ``lowdim train``'s options and a config's
    ``[ars]`` table are checked by the same rules, by :meth:`validate`."""

    step_size: float = field(default=0.02, metadata=ruled(STEP_SIZE))  # alpha
    noise: float = field(default=0.025, metadata=ruled(NOISE))  # sigma
    directions: int = field(default=50, metadata=ruled(DIRECTIONS))  # N (2N rollouts)
    top: int = field(default=20, metadata=ruled(TOP))  # b: directions that update the weights
    rollout_steps: int = field(default=1000, metadata=ruled(ROLLOUT_STEPS))  # training episodes
    bias: bool = field(default=True, metadata=ruled(BIAS))  # the paper's policies have a bias
    transient: int = field(default=TRANSIENT_STEPS, metadata=ruled(TRANSIENT))  # Tr (mesh posts)

    def validate(self) -> ARSConfig:
        """This config with its numbers as their fields' types (a TOML ``step_size = 1`` is
        1.0), or a :class:`~lowdim.params.ParamError` naming the first hyper-parameter that
        cannot work (wrong type, e.g. from a hand-edited config.json, or out of its rule's
        range), or a top larger than the number of directions."""
        checked = replace(
            self, **{f.name: check_field(f, getattr(self, f.name)) for f in fields(self)}
        )
        if checked.top > checked.directions:
            raise ParamError(
                f"{{top}} (b={self.top}) must be at most {{directions}} (N={self.directions}): "
                "an epoch keeps the best b of its N directions",
                ("top", "directions"),
            )
        return checked

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class TrainingDiverged(RuntimeError):
    """An epoch produced NaN or infinite returns, weights or statistics, or absurd weights."""


WEIGHT_GROWTH_LIMIT = 1e6
"""An update that takes a weight beyond this many times the epoch's starting scale is divergence,
not learning. The scale is the largest weight, and at least 1: observations are normalised and
actions clipped to [-1, 1], so 1 is a weight's natural size, and a healthy ARS step (``alpha /
sigma_R`` times return differences of order ``sigma_R``) moves weights by about alpha (0.02).
Finite weights of 1e301 (``--step-size 1e300``) otherwise pass every NaN check and train on as a
bang-bang controller."""


def epoch_rng(seed: int, epoch: int) -> np.random.Generator:
    """The generator of epoch ``epoch`` (0-based) of a run with ``seed``: child ``epoch`` of
    ``SeedSequence(seed)``, independent of every other epoch and of how the run was split."""
    return np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(epoch,)))


RolloutFn = Callable[..., Any]


def _default_rollout(env: Any, W: np.ndarray, b: np.ndarray, mean, std, **kw: Any) -> Any:
    from lowdim.envs import rollout

    return rollout(env, W, b, mean, std, **kw)


def prepare_postprocessor(post: PostProcessor, config: ARSConfig) -> PostProcessor:
    """Give a post-processor measured after the transient (mesh, correlation, mle) the
    configured transient and check rollouts are long enough."""
    if isinstance(post, AfterTransient):
        post.transient = config.transient
        if config.rollout_steps < config.transient + post.min_states:
            raise ValueError(
                f"the {post.name} post-processor leaves out the first {config.transient} states; "
                f"rollouts of {config.rollout_steps} steps leave fewer than {post.min_states} "
                "to measure (use more rollout steps or a smaller transient)"
            )
    return post


@dataclass(frozen=True)
class EpochPlan:
    """The first half of an ARS epoch (:func:`plan_epoch`): the directions drawn and the 2N
    perturbed policies to roll out, all acting with the normaliser snapshot ``mean``/``std``.

    Row ``k`` of ``weights``/``biases`` is ``theta + sigma*delta_k`` for ``k < N`` and ``theta -
    sigma*delta_{k-N}`` after. :func:`finish_epoch` takes the plan and the rollouts' result."""

    policy: LinearPolicy  # the policy the epoch starts from
    config: ARSConfig
    profile: Profile
    theta: np.ndarray  # (n_act, n_obs [+ 1]): W, with b as its last column under config.bias
    deltas: np.ndarray  # (N, *theta.shape), standard normal
    weights: np.ndarray  # (2N, n_act, n_obs)
    biases: np.ndarray  # (2N, n_act)
    mean: np.ndarray  # (n_obs,) the snapshot every rollout of the epoch acts with
    std: np.ndarray  # (n_obs,)

    @property
    def rollouts(self) -> int:
        """2N: the simulations the epoch rolls out."""
        return 2 * self.config.directions

    @property
    def clip_actions(self) -> bool:
        """Whether training actions are clipped (the profile's ``train_clip_actions``)."""
        return bool(self.profile.train_clip_actions)


def plan_epoch(
    policy: LinearPolicy,
    config: ARSConfig,
    rng: np.random.Generator,
    profile: Profile | str | None = None,
) -> EpochPlan:
    """Everything of an epoch before its rollouts: draw the N directions from ``rng`` (its
    first draws: the rollouts' reset noise comes after them) and perturb the policy both ways."""
    profile = get_profile(profile)
    n_dirs = config.directions
    n_act, n_obs = policy.W.shape
    theta = np.concatenate([policy.W, policy.b[:, None]], axis=1) if config.bias else policy.W
    deltas = rng.standard_normal((n_dirs, *theta.shape))
    perturbed = np.concatenate([theta + config.noise * deltas, theta - config.noise * deltas])
    weights = perturbed[:, :, :n_obs]
    biases = perturbed[:, :, n_obs] if config.bias else np.zeros((2 * n_dirs, n_act))
    mean, std = policy.mean.copy(), policy.std.copy()  # the snapshot every rollout acts with
    return EpochPlan(policy, config, profile, theta, deltas, weights, biases, mean, std)


def ars_epoch(
    policy: LinearPolicy,
    env: Any,
    post: PostProcessor,
    config: ARSConfig,
    rng: np.random.Generator,
    *,
    rollout_fn: RolloutFn = _default_rollout,
    threads: int = 1,
    profile: Profile | str | None = None,
    first_epoch: bool = False,
) -> tuple[LinearPolicy, dict[str, float]]:
    """One ARS V2-t epoch; returns the updated policy (a new object) and the epoch's metrics.

    ``env`` must simulate ``2 * config.directions`` rollouts at once (a ``lowdim.envs.BatchEnv``);
    sims ``0..N-1`` run ``theta + sigma*delta``, sims ``N..2N-1`` run ``theta - sigma*delta``.
    ``profile`` (default paper) picks the step rule, the normaliser merge and whether training
    actions are clipped; ``first_epoch`` says this is a run's epoch 0 (the authors' normaliser
    then ignores the statistics the policy starts with).

    It is :func:`plan_epoch`, the rollouts (``rollout_fn``, reset from the same ``rng``), then
    :func:`finish_epoch`; :mod:`lowdim.lockstep` runs the middle part for many runs at once.
    """
    plan = plan_epoch(policy, config, rng, profile)
    # MuJoCo would print a line per unstable simulation (and numpy per overflow) onto the
    # progress bar; absurd updates are caught below as divergence instead.
    with simulation_warnings_counted():
        clip = {} if plan.clip_actions else {"clip_actions": False}
        result = rollout_fn(
            env,
            plan.weights,
            plan.biases,
            plan.mean,
            plan.std,
            steps=config.rollout_steps,
            rng=rng,
            record_states=True,
            **clip,
            **post.training_noise(),  # drawn from rng after the reset noise
        )
    return finish_epoch(plan, result, post, threads=threads, first_epoch=first_epoch)


def finish_epoch(
    plan: EpochPlan,
    result: Any,
    post: PostProcessor,
    *,
    threads: int = 1,
    first_epoch: bool = False,
) -> tuple[LinearPolicy, dict[str, float]]:
    """Everything of an epoch after its rollouts: check and post-process the returns of the
    plan's 2N rollouts (``result``: a :class:`lowdim.envs.Rollout` of them, states recorded),
    take the ARS step, check it for divergence (:class:`TrainingDiverged`) and merge the states
    into the normaliser. Returns the new policy and the epoch's metrics."""
    policy, config, profile = plan.policy, plan.config, plan.profile
    n_dirs, n_top = config.directions, config.top
    n_obs = policy.W.shape[1]
    theta, deltas, mean, std = plan.theta, plan.deltas, plan.mean, plan.std
    returns = np.asarray(result.returns, dtype=np.float64)
    if not np.all(np.isfinite(returns)):
        bad = int(np.sum(~np.isfinite(returns)))
        raise TrainingDiverged(f"{bad} of {len(returns)} rollouts returned NaN or infinity")
    states = np.asarray(result.states, dtype=np.float64)
    normalized = (states - mean) / std if post.needs_states else None
    # a rollout that blew up ended as badly as one that fell (the mesh post-processors' n_obs/2)
    unstable = getattr(result, "unstable", None)  # a rollout_fn of another system has none
    ended = result.terminated if unstable is None else result.terminated | unstable
    processed = post(returns, normalized, result.lengths, ended, threads=threads)
    if not np.all(np.isfinite(processed.returns)):
        raise TrainingDiverged(f"the {post.name} post-processor gave NaN or infinite returns")

    r_plus, r_minus = processed.returns[:n_dirs], processed.returns[n_dirs:]
    # An absurd step overflows here; the checks below report that as divergence, so numpy's
    # overflow warnings would only add noise on stderr (errstate does not change any value).
    with np.errstate(over="ignore", invalid="ignore"):
        step, sigma_r, kept = ars_step(
            r_plus, r_minus, deltas, top=n_top, step_size=config.step_size, rule=profile.ars_step
        )
        new_theta = theta + step
    if not np.all(np.isfinite(new_theta)):
        raise TrainingDiverged("the weight update is NaN or infinite")
    scale = max(float(np.max(np.abs(theta), initial=0.0)), 1.0)
    largest = float(np.max(np.abs(new_theta), initial=0.0))
    if largest > WEIGHT_GROWTH_LIMIT * scale:
        raise TrainingDiverged(
            f"the update made a weight of {largest:.3g}, more than {WEIGHT_GROWTH_LIMIT:.0e} "
            f"times the epoch's starting scale {scale:.3g}"
        )
    with np.errstate(over="ignore"):  # an overflowing norm is reported just below
        step_norm = float(np.linalg.norm(step))
    if not math.isfinite(step_norm):  # finite entries whose norm overflows (near 1e308)
        raise TrainingDiverged("the weight update is too large to measure (its norm is infinite)")

    stats = policy.stats.copy()
    with np.errstate(over="ignore", invalid="ignore"):  # states near 1e308: checked just below
        if profile.normalizer == "authors":
            # Their count starts at 0 in every run, so the first epoch replaces the statistics a
            # policy was loaded with (--init); afterwards the old ones weigh their state count.
            stats.update(states, rule="authors", old_weight=0.0 if first_epoch else None)
        else:
            stats.update(states)
    if not (
        math.isfinite(stats.count)
        and np.all(np.isfinite(stats.mean))
        and np.all(np.isfinite(stats.m2))
    ):
        raise TrainingDiverged("the state normaliser became NaN or infinite (states blew up)")
    new_policy = LinearPolicy(
        new_theta[:, :n_obs].copy(),
        new_theta[:, n_obs].copy() if config.bias else policy.b.copy(),
        stats,
        policy.env,
    )
    metrics = {
        "timesteps": int(result.steps_taken),
        "return_mean": float(returns.mean()),
        "return_max": float(returns.max()),
        "return_std": float(returns.std()),
        "post_return_mean": float(processed.returns.mean()),
        # the authors' training curve: the mean of the 2b kept post-processed returns
        "post_return_top_mean": float(np.concatenate([r_plus[kept], r_minus[kept]]).mean()),
        "dim_mean": float(processed.dims.mean()),
        "terminated_frac": float(np.mean(result.terminated)),
        "sigma_r": sigma_r,
        "step_norm": step_norm,
    }
    return new_policy, metrics


def ars_step(
    r_plus: np.ndarray,
    r_minus: np.ndarray,
    deltas: np.ndarray,
    *,
    top: int,
    step_size: float,
    rule: str = "paper",
) -> tuple[np.ndarray, float, np.ndarray]:
    """ARS V2-t's update of the weights: ``(step, sigma_R, kept)`` (paper Section 3.3).

    The top ``top`` directions by ``max(r+, r-)`` are ``kept`` (ties in index order).
    ``rule="paper"`` (Mania et al.): ``step = alpha / (b * sigma_R) * sum_kept (r+ - r-) delta``
    with ``sigma_R`` the population std of the 2b kept returns; equal kept returns carry no
    signal (sigma_R = 0) and give a zero step rather than a division by zero.
    ``rule="authors"`` (their released code): ``alpha / (N * sigma_R + 1e-6)`` with N the number
    of directions and ``sigma_R`` the sample std (ddof 1), a step about 3x smaller at N 60, b 20.
    """
    if rule not in ("paper", "authors"):
        raise ValueError(f"ARS step rule must be 'paper' or 'authors', got {rule!r}")
    n_dirs = len(r_plus)
    kept = np.argsort(-np.maximum(r_plus, r_minus), kind="stable")[:top]
    kept_returns = np.concatenate([r_plus[kept], r_minus[kept]])
    direction = np.tensordot(r_plus[kept] - r_minus[kept], deltas[kept], axes=1)
    if rule == "authors":
        sigma_r = float(kept_returns.std(ddof=1))
        return step_size / (n_dirs * sigma_r + 1e-6) * direction, sigma_r, kept
    sigma_r = float(kept_returns.std())
    step = step_size / (top * sigma_r) * direction if sigma_r > 0 else 0 * direction
    return step, sigma_r, kept

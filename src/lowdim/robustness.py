"""The robustness study (paper Section 4, Table 4): calibrate a disturbance, compare policies.

The paper asks whether low-dimensional policies are more robust. It takes three disturbances,

- ``action``: zero-mean Gaussian noise of std ``level`` added to every action,
- ``obs``: zero-mean Gaussian noise of std ``level`` added to every observation,
- ``push``: at each step, with probability ``push_rate`` (0.2 in the paper), a force of
  ``level`` newtons at a uniformly random angle in the x-z plane on the torso,

and for each one looks for the level at which the *baseline* policies (identity; Hopper: madogram)
fail in about 20% of episodes; at that level it measures the *candidates* (lower mesh dimension).
Table 4 (``tab:robust``) reports, e.g., HalfCheetah under action noise of std 0.05: identity
fails 24% of the time, lower-mesh 5%. The paper found its levels by a grid search; here
:func:`calibrate` finds them by a bracketing search with a stated tolerance, and the paper's own
levels and rates are kept in :data:`PAPER_LEVELS` and :data:`PAPER_FAILURE_RATES` for reference.

What "failure" means is the profile's rule (:attr:`lowdim.profile.Profile.failure`):

- ``termination`` (the paper's text, ``Profile("paper")``): the episode ended early. HalfCheetah
  never terminates, so under this rule it cannot fail and it cannot be calibrated;
- ``final-x`` (the authors' code, ``Profile("authors")``): the 10,000-step run's final x is below
  0.85 x the mean final x of undisturbed runs from the same initial states. It is the only rule
  that can fail HalfCheetah (its Table 4 row must come from it).

Every level sees the same randomness: baseline policy ``i`` is evaluated with seed ``seed + i``
at every level, so the initial states and the standard-normal noise draws are the same and only
their scale changes (common random numbers). The failure curve over the level is then nearly
monotone, which a bracketing search needs, and two nearby levels differ by the disturbance, not
by luck.

A policy here is a :class:`~lowdim.policy.LinearPolicy`, a policy file, or any callable
``act(obs) -> actions`` (a Stable-Baselines3 or PyTorch policy; see :mod:`lowdim.evaluate`), and
one group may mix them: every policy sees the same seeds, disturbances and failure rule.

Typical use::

    from lowdim.robustness import calibrate, failures, summarize_failures

    cal = calibrate(baseline, "Hopper", "action", profile="paper")
    cal.level, cal.failure_rate, cal.converged, cal.probes
    candidate = summarize_failures(failures(candidates, "Hopper", "action", cal.level))
    candidate.rate, candidate.interval, candidate.per_policy
"""

from __future__ import annotations

import math
import os
import statistics
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lowdim.disturbance_registry import (
    DISTURBANCE_REGISTRY,
    PAPER_PUSH_RATE,
    REGISTERED_DISTURBANCES,
    ByDisturbance,
    PaperTable,
    disturbance_names,
)
from lowdim.envs.disturbances import PUSH_RATE
from lowdim.envs.gym_env import GymEnvError
from lowdim.limits import MAX_PROBES
from lowdim.params import ParamError, Rule, check, escape
from lowdim.policy import LinearPolicy, Policy, load_policy
from lowdim.profile import Profile, get_profile

DISTURBANCES: Sequence[str] = REGISTERED_DISTURBANCES
"""Every registered disturbance (a live view of :mod:`lowdim.disturbance_registry`'s registry): the
paper's three of Table 4, action noise std, observation noise std and push magnitude, and any a
module registers (:func:`lowdim.disturbance_registry.register_disturbance`)."""

# The rules of the calibration's parameters (lowdim.params): lowdim robustness, calibrate and
# failures, and the [robustness] table of a reproduce config check with these (the push rate's
# is lowdim.envs.disturbances.PUSH_RATE; episodes, steps and seed are lowdim.evaluate's).
DISTURBANCE = Rule(
    "disturbance",
    str,
    choices=disturbance_names,
    meaning="a registered disturbance: action (noise std), obs (noise std) or push "
    "(magnitude, N), or one a module registers (lowdim.disturbance_registry.register_disturbance)",
)
TARGET = Rule(
    "target",
    float,
    low=0.0,
    high=1.0,
    low_open=True,
    high_open=True,
    meaning="failure rate sought on the baseline group",
)
TOLERANCE = Rule(
    "tolerance",
    float,
    low=0.0,
    high=1.0,
    low_open=True,
    meaning="the search stops when |failure rate - target| <= this",
)
PROBES = Rule(
    "max_probes", int, low=1, limit=MAX_PROBES, meaning="the search stops after this many levels"
)
LEVEL = Rule(
    "level",
    float,
    low=0.0,
    meaning="disturbance level: action or observation noise std, or push magnitude (N)",
)

DISTURBANCE_NAMES: Mapping[str, str] = ByDisturbance("meaning")
"""What ``level`` measures for each disturbance (for messages and tables; the registry's
``meaning``)."""

PAPER_LEVELS: Mapping[tuple[str, str], float] = PaperTable("paper_levels")
"""Table 4's levels: (env, disturbance) -> action std, observation std, or push magnitude (N)
at :data:`PAPER_PUSH_RATE` (the registry's ``paper_levels``). They were found on the authors'
v2-era models with their policies, so ours need not fail 20% of the time there."""

PAPER_FAILURE_RATES: Mapping[tuple[str, str], tuple[float, float]] = PaperTable(
    "paper_failure_rates"
)
"""Table 4's failure rates at :data:`PAPER_LEVELS`: (env, disturbance) -> (identity, lower
mesh dimension); the registry's ``paper_failure_rates``. Hopper's baseline is its madogram
policies (Table 1 footnote)."""

DEFAULT_LEVELS: Mapping[str, float] = ByDisturbance("start_level")
"""A starting scale for environments without a paper level (a caller's own system; the
registry's ``start_level``)."""

BRACKET_GROWTH = 2.0
"""Factor by which the upper end of the bracket grows while the failure rate is below target."""

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 4000


def paper_level(env: str, disturbance: str) -> float | None:
    """Table 4's level for ``env`` (any spelling, ``-v4`` included) and ``disturbance``."""
    return PAPER_LEVELS.get((_task(env), disturbance))


def paper_failure_rates(env: str, disturbance: str) -> tuple[float, float] | None:
    """Table 4's (identity, lower-mesh) failure rates for ``env`` and ``disturbance``."""
    return PAPER_FAILURE_RATES.get((_task(env), disturbance))


def _task(env: str) -> str:
    from lowdim.envs import canonical_env_name

    try:
        return canonical_env_name(env).split("-v")[0]
    except ValueError:
        return env


def check_disturbance(disturbance: str) -> str:
    """``disturbance`` if it is one of :data:`DISTURBANCES`, else a
    :class:`~lowdim.params.ParamError` naming them (the rule :data:`DISTURBANCE`)."""
    return check(DISTURBANCE, disturbance)


def disturbance_kwargs(
    disturbance: str,
    level: float,
    *,
    push_rate: float = PAPER_PUSH_RATE,
    profile: Profile | str | None = None,
) -> dict[str, Any]:
    """The :func:`lowdim.evaluate.evaluate_policy` keyword arguments of ``disturbance`` at
    ``level``: its registry entry's ``apply`` (:mod:`lowdim.disturbance_registry`), e.g.
    ``{"action_std": level}``, ``{"obs_std": level}`` or ``{"push": Push(level, push_rate)}``
    (held until the next push when the profile says so, as the authors' code did).
    """
    check_disturbance(disturbance)
    level = check(LEVEL, level)
    return DISTURBANCE_REGISTRY[disturbance].apply(level, push_rate, get_profile(profile))


def can_fail(env: str, profile: Profile | str | None = None) -> bool:
    """Whether the profile's failure rule can ever fail an episode of ``env``: always under
    ``final-x``; under ``termination`` only if the environment terminates (not HalfCheetah).
    A ``gym:<id>``: under ``final-x`` only a ``MujocoEnv`` (the rule reads ``qpos[0]``), under
    ``termination`` always (Gymnasium does not say whether an environment terminates)."""
    from lowdim.envs import env_spec
    from lowdim.envs.gym_env import gym_spec, is_gym_name

    profile = get_profile(profile)
    if is_gym_name(env):  # final x is qpos[0] of a MujocoEnv; whether it terminates is unknown
        return profile.failure != "final-x" or gym_spec(env).mujoco
    if profile.failure == "final-x":
        return True
    try:
        return bool(env_spec(profile.env_id(env)).terminates)
    except ValueError:  # a caller's own system: nothing known, let the search find out
        return True


def check_can_fail(env: str, profile: Profile | str | None = None) -> None:
    """Raise ``ValueError`` (saying what to use instead) when nothing can fail ``env``."""
    from lowdim.envs.gym_env import is_gym_name

    profile = get_profile(profile)
    if is_gym_name(env) and not can_fail(env, profile):
        raise ParamError(
            escape(
                f"{env} is not a MuJoCo environment: it has no final x, so under the failure "
                f"rule 'final-x' of profile {profile.name!r} nothing can fail it; "
            )
            + "use a profile with failure='termination' (an episode that ends early fails)",
            ("profile",),
        )
    if not can_fail(env, profile):
        raise ParamError(
            escape(
                f"{env} never terminates, so under the failure rule {profile.failure!r} of "
                f"profile {profile.name!r} no disturbance can make it fail and there is no "
                "level to calibrate; "
            )
            + "set {profile} to authors, or use a profile with failure='final-x' (final x "
            "below 0.85 x the undisturbed runs' mean: the rule the authors used for HalfCheetah)",
            ("profile",),
        )


PolicyLike = Policy | str | os.PathLike[str]
"""One policy of a group: a :class:`LinearPolicy`, a policy file, or a callable ``act``."""


def _as_policies(policies: Sequence[PolicyLike] | PolicyLike, env: str) -> list[Policy]:
    """The group as policies, files read (safely); a ``TypeError`` for anything else, before
    any simulation."""
    if isinstance(policies, LinearPolicy | str | os.PathLike) or callable(policies):
        policies = [policies]
    try:
        group = list(policies)
    except TypeError:
        raise TypeError(
            f"policies must be a list of policies (LinearPolicy, policy file or callable "
            f"act(obs) -> actions), got {type(policies).__name__}"
        ) from None
    out: list[Policy] = []
    for i, policy in enumerate(group):
        if isinstance(policy, str | os.PathLike):
            out.append(load_policy(Path(policy), env=env))
        elif isinstance(policy, LinearPolicy) or callable(policy):
            out.append(policy)
        else:
            raise TypeError(
                f"policy {i} is a {type(policy).__name__}; expected a LinearPolicy, a policy "
                "file or a callable act(obs) -> actions"
            )
    if not out:
        raise ValueError("no policies given; a failure rate needs at least one policy")
    return out


def failures(
    policies: Sequence[PolicyLike] | PolicyLike,
    env: str,
    disturbance: str,
    level: float,
    *,
    profile: Profile | str | None = None,
    episodes: int = 10,
    steps: int = 10_000,
    seed: int = 0,
    push_rate: float = PAPER_PUSH_RATE,
    threads: int | None = None,
    unstable_out: list[np.ndarray] | None = None,
    push_body: str | None = None,
) -> np.ndarray:
    """Which episodes fail: a ``(n_policies, episodes)`` bool array, by the profile's rule.

    Policy ``i`` (a :class:`LinearPolicy`, a path, read with the safe
    :func:`lowdim.policy.load_policy`, or a callable ``act(obs) -> actions``, see
    :func:`lowdim.evaluate.evaluate_policy`) runs ``episodes`` rollouts of ``steps`` steps in
    one batch with seed ``seed + i``, so every level sees the same initial states and noise
    draws (see the module docstring). Row ``i`` is :func:`lowdim.evaluate.evaluate_policy`'s
    ``terminated`` (rule ``termination``) or ``failed_authors`` (rule ``final-x``; at level 0
    nothing is disturbed and that rule has no reference, so termination counts, as in
    :attr:`lowdim.evaluate.Evaluation.failure_rate`); an episode whose simulation blew up
    failed under either rule. ``unstable_out``, a list, gets the ``(n_policies, episodes)``
    bool array of the episodes that blew up appended (MuJoCo found them unstable and reset
    them; a list, so that this stays the one function that simulates failures).
    ``push_body``: the body pushes act on for a ``gym:<id>`` MujocoEnv (``evaluate_policy``'s).
    """
    from lowdim.evaluate import evaluate_policy

    profile = get_profile(profile)
    kwargs = disturbance_kwargs(disturbance, level, push_rate=push_rate, profile=profile)
    if push_body is not None and kwargs.get("push") is not None:
        kwargs["push_body"] = push_body
    rows, unstable = [], []
    for i, policy in enumerate(_as_policies(policies, env)):
        result = evaluate_policy(
            policy,
            env,
            episodes=episodes,
            steps=steps,
            return_steps=min(1000, steps),
            seed=seed + i,
            profile=profile,
            threads=threads,
            # A transient longer than the rollout leaves no states to measure: the dimensions
            # are NaN and cost nothing (a failure needs none; they are a quarter of the time).
            transient=steps + 1,
            **kwargs,
        )
        rows.append(result.failed)
        unstable.append(result.unstable_mask)
    if unstable_out is not None:
        unstable_out.append(np.vstack(unstable))
    return np.vstack(rows)


@dataclass(frozen=True)
class FailureSummary:
    """A group's failure rate with its uncertainty (see :func:`summarize_failures`)."""

    rate: float
    """Pooled share of failed episodes over all policies and episodes."""
    interval: tuple[float, float]
    """95% interval: the envelope of ``wilson`` and ``bootstrap`` (see below)."""
    wilson: tuple[float, float]
    """Wilson score interval over all episodes, as if they were independent."""
    bootstrap: tuple[float, float]
    """Percentile interval of a bootstrap over policies (seeds), episodes kept together."""
    per_policy: list[float]
    """Each policy's own failure rate (the clusters)."""
    failed: int
    episodes: int

    def to_dict(self, prefix: str = "") -> dict[str, Any]:
        """Flat JSON fields: ``{prefix}failure_rate``, ``{prefix}failure_rate_ci``, ..."""
        return {
            f"{prefix}failure_rate": self.rate,
            f"{prefix}failure_rate_ci": list(self.interval),
            f"{prefix}failure_rate_wilson_ci": list(self.wilson),
            f"{prefix}failure_rate_bootstrap_ci": list(self.bootstrap),
            f"{prefix}failure_rate_per_policy": list(self.per_policy),
            f"{prefix}failed": self.failed,
            f"{prefix}episodes": self.episodes,
        }


def wilson_interval(failed: int, total: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``failed / total`` (sound at 0 and 1)."""
    if total <= 0:
        raise ValueError("a proportion needs at least one episode")
    z = statistics.NormalDist().inv_cdf(0.5 + confidence / 2)
    p = failed / total
    denom = 1 + z * z / total
    centre = (p + z * z / (2 * total)) / denom
    half = z * math.sqrt(p * (1 - p) / total + z * z / (4 * total * total)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize_failures(
    failed: np.ndarray,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
) -> FailureSummary:
    """Failure rate of a ``(n_policies, episodes)`` bool array with a ``confidence`` interval.

    The episodes are clustered: the episodes of one policy share its weights, so they are not
    independent draws of the group's failure rate. Two intervals each miss one source of
    uncertainty, and the reported ``interval`` is their envelope (conservative):

    - ``wilson``: the Wilson score interval over all episodes pooled. It sees the binomial noise
      of a finite number of episodes but not the spread between policies;
    - ``bootstrap``: a cluster bootstrap, resampling whole policies (seeds) with replacement
      (``resamples`` draws, a fixed ``seed``: deterministic) and taking percentiles of the pooled
      rate. It sees the spread between policies, but with few policies it has few distinct
      values and with one policy, or policies that all failed 0 times, it collapses to a point.
    """
    failed = np.atleast_2d(np.asarray(failed, dtype=bool))
    if failed.ndim != 2 or failed.size == 0:
        raise ValueError(
            f"failures are a (policies, episodes) array with at least one episode, got shape "
            f"{failed.shape}"
        )
    n_policies = failed.shape[0]
    per_policy = failed.mean(axis=1)
    total, count = failed.size, int(failed.sum())
    rate = count / total
    wilson = wilson_interval(count, total, confidence)
    if n_policies > 1:
        rng = np.random.default_rng(seed)
        picks = rng.integers(0, n_policies, size=(resamples, n_policies))
        # Every policy has the same number of episodes, so the pooled rate of a resample is the
        # mean of its policies' rates.
        means = per_policy[picks].mean(axis=1)
        alpha = (1 - confidence) / 2
        low, high = np.quantile(means, [alpha, 1 - alpha])
        bootstrap = (float(low), float(high))
    else:
        bootstrap = (rate, rate)
    interval = (min(wilson[0], bootstrap[0]), max(wilson[1], bootstrap[1]))
    return FailureSummary(
        rate=rate,
        interval=interval,
        wilson=wilson,
        bootstrap=bootstrap,
        per_policy=[float(r) for r in per_policy],
        failed=count,
        episodes=total,
    )


@dataclass
class Calibration:
    """The result of :func:`calibrate` on a baseline group.

    ``level`` is the level whose pooled failure rate ``failure_rate`` came closest to
    ``target`` among the probes; ``converged`` says whether it is within ``tolerance``.
    ``probes`` lists every ``(level, failure_rate)`` evaluated, in order; ``failed`` holds the
    baseline's ``(n_policies, episodes)`` failures at ``level`` (no need to run it again).
    """

    disturbance: str
    level: float
    failure_rate: float
    probes: list[tuple[float, float]]
    target: float
    tolerance: float
    converged: bool
    failed: np.ndarray | None = field(default=None, repr=False)
    push_rate: float | None = None
    unstable: np.ndarray | None = field(default=None, repr=False)  # which failed by blowing up

    def to_dict(self) -> dict[str, Any]:
        return {
            "disturbance": self.disturbance,
            "level": self.level,
            "failure_rate": self.failure_rate,
            "probes": [list(p) for p in self.probes],
            "target": self.target,
            "tolerance": self.tolerance,
            "converged": self.converged,
            "push_rate": self.push_rate,
        }


def check_calibration_options(
    *,
    target: float,
    tolerance: float,
    lo: float | None = None,
    hi: float | None = None,
    max_probes: int = 12,
    push_rate: float = PAPER_PUSH_RATE,
) -> None:
    """Raise :class:`~lowdim.params.ParamError` naming the first search argument that cannot
    work (before any work): :data:`TARGET`, :data:`TOLERANCE`, :data:`PROBES`, the push rate
    (:data:`lowdim.envs.disturbances.PUSH_RATE`) and the bracket (:data:`LEVEL`)."""
    check(TARGET, target)
    check(TOLERANCE, tolerance)
    check(PROBES, max_probes)
    check(PUSH_RATE, push_rate)
    for name, value in (("lo", lo), ("hi", hi)):
        if value is not None:
            check(LEVEL, value, name)
    if hi is not None and hi <= (lo or 0.0):
        raise ParamError(f"the bracket needs {{hi}} > {{lo}}, got lo={lo}, hi={hi}", ("hi", "lo"))


def calibrate(
    policies: Sequence[PolicyLike] | PolicyLike,
    env: str,
    disturbance: str,
    *,
    target: float = 0.2,
    tolerance: float = 0.05,
    profile: Profile | str | None = None,
    episodes: int = 10,
    steps: int = 10_000,
    seed: int = 0,
    push_rate: float = PAPER_PUSH_RATE,
    lo: float | None = None,
    hi: float | None = None,
    max_probes: int = 12,
    threads: int | None = None,
    on_probe: Callable[[int, float, np.ndarray], None] | None = None,
    push_body: str | None = None,
) -> Calibration:
    """Find the level of ``disturbance`` at which ``policies`` fail at rate ``target`` (paper
    Section 4). ``policies`` as in :func:`failures` (callables included), ``push_body`` too.

    The pooled failure rate of the group (:func:`failures`, common random numbers) is searched
    for ``|rate - target| <= tolerance`` by bracketing, deterministically:

    1. the bracket is ``[lo, hi]``, by default ``lo = 0`` and ``hi = 2 x`` Table 4's level
       (:data:`DEFAULT_LEVELS` for other systems), so the paper's level is the second probe;
    2. ``hi`` is probed, and while its rate is below ``target - tolerance`` the bracket moves
       up: ``lo = hi``, ``hi = 2 hi``;
    3. then bisection: the midpoint (geometric, ``sqrt(lo hi)``, once ``lo > 0``: levels span
       decades; ``hi / 2`` while ``lo = 0``) replaces ``lo`` when its rate is below target and
       ``hi`` when above;
    4. it stops at the first probe within ``tolerance``, or after ``max_probes`` probes.

    The result's ``level`` is the probe closest to target (``converged`` False when none was
    within tolerance: e.g. the baseline fails more than target even undisturbed, or cannot
    reach it below ``2 ** max_probes x hi``). With ``n`` policies x ``episodes`` the rate moves
    in steps of ``1 / (n episodes)``; a tolerance below half of that may be unreachable.

    ``on_probe(k, level, failed)`` is called after each probe (progress display). Raises
    ``ValueError`` up front for bad options, and when the profile's rule can never fail ``env``
    (HalfCheetah with rule ``termination``).
    """
    check_disturbance(disturbance)
    check_calibration_options(
        target=target, tolerance=tolerance, lo=lo, hi=hi, max_probes=max_probes, push_rate=push_rate
    )
    profile = get_profile(profile)
    check_can_fail(env, profile)
    policies = _as_policies(policies, env)
    lo = 0.0 if lo is None else float(lo)
    if hi is None:
        start = paper_level(env, disturbance) or DEFAULT_LEVELS[disturbance]
        hi = max(2.0 * start, 2.0 * lo) if lo > 0 else 2.0 * start
    hi = float(hi)

    probes: list[tuple[float, float]] = []
    seen: dict[float, np.ndarray] = {}
    blown: dict[float, np.ndarray] = {}

    def probe(level: float) -> float:
        if level not in seen:  # a level is never simulated twice (same seeds, same answer)
            try:
                blown_up: list[np.ndarray] = []
                seen[level] = failures(
                    policies,
                    env,
                    disturbance,
                    level,
                    profile=profile,
                    episodes=episodes,
                    steps=steps,
                    seed=seed,
                    push_rate=push_rate,
                    threads=threads,
                    unstable_out=blown_up,
                    push_body=push_body,
                )
                blown[level] = blown_up[0] if blown_up else np.zeros_like(seen[level])
            except ValueError as exc:
                where = f"calibrating {DISTURBANCE_NAMES[disturbance]} at {level:.6g}: "
                if isinstance(exc, ParamError | GymEnvError):
                    raise exc.prefixed(where) from None
                raise ValueError(f"{where}{exc}") from None
        rate = float(np.mean(seen[level]))
        probes.append((level, rate))
        if on_probe is not None:
            on_probe(len(probes), level, seen[level])
        return rate

    def close_enough(rate: float) -> bool:
        # A small allowance: 0.25 - 0.2 is 0.04999999999999999 or 0.05000000000000002.
        return abs(rate - target) <= tolerance + 1e-12

    rate = probe(hi)
    # Grow: the bracket's top must fail at least the target.
    while rate < target and not close_enough(rate) and len(probes) < max_probes:
        lo, hi = hi, hi * BRACKET_GROWTH
        rate = probe(hi)
    # Bisect: the last probe, at hi, failed more than target + tolerance (or probes ran out).
    while not close_enough(rate) and len(probes) < max_probes:
        mid = math.sqrt(lo * hi) if lo > 0 else hi / 2.0
        rate = probe(mid)
        if rate < target:
            lo = mid
        else:
            hi = mid
    best_level, best_rate = min(probes, key=lambda p: (abs(p[1] - target), p[0]))
    return Calibration(
        disturbance=disturbance,
        level=best_level,
        failure_rate=best_rate,
        probes=probes,
        target=float(target),
        tolerance=float(tolerance),
        converged=close_enough(best_rate),
        failed=seen[best_level],
        push_rate=float(push_rate) if DISTURBANCE_REGISTRY[disturbance].needs_torso else None,
        unstable=blown[best_level],
    )

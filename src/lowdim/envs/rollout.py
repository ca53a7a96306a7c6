"""Closed-loop rollouts of many linear policies at once, one policy per simulation.

ARS (paper, Section 3; Mania et al. 2018) evaluates hundreds of perturbed linear policies per
epoch. Here policy ``p`` drives simulation ``p`` of a :class:`~lowdim.envs.BatchEnv`, and the
actions of all of them are one vectorised expression per control step,

    action[p] = clip(W[p] @ ((obs_seen[p] - mean[p]) / std[p]) + b[p], low, high)  (+ noise),

computed with ``np.einsum`` into a preallocated buffer, ``[low, high]`` the actuators' control
range (Gymnasium's action space: ``[-1, 1]``, Humanoid ``[-0.4, 0.4]``). The loop below is the
whole inner loop of training: every array it touches is allocated before it starts (recorded
states included), and simulations that terminate stop stepping unless
``continue_after_termination``.

:func:`rollout_callable` runs the same loop with any policy given as a function ``act(obs) ->
actions`` (a Stable-Baselines3 or PyTorch policy measured with the paper's protocol,
Sections 3.4 and 4). Once per control step ``act`` gets a fresh copy of every simulation's
(noisy, under observation noise) observation, ``(nsim, obs_dim)`` float64, unnormalised, and
returns ``(nsim, act_dim)`` real finite actions, checked every step; they then take the place of
``W z + b`` above (clipped, action noise, as for a linear policy). The linear path is untouched
by it: the same operations on the same buffers, the same random numbers.
:func:`rollout_network` runs it with a batched network lowdim computes itself (random search
over a network's parameters), without the callable's per-step copy and checks.

Three switches reproduce what the paper's authors' released code did where it differs from the
expression above; each defaults to lowdim's behaviour:

- ``clip_actions=False`` (item 3): step with the unclipped ``W z + b``. MuJoCo still clamps the
  control to its range (the actuators are ``ctrllimited``), so the motion is the same, but the
  reward's control cost is charged on the unclipped action, as Gymnasium charges what it is
  given. The authors trained so.
- ``action_noise_before_clip=True`` (item 4): add the action noise to ``W z + b``, then clip
  (lowdim: clip, then add, and the noisy action may leave ``[low, high]``).
- ``record_noisy_obs=True`` (item 5): the recorded states (what dimensions are measured on) are
  the noisy observations the policy saw, not the true ones.
- ``returns_past_termination=True`` (item 9, with ``continue_after_termination``): a return sums
  the rewards of all ``return_steps`` steps, as the authors' evaluation loops ignored ``done``.

Held pushes (item 6) are ``Push(..., hold=True)``, see :mod:`lowdim.envs.disturbances`.
None of the switches changes which random numbers are drawn, nor when.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lowdim.envs.batch_env import BatchEnv
from lowdim.envs.disturbances import Pusher, add_gaussian
from lowdim.envs.physics import env_physics
from lowdim.envs.rollout_common import Rollout, RolloutOptions, action_bounds, start_rollout


def rollout(
    env: BatchEnv,
    W: np.ndarray,
    b: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    options: RolloutOptions | None = None,
    *,
    rng: np.random.Generator,
    **changes: Any,
) -> Rollout:
    """Run policy ``p`` on simulation ``p`` of ``env`` for ``steps`` control steps.

    The options are a :class:`~lowdim.envs.rollout_common.RolloutOptions` (``options``, passed
    whole), changed by any of its fields given by name (``steps=...``, ``record_states=...``):
    ``rollout(env, W, b, mean, std, steps=1000, rng=rng)`` and ``rollout(env, W, b, mean,
    std, RolloutOptions(steps=1000), rng=rng)`` are the same rollout.

    ``W`` ``(P, act, obs)``, ``b`` ``(P, act)``, ``mean``/``std`` ``(P, obs)`` with ``P ==
    env.nsim``, or one unbatched policy for all. The env is reset with Gymnasium's reset noise
    from ``rng`` (or started at ``init_qpos``/``init_qvel``); the same ``rng`` then draws the
    disturbances in the order documented in :mod:`lowdim.envs.disturbances` (on a warp env
    the whole rollout runs on the device, which draws them from one seed that ``rng`` gives:
    :mod:`lowdim.envs.warp_rollout`). A return is Gymnasium's episode return: rewards up to the
    first termination (its step included) within the first ``return_steps`` (default
    ``steps``) steps. ``states[:, t]`` is the noise-free
    observation the policy acted on at step ``t`` (with ``record_noisy_obs``: that observation
    plus its noise, as the policy saw it; the authors' code); rows after
    termination are NaN unless ``continue_after_termination``, with which terminated
    simulations keep stepping (the authors' long rollouts did).

    A simulation that blows up (:attr:`BatchEnv.unstable`: MuJoCo reset it, or its state left
    finite range) stops there, whatever ``continue_after_termination``: it earns nothing from
    that step on, its length ends at that step, its later rows are NaN, its ``final_x`` is NaN
    and ``unstable`` marks it (a failure; ``terminated`` stays Gymnasium's flag).

    The action is ``W z + b`` clipped to ``[low, high]`` (:func:`action_bounds`), then action
    noise is added; MuJoCo clamps the noisy action to the control range and the control cost is
    charged on it, as Gymnasium would. ``action_noise_before_clip`` adds the noise first, then
    clips (the authors' code, item 4). ``clip_actions=False`` does not clip at all: the env gets
    the (noisy) ``W z + b``, MuJoCo clamps it, and the control cost is charged on the unclipped
    value (the authors' training, item 3).
    """
    P, n_act, n_obs = env.nsim, env.act_dim, env.obs_dim
    W = _policy_part(W, (P, n_act, n_obs), "W")
    b = _policy_part(b, (P, n_act), "b")
    mean = _policy_part(mean, (P, n_obs), "mean")
    std = _policy_part(std, (P, n_obs), "std")
    if not (std > 0).all():
        raise ValueError("std must be > 0 everywhere (it divides the observation)")
    options = RolloutOptions.of(options, **changes)
    whole = env_physics(env).rollout  # a back end that runs the rollout itself (on its device)
    if whole is not None:
        return whole(env, W, b, mean, std, options, rng=rng)
    z = np.zeros((P, n_obs))

    def linear(observed: np.ndarray, actions: np.ndarray) -> None:  # W z + b into actions
        np.subtract(observed, mean, out=z)
        np.divide(z, std, out=z)
        np.einsum("pao,po->pa", W, z, out=actions)
        actions += b

    return _closed_loop(env, linear, options, rng)


def rollout_callable(
    env: BatchEnv,
    act: Callable[[np.ndarray], Any],
    options: RolloutOptions | None = None,
    *,
    rng: np.random.Generator,
    **changes: Any,
) -> Rollout:
    """:func:`rollout` with the policy ``act(obs) -> actions`` driving every simulation (any
    policy measured by the paper's protocol, Sections 3.4 and 4).

    ``options``, ``rng`` and ``changes`` as for :func:`rollout` (``steps``, ``action_std``,
    ``obs_std``, ``push``, ...), with the same meaning, random numbers and results. Each
    control step ``act`` is called once, with a fresh ``(env.nsim, env.obs_dim)``
    float64 copy of the observations of every simulation (terminated ones included, their state
    frozen): the noisy ones under ``obs_std``, never normalised (that is ``act``'s business). It
    must return ``(env.nsim, env.act_dim)`` finite real numbers (any array-like, float32 or a
    CPU tensor included), which are then clipped to ``[low, high]`` and disturbed as ``W z + b`` is
    (``clip_actions``, ``action_noise_before_clip``). Anything else is a ``TypeError`` (not an
    array of real numbers) or ``ValueError`` (shape, NaN or inf) that says what ``act`` returned
    at which step; an exception from the first call (typically a policy made for another
    environment's observations) comes back as a ``ValueError`` naming the environment, chained
    to the original. ``act`` is called on the whole batch at once, so its results (and these)
    do not depend on ``env.nthread``.
    """
    if not callable(act):
        raise TypeError(f"act must be a callable act(obs) -> actions, got {type(act).__name__}")
    options = RolloutOptions.of(options, **changes)
    return _closed_loop(env, _checked_act(act, env), options, rng)


def rollout_network(
    env: BatchEnv,
    actions_into: Callable[[np.ndarray, np.ndarray], None],
    options: RolloutOptions | None = None,
    *,
    rng: np.random.Generator,
    **changes: Any,
) -> Rollout:
    """:func:`rollout` with ``actions_into(observed, actions)`` writing every simulation's
    actions (before clipping and noise) into the loop's ``(env.nsim, env.act_dim)`` buffer: a
    batched network of lowdim's own (:meth:`lowdim.deep.MLPBatch.forward_into`, random
    search's perturbed copies). Unlike :func:`rollout_callable` nothing is copied or checked per
    step: ``actions_into`` must leave ``observed`` (the env's live buffer) unchanged and write
    finite actions of the right shape. ``options``, ``rng`` and ``changes`` as for
    :func:`rollout`, with the same random numbers. The host loop only: a back end that runs
    whole rollouts on its device (``warp``) runs linear policies, not this."""
    if not callable(actions_into):
        raise TypeError(f"actions_into must be callable, got {type(actions_into).__name__}")
    if env_physics(env).rollout is not None:
        raise ValueError(
            "a batched network runs on the host loop (the mujoco.batch back end); this "
            "environment's back end runs whole rollouts on its device"
        )
    options = RolloutOptions.of(options, **changes)
    return _closed_loop(env, actions_into, options, rng)


def _checked_act(
    act: Callable[[np.ndarray], Any], env: BatchEnv
) -> Callable[[np.ndarray, np.ndarray], None]:
    """``act`` as the loop's ``actions_into(observed, actions)``, checking what it returns."""
    shape, name, step = (env.nsim, env.act_dim), env.spec.name, 0

    def actions_into(observed: np.ndarray, actions: np.ndarray) -> None:
        nonlocal step
        obs = observed.copy()  # act may keep or change it; the env's buffers stay the env's
        try:
            returned = act(obs)
        except Exception as exc:
            if step:
                raise
            raise ValueError(
                f"act failed on its first observations, shape {obs.shape} from {name} "
                f"(obs_dim {env.obs_dim}, act_dim {env.act_dim}): {type(exc).__name__}: {exc}; "
                f"is it a policy for {name}?"
            ) from exc
        np.copyto(actions, _checked_actions(returned, shape, step, name))
        step += 1

    return actions_into


def _checked_actions(returned: Any, shape: tuple[int, int], step: int, name: str) -> np.ndarray:
    """What ``act`` returned at ``step``, as a real finite array of ``shape``, or an error."""
    n, n_act = shape
    at = f"at step {step}"
    try:
        array = np.asarray(returned)
    except Exception as exc:  # e.g. a CUDA tensor
        raise TypeError(
            f"act returned {type(returned).__name__} {at}, which numpy cannot read ({exc}); "
            f"return a numpy array of shape {shape}"
        ) from None
    if array.dtype.kind not in "fiu":
        raise TypeError(
            f"act returned an array of dtype {array.dtype} {at}; expected real numbers, "
            f"shape {shape}"
        )
    if array.shape != shape:
        raise ValueError(
            f"act returned shape {array.shape} for {n} observations {at}; expected {shape} "
            f"({n} observations x act_dim {n_act} of {name})"
        )
    bad = np.flatnonzero(~np.isfinite(array).all(axis=1))
    if bad.size:
        rows = bad[:5].tolist()
        raise ValueError(
            f"act returned NaN or inf {at} for observation{'s' if bad.size > 1 else ''} "
            f"{rows}{' ...' if bad.size > 5 else ''}; actions must be finite"
        )
    return array


def _closed_loop(
    env: BatchEnv,
    actions_into: Callable[[np.ndarray, np.ndarray], None],
    options: RolloutOptions,
    rng: np.random.Generator,
) -> Rollout:
    """The loop of :func:`rollout`; ``actions_into(observed, actions)`` writes the policy's
    actions (before clipping and action noise) into ``actions``."""
    P, n_act, n_obs = env.nsim, env.act_dim, env.obs_dim
    o, rng = start_rollout(env, options, rng)
    steps, return_steps, action_std, obs_std = o.steps, o.return_steps, o.action_std, o.obs_std
    record_states, push, record_noisy_obs = o.record_states, o.push, o.record_noisy_obs
    continue_after_termination, clip_actions = o.continue_after_termination, o.clip_actions
    action_noise_before_clip, returns_past_termination = (
        o.action_noise_before_clip,
        o.returns_past_termination,
    )

    obs, reward, terminated = env._obs, env._reward, env._terminated  # live env buffers
    seen, obs_noise = np.zeros((P, n_obs)), np.zeros((P, n_obs))
    actions, action_noise = np.zeros((P, n_act)), np.zeros((P, n_act))
    states = np.full((P, steps, n_obs), np.nan) if record_states else None
    recorded = seen if record_noisy_obs and obs_std else obs  # the buffer states copies from
    returns, lengths = np.zeros(P), np.full(P, steps, dtype=np.int64)
    alive, newly_terminated = np.ones(P, dtype=bool), np.zeros(P, dtype=bool)
    paid = np.ones(P, dtype=bool) if returns_past_termination else alive  # who earns rewards
    unstable, seen_unstable, n_unstable = env._unstable, np.zeros(P, dtype=bool), 0  # live, own
    rows_end, taken = np.full(P, steps, dtype=np.int64), 0  # rows_end: first row not a state
    pusher = None if push is None else Pusher(push, env.xfrc_applied, env.torso_id)
    stop = not continue_after_termination
    low, high = action_bounds(env)
    noise_first = bool(action_std) and action_noise_before_clip  # noise on W z + b (authors)
    noise_last = bool(action_std) and not action_noise_before_clip  # noise on the clipped action

    for t in range(steps):
        observed = add_gaussian(obs, obs_std, rng, obs_noise, out=seen) if obs_std else obs
        if states is not None:
            states[:, t] = recorded
        actions_into(observed, actions)  # W z + b, or what act returned
        if noise_first:
            add_gaussian(actions, action_std, rng, action_noise, out=actions)
        if clip_actions:
            np.clip(actions, low, high, out=actions)
        if noise_last:
            add_gaussian(actions, action_std, rng, action_noise, out=actions)
        if pusher is not None:
            pusher.draw(rng)
        taken += env._n_active
        env._advance(actions, stop_terminated=stop, stop_unstable=True)  # unstable: reward 0
        if t < return_steps:  # return_steps > steps counts to the end
            np.add(returns, reward, out=returns, where=paid)
        np.logical_and(terminated, alive, out=newly_terminated)
        if env._n_unstable:  # rare: a blown-up simulation stops, and its health means nothing
            newly_terminated &= ~unstable
            if env._n_unstable > n_unstable:
                n_unstable, new = env._n_unstable, unstable & ~seen_unstable
                seen_unstable |= new
                rows_end[new] = t + 1
                lengths[new & alive] = t + 1
        if newly_terminated.any():  # rare: at most once per simulation
            lengths[newly_terminated] = t + 1
            alive ^= newly_terminated
        if not env._n_active:
            break

    if states is not None:
        end = lengths if stop else rows_end
        for p in np.flatnonzero(end < steps):
            states[p, end[p] :] = np.nan
    final_x = env.x_position
    final_x[seen_unstable] = np.nan
    return Rollout(
        returns=returns,
        lengths=lengths,
        terminated=~alive,
        states=states,
        final_x=final_x,
        steps_taken=taken,
        unstable=seen_unstable if n_unstable else None,
    )


def _policy_part(value: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``value`` as a contiguous float64 array of ``shape`` (an unbatched one is broadcast)."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a numeric array of shape {shape}") from None
    if array.shape not in (shape, shape[1:]):
        raise ValueError(
            f"{what} must have shape {shape} (one per simulation) or {shape[1:]}, got {array.shape}"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"{what} contains NaN or inf")
    return np.ascontiguousarray(np.broadcast_to(array, shape))

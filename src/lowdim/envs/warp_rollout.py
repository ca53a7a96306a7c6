"""Training rollouts wholly on the device: MuJoCo Warp physics and the task in Warp kernels.

ARS's training rollouts (no noise, no pushes, stop at termination) are nearly all of the
paper's env-steps. On :mod:`lowdim.envs.warp_physics` they need not come back to the host
every control step: per step, one kernel computes each world's observation (``qpos[skip:]``,
``qvel`` clipped as the task says), records it, and writes the linear policy's action

    ctrl = clip(W[p] @ ((obs - mean[p]) / std[p]) + b[p], low, high)

into the world's controls; MuJoCo Warp takes ``frame_skip`` steps; a second kernel adds
Gymnasium's reward terms (``forward_reward + healthy_reward - ctrl_cost``), checks health and
stability, and ends the worlds that terminated (their length, final x; a blown-up world is
reset to the initial state, as MuJoCo does, and counts as failed). Only the returns, lengths,
flags and recorded states come back, once, at the end. The numbers are float32 throughout, so
a rollout here is close to, not equal to, the host-semantics rollout on the same physics
(tested as such); a run trained on ``physics="warp"`` uses this path for every training epoch,
so its results are the same wherever it is resumed or batched with other runs.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np


def device_rollout_supported(env: Any, **options: Any) -> bool:
    """Whether :func:`lowdim.envs.rollout`'s call can run here: a warp env, no noise, no
    pushes, stopping at termination, returns over all steps (what ARS training asks)."""
    if getattr(env, "physics", "mujoco") != "warp":
        return False
    return (
        not options.get("action_std")
        and not options.get("obs_std")
        and options.get("push") is None
        and not options.get("continue_after_termination")
        and options.get("return_steps") in (None, options.get("steps", 1000))
    )


@cache
def _kernels():
    """The two kernels, compiled once per process (Warp caches them on disk)."""
    import warp as wp

    @wp.kernel
    def act(
        qpos: wp.array2d(dtype=float),
        qvel: wp.array2d(dtype=float),
        W: wp.array3d(dtype=float),
        b: wp.array2d(dtype=float),
        mean: wp.array2d(dtype=float),
        std: wp.array2d(dtype=float),
        low: wp.array(dtype=float),
        high: wp.array(dtype=float),
        active: wp.array(dtype=int),
        t: int,
        skip: int,
        clip_qvel: float,
        clip_actions: int,
        record: int,
        states: wp.array3d(dtype=float),
        obs: wp.array2d(dtype=float),
        ctrl: wp.array2d(dtype=float),
        ctrl_cost: wp.array(dtype=float),
        x_before: wp.array(dtype=float),
    ):
        p = wp.tid()
        if active[p] == 0:
            for a in range(ctrl.shape[1]):
                ctrl[p, a] = 0.0  # at rest: the world is not read any more
            return
        n_pos = qpos.shape[1] - skip
        for i in range(n_pos):
            obs[p, i] = qpos[p, i + skip]
        for i in range(qvel.shape[1]):
            v = float(qvel[p, i])
            if clip_qvel > 0.0:
                v = wp.clamp(v, -clip_qvel, clip_qvel)
            obs[p, n_pos + i] = v
        if record != 0:
            for i in range(obs.shape[1]):
                states[p, t, i] = obs[p, i]
        squares = float(0.0)  # noqa: UP018 (Warp: a variable a loop changes is typed)
        for a in range(ctrl.shape[1]):
            total = float(b[p, a])
            for i in range(obs.shape[1]):
                total += W[p, a, i] * ((obs[p, i] - mean[p, i]) / std[p, i])
            if clip_actions != 0:
                total = wp.clamp(total, low[a], high[a])
            ctrl[p, a] = total  # MuJoCo clamps an unclipped one to the control range
            squares += total * total
        ctrl_cost[p] = squares
        x_before[p] = qpos[p, 0]

    @wp.kernel
    def score(
        qpos: wp.array2d(dtype=float),
        qvel: wp.array2d(dtype=float),
        qpos0: wp.array(dtype=float),
        overflow: wp.array(dtype=int),
        badqacc: int,
        t: int,
        dt: float,
        forward_weight: float,
        ctrl_weight: float,
        healthy_reward: float,
        every_step: int,
        terminates: int,
        z_range: wp.vec2,
        angle_range: wp.vec2,
        state_range: wp.vec2,
        check_state: int,
        ctrl_cost: wp.array(dtype=float),
        x_before: wp.array(dtype=float),
        active: wp.array(dtype=int),
        returns: wp.array(dtype=float),
        lengths: wp.array(dtype=int),
        terminated: wp.array(dtype=int),
        unstable: wp.array(dtype=int),
        final_x: wp.array(dtype=float),
        frozen_qpos: wp.array2d(dtype=float),
        frozen_qvel: wp.array2d(dtype=float),
    ):
        p = wp.tid()
        if active[p] == 0:
            return
        bad = bool((overflow[p] & badqacc) != 0)
        for i in range(qpos.shape[1]):
            if not (wp.abs(qpos[p, i]) <= 1.0e10):  # mjMAXVAL; NaN compares False
                bad = True
        for i in range(qvel.shape[1]):
            if not (wp.abs(qvel[p, i]) <= 1.0e10):
                bad = True
        if bad:  # earns nothing from this step on; reset as MuJoCo would, and ended
            unstable[p] = 1
            active[p] = 0
            lengths[p] = t + 1
            final_x[p] = wp.nan
            for i in range(qpos.shape[1]):
                qpos[p, i] = qpos0[i]
            for i in range(qvel.shape[1]):
                qvel[p, i] = 0.0
            return
        healthy = bool(True)  # noqa: UP018 (Warp: a variable a loop changes is typed)
        if terminates != 0:
            z = qpos[p, 1]
            angle = qpos[p, 2]
            healthy = z > z_range[0] and z < z_range[1]
            healthy = healthy and angle > angle_range[0] and angle < angle_range[1]
            if check_state != 0:
                for i in range(2, qpos.shape[1]):
                    v = qpos[p, i]
                    healthy = healthy and v > state_range[0] and v < state_range[1]
                for i in range(qvel.shape[1]):
                    v = qvel[p, i]
                    healthy = healthy and v > state_range[0] and v < state_range[1]
        reward = float(forward_weight * ((qpos[p, 0] - x_before[p]) / dt))
        if terminates != 0:
            if every_step != 0 or healthy:
                reward += healthy_reward
        reward -= ctrl_weight * ctrl_cost[p]
        returns[p] += reward
        if not healthy:  # ended: its state kept for the host, the world rests from here on
            terminated[p] = 1
            active[p] = 0
            lengths[p] = t + 1
            final_x[p] = qpos[p, 0]
            for i in range(qpos.shape[1]):
                frozen_qpos[p, i] = qpos[p, i]
                qpos[p, i] = qpos0[i]
            for i in range(qvel.shape[1]):
                frozen_qvel[p, i] = qvel[p, i]
                qvel[p, i] = 0.0

    return act, score


def device_rollout(
    env: Any,
    W: np.ndarray,
    b: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    *,
    steps: int,
    rng: np.random.Generator,
    record_states: bool = False,
    init_qpos: np.ndarray | None = None,
    init_qvel: np.ndarray | None = None,
    clip_actions: bool = True,
    check_every: int = 16,
) -> Any:
    """:func:`lowdim.envs.rollout` of a warp env on the device (module docstring): ``W``,
    ``b``, ``mean``, ``std`` already one per simulation, float64 (checked by ``rollout``).
    The reset noise is drawn on the host from ``rng`` as :meth:`BatchEnv.reset` draws it;
    every ``check_every`` steps the host asks whether any world is still running."""
    import warp as wp

    from lowdim.envs.rollout import Rollout, action_bounds

    if init_qpos is None:
        env.reset(rng)
    else:
        env.set_state(init_qpos, init_qvel)
    batch, spec = env.batch, env.spec
    P, n_obs, n_act = env.nsim, env.obs_dim, env.act_dim
    act, score = _kernels()
    low, high = action_bounds(env)
    with wp.ScopedDevice(batch.device):
        data = batch._data
        batch._upload(None)  # the start state (and zero controls) on the device

        def put(values: Any, shape: tuple[int, ...], dtype: Any = np.float32) -> Any:
            return wp.array(np.ascontiguousarray(np.broadcast_to(values, shape), dtype=dtype))

        f32 = (put(W, (P, n_act, n_obs)), put(b, (P, n_act)), put(mean, (P, n_obs)))
        std_d = put(std, (P, n_obs))
        low_d, high_d = put(low, (n_act,)), put(high, (n_act,))
        active = put(1, (P,), np.int32)
        states = wp.zeros((P, steps, n_obs) if record_states else (1, 1, 1), dtype=float)
        obs, ctrl_cost, x_before = wp.zeros((P, n_obs)), wp.zeros(P), wp.zeros(P)
        returns, final_x = wp.zeros(P), wp.zeros(P)
        lengths = put(steps, (P,), np.int32)
        terminated, unstable = wp.zeros(P, dtype=int), wp.zeros(P, dtype=int)
        qpos0 = put(env.model.qpos0, (env.model.nq,))
        frozen_qpos, frozen_qvel = wp.zeros_like(data.qpos), wp.zeros_like(data.qvel)
        clip_qvel = float(spec.obs_qvel_clip or 0.0)
        z_range = wp.vec2(*(spec.healthy_z_range or (0.0, 0.0)))
        angle_range = wp.vec2(*(spec.healthy_angle_range or (0.0, 0.0)))
        state_range = wp.vec2(*(spec.healthy_state_range or (0.0, 0.0)))
        badqacc = batch._badqacc_bit
        for t in range(steps):
            wp.launch(
                act,
                dim=P,
                inputs=[data.qpos, data.qvel, *f32, std_d, low_d, high_d, active, t,
                        spec.obs_skip_qpos, clip_qvel, int(clip_actions), int(record_states)],
                outputs=[states, obs, data.ctrl, ctrl_cost, x_before],
            )  # fmt: skip
            data.overflow.zero_()
            for _ in range(spec.frame_skip):
                batch._mjw.step(batch._model, data)
            wp.launch(
                score,
                dim=P,
                inputs=[data.qpos, data.qvel, qpos0, data.overflow, badqacc, t, spec.dt,
                        spec.forward_reward_weight, spec.ctrl_cost_weight, spec.healthy_reward,
                        int(spec.healthy_reward_every_step), int(spec.terminates), z_range,
                        angle_range, state_range, int(spec.healthy_state_range is not None),
                        ctrl_cost, x_before, active],
                outputs=[returns, lengths, terminated, unstable, final_x, frozen_qpos, frozen_qvel],
            )  # fmt: skip
            if (t + 1) % check_every == 0 and not active.numpy().any():
                break
        alive = active.numpy().astype(bool)
        qpos = data.qpos.numpy()
        x_end = final_x.numpy().astype(np.float64)
        x_end[alive] = qpos[alive, 0]
        lengths_h = lengths.numpy().astype(np.int64)
        recorded = None
        if record_states:
            recorded = states.numpy().astype(np.float64)
            for p in np.flatnonzero(lengths_h < steps):
                recorded[p, lengths_h[p] :] = np.nan
        unstable_h = unstable.numpy().astype(bool)
        terminated_h = terminated.numpy().astype(bool)
        # the host rows as on the host path: running worlds as they are, terminated ones as
        # they ended (frozen), blown-up ones reset to the initial state
        qvel = data.qvel.numpy()
        qpos[terminated_h], qvel[terminated_h] = (
            frozen_qpos.numpy()[terminated_h],
            frozen_qvel.numpy()[terminated_h],
        )
        batch._host["qpos"][...] = qpos
        batch._host["qvel"][...] = qvel
    env.set_active(alive)  # the ended worlds leave env.active, as on the host path
    env._unstable[...] = unstable_h
    env._n_unstable = int(unstable_h.sum())
    env._observe()
    return Rollout(
        returns=returns.numpy().astype(np.float64),
        lengths=lengths_h,
        terminated=terminated_h,
        states=recorded,
        final_x=x_end,
        steps_taken=int(lengths_h.sum()),
        unstable=unstable_h if unstable_h.any() else None,
    )

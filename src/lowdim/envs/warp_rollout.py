"""Rollouts of linear policies wholly on the device: MuJoCo Warp physics, the task, the policy
and the disturbances in Warp kernels.

A :func:`lowdim.envs.rollout` of an env with ``physics="warp"`` runs here, whatever its
options: ARS's training rollouts (no noise, no pushes, stop at termination; nearly all of the
paper's env-steps) and the robustness protocol's (action and observation noise, pushes, long
rollouts past termination, returns over the first ``return_steps``, the authors' switches).
Nothing comes back to the host during the rollout. Per control step, one kernel (``act``)
computes each world's observation (``qpos[skip:]``, ``qvel`` clipped as the task says), the
noisy one the policy sees, records one of them, writes the linear policy's action

    ctrl = clip(W[p] @ ((seen - mean[p]) / std[p]) + b[p], low, high)  (+ action noise)

into the world's controls and draws its push into the torso's ``xfrc_applied``; MuJoCo Warp
takes ``frame_skip`` steps; a second kernel (``score``) adds Gymnasium's reward terms
(``forward_reward + healthy_reward - ctrl_cost``) to the return while it counts, checks health
and stability, and ends the worlds that stop (their length, final x; a terminated world's state
is kept for the host; a blown-up world is reset to the initial state, as MuJoCo does, and counts
as failed). Only the returns, lengths, flags, recorded states and final rows come back, once, at
the end. The semantics are those of :func:`lowdim.envs.rollout._closed_loop` option for option
(tested against it); :func:`lowdim.envs.rollout_callable` (a Python policy) stays on the host.

Random numbers. Reset noise is drawn on the host from the caller's generator, as
:meth:`BatchEnv.reset` draws it. The disturbances are drawn on the device: after the reset,
when any disturbance is on, ONE seed ``rng.integers(2**31)`` is drawn from the caller's
generator (with none on, nothing is drawn, as on the host), and every number derives from it
with Warp's counter-based generator (``wp.rand_init``, a PCG hash of 32 bits)::

    key[p] = randi(rand_init(seed, p))                 # world p's own key
    stream(t, p, kind) = rand_init(key[p], 3 t + kind)  # kind 0: observation noise,
                                                        # 1: action noise, 2: push

and within a stream the draws are taken in order (observation entries, actuators; for a push
its chance, then its angle). A number is thus a function of (seed, step, world, draw) only: a
world's disturbances do not depend on the other worlds, the batch size, which worlds are still
running, nor on which other disturbances are on; the same seed gives the same rollout bit for
bit. The stream is not the host's (``numpy``'s generator, in the order documented in
:mod:`lowdim.envs.disturbances`), so a rollout here equals a host rollout in distribution only
(tested as such), as its float32 physics does. Two limits of 32 bits, both far below the
statistics' resolution: a stream starts from one 32-bit state, so among the 12 million streams
of 4,096 worlds x 1,000 steps about 0.14% start where another does (the same noise vector or
push draw twice); and a push's chance is a float32 uniform, so a rate is resolved to 2^-24
(a rate below ~1e-6 is pushed more often than asked). Returns sum float32 rewards, ~1e-2
over 1,000 steps, against float32 physics that moves them far more. The numbers are float32
throughout, so even without disturbances a rollout here is close to, not equal to, the
host-semantics rollout on the same physics. A run trained on ``physics="warp"`` uses this
path for every training epoch, so its results are the same wherever it is resumed or batched
with other runs.
"""

# no `from __future__ import annotations`: Warp reads the structs' and kernels' annotations
# as objects (``wp.vec2``, ``Task``), which a string would hide in this module's closures
from functools import cache
from typing import Any

import numpy as np


@cache
def _kernels():
    """The structs and two kernels, compiled once per process (Warp caches them on disk)."""
    import warp as wp

    @wp.struct
    class Task:  # the task's constants (its EnvSpec), as the kernels read them
        skip: int
        clip_qvel: float
        torso: int
        dt: float
        forward_weight: float
        ctrl_weight: float
        healthy_reward: float
        every_step: int
        terminates: int
        z_range: wp.vec2
        angle_range: wp.vec2
        state_range: wp.vec2
        check_state: int
        badqacc: int

    @wp.struct
    class Options:  # rollout()'s options
        clip_actions: int
        record: int
        record_noisy: int
        stop: int  # stop at termination (not continue_after_termination)
        return_steps: int
        past: int  # returns_past_termination
        seed: int
        obs_std: float
        action_std: float
        noise_first: int  # action_noise_before_clip
        push: int
        push_rate: float
        push_magnitude: float
        push_hold: int

    @wp.func
    def stream(seed: int, t: int, p: int, kind: int):
        """World ``p``'s random stream of step ``t`` for ``kind`` (module docstring)."""
        key = wp.rand_init(seed, p)
        return wp.rand_init(wp.randi(key), 3 * t + kind)

    @wp.func
    def observe(
        qpos: wp.array2d(dtype=float),
        qvel: wp.array2d(dtype=float),
        p: int,
        task: Task,
        obs: wp.array2d(dtype=float),
    ):
        n_pos = qpos.shape[1] - task.skip
        for i in range(n_pos):
            obs[p, i] = qpos[p, i + task.skip]
        for i in range(qvel.shape[1]):
            v = float(qvel[p, i])
            if task.clip_qvel > 0.0:
                v = wp.clamp(v, -task.clip_qvel, task.clip_qvel)
            obs[p, n_pos + i] = v

    @wp.func
    def see(
        obs: wp.array2d(dtype=float), p: int, t: int, opts: Options, seen: wp.array2d(dtype=float)
    ):
        """The observation the policy sees: the true one plus observation noise."""
        state = stream(opts.seed, t, p, 0)
        for i in range(obs.shape[1]):
            noise = float(0.0)  # noqa: UP018 (Warp: a variable an if changes is typed)
            if opts.obs_std > 0.0:
                noise = opts.obs_std * wp.randn(state)
            seen[p, i] = obs[p, i] + noise

    @wp.func
    def control(
        W: wp.array3d(dtype=float),
        b: wp.array2d(dtype=float),
        mean: wp.array2d(dtype=float),
        std: wp.array2d(dtype=float),
        low: wp.array(dtype=float),
        high: wp.array(dtype=float),
        seen: wp.array2d(dtype=float),
        p: int,
        t: int,
        opts: Options,
        ctrl: wp.array2d(dtype=float),
    ):
        """The action into ``ctrl`` (MuJoCo clamps an unclipped or noisy one to the control
        range); returns the sum of its squares, which the control cost charges."""
        state = stream(opts.seed, t, p, 1)
        squares = float(0.0)  # noqa: UP018 (Warp: a variable a loop changes is typed)
        for a in range(ctrl.shape[1]):
            u = float(b[p, a])
            for i in range(seen.shape[1]):
                u += W[p, a, i] * ((seen[p, i] - mean[p, i]) / std[p, i])
            noise = float(0.0)  # noqa: UP018
            if opts.action_std > 0.0:
                noise = opts.action_std * wp.randn(state)
            if opts.noise_first != 0:  # the authors' order: noise on W z + b, then clip
                u += noise
                noise = 0.0
            if opts.clip_actions != 0:
                u = wp.clamp(u, low[a], high[a])
            u += noise
            ctrl[p, a] = u
            squares += u * u
        return squares

    @wp.func
    def push(
        p: int,
        t: int,
        task: Task,
        opts: Options,
        force: wp.array(dtype=wp.vec2),
        xfrc: wp.array2d(dtype=wp.spatial_vector),
    ):
        """This step's push (:class:`~lowdim.envs.disturbances.Pusher`'s rule): with chance
        ``rate`` a force of ``magnitude`` at a uniform angle in the x-z plane; else none, or,
        held, the last one. ``force`` keeps each world's (x, z) force between steps."""
        state = stream(opts.seed, t, p, 2)
        chance = wp.randf(state)
        angle = wp.randf(state) * 2.0 * wp.pi
        f = force[p]
        if chance < opts.push_rate:
            f = opts.push_magnitude * wp.vec2(wp.cos(angle), wp.sin(angle))
        elif opts.push_hold == 0:
            f = wp.vec2(0.0, 0.0)
        force[p] = f
        xfrc[p, task.torso] = wp.spatial_vector(f[0], 0.0, f[1], 0.0, 0.0, 0.0)  # world frame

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
        task: Task,
        opts: Options,
        states: wp.array3d(dtype=float),
        obs: wp.array2d(dtype=float),
        seen: wp.array2d(dtype=float),
        ctrl: wp.array2d(dtype=float),
        ctrl_cost: wp.array(dtype=float),
        x_before: wp.array(dtype=float),
        force: wp.array(dtype=wp.vec2),
        xfrc: wp.array2d(dtype=wp.spatial_vector),
    ):
        p = wp.tid()
        if active[p] == 0:  # at rest from the initial state, unforced: not read any more
            for a in range(ctrl.shape[1]):
                ctrl[p, a] = 0.0
            if opts.push != 0:
                xfrc[p, task.torso] = wp.spatial_vector()
            return
        observe(qpos, qvel, p, task, obs)
        see(obs, p, t, opts, seen)
        if opts.record != 0:
            for i in range(obs.shape[1]):
                if opts.record_noisy != 0:
                    states[p, t, i] = seen[p, i]
                else:
                    states[p, t, i] = obs[p, i]
        ctrl_cost[p] = control(W, b, mean, std, low, high, seen, p, t, opts, ctrl)
        if opts.push != 0:
            push(p, t, task, opts, force, xfrc)
        x_before[p] = qpos[p, 0]

    @wp.func
    def blew_up(qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float), bad_acc: int, p: int):
        """MuJoCo's instability: a bad acceleration, or a state beyond mjMAXVAL or NaN."""
        bad = bool(bad_acc != 0)
        for i in range(qpos.shape[1]):
            if not (wp.abs(qpos[p, i]) <= 1.0e10):  # NaN compares False
                bad = True
        for i in range(qvel.shape[1]):
            if not (wp.abs(qvel[p, i]) <= 1.0e10):
                bad = True
        return bad

    @wp.func
    def healthy(qpos: wp.array2d(dtype=float), qvel: wp.array2d(dtype=float), p: int, task: Task):
        """Gymnasium's ``is_healthy`` (strict bounds) of the planar tasks."""
        ok = bool(True)  # noqa: UP018 (Warp: a variable a loop changes is typed)
        if task.terminates != 0:
            z = qpos[p, 1]
            angle = qpos[p, 2]
            ok = z > task.z_range[0] and z < task.z_range[1]
            ok = ok and angle > task.angle_range[0] and angle < task.angle_range[1]
            if task.check_state != 0:
                for i in range(2, qpos.shape[1]):
                    v = qpos[p, i]
                    ok = ok and v > task.state_range[0] and v < task.state_range[1]
                for i in range(qvel.shape[1]):
                    v = qvel[p, i]
                    ok = ok and v > task.state_range[0] and v < task.state_range[1]
        return ok

    @wp.func
    def rest(
        qpos: wp.array2d(dtype=float),
        qvel: wp.array2d(dtype=float),
        qpos0: wp.array(dtype=float),
        p: int,
    ):
        """The world to the model's initial state, at rest: it cannot blow up while it waits."""
        for i in range(qpos.shape[1]):
            qpos[p, i] = qpos0[i]
        for i in range(qvel.shape[1]):
            qvel[p, i] = 0.0

    @wp.kernel
    def score(
        qpos: wp.array2d(dtype=float),
        qvel: wp.array2d(dtype=float),
        qpos0: wp.array(dtype=float),
        overflow: wp.array(dtype=int),
        t: int,
        task: Task,
        opts: Options,
        ctrl_cost: wp.array(dtype=float),
        x_before: wp.array(dtype=float),
        active: wp.array(dtype=int),
        returns: wp.array(dtype=float),
        lengths: wp.array(dtype=int),
        ends: wp.array(dtype=int),
        terminated: wp.array(dtype=int),
        unstable: wp.array(dtype=int),
        final_x: wp.array(dtype=float),
        frozen_qpos: wp.array2d(dtype=float),
        frozen_qvel: wp.array2d(dtype=float),
    ):
        p = wp.tid()
        if active[p] == 0:
            return
        if blew_up(qpos, qvel, overflow[p] & task.badqacc, p):  # stops, whatever opts.stop:
            unstable[p] = 1  # it earns nothing from this step on, a failure
            active[p] = 0
            ends[p] = t + 1
            if terminated[p] == 0:
                lengths[p] = t + 1
            final_x[p] = wp.nan
            rest(qpos, qvel, qpos0, p)
            return
        ok = healthy(qpos, qvel, p, task)
        reward = float(task.forward_weight * ((qpos[p, 0] - x_before[p]) / task.dt))
        if task.terminates != 0:
            if task.every_step != 0 or ok:
                reward += task.healthy_reward
        reward -= task.ctrl_weight * ctrl_cost[p]
        if t < opts.return_steps and (terminated[p] == 0 or opts.past != 0):
            returns[p] += reward  # Gymnasium's episode: up to the termination, its step included
        if not ok and terminated[p] == 0:  # the first termination ends the episode
            terminated[p] = 1
            lengths[p] = t + 1
            if opts.stop != 0:  # the world stops: its state kept for the host, then at rest
                active[p] = 0
                ends[p] = t + 1
                final_x[p] = qpos[p, 0]
                for i in range(qpos.shape[1]):
                    frozen_qpos[p, i] = qpos[p, i]
                for i in range(qvel.shape[1]):
                    frozen_qvel[p, i] = qvel[p, i]
                rest(qpos, qvel, qpos0, p)

    return Task, Options, act, score


def device_rollout(
    env: Any,
    W: np.ndarray,
    b: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray,
    options: Any,
    *,
    rng: np.random.Generator,
    check_every: int = 16,
) -> Any:
    """:func:`lowdim.envs.rollout` of a warp env on the device (module docstring), with its
    options, checks and meaning: ``W``, ``b``, ``mean``, ``std`` already one per simulation,
    float64 (checked by ``rollout``), ``options`` a
    :class:`~lowdim.envs.rollout_common.RolloutOptions`. The reset noise is drawn on the host
    from ``rng``, then, if any disturbance is on, the one seed of the device's random
    numbers."""
    import warp as wp

    from lowdim.envs.checks import positive_int
    from lowdim.envs.rollout_common import start_rollout

    o, rng = start_rollout(env, options, rng)
    steps, return_steps, action_std, obs_std, push = (
        o.steps, o.return_steps, o.action_std, o.obs_std, o.push
    )  # fmt: skip
    check_every = positive_int(check_every, "check_every")
    disturbed = bool(action_std or obs_std or push is not None)
    seed = int(rng.integers(2**31)) if disturbed else 0  # the one draw (module docstring)
    Task, Options, _, _ = _kernels()
    opts = Options()
    opts.clip_actions, opts.record = int(o.clip_actions), int(o.record_states)
    opts.record_noisy = int(o.record_noisy_obs and obs_std > 0)  # as the host: none, true ones
    opts.stop, opts.past = int(not o.continue_after_termination), int(o.returns_past_termination)
    opts.return_steps = min(return_steps, steps)  # more than steps counts to the end
    opts.seed, opts.obs_std, opts.action_std = seed, obs_std, action_std
    opts.noise_first = int(o.action_noise_before_clip)
    opts.push = int(push is not None)
    if push is not None:
        opts.push_rate, opts.push_magnitude = push.rate, push.magnitude
        opts.push_hold = int(push.hold)
    with wp.ScopedDevice(env.batch.device):
        env.batch._upload(None)  # the start state, zero controls and forces, on the device
        world = _World(env, W, b, mean, std, steps, o.record_states)
        _run(env, world, _task(Task, env), opts, steps, check_every)
        return world.finish(env)


def _run(env: Any, world: Any, task: Any, opts: Any, steps: int, check_every: int) -> None:
    """The control steps, all on the device: act, ``frame_skip`` MuJoCo steps, score; every
    ``check_every`` steps the host asks whether any world is still running."""
    import warp as wp

    _, _, act, score = _kernels()
    batch = env.batch
    data = batch._data
    for t in range(steps):
        wp.launch(act, dim=env.nsim,
                  inputs=[data.qpos, data.qvel, *world.policy, world.active, t, task, opts],
                  outputs=[world.states, world.obs, world.seen, data.ctrl, world.ctrl_cost,
                           world.x_before, world.force, data.xfrc_applied])  # fmt: skip
        data.overflow.zero_()
        for _ in range(env.spec.frame_skip):
            batch._mjw.step(batch._model, data)
        wp.launch(score, dim=env.nsim,
                  inputs=[data.qpos, data.qvel, world.qpos0, data.overflow, t, task, opts,
                          world.ctrl_cost, world.x_before, world.active],
                  outputs=[world.returns, world.lengths, world.ends, world.terminated,
                           world.unstable, world.final_x, world.frozen_qpos,
                           world.frozen_qvel])  # fmt: skip
        if (t + 1) % check_every == 0 and not world.active.numpy().any():
            break


def _task(Task: Any, env: Any) -> Any:
    """The task's constants as the kernels' ``Task`` struct."""
    import warp as wp

    spec, task = env.spec, Task()
    task.skip, task.clip_qvel = spec.obs_skip_qpos, float(spec.obs_qvel_clip or 0.0)
    task.torso, task.dt = env.torso_id, spec.dt
    task.forward_weight, task.ctrl_weight = spec.forward_reward_weight, spec.ctrl_cost_weight
    task.healthy_reward, task.every_step = spec.healthy_reward, int(spec.healthy_reward_every_step)
    task.terminates = int(spec.terminates)
    task.z_range = wp.vec2(*(spec.healthy_z_range or (0.0, 0.0)))
    task.angle_range = wp.vec2(*(spec.healthy_angle_range or (0.0, 0.0)))
    task.state_range = wp.vec2(*(spec.healthy_state_range or (0.0, 0.0)))
    task.check_state = int(spec.healthy_state_range is not None)
    task.badqacc = env.batch._badqacc_bit
    return task


class _World:
    """The device arrays of one rollout (policy, per-world buffers and results), and how
    they come back as a :class:`~lowdim.envs.rollout.Rollout`."""

    def __init__(self, env: Any, W, b, mean, std, steps: int, record: bool) -> None:
        import warp as wp

        from lowdim.envs.rollout_common import action_bounds

        P, n_obs, n_act = env.nsim, env.obs_dim, env.act_dim
        low, high = action_bounds(env)
        self.steps, self.record = steps, record
        self.policy = (
            _put(W, (P, n_act, n_obs)),
            _put(b, (P, n_act)),
            _put(mean, (P, n_obs)),
            _put(std, (P, n_obs)),
            _put(low, (n_act,)),
            _put(high, (n_act,)),
        )
        self.active = _put(1, (P,), np.int32)
        self.states = wp.zeros((P, steps, n_obs) if record else (1, 1, 1), dtype=float)
        self.obs, self.seen = wp.zeros((P, n_obs)), wp.zeros((P, n_obs))
        self.ctrl_cost, self.x_before = wp.zeros(P), wp.zeros(P)
        self.force = wp.zeros(P, dtype=wp.vec2)
        self.returns, self.final_x = wp.zeros(P), wp.zeros(P)
        self.lengths, self.ends = _put(steps, (P,), np.int32), _put(steps, (P,), np.int32)
        self.terminated, self.unstable = wp.zeros(P, dtype=int), wp.zeros(P, dtype=int)
        self.qpos0 = _put(env.model.qpos0, (env.model.nq,))
        data = env.batch._data
        self.frozen_qpos, self.frozen_qvel = wp.zeros_like(data.qpos), wp.zeros_like(data.qvel)

    def finish(self, env: Any) -> Any:
        """The results to the host, once, and the env left as the host path leaves it: running
        worlds as they are, stopped terminated ones as they ended, blown-up ones reset; the
        stopped worlds out of ``env.active``; the last step's actions in its controls and
        the running worlds' last pushes in its ``xfrc_applied`` (the stopped worlds': zero,
        where the host path leaves their last ones; nothing reads them)."""
        from lowdim.envs.rollout_common import Rollout

        batch = env.batch
        alive = self.active.numpy().astype(bool)
        lengths, ends = self.lengths.numpy().astype(np.int64), self.ends.numpy().astype(np.int64)
        terminated = self.terminated.numpy().astype(bool)
        unstable = self.unstable.numpy().astype(bool)
        # copies: on the CPU device .numpy() is the device's memory, on CUDA a copy; the host
        # rows below are the env's state, and _stale sends them with the next step
        qpos, qvel = batch._data.qpos.numpy().copy(), batch._data.qvel.numpy().copy()
        frozen = terminated & ~alive & ~unstable  # stopped at their termination
        qpos[frozen], qvel[frozen] = (
            self.frozen_qpos.numpy()[frozen],
            self.frozen_qvel.numpy()[frozen],
        )
        qpos[unstable], qvel[unstable] = env.model.qpos0, 0.0  # reset, as MuJoCo does (the
        # stopped worlds have been stepping from there since, unforced)
        batch._host["qpos"][...] = qpos
        batch._host["qvel"][...] = qvel
        batch._stale = True  # the stopped worlds' device rows fell on since: not the env's
        batch._host["ctrl"][...] = batch._data.ctrl.numpy()  # the last actions (stopped: 0)
        force = np.where(alive[:, None], self.force.numpy(), 0.0)
        batch._host["xfrc_applied"][:, env.torso_id, 0] = force[:, 0]
        batch._host["xfrc_applied"][:, env.torso_id, 2] = force[:, 1]
        batch._pushed = True  # the device's forces are the host's; the next step sends them
        final_x = self.final_x.numpy().astype(np.float64)
        final_x[alive] = qpos[alive, 0]
        states = None
        if self.record:
            states = self.states.numpy().astype(np.float64)
            for p in np.flatnonzero(ends < self.steps):
                states[p, ends[p] :] = np.nan  # after the world stopped
        env.set_active(alive)
        env._unstable[...] = unstable
        env._n_unstable = int(unstable.sum())
        env._observe()
        return Rollout(
            returns=self.returns.numpy().astype(np.float64),
            lengths=lengths,
            terminated=terminated,
            states=states,
            final_x=final_x,
            steps_taken=int(ends.sum()),  # a world steps until it stops
            unstable=unstable if unstable.any() else None,
        )


def _put(values: Any, shape: tuple[int, ...], dtype: Any = np.float32) -> Any:
    """``values`` broadcast to ``shape`` as a new device array (the current Warp device)."""
    import warp as wp

    return wp.array(np.ascontiguousarray(np.broadcast_to(values, shape), dtype=dtype))

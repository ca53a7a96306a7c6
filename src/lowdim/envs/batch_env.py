"""Many copies of one Gymnasium (v5 or v4) locomotion task, stepped together on ``mujoco.batch``.

``mujoco.batch.Batch`` keeps every simulation's integration state as one row of an array
(time, qpos, qvel, warm start, ctrl, applied forces, ...) and steps the rows on a thread pool
with the GIL released, bit-identically at any thread count. :class:`BatchEnv` puts Gymnasium's
task semantics around it, vectorised over the simulations:

    env = BatchEnv("Hopper", nsim=64, nthread=2)
    obs = env.reset(np.random.default_rng(0))          # (64, 11), Gymnasium's reset noise
    obs, reward, terminated = env.step(actions)        # actions (64, 3)

For HalfCheetah, Hopper, Walker2d and Swimmer everything a step needs is a state field (qpos,
qvel): Gymnasium's observation, reward and health checks read nothing else, so no
``mj_forward`` is needed after the physics. Ant and Humanoid also read fields MuJoCo derives
(``xpos``, ``xipos``, ``cinert``, ``cvel``, ``qfrc_actuator``, ``cfrc_ext``), and read them as
Gymnasium does: as ``mj_step`` leaves them (computed before its last integration, at the last
Runge-Kutta stage of these RK4 models; ``mj_forward`` at the reset state), which is what the
batch's bound outputs hold after each call. ``cfrc_ext`` is computed by neither ``mj_step`` nor
``mj_forward`` but by ``mj_rnePostConstraint``, which Gymnasium runs after every step from the
contacts and constraint forces of that last stage, held only in the arena of the MjData that
stepped; ``mujoco.batch`` can bind neither (``cfrc_ext`` as an output holds whatever the shared
MjData held) nor run it. So these two tasks run a persistent batch (one MjData per simulation)
and, after each control step, for each stepped simulation copy its MjData out
(``Batch.get_data``) and run ``mj_rnePostConstraint`` on the copy: the one per-simulation
Python loop of a step, on the calling thread, about 25 us per simulation (measured: about 9% of
the CPU time of Ant's and of Humanoid's physics on one thread; its share grows with threads).
After a reset they run ``Batch.forward`` (Gymnasium's ``set_state`` runs ``mj_forward``), and
``cfrc_ext`` is zero, as ``mj_resetData`` leaves it.
Simulations that terminate stop stepping: they leave :attr:`BatchEnv.active`, are no longer
passed to ``Batch.step`` (``ids``), cost nothing, and report reward 0 and ``terminated`` from
then on, their state frozen. All buffers are allocated once, here; a step writes into them.

Instability. MuJoCo checks every substep for a NaN, infinite or huge (> ``mjMAXVAL`` = 1e10)
position, velocity or acceleration; it then warns, *resets that simulation* (``mj_resetData``)
and carries on, so a simulation blown up by a huge push looks alive and well at its initial
state. :attr:`BatchEnv.unstable` marks, once per simulation, every simulation whose MuJoCo
warning counters for that (``mjWARN_BADQPOS``, ``mjWARN_BADQVEL``, ``mjWARN_BADQACC``: the
batch's per-simulation ``warning`` array, zeroed by a reset) rose: its state left finite range.
Gymnasium's ``terminated`` is not touched by it; a rollout counts instability as failure
(:mod:`lowdim.envs.rollout`). With ``stop_terminated`` an unstable simulation stops stepping too.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from lowdim.envs.checks import check_rng, positive_int, read_only
from lowdim.envs.physics import DEFAULT_PHYSICS, get_physics
from lowdim.envs.specs import EnvSpec, env_spec, load_model

# observation extras: the rows of each field that Gymnasium leaves out (the world body; the free
# joint's six dofs)
_EXTRA_SKIP = {"cinert": 1, "cvel": 1, "cfrc_ext": 1, "qfrc_actuator": 6}


class BatchEnv:
    """``nsim`` simulations of one task on ``nthread`` threads, with Gymnasium's semantics.

    ``name`` is any name :func:`~lowdim.envs.specs.canonical_env_name` accepts: ``"Hopper"``
    (Gymnasium v5) or ``"Hopper-v4"`` (v4, the v2-era models; see :mod:`lowdim.envs.specs`).

    ``nthread=None`` uses every core this process may run on (its CPU affinity, which a cluster
    scheduler narrows; ``os.cpu_count()`` would count the whole node); results do not depend on
    it. Arrays returned by :meth:`reset`, :meth:`set_state` and :meth:`step` are fresh copies.
    """

    def __init__(
        self,
        name: str,
        nsim: int,
        nthread: int | None = None,
        *,
        physics: str = DEFAULT_PHYSICS,
        device: str = "cpu",
    ) -> None:
        spec = env_spec(name)
        nsim = positive_int(nsim, "nsim")
        nthread = positive_int(available_cores() if nthread is None else nthread, "nthread")
        backend = get_physics(physics)  # lowdim.envs.physics: the registered back ends
        backend.check_device(device)
        backend.check_task(spec.name)
        self.physics, self.device, self._backend = physics, device, backend
        model = load_model(spec)
        self.spec: EnvSpec = spec
        self.model = model
        self.batch = self._make_batch(nsim, nthread)
        self.nsim, self.nthread = nsim, nthread
        self.obs_dim, self.act_dim = spec.obs_dim, spec.act_dim
        self._dt = spec.dt
        self._init_qpos = model.qpos0.copy()  # Gymnasium's init_qpos: a fresh MjData's qpos
        self._init_qvel = np.zeros(model.nv)
        self.torso_id = model.body(spec.torso_body).id
        # live views of the state rows, bound once
        self._qpos = self.batch.bind("qpos")
        self._qvel = self.batch.bind("qvel")
        self._ctrl = self.batch.bind("ctrl")
        self.xfrc_applied = self.batch.bind("xfrc_applied")  # (nsim, nbody, 6), world frame
        # step buffers
        self._obs = np.zeros((nsim, spec.obs_dim))
        n_pos = model.nq - spec.obs_skip_qpos  # qpos[1:] (qpos[2:]), then qvel, then extras
        self._obs_qpos = self._obs[:, :n_pos]
        self._obs_qvel = self._obs[:, n_pos : n_pos + model.nv]
        self._init_derived(n_pos + model.nv)
        self._reward = np.zeros(nsim)
        self._terminated = np.zeros(nsim, dtype=bool)
        self._healthy = np.ones(nsim, dtype=bool)
        self._x_before = np.zeros(nsim)
        self._squares = np.zeros((nsim, spec.act_dim))
        self._ctrl_cost = np.zeros(nsim)
        self._flags = np.zeros(nsim, dtype=bool)
        self._scratch = np.zeros(nsim)
        # (values, above-lower flags, below-upper flags) for Hopper's state-range check
        self._state_checks = [
            (values, np.zeros(values.shape, bool), np.zeros(values.shape, bool))
            for values in (self._qpos[:, 2:], self._qvel)
        ]
        # (values, finite flags) for Ant's check that state_vector() is finite
        self._finite_checks = [
            (values, np.zeros(values.shape, bool)) for values in (self._qpos, self._qvel)
        ]
        # MuJoCo's per-simulation warning counters (number of BADQPOS, BADQVEL, BADQACC), live
        from mujoco import mjtWarning

        first, last = int(mjtWarning.mjWARN_BADQPOS), int(mjtWarning.mjWARN_BADQACC)
        self._bad_counts = self.batch.warning[:, first : last + 1, 1]
        self._unstable = np.zeros(nsim, dtype=bool)
        self._unstable_now = np.zeros(nsim, dtype=bool)
        self._n_unstable = 0
        self._active = np.ones(nsim, dtype=bool)
        self._ids: np.ndarray | None = None  # Batch.step ids: None while all are active
        self._n_active = nsim
        self._observe()

    def _make_batch(self, nsim: int, nthread: int):
        """The physics: the back end's batch (:mod:`lowdim.envs.physics`; on ``mujoco``, a
        ``mujoco.batch.Batch``, for Ant and Humanoid one MjData per simulation, for
        ``cfrc_ext``: module docstring) on ``device``."""
        spec = self.spec
        return self._backend.make_batch(self.model, nsim, nthread, self.device, spec.needs_cfrc_ext)

    def _init_derived(self, at: int) -> None:
        """Buffers and bound outputs of what Ant and Humanoid read beyond the state (the
        observation's extras from column ``at``, the forward reward's x, ``cfrc_ext``)."""
        spec, model, nsim = self.spec, self.model, self.nsim
        self._x_now = self._qpos[:, 0]  # the x of the forward reward, now ("qpos": a view)
        if spec.forward_position == "xpos":  # Ant: the torso's xpos
            self._x_now = self.batch.bind("xpos")[:, self.torso_id, 0]
        elif spec.forward_position == "mass_center":  # Humanoid: mass-weighted xipos
            self._xipos = self.batch.bind("xipos")
            self._body_mass = model.body_mass.copy()
            self._total_mass = model.body_mass.sum()  # Gymnasium's denominator, summed alike
            self._mass_moment = np.zeros((nsim, 3))
            self._x_now = np.zeros(nsim)
        elif spec.forward_position != "qpos":
            raise ValueError(f"unknown forward_position {spec.forward_position!r}")
        if spec.needs_cfrc_ext:
            import mujoco

            self._cfrc_ext = np.zeros((nsim, model.nbody, 6))  # after mj_rnePostConstraint
            self._contact_forces = self._cfrc_ext  # what the cost and observation read
            if spec.contact_force_range is not None:  # Ant: clipped
                self._contact_forces = np.zeros((nsim, model.nbody, 6))
            self._contact_squares = np.zeros((nsim, model.nbody * 6))
            self._contact_cost = np.zeros(nsim)
            self._rne_data = mujoco.MjData(model)  # each simulation's MjData is copied into it
            self._rne_cfrc_ext = self._rne_data.cfrc_ext  # a live view of its buffer
            self._rne = mujoco.mj_rnePostConstraint
        self._extras: list[tuple[np.ndarray, np.ndarray]] = []  # (observation part, source)
        for field in spec.obs_extras:
            if field == "cfrc_ext":
                source = self._contact_forces
            else:
                source = self.batch.bind(field)  # refreshed by every call, as with mj_step
            rows = source[:, _EXTRA_SKIP[field] :].reshape(nsim, -1)
            self._extras.append((self._obs[:, at : at + rows.shape[1]], rows))
            at += rows.shape[1]
        if at != spec.obs_dim:
            raise RuntimeError(f"{spec.name}'s observation has {at} entries, not {spec.obs_dim}")

    # ----------------------------------------------------------------- state in and out
    def reset(self, rng: np.random.Generator) -> np.ndarray:
        """Gymnasium's reset of every simulation; returns the observations ``(nsim, obs_dim)``.

        Simulation by simulation (in order), as ``reset_model`` draws them: ``qpos = init_qpos +
        U(-s, s)``, then ``qvel = init_qvel + s * N(0, 1)`` (HalfCheetah, Ant) or ``+ U(-s, s)``
        (Hopper, Walker2d, Swimmer, Humanoid), with ``s = reset_noise_scale``. ``nsim``
        Gymnasium resets with the same generator draw the same numbers.
        """
        qpos, qvel = reset_states(self.spec, self._init_qpos, self._init_qvel, self.nsim, rng)
        return self._start(qpos, qvel)

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """Start every simulation from exactly ``qpos``/``qvel`` (``(nsim, n)`` or ``(n,)``).

        Equal to Gymnasium's ``reset()`` followed by ``set_state(qpos, qvel)``: controls, applied
        forces and the solver's warm start are zeroed too. Returns the observations.
        """
        qpos = _finite_state(qpos, (self.nsim, self.model.nq), "qpos")
        qvel = _finite_state(qvel, (self.nsim, self.model.nv), "qvel")
        return self._start(qpos, qvel)

    def _start(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        from mujoco import mjtStage

        self.batch.reset(stage=mjtStage.mjSTAGE_NONE)  # mj_resetData: zero ctrl, forces, warm start
        self._qpos[...] = qpos
        self._qvel[...] = qvel
        if self._backend.float_type != "float64":  # the state as the device holds it
            self.batch.round_state()
        if self.spec.needs_derived:  # Gymnasium's set_state: mj_forward (derived fields)
            self.batch.forward()
        if self.spec.needs_cfrc_ext:  # zeroed by mj_resetData, not computed by mj_forward
            self._cfrc_ext.fill(0.0)
            self._contact_forces.fill(0.0)
        self.set_active(np.ones(self.nsim, dtype=bool))
        self._unstable.fill(False)  # the reset zeroed MuJoCo's warning counters too
        self._n_unstable = 0
        self._reward.fill(0.0)
        self._observe()
        self._update_health()
        return self._obs.copy()

    @property
    def obs(self) -> np.ndarray:
        """Current observations, ``(nsim, obs_dim)`` (a copy)."""
        return self._obs.copy()

    @property
    def qpos(self) -> np.ndarray:
        """Current joint positions, ``(nsim, nq)`` (a copy; x position in column 0)."""
        return self._qpos.copy()

    @property
    def qvel(self) -> np.ndarray:
        """Current joint velocities, ``(nsim, nv)`` (a copy, not clipped)."""
        return self._qvel.copy()

    @property
    def x_position(self) -> np.ndarray:
        """Torso x position of every simulation, ``(nsim,)`` (a copy)."""
        return self._qpos[:, 0].copy()

    @property
    def active(self) -> np.ndarray:
        """``(nsim,)`` bool, read-only: the simulations that :meth:`step` advances."""
        return read_only(self._active)

    @property
    def unstable(self) -> np.ndarray:
        """``(nsim,)`` bool, read-only: simulations that blew up since the last reset (MuJoCo
        reset them or their state left finite range; see the module docstring)."""
        return read_only(self._unstable)

    def set_active(self, mask: np.ndarray) -> None:
        """Choose which simulations :meth:`step` advances (``(nsim,)`` bool)."""
        mask = np.asarray(mask)
        if mask.shape != (self.nsim,) or mask.dtype != bool:
            raise ValueError(
                f"active mask must be a bool array of shape ({self.nsim},), "
                f"got {mask.dtype} {mask.shape}"
            )
        self._active[...] = mask
        self._refresh_ids()

    def _refresh_ids(self) -> None:
        self._n_active = int(self._active.sum())
        all_active = self._n_active == self.nsim
        self._ids = None if all_active else np.flatnonzero(self._active).astype(np.int32)

    # ----------------------------------------------------------------------------- step
    def step(
        self, actions: np.ndarray, *, stop_terminated: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance the active simulations one control step (``frame_skip`` MuJoCo steps).

        ``actions`` is ``(nsim, act_dim)``, finite; values outside ``[-1, 1]`` are clamped by
        MuJoCo's control range but charged by the control cost, as in Gymnasium. Returns
        ``(obs, reward, terminated)``, each with one row per simulation; simulations that were
        not active get reward 0. With ``stop_terminated`` (default), simulations that terminate
        leave :attr:`active`; without, they keep stepping (Gymnasium's unwrapped env allows it).
        Simulations that become :attr:`unstable` leave :attr:`active` with ``stop_terminated``.
        """
        self._advance(self._check_actions(actions), stop_terminated)
        return self._obs.copy(), self._reward.copy(), self._terminated.copy()

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        shape = (self.nsim, self.act_dim)
        try:
            array = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"actions must be numeric, shape {shape}: {error}") from None
        if array.shape != shape:
            raise ValueError(
                f"actions must have shape (nsim, act_dim) = {shape} for {self.spec.name}, "
                f"got {array.shape}"
            )
        bad = ~np.isfinite(array).all(axis=1)
        if bad.any():
            sims = np.flatnonzero(bad)
            raise ValueError(
                f"actions contain NaN or inf (simulations {sims[:5].tolist()}"
                f"{', ...' if len(sims) > 5 else ''}); actions must be finite"
            )
        return array

    def _advance(
        self, actions: np.ndarray, stop_terminated: bool = True, stop_unstable: bool | None = None
    ) -> None:
        """One control step into the env's buffers: float64 ``(nsim, act_dim)`` actions, trusted.

        ``stop_unstable`` (default: ``stop_terminated``): simulations that become unstable
        leave :attr:`active`."""
        self._ctrl[...] = actions
        np.copyto(self._x_before, self._forward_x())
        if self._n_active:
            stepped = self._ids
            self.batch.step(stepped, nstep=self.spec.frame_skip)
            self._update_stability(stop_terminated if stop_unstable is None else stop_unstable)
            if self.spec.needs_cfrc_ext:
                self._post_constraint(stepped)
        self._observe()
        reward, spec = self._reward, self.spec
        # Gymnasium's reward = forward_reward + healthy_reward - ctrl_cost, summed in that order
        # (Ant, Humanoid: - (ctrl_cost + contact_cost)):
        # forward_reward = forward_reward_weight * ((x_after - x_before) / dt)
        np.subtract(self._forward_x(), self._x_before, out=reward)
        reward /= self._dt
        reward *= spec.forward_reward_weight
        if spec.terminates:
            self._update_health()
            if spec.healthy_reward_every_step:  # v4: healthy_reward, healthy or not
                reward += spec.healthy_reward
            else:  # v5: healthy_reward = is_healthy * healthy_reward
                np.multiply(self._healthy, spec.healthy_reward, out=self._scratch)
                reward += self._scratch
            np.logical_not(self._healthy, out=self._terminated)
        # ctrl_cost = ctrl_cost_weight * sum(action**2), on the action as given (not clamped)
        np.square(actions, out=self._squares)
        np.sum(self._squares, axis=1, out=self._ctrl_cost)
        self._ctrl_cost *= spec.ctrl_cost_weight
        if spec.contact_cost_weight:  # costs = ctrl_cost + contact_cost (Ant, Humanoid)
            self._ctrl_cost += self._update_contact_cost()
        reward -= self._ctrl_cost
        if self._n_active < self.nsim:
            reward *= self._active  # not stepped: no reward
        if stop_terminated and spec.terminates:
            np.logical_and(self._terminated, self._active, out=self._flags)
            if self._flags.any():
                self._active &= self._healthy
                self._refresh_ids()

    def _update_stability(self, stop: bool) -> None:
        """Mark the simulations whose MuJoCo instability counters rose in ``_unstable``; with
        ``stop`` they leave :attr:`active`. MuJoCo checks the state at every substep (a NaN,
        infinite or beyond ``mjMAXVAL`` position, velocity or acceleration), so a state out of
        finite range is always counted there: no second check of our own is needed."""
        if not np.count_nonzero(self._bad_counts):  # ~3x cheaper than .any() on this view
            return  # the usual case: one cheap call per step
        now = self._unstable_now
        np.any(self._bad_counts, axis=1, out=now)
        self._unstable |= now
        self._n_unstable = int(self._unstable.sum())
        if stop and (self._active & self._unstable).any():
            self._active &= ~self._unstable
            self._refresh_ids()

    def _forward_x(self) -> np.ndarray:
        """The x of the forward reward now: ``qpos[0]``, Ant's torso ``xpos`` or Humanoid's
        centre of mass, as Gymnasium's ``mass_center`` computes it (a live view or buffer)."""
        if self.spec.forward_position == "mass_center":
            np.einsum("b,pbj->pj", self._body_mass, self._xipos, out=self._mass_moment)
            np.divide(self._mass_moment[:, 0], self._total_mass, out=self._x_now)
        return self._x_now

    def _post_constraint(self, ids: np.ndarray | None) -> None:
        """``cfrc_ext`` of the simulations just stepped, as Gymnasium's ``mj_rnePostConstraint``
        after ``mj_step`` computes it: on a copy of each one's MjData (module docstring)."""
        get_data, data, model = self.batch.get_data, self._rne_data, self.model
        rne, source, cfrc_ext = self._rne, self._rne_cfrc_ext, self._cfrc_ext
        for i in range(self.nsim) if ids is None else ids.tolist():
            get_data(i, data)
            rne(model, data)
            cfrc_ext[i] = source
        if self.spec.contact_force_range is not None:  # Ant's contact_forces
            low, high = self.spec.contact_force_range
            np.clip(cfrc_ext, low, high, out=self._contact_forces)

    def _update_contact_cost(self) -> np.ndarray:
        """``contact_cost = weight * sum(forces**2)`` over every body's six entries (Humanoid:
        then clipped to at most ``contact_cost_max``), into ``_contact_cost``."""
        spec, cost = self.spec, self._contact_cost
        np.square(self._contact_forces.reshape(self.nsim, -1), out=self._contact_squares)
        np.sum(self._contact_squares, axis=1, out=cost)
        cost *= spec.contact_cost_weight
        if spec.contact_cost_max is not None:
            np.clip(cost, -np.inf, spec.contact_cost_max, out=cost)
        return cost

    def _observe(self) -> None:
        """Observation = qpos[1:] (Swimmer, Ant, Humanoid: qpos[2:]) then qvel (clipped for
        Hopper/Walker2d), then the extras of Ant and Humanoid, into ``_obs``."""
        np.copyto(self._obs_qpos, self._qpos[:, self.spec.obs_skip_qpos :])
        clip = self.spec.obs_qvel_clip
        if clip is None:
            np.copyto(self._obs_qvel, self._qvel)
        else:
            np.clip(self._qvel, -clip, clip, out=self._obs_qvel)
        for part, source in self._extras:
            np.copyto(part, source)

    def _update_health(self) -> None:
        """Gymnasium's ``is_healthy`` for every simulation, into ``_healthy`` (strict bounds;
        Ant's z range includes its bounds)."""
        spec, healthy, flags = self.spec, self._healthy, self._flags
        if not spec.terminates:
            return
        if spec.healthy_angle_range is None:  # Ant, Humanoid: z = qpos[2] only
            self._update_z_health()
            return
        z, angle = self._qpos[:, 1], self._qpos[:, 2]
        (z_lo, z_hi), (a_lo, a_hi) = spec.healthy_z_range, spec.healthy_angle_range
        np.greater(z, z_lo, out=healthy)
        healthy &= np.less(z, z_hi, out=flags)
        healthy &= np.greater(angle, a_lo, out=flags)
        healthy &= np.less(angle, a_hi, out=flags)
        if spec.healthy_state_range is not None:  # on state_vector()[2:] = qpos[2:], qvel
            lo, hi = spec.healthy_state_range
            for values, above, below in self._state_checks:
                np.greater(values, lo, out=above)
                above &= np.less(values, hi, out=below)
                healthy &= np.all(above, axis=1, out=flags)

    def _update_z_health(self) -> None:
        """Ant's and Humanoid's ``is_healthy``: the height ``z`` in its range (Ant: bounds
        included, and ``state_vector()`` finite), into ``_healthy``."""
        spec, healthy, flags = self.spec, self._healthy, self._flags
        z = self._qpos[:, spec.healthy_z_index]
        z_lo, z_hi = spec.healthy_z_range
        if spec.healthy_closed:
            np.greater_equal(z, z_lo, out=healthy)
            healthy &= np.less_equal(z, z_hi, out=flags)
        else:
            np.greater(z, z_lo, out=healthy)
            healthy &= np.less(z, z_hi, out=flags)
        if spec.healthy_finite:
            for values, finite in self._finite_checks:
                np.isfinite(values, out=finite)
                healthy &= np.all(finite, axis=1, out=flags)


def reset_states(
    spec: EnvSpec, init_qpos: np.ndarray, init_qvel: np.ndarray, n: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """The ``(n, nq)`` qpos and ``(n, nv)`` qvel that :meth:`BatchEnv.reset` draws from ``rng``
    for ``n`` simulations (it calls this), in the same order: simulation by simulation, ``qpos =
    init_qpos + U(-s, s)``, then ``qvel`` (``spec.qvel_noise``). Starting a batch at them with
    :meth:`BatchEnv.set_state` is starting it with ``reset(rng)``; :mod:`lowdim.lockstep` draws
    each run's part of one large batch so."""
    rng = check_rng(rng)
    s, nq, nv = spec.reset_noise_scale, len(init_qpos), len(init_qvel)
    qpos = np.empty((n, nq))
    qvel = np.empty((n, nv))
    for i in range(n):
        qpos[i] = init_qpos + rng.uniform(low=-s, high=s, size=nq)
        if spec.qvel_noise == "normal":
            qvel[i] = init_qvel + s * rng.standard_normal(nv)
        else:
            qvel[i] = init_qvel + rng.uniform(low=-s, high=s, size=nv)
    return qpos, qvel


def available_cores() -> int:
    """Cores this process may run on: its CPU affinity where the OS has one, else all."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _finite_state(values: np.ndarray, shape: tuple[int, int], what: str) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    try:
        array = np.broadcast_to(array, shape)
    except ValueError:
        raise ValueError(
            f"{what} must have shape {shape} or ({shape[1]},), got {array.shape}"
        ) from None
    if not np.isfinite(array).all():
        raise ValueError(f"{what} contains NaN or inf; initial states must be finite")
    return array


def instability_note(counts: Sequence[tuple[int, int, str]], level: str) -> str | None:
    """The one stderr line that says how many runs blew up, from ``(unstable, total, what)``
    counts (e.g. ``(3, 10, "episodes")``); ``None`` when none did. When most of any count did,
    ``level`` (e.g. ``"push magnitude 1e+12"``) is beyond what the model can integrate, which
    the line says."""
    shown = [(n, total, what) for n, total, what in counts if n > 0]
    if not shown:
        return None
    parts = " and ".join(f"{n} of {total} {what}" for n, total, what in shown)
    text = (
        f"lowdim: note: MuJoCo found {parts} unstable (a NaN, infinite or huge state; it "
        "resets such a simulation), and they count as failed"
    )
    if any(2 * n > total for n, total, _ in shown):
        text += (
            f"; {level} is outside the model's range (most runs blew up): the results describe "
            "the integrator, not the policy"
        )
    return text

"""MuJoCo Warp physics behind the ``mujoco.batch.Batch`` interface that :class:`BatchEnv` uses.

MuJoCo Warp (``mujoco_warp``, Google DeepMind and NVIDIA) runs one MuJoCo model in ``nworld``
worlds at once, in float32, as Warp kernels on an NVIDIA GPU (``device="cuda"``) or on the CPU
(``device="cpu"``: Warp's CPU device, slow, for development and tests). :class:`WarpBatch`
gives :class:`~lowdim.envs.BatchEnv` what it needs of a ``mujoco.batch.Batch``:

    batch = WarpBatch(model, nsim=4096, device="cuda")
    qpos = batch.bind("qpos")                  # (nsim, nq) float64 host rows, the state
    batch.step(ids, nstep=frame_skip)          # ids: the active simulations (None: all)

so every task semantic (observation, reward terms, health, pushes, noise) stays the one
computed in float64 by :class:`BatchEnv` and :func:`~lowdim.envs.rollout`, on the state the
device integrated. Per control step the host's rows (``qpos``, ``qvel``, ``ctrl``,
``xfrc_applied``) go to the device as float32, the device takes ``nstep`` MuJoCo steps, and
``qpos``/``qvel`` of the active simulations come back: the inactive rows on the host stay
frozen, as with ``mujoco.batch`` (their worlds step from the model's initial state, harmless
work that keeps a blown-up world's NaNs off the device). Instability, as MuJoCo handles it: a
world whose acceleration went bad at a step (MuJoCo Warp's per-world ``overflow`` flag
``BADQACC``) or whose position or velocity is NaN, infinite or beyond ``mjMAXVAL`` (1e10)
after the control step raises its ``mjWARN_BADQACC``/``BADQPOS``/``BADQVEL`` counter in
:attr:`WarpBatch.warning`, which :class:`BatchEnv` reads as it reads ``mujoco.batch``'s, and
is reset to the model's initial state (MuJoCo resets at the substep, here at the end of the
control step; the rollout stops such a simulation either way).

Worlds are stepped with every determinism feature of MuJoCo Warp on (stable contact order,
canonical constraint rows, invariant atomic sums), so a world's trajectory does not depend on
the other worlds of its batch (lockstep runs). Tasks that read MuJoCo's derived
fields (Ant, Humanoid) are not offered on this back end yet.
"""

from __future__ import annotations

import numpy as np

INSTALL_LINE = "pip install 'lowdim[warp]'  (mujoco-warp and warp-lang)"
_MAXVAL = 1e10  # mjMAXVAL: MuJoCo's bound on a finite state


def warp_available() -> bool:
    """Whether MuJoCo Warp and Warp import here (the ``lowdim[warp]`` extra)."""
    try:
        import mujoco_warp  # noqa: F401
        import warp  # noqa: F401
    except ImportError:
        return False
    return True


def require_warp():
    """``(warp, mujoco_warp)``, Warp initialised quietly; ``ImportError`` with the install line
    when the extra is missing."""
    try:
        import warp as wp

        wp.config.log_level = wp.LOG_WARNING  # no banner, no module-load lines on stdout
        import mujoco_warp as mjw
    except ImportError as error:
        raise ImportError(
            f"--physics warp needs MuJoCo Warp, which is not installed ({error}); install it "
            f"with: {INSTALL_LINE}"
        ) from None
    wp.init()
    return wp, mjw


class WarpBatch:
    """``nsim`` worlds of ``model`` on MuJoCo Warp, with the part of ``mujoco.batch.Batch``'s
    interface :class:`~lowdim.envs.BatchEnv` uses (``bind``, ``reset``, ``step``, ``warning``)."""

    _BOUND = ("qpos", "qvel", "ctrl", "xfrc_applied")

    def __init__(self, model, nsim: int, device: str = "cpu") -> None:
        import mujoco

        wp, mjw = require_warp()
        if device == "cuda" and not wp.is_cuda_available():
            raise ValueError(
                "--device cuda: Warp finds no CUDA device here (no NVIDIA driver or GPU); "
                "use --device cpu (slow) or run on a machine with an NVIDIA GPU"
            )
        self._wp, self._mjw, self.device = wp, mjw, device
        self.nsim, self.model = nsim, model
        with wp.ScopedDevice(device):
            self._model = mjw.put_model(model)
            self._model.opt.deterministic = int(mjw.DeterminismType.ALL)
            # bad accelerations are counted below, not printed by the kernel world by world
            overflow = mjw.OverflowType
            self._model.opt.warn_overflow = int(overflow.ALL) & ~int(overflow.BADQACC)
            self._data = mjw.make_data(model, nworld=nsim)
        self._badqacc_bit = int(overflow.BADQACC)
        self._host = {
            "qpos": np.zeros((nsim, model.nq)),
            "qvel": np.zeros((nsim, model.nv)),
            "ctrl": np.zeros((nsim, model.nu)),
            "xfrc_applied": np.zeros((nsim, model.nbody, 6)),
        }
        # float32 staging rows for the uploads; inactive rows hold the initial state, at rest
        # and unforced (nothing there can blow up and crowd the worlds' shared contact arrays)
        self._stage = {name: np.zeros(a.shape, np.float32) for name, a in self._host.items()}
        self._initial = {"qpos": model.qpos0.astype(np.float32), "qvel": 0.0, "ctrl": 0.0}
        self._initial["xfrc_applied"] = 0.0
        self.warning = np.zeros((nsim, int(mujoco.mjtWarning.mjNWARNING), 2), dtype=np.int32)
        self._bad_qpos = int(mujoco.mjtWarning.mjWARN_BADQPOS)
        self._bad_qvel = int(mujoco.mjtWarning.mjWARN_BADQVEL)
        self._bad_qacc = int(mujoco.mjtWarning.mjWARN_BADQACC)
        self.reset()

    def bind(self, field: str) -> np.ndarray:
        """The host rows of ``field`` (``qpos``, ``qvel``, ``ctrl``, ``xfrc_applied``): live
        arrays that :meth:`step` reads and writes, as ``Batch.bind``'s views."""
        if field not in self._host:
            raise ValueError(
                f"the warp back end binds {', '.join(self._BOUND)}, not {field!r} (tasks that "
                "read MuJoCo's derived fields, Ant and Humanoid, need --physics mujoco)"
            )
        return self._host[field]

    def reset(self, stage: object = None) -> None:
        """``mj_resetData`` of every world: the model's initial state, zero controls and
        forces, no warm start, warning counters zeroed (``stage`` is accepted and ignored)."""
        with self._wp.ScopedDevice(self.device):
            self._mjw.reset_data(self._model, self._data)
        self._host["qpos"][...] = self.model.qpos0
        for name in ("qvel", "ctrl", "xfrc_applied"):
            self._host[name].fill(0.0)
        self.warning.fill(0)
        self._stale = True  # the host state goes to the device with the next step
        self._pushed = True
        self._stepped: np.ndarray | None = None

    def round_state(self) -> None:
        """Round the host state to what the device holds (float32), after it was set."""
        for name in ("qpos", "qvel"):
            self._host[name][...] = self._host[name].astype(np.float32)
        self._stale = True

    def forward(self) -> None:
        raise NotImplementedError("the warp back end does not compute MuJoCo's derived fields")

    def step(self, ids: np.ndarray | None = None, nstep: int = 1) -> None:
        """``nstep`` MuJoCo steps of the worlds ``ids`` (all when None) on the device."""
        active = None
        if ids is not None:
            active = np.zeros(self.nsim, dtype=bool)
            active[ids] = True
        self._upload(active)
        self._data.overflow.zero_()
        with self._wp.ScopedDevice(self.device):
            for _ in range(nstep):
                self._mjw.step(self._model, self._data)
        qpos, qvel = self._data.qpos.numpy(), self._data.qvel.numpy()
        bad_qacc = (self._data.overflow.numpy() & self._badqacc_bit) != 0
        bad = self._count_bad(bad_qacc, self._bad_qacc, active)
        bad |= self._count_bad(~(np.abs(qpos) <= _MAXVAL).all(axis=1), self._bad_qpos, active)
        bad |= self._count_bad(~(np.abs(qvel) <= _MAXVAL).all(axis=1), self._bad_qvel, active)
        if bad.any():  # as MuJoCo does: reset the world (mj_resetData's state) and carry on
            qpos[bad], qvel[bad] = self.model.qpos0, 0.0
            self._stale = True
        if active is None:
            self._host["qpos"][...] = qpos
            self._host["qvel"][...] = qvel
        else:
            self._host["qpos"][active] = qpos[active]
            self._host["qvel"][active] = qvel[active]

    def _upload(self, active: np.ndarray | None) -> None:
        """The host rows the device does not hold yet, as float32: the controls always; the
        state after it was set, a world reset, or the active set changed (inactive worlds get
        the initial state, no control, no push); pushes while any is on. Between those the
        device's state is exactly the host's (float32 values both): nothing else needs to go."""
        same = (active is None) == (self._stepped is None) and (
            active is None or np.array_equal(active, self._stepped)
        )
        self._stale |= not same
        self._stepped = None if active is None else active.copy()
        pushing = bool(self._host["xfrc_applied"].any())
        names = ["ctrl"]
        if self._stale:
            names += ["qpos", "qvel"]
        if pushing or self._pushed:  # a push on, or one to clear (inactive rows: never on)
            names.append("xfrc_applied")
        for name in names:
            staged = self._stage[name]
            np.copyto(staged, self._host[name], casting="same_kind")
            if active is not None and name in self._initial:
                staged[~active] = self._initial[name]
            getattr(self._data, name).assign(staged)
        self._stale, self._pushed = False, pushing

    def _count_bad(self, bad: np.ndarray, warning: int, active: np.ndarray | None) -> np.ndarray:
        """Raise ``warning``'s counter of each stepped world flagged ``bad`` (NaN compares
        False, so ``~(|x| <= max)`` flags it); returns the flags of the stepped worlds."""
        if active is not None:
            bad &= active
        if bad.any():
            self.warning[bad, warning, 1] += 1
        return bad

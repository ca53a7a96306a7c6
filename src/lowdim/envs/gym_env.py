"""Any Gymnasium environment with Box spaces, behind the interface the closed loop drives.

``--env gym:<id>`` (``gym:Pendulum-v1``, or ``gym:mypkg/MyEnv-v0`` after ``lowdim --import
mypkg``, whose import registers the id) names the environment ``gymnasium.make(id)`` builds, on
the *general path*: :class:`GymEnv` holds ``nsim`` such environments in this process (a
same-process vector env, as ``gymnasium.vector.SyncVectorEnv`` is) and steps them one after the
other. It does not use ``SyncVectorEnv`` itself because that steps every sub-environment at every
step and resets those that end (or, with autoreset disabled, refuses to step them), while
lowdim's closed loop (:mod:`lowdim.envs.rollout`) freezes a terminated simulation, or keeps
stepping it for the long rollouts of an evaluation. The registered MuJoCo tasks (``Hopper``, ...)
stay on the fast path (:class:`~lowdim.envs.BatchEnv` on ``mujoco.batch``), which is the default;
``gym:Hopper-v5`` steps Gymnasium's own ``Hopper-v5`` and gives the same returns.

Semantics, as :class:`~lowdim.envs.BatchEnv` has them where they apply:

- The observation and action dimensions are those of the spaces, which must be 1-D ``Box``
  spaces (anything else is refused with a ``ValueError`` naming the space); observations are
  read as float64 (they are also the states the dimension estimators measure); actions are
  clipped to the action space's bounds by the closed loop (:func:`lowdim.envs.rollout.
  action_bounds`) and handed over as float64 rows.
- Seeds: :meth:`GymEnv.reset` seeds simulation ``i`` with ``seeds[i]`` (Gymnasium's
  ``reset(seed=...)``); given a generator instead, it draws the seeds from it, one 64-bit draw
  per simulation in order (:func:`episode_seeds`). A simulation's trajectory therefore depends on
  its seed and its actions only, never on how many simulations are stepped together, and the
  first ``k`` episodes of ``lowdim evaluate --episodes n`` are those of ``--episodes k``.
- A simulation that terminates leaves :attr:`GymEnv.active` (reward 0, state frozen) unless the
  caller keeps stepping it. Truncation (Gymnasium's ``TimeLimit``) is ignored: the caller's
  ``steps`` (and ``return_steps``) decide how long a rollout lasts, as they do for the tasks.
- Every reset and step is checked (the environment is not lowdim's, so it is not trusted): an
  observation must be real numbers (bool, integer or float; not complex, not a dict or tuple:
  ``gymnasium.wrappers.FlattenObservation`` makes those a Box) of exactly the declared shape
  ``(obs_dim,)``, and finite; a reward one finite real number (a Python or NumPy scalar, or an
  array holding exactly one real number, which is unambiguous; a longer array is refused);
  ``terminated`` a bool; ``reset`` must return ``(observation, info)`` and ``step`` five
  values. An environment that breaks any of these, or raises inside ``reset`` or ``step``,
  stops the work with a :class:`GymEnvError` (a ``ValueError``: one line on the command line,
  exit 2) naming the environment, the episode (and its reset seed) and the step, so a broken
  environment never yields a number that looks like a result. :func:`gym_spec` already resets
  and steps one copy of an environment from outside Gymnasium once, so most such faults are
  refused before any file is written.
  Gymnasium's passive checker is off (``disable_env_checker=True``): these checks replace it,
  and its warnings would be extra lines on stderr.
- A ``MujocoEnv`` whose MuJoCo instability counters rose (MuJoCo reset it) is
  :attr:`GymEnv.unstable`, as on the fast path: a physics blow-up under a disturbance or a bad
  policy, counted as a failed rollout, not an error of the environment.
- ``x_position`` is ``data.qpos[0]`` of a ``MujocoEnv`` and NaN otherwise (the authors' final-x
  failure rule then never fires). Initial states (``set_state``) are for lowdim's tasks.
- Pushes (``push_body``: ``lowdim evaluate --push-body NAME``): on a ``MujocoEnv`` only, on the
  body of that name. :attr:`GymEnv.xfrc_applied` is then a ``(nsim, nbody, 6)`` buffer that the
  closed loop's :class:`~lowdim.envs.disturbances.Pusher` writes as on the fast path (force in the
  x-z plane at the body's centre of mass, world frame), copied into each simulation's
  ``data.xfrc_applied`` before its step; so ``gym:Hopper-v5`` pushed on ``torso`` equals the fast
  path's pushed Hopper from the same initial states and draws. A body the model does not have is
  refused naming a few it has; pushes on an environment that is not a ``MujocoEnv`` are refused.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from lowdim.envs.checks import check_rng, positive_int, read_only
from lowdim.envs.gym_names import GYM_PREFIX, gym_id, is_gym_name
from lowdim.envs.task_registry import TASKS

SEED_HIGH = 2**63
"""Seeds drawn from a generator are uniform in ``[0, SEED_HIGH)`` (one 64-bit draw each)."""
SIM_BYTES = 1 << 18
"""Memory assumed per simulation of a ``gym:`` id (a Python env object and its buffers; a
MuJoCo one holds an ``MjData``): :func:`lowdim.envs.memory.simulation_bytes`."""


class GymEnvError(ValueError):
    """A ``gym:<id>`` environment that broke the contract lowdim reads it by (module
    docstring): raised inside ``reset``/``step``, or returned something that is not a finite
    real observation of its declared shape, a finite real reward, a bool ``terminated``. The
    message names the environment, the episode and the step, in one line. Bad input (exit 2
    on the command line), never a result: no caller counts it as a failed rollout."""

    def prefixed(self, text: str) -> GymEnvError:
        """This error after ``text`` (``"calibrating action noise std at 0.2: "``)."""
        return GymEnvError(text + str(self))


@dataclass(frozen=True)
class GymSpec:
    """What lowdim reads about a ``gym:`` environment (the role :class:`~lowdim.envs.EnvSpec`
    plays for a task): ``name`` (``"gym:Pendulum-v1"``, also its ``task``: a policy trained on
    it is for it alone), the Gymnasium id and the dimensions of its Box spaces."""

    name: str
    gymnasium_id: str
    obs_dim: int
    act_dim: int
    mujoco: bool  # a gymnasium MujocoEnv (qpos, instability counters)
    bodies: tuple[str, ...] = ()  # a MujocoEnv's body names, body id order (0: world)

    @property
    def task(self) -> str:
        return self.name


def canonical_gym_name(name: str) -> str:
    """``"gym:Pendulum-v1"`` for any accepted spelling, once :func:`gym_spec` accepts it."""
    return gym_spec(name).name


def gym_spec(name: str) -> GymSpec:
    """The :class:`GymSpec` of ``gym:<id>``, built once per id (by making one environment).

    Raises ``ValueError`` for an id Gymnasium does not know (saying that a package's id needs
    ``lowdim --import PKG``), an environment that cannot be made, and spaces that are not 1-D
    ``Box`` spaces (naming them)."""
    return _spec(gym_id(name))


@lru_cache(maxsize=64)  # a failure is not cached: an --import may register the id later
def _spec(env_id: str) -> GymSpec:
    env = make_gym_env(env_id)
    try:
        obs_dim = _box_dim(env.observation_space, env_id, "observation")
        act_dim = _box_dim(env.action_space, env_id, "action")
        if not np.issubdtype(env.action_space.dtype, np.floating):
            raise ValueError(
                f"gym:{env_id}: its action space {env.action_space} holds integers; a linear "
                "policy's actions are real numbers (a Box of floats)"
            )
        mujoco = hasattr(env.unwrapped, "data") and hasattr(env.unwrapped, "model")
        bodies: tuple[str, ...] = ()
        if mujoco:
            model = env.unwrapped.model
            bodies = tuple(model.body(i).name for i in range(model.nbody))
        if not type(env.unwrapped).__module__.startswith("gymnasium."):  # not Gymnasium's own
            _probe(env, f"{GYM_PREFIX}{shown_text(env_id)}", obs_dim, act_dim)
    finally:
        _close(env)
    return GymSpec(f"{GYM_PREFIX}{env_id}", env_id, obs_dim, act_dim, mujoco, bodies)


def _probe(env: Any, name: str, obs_dim: int, act_dim: int) -> None:
    """One checked reset (seed 0) and one checked step (the action nearest zero in the Box) of
    ``env``, a copy made for the spec alone: an environment broken from the start is refused
    before any command writes a file. Its own copy, so no result depends on it. Gymnasium's own
    environments (``gym:Hopper-v5``, ``gym:Pendulum-v1``) are not probed: they keep their
    contract, and making their spec stays free of simulation."""
    row = np.zeros(obs_dim)
    obs, _ = _checked_reset(env, 0, name, 0)
    _put_observation(row, obs, name, "reset", 0, 0)
    space = env.action_space
    action = np.clip(np.zeros(act_dim), space.low, space.high).astype(np.float64)
    obs, reward, _ = _checked_step(env, action, name, 0, 0, 1)
    _put_observation(row, obs, name, "step 1", 0, 0)
    _reward(reward, name, 0, 0, 1)


def push_body_id(name: str, body: str) -> int:
    """The id of body ``body`` of the ``MujocoEnv`` ``gym:<id>`` ``name``, the body pushes act
    on. Raises ``ValueError`` in one line for an environment that is not a ``MujocoEnv``
    (pushes need MuJoCo's ``xfrc_applied``) and for a body its model does not have (naming a
    few it has)."""
    spec = gym_spec(name)
    if not spec.mujoco:
        raise ValueError(
            f"pushes need a MuJoCo environment; {spec.name} is not a gymnasium MujocoEnv "
            "(no bodies to push): use action or observation noise"
        )
    if not isinstance(body, str) or not body.strip() or body == spec.bodies[0]:
        raise ValueError(f"--push-body needs a body of {spec.name}: {_some_bodies(spec)}")
    if body not in spec.bodies:
        raise ValueError(
            f"{spec.name} has no body {body[:40]!r}; its bodies are {_some_bodies(spec)}"
        )
    return spec.bodies.index(body)


def _some_bodies(spec: GymSpec, shown: int = 8) -> str:
    names = [b for b in spec.bodies[1:] if b]  # body 0 is the world
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more


def task_twin(name: str) -> str | None:
    """The registered task whose Gymnasium model ``gym:<id>`` steps (``gym:Hopper-v5`` ->
    ``Hopper``, ``gym:Hopper-v4`` -> ``Hopper-v4``), or None: a policy trained on either fits
    the other (the same observation, action and model)."""
    if not is_gym_name(name):
        return None
    base, _, version = gym_id(name).rpartition("-v")
    task = TASKS.get(base)
    if task is None or not version.isdigit():
        return None
    for spec in (task.spec, task.v4):
        if spec is not None and spec.version == int(version):
            return spec.name
    return None


def make_gym_env(env_id: str) -> Any:
    """``gymnasium.make(env_id)``, its failures as one ``ValueError`` that says what to do."""
    import gymnasium
    from gymnasium.error import Error as GymnasiumError

    if not env_id:
        raise ValueError("gym: needs a Gymnasium id after it, e.g. gym:Pendulum-v1")
    try:
        gymnasium.spec(env_id)
    except GymnasiumError as exc:
        namespace = env_id.split("/")[0] if "/" in env_id else None
        if namespace and all(part.isidentifier() for part in namespace.split(".")):
            hint = (
                f"an id of namespace {namespace} exists once its package is imported: lowdim "
                f"--import {namespace} (or the module that registers it)"
            )
        elif namespace:  # not a module name (a path, say): no --import can register it
            hint = "a Gymnasium id reads [namespace/]Name-vN, its namespace a Python package"
        else:
            hint = (
                "an id that a package of yours registers (gym:mypkg/MyEnv-v0) needs lowdim "
                "--import mypkg"
            )
        reason = shown_text(str(exc).rstrip("."), 4 * SHOWN_CHARACTERS)
        raise ValueError(
            f"unknown Gymnasium environment gym:{shown_text(env_id)}: {reason}; {hint}"
        ) from None
    try:  # the passive checker off: GymEnv checks every reset and step itself, in one line
        return gymnasium.make(env_id, disable_env_checker=True)
    except Exception as exc:  # the environment's own code, or a missing dependency of it
        raise ValueError(
            f"gym:{env_id}: gymnasium.make failed ({type(exc).__name__}: {exc})"
        ) from None


SHOWN_CHARACTERS = 80
"""An id or message from the user longer than this is shown cut, with its length."""


def shown_text(text: str, limit: int = SHOWN_CHARACTERS) -> str:
    """``text`` as an error line shows it: whole up to ``limit`` characters, else its start,
    an ellipsis and how long it is (a 5,000-character id is not echoed whole)."""
    if len(text) <= limit:
        return text
    return f"{text[: limit - 20]}... ({len(text):,} characters)"


# ------------------------------------------------------- what a foreign env may return
FIX = "fix the environment: lowdim uses nothing a broken one returns"


def _where(name: str, step: str, episode: int, seed: int) -> str:
    """Where it happened: episode 0 is :func:`gym_spec`'s check of a copy, before any work."""
    if episode == 0:
        return f"{name}, checked before use (reset seed {seed}), {step}"
    return f"{name}, episode {episode} (reset seed {seed}), {step}"


def _refuse(name: str, step: str, episode: int, seed: int, what: str) -> GymEnvError:
    return GymEnvError(f"{_where(name, step, episode, seed)}: {what}; {FIX}")


def _raised(name: str, step: str, episode: int, seed: int, exc: BaseException) -> GymEnvError:
    told = shown_text(" ".join(str(exc).split()), 2 * SHOWN_CHARACTERS)
    return GymEnvError(
        f"{_where(name, step, episode, seed)}: the environment raised "
        f"{type(exc).__name__}{': ' + told if told else ''}; {FIX}"
    )


def _checked_reset(env: Any, seed: int, name: str, episode: int) -> tuple[Any, Any]:
    """``env.reset(seed=seed)`` as ``(obs, info)``; its exceptions (SystemExit too: a plugin's
    env must not end lowdim silently) and a return of another form as :class:`GymEnvError`."""
    try:
        result = env.reset(seed=seed)
    except (Exception, SystemExit) as exc:
        raise _raised(name, "reset", episode, seed, exc) from None
    if not isinstance(result, tuple) or len(result) != 2:
        what = f"reset returned {_kind(result)}, not (observation, info) as Gymnasium's has it"
        raise _refuse(name, "reset", episode, seed, what)
    return result


def _checked_step(
    env: Any, action: np.ndarray, name: str, episode: int, seed: int, t: int
) -> tuple[Any, Any, bool]:
    """``env.step(action)`` as ``(obs, reward, terminated)``, ``terminated`` a checked bool;
    exceptions and a return of another form as :class:`GymEnvError`."""
    try:
        result = env.step(action)
    except (Exception, SystemExit) as exc:
        raise _raised(name, f"step {t}", episode, seed, exc) from None
    if not isinstance(result, tuple) or len(result) != 5:
        what = f"step returned {_kind(result)}, not (obs, reward, terminated, truncated, info)"
        raise _refuse(name, f"step {t}", episode, seed, what)
    terminated = _flag(result[2])
    if terminated is None:
        what = f"terminated is {_kind(result[2])}, not a bool"
        raise _refuse(name, f"step {t}", episode, seed, what)
    return result[0], result[1], terminated


def _flag(value: Any) -> bool | None:
    """``value`` as a bool if it is one (a NumPy bool, 0 or 1, a one-element array of
    those), else None: a text or a longer array is no answer to "terminated?"."""
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if not isinstance(value, np.ndarray | int | np.integer):
        return None
    array = np.asarray(value)
    if array.size != 1 or array.dtype.kind not in "biu" or array.item() not in (0, 1):
        return None
    return bool(array.item())


def _kind(value: Any) -> str:
    """What ``value`` is, in a few words, for an error line (never its whole text)."""
    if isinstance(value, np.ndarray):
        return f"an array of {value.dtype}, shape {value.shape}"
    if isinstance(value, tuple | list):
        return f"a {type(value).__name__} of {len(value)}"
    return f"a {type(value).__name__}"


def _put_observation(
    row: np.ndarray, obs: Any, name: str, step: str, episode: int, seed: int
) -> None:
    """Write ``obs`` into ``row`` (float64, ``(obs_dim,)``) if it is real numbers of exactly
    that shape and finite, else :class:`GymEnvError` saying which of these it is not."""
    if not (isinstance(obs, np.ndarray) and obs.dtype.kind in "biuf" and obs.shape == row.shape):
        problem = _observation_problem(obs, row.shape)
        if problem:
            raise _refuse(name, step, episode, seed, problem)
    row[...] = obs
    if not np.isfinite(row).all():
        bad = int((~np.isfinite(row)).sum())
        kind = "nan" if np.isnan(row).any() else "inf"
        what = f"its observation is not finite ({kind} in {bad} of {row.size} entries)"
        raise _refuse(name, step, episode, seed, what)


def _observation_problem(obs: Any, shape: tuple[int, ...]) -> str:
    """Why ``obs`` is not real numbers of ``shape`` ('' when it is: a list, a float32 array)."""
    flatten = "a 1-D Box needs one array (gymnasium.wrappers.FlattenObservation makes one)"
    if isinstance(obs, Mapping):
        keys = ", ".join(shown_text(str(k), 20) for k in list(obs)[:4])
        return f"its observation is a dict (keys {keys}); {flatten}"
    try:
        array = np.asarray(obs)
    except Exception:  # ragged tuples and lists, objects NumPy cannot read
        return f"its observation is {_kind(obs)} that is not one array of numbers; {flatten}"
    if array.dtype.kind == "c":
        return (
            f"its observation is complex ({array.dtype}); lowdim's states are real numbers: "
            "return the real and imaginary parts as separate entries"
        )
    if array.dtype.kind not in "biuf":
        return f"its observation is {_kind(obs)} of {array.dtype}, not real numbers"
    if array.shape != shape:
        return f"its observation has shape {array.shape}; its observation space declares {shape}"
    return ""


def _reward(reward: Any, name: str, episode: int, seed: int, t: int) -> float:
    """``reward`` as a float if it is one finite real number, else :class:`GymEnvError`."""
    value = _real_number(reward)
    if value is None:
        what = f"its reward is {_kind(reward)}, not one real number"
        raise _refuse(name, f"step {t}", episode, seed, what)
    if not np.isfinite(value):
        raise _refuse(name, f"step {t}", episode, seed, f"its reward is {value}")
    return value


def _real_number(value: Any) -> float | None:
    """``value`` as a float: a Python or NumPy real scalar, or an array holding exactly one
    real number; None for anything else (text, complex, a longer array)."""
    if not isinstance(value, float | int | np.floating | np.integer):
        try:
            array = np.asarray(value)
        except Exception:
            return None
        if array.dtype.kind not in "biuf" or array.size != 1:
            return None
        value = array.reshape(-1)[0]
    try:
        return float(value)
    except OverflowError:  # a Python int past float64's range
        return float("inf")


def _close(env: Any) -> None:
    """``env.close()``; what a foreign close raises is dropped: it cannot change a result."""
    try:
        env.close()
    except Exception:
        pass


def _box_dim(space: Any, env_id: str, what: str) -> int:
    from gymnasium.spaces import Box

    need = "lowdim's linear policies need 1-D Box observation and action spaces"
    if not isinstance(space, Box):
        kind = type(space).__name__
        raise ValueError(f"gym:{env_id}: its {what} space is {space} ({kind}); {need}")
    if len(space.shape) != 1 or space.shape[0] < 1:
        raise ValueError(f"gym:{env_id}: its {what} space is a Box of shape {space.shape}; {need}")
    return int(space.shape[0])


def episode_seeds(rng: np.random.Generator, n: int) -> np.ndarray:
    """The seeds :meth:`GymEnv.reset` draws from ``rng`` for ``n`` simulations: ``(n,)`` int64,
    one 64-bit draw each, so the first ``k`` of ``n`` are the seeds of ``k``."""
    return rng.integers(0, SEED_HIGH, size=n, dtype=np.int64)


class GymEnv:
    """``nsim`` copies of ``gymnasium.make(id)`` behind :class:`~lowdim.envs.BatchEnv`'s
    interface (module docstring); ``name`` is ``"gym:<id>"``. ``nthread`` is accepted for the
    same signature and ignored: the simulations are stepped one after the other in this
    thread, so results do not depend on it either."""

    def __init__(
        self, name: str, nsim: int, nthread: int | None = None, *, push_body: str | None = None
    ) -> None:
        spec = gym_spec(name)
        self.push_body = push_body
        self.torso_id = -1 if push_body is None else push_body_id(name, push_body)
        nsim = positive_int(nsim, "nsim")
        self.spec = spec
        self.nsim, self.nthread = nsim, 1
        self.obs_dim, self.act_dim = spec.obs_dim, spec.act_dim
        self.envs = [make_gym_env(spec.gymnasium_id) for _ in range(nsim)]
        space = self.envs[0].action_space
        self.action_low = np.asarray(space.low, dtype=np.float64).copy()
        self.action_high = np.asarray(space.high, dtype=np.float64).copy()
        self.seeds = np.zeros(nsim, dtype=np.int64)  # of the last reset
        self._obs = np.zeros((nsim, spec.obs_dim))
        self._reward = np.zeros(nsim)
        self._terminated = np.zeros(nsim, dtype=bool)
        self._unstable = np.zeros(nsim, dtype=bool)
        self._n_unstable = 0
        self._active = np.ones(nsim, dtype=bool)
        self._n_active = nsim
        self._bad_warnings: tuple[int, ...] = ()
        self._t = 0  # steps since the last reset (error lines name the step)
        self._shown_name = f"{GYM_PREFIX}{shown_text(spec.gymnasium_id)}"
        # pushes: the loop's Pusher writes here, _advance copies each row into its MjData
        self._xfrc = None if push_body is None else np.zeros((nsim, len(spec.bodies), 6))
        if spec.mujoco:
            from mujoco import mjtWarning

            first, last = int(mjtWarning.mjWARN_BADQPOS), int(mjtWarning.mjWARN_BADQACC)
            self._bad_warnings = tuple(range(first, last + 1))

    # ----------------------------------------------------------------- state in and out
    def reset(self, rng: np.random.Generator | None = None, *, seeds: Any = None) -> np.ndarray:
        """Reset simulation ``i`` with ``seeds[i]`` (``(nsim,)`` non-negative integers), or with
        seeds drawn from ``rng`` (:func:`episode_seeds`); returns the observations."""
        if seeds is None:
            seeds = episode_seeds(check_rng(rng), self.nsim)
        seeds = np.asarray(seeds)
        if seeds.shape != (self.nsim,) or seeds.dtype.kind not in "iu" or (seeds < 0).any():
            raise ValueError(f"seeds must be {self.nsim} non-negative integers, got {seeds!r}")
        self.seeds = seeds.astype(np.int64)
        if self._xfrc is not None:
            self._xfrc.fill(0.0)  # as MuJoCo's reset clears xfrc_applied
        self._t = 0
        name = self._shown_name
        for i, env in enumerate(self.envs):
            seed = int(seeds[i])
            obs, _ = _checked_reset(env, seed, name, i + 1)
            _put_observation(self._obs[i], obs, name, "reset", i + 1, seed)
        self._reward.fill(0.0)
        self._terminated.fill(False)
        self._unstable.fill(False)
        self._n_unstable = 0
        self.set_active(np.ones(self.nsim, dtype=bool))
        return self._obs.copy()

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        raise ValueError(
            f"{self.spec.name} starts from its own reset; initial states (init_qpos/init_qvel) "
            "are for lowdim's tasks"
        )

    @property
    def xfrc_applied(self) -> np.ndarray:
        """The ``(nsim, nbody, 6)`` forces applied at the next step (``push_body`` given)."""
        if self._xfrc is None:
            raise ValueError(
                f"pushes on {self.spec.name} (the general path) need the body to push: "
                "--push-body NAME (push_body=...), on a MuJoCo environment"
            )
        return self._xfrc

    @property
    def obs(self) -> np.ndarray:
        return self._obs.copy()

    @property
    def x_position(self) -> np.ndarray:
        """``data.qpos[0]`` of each simulation of a ``MujocoEnv``, else NaN (a copy)."""
        if not self.spec.mujoco:
            return np.full(self.nsim, np.nan)
        return np.array([float(env.unwrapped.data.qpos[0]) for env in self.envs])

    @property
    def active(self) -> np.ndarray:
        return read_only(self._active)

    @property
    def unstable(self) -> np.ndarray:
        return read_only(self._unstable)

    def set_active(self, mask: np.ndarray) -> None:
        mask = np.asarray(mask)
        if mask.shape != (self.nsim,) or mask.dtype != bool:
            raise ValueError(f"active mask must be a bool array of shape ({self.nsim},)")
        self._active[...] = mask
        self._n_active = int(self._active.sum())

    def close(self) -> None:
        for env in self.envs:
            _close(env)

    # ----------------------------------------------------------------------------- step
    def step(
        self, actions: np.ndarray, *, stop_terminated: bool = True
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance the active simulations one step with ``actions`` ``(nsim, act_dim)`` (not
        clipped here); returns copies of ``(obs, reward, terminated)``."""
        array = np.asarray(actions, dtype=np.float64)
        if array.shape != (self.nsim, self.act_dim) or not np.isfinite(array).all():
            raise ValueError(
                f"actions must be finite, shape {(self.nsim, self.act_dim)}, got {array.shape}"
            )
        self._advance(array, stop_terminated)
        return self._obs.copy(), self._reward.copy(), self._terminated.copy()

    def _advance(
        self, actions: np.ndarray, stop_terminated: bool = True, stop_unstable: bool | None = None
    ) -> None:
        """One step of every active simulation into the buffers (``BatchEnv._advance``)."""
        stop_unstable = stop_terminated if stop_unstable is None else stop_unstable
        self._reward.fill(0.0)
        self._t += 1
        t, name = self._t, self._shown_name
        for i in np.flatnonzero(self._active).tolist():
            env, seed = self.envs[i], int(self.seeds[i])
            if self._xfrc is not None:
                env.unwrapped.data.xfrc_applied[...] = self._xfrc[i]
            obs, reward, terminated = _checked_step(env, actions[i].copy(), name, i + 1, seed, t)
            self._terminated[i] = terminated
            if self._blew_up(env):  # MuJoCo reset it: a failed rollout, as on the fast path
                self._unstable[i] = True
                self._obs[i] = np.asarray(obs, dtype=np.float64).reshape(self.obs_dim)
                self._reward[i] = 0.0  # a simulation that blew up earns nothing
                continue
            _put_observation(self._obs[i], obs, name, f"step {t}", i + 1, seed)
            self._reward[i] = _reward(reward, name, i + 1, seed, t)
        self._n_unstable = int(self._unstable.sum())
        leaving = self._terminated if stop_terminated else np.zeros(self.nsim, dtype=bool)
        if stop_unstable:
            leaving = leaving | self._unstable
        if (self._active & leaving).any():
            self.set_active(self._active & ~leaving)

    def _blew_up(self, env: Any) -> bool:
        """A ``MujocoEnv`` whose MuJoCo instability warnings (bad qpos, qvel, qacc: MuJoCo then
        resets the simulation) were counted since its reset."""
        if not self._bad_warnings:
            return False
        warning = env.unwrapped.data.warning
        return any(warning[k].number for k in self._bad_warnings)

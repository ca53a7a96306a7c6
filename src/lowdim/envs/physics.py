"""The physics back ends: one :class:`Physics` entry per back end, registered by name.

A back end is what integrates the simulations of a :class:`~lowdim.envs.BatchEnv`: it builds
the batched model (``make_batch``, an object with ``mujoco.batch.Batch``'s ``bind``, ``reset``,
``step``, ``forward`` and ``warning``), says what it supports (devices, tasks, ``gym:<id>``
environments, disturbances, its float type) and, optionally, runs a linear policy's whole
rollout itself (``rollout``; otherwise :func:`lowdim.envs.rollout`'s host loop steps it).
Everything else (``train.physics`` in a config, :class:`~lowdim.run.TrainConfig`, the CLI's
``--physics``/``--device`` and their help, ``lowdim bench rollout``) reads this registry, so a
new back end is one :func:`register_physics` call, in lowdim or in a module named with
``lowdim --import``::

    from dataclasses import replace
    from lowdim.envs.physics import get_physics, register_physics

    register_physics(replace(get_physics("mujoco"), name="my-batch", summary="..."))

Built in: ``mujoco`` (``mujoco.batch``, float64, CPU threads; the default and the reference)
and ``warp`` (MuJoCo Warp, float32, on a GPU or Warp's CPU device:
:mod:`lowdim.envs.warp_physics`, :mod:`lowdim.envs.warp_rollout`). This module is the only
place that knows the back ends by name.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from lowdim.envs.gym_names import is_gym_name
from lowdim.envs.specs import env_spec
from lowdim.envs.task_registry import task_names
from lowdim.envs.warp_physics import INSTALL_LINE

DEFAULT_PHYSICS = "mujoco"
"""The default back end: a run on it writes ``config.json`` without a ``physics`` key."""
DISTURBANCE_KINDS = frozenset({"action", "obs", "push"})
"""What a rollout can disturb: action noise, observation noise, pushes."""
_NAME = re.compile(r"[a-z][a-z0-9-]{0,31}")


def _no_problem(device: str) -> str | None:
    return None


def _always() -> bool:
    return True


@dataclass(frozen=True)
class Physics:
    """One physics back end (module docstring).

    ``make_batch(model, nsim, nthread, device, persistent)``: the batched model of ``nsim``
    simulations of the ``mujoco.MjModel`` ``model`` (``persistent``: one MjData per simulation,
    which Ant and Humanoid need for ``cfrc_ext``). ``float_type``: what the back end integrates
    in; anything but ``"float64"`` rounds the state set on the host to what the device holds
    (the batch's ``round_state()``). ``derived_fields``: it computes MuJoCo's derived fields
    (``xpos``, ``cinert``, ...), which Ant and Humanoid read. ``gym_ids``: it runs ``gym:<id>``
    environments (on Gymnasium's own MuJoCo). ``rollout``: a function with
    :func:`lowdim.envs.rollout`'s signature that runs a linear policy's whole rollout on the
    back end (None: the host loop steps ``make_batch``'s batch). ``available()``: whether it can
    run here (its packages installed); ``install``: how to install them.
    """

    name: str
    summary: str
    make_batch: Callable[..., Any]
    devices: tuple[str, ...] = ("cpu",)
    float_type: str = "float64"
    derived_fields: bool = True
    gym_ids: bool = False
    disturbances: frozenset[str] = field(default=DISTURBANCE_KINDS)
    rollout: Callable[..., Any] | None = None
    available: Callable[[], bool] = _always
    install: str = ""
    device_problem: Callable[[str], str | None] = _no_problem
    """Why ``device`` cannot be used on this machine (None: it can), asked before anything
    is written: a reproduce store is not begun for a GPU that is not there."""

    def simulates(self, env_id: str) -> bool:
        """Whether this back end can simulate ``env_id`` (a task name or ``gym:<id>``)."""
        if is_gym_name(env_id):
            return self.gym_ids
        return self.derived_fields or not env_spec(env_id).needs_derived

    def check_task(self, env_id: str) -> None:
        """``ValueError`` unless this back end can simulate ``env_id``."""
        if self.simulates(env_id):
            return
        able = [name for name in task_names() if self.simulates(name)]
        others = [p.name for p in PHYSICS_REGISTRY.values() if p.simulates(env_id)]
        raise ValueError(
            f"--physics {self.name} simulates {', '.join(able) or 'no registered task'}, not "
            f"{env_id}; use --physics {' or '.join(others) or DEFAULT_PHYSICS} for it"
        )

    def check_device(self, device: str, *, key: str = "--physics") -> None:
        """``ValueError`` unless this back end runs on ``device``; ``key``: how the back end is
        chosen where the message is read (``--physics``; ``train.physics =``, a config key)."""
        known = device_names()
        if device not in known:
            raise ValueError(f"device must be one of {', '.join(known)}, got {device!r}")
        if device not in self.devices:
            able = [p.name for p in PHYSICS_REGISTRY.values() if device in p.devices]
            shown = [f'"{n}"' if key.endswith("=") else n for n in able]
            raise ValueError(
                f"--device {device} needs {key} {' or '.join(shown)} ({self.name}: "
                f"{self.summary}; runs on {', '.join(self.devices)})"
            )

    def check_disturbances(self, kinds: set[str]) -> None:
        """``ValueError`` unless this back end's rollouts can apply each of ``kinds``."""
        missing = sorted(set(kinds) - self.disturbances)
        if missing:
            raise ValueError(
                f"--physics {self.name} cannot apply {', '.join(missing)} disturbances "
                f"(it applies {', '.join(sorted(self.disturbances)) or 'none'})"
            )


PHYSICS_REGISTRY: dict[str, Physics] = {}
"""Every registered back end by name, in registration order (the default first)."""


def register_physics(entry: Physics) -> Physics:
    """Add ``entry`` to the registry; ``ValueError`` for a name taken or an entry that cannot
    work (nothing is registered then)."""
    if not isinstance(entry, Physics):
        raise TypeError(f"register_physics takes a Physics, got {type(entry).__name__}")
    name = entry.name
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(
            f"physics {name!r}: a name is 1-32 lower-case letters, digits or '-', a letter first"
        )
    if name in PHYSICS_REGISTRY:
        raise ValueError(f"physics {name!r}: already registered")
    if not callable(entry.make_batch) or not callable(entry.available):
        raise ValueError(f"physics {name!r}: make_batch and available must be functions")
    if entry.rollout is not None and not callable(entry.rollout):
        raise ValueError(f"physics {name!r}: rollout must be a function or None")
    if not entry.devices or not all(isinstance(d, str) and d for d in entry.devices):
        raise ValueError(f"physics {name!r}: devices must name at least one device")
    unknown = set(entry.disturbances) - DISTURBANCE_KINDS
    if unknown:
        raise ValueError(f"physics {name!r}: unknown disturbances {sorted(unknown)}")
    if not isinstance(entry.summary, str) or "\n" in entry.summary or not entry.summary.strip():
        raise ValueError(f"physics {name!r}: its summary must be one line of text")
    PHYSICS_REGISTRY[name] = entry
    return entry


def unregister_physics(name: str) -> None:
    """Remove a registered back end (tests, plugins); the default cannot be removed."""
    if name == DEFAULT_PHYSICS:
        raise ValueError(f"physics {name!r} is the default back end and stays registered")
    PHYSICS_REGISTRY.pop(name, None)


def physics_names() -> tuple[str, ...]:
    """Every registered back end, in registration order."""
    return tuple(PHYSICS_REGISTRY)


def device_names() -> tuple[str, ...]:
    """Every device some registered back end runs on, in order of first mention."""
    return tuple(dict.fromkeys(d for p in PHYSICS_REGISTRY.values() for d in p.devices))


def get_physics(name: str) -> Physics:
    """The back end called ``name``; ``ValueError`` listing the registered ones otherwise."""
    entry = PHYSICS_REGISTRY.get(name) if isinstance(name, str) else None
    if entry is None:
        raise ValueError(
            f"physics must be one of {', '.join(PHYSICS_REGISTRY)} (the registered back ends; "
            f"lowdim --import MODULE may register more), got {name!r}"
        )
    return entry


def env_physics(env: Any) -> Physics:
    """The back end ``env`` simulates on (an env without a ``physics`` name: the default)."""
    return get_physics(getattr(env, "physics", DEFAULT_PHYSICS))


def physics_help() -> str:
    """``--physics``'s help: each registered back end and what it is."""
    parts = [f"{p.name} ({p.summary})" for p in PHYSICS_REGISTRY.values()]
    return f"Physics back end: {' or '.join(parts)} [{DEFAULT_PHYSICS}]."


def device_help() -> str:
    """``--device``'s help: the back ends that run beyond the CPU."""
    other = [p.name for p in PHYSICS_REGISTRY.values() if tuple(p.devices) != ("cpu",)]
    return (
        f"Where --physics {' or '.join(other) or DEFAULT_PHYSICS} runs: "
        f"{' or '.join(device_names())}."
    )


# ----------------------------------------------------------------- the built-in back ends
def _mujoco_batch(model: Any, nsim: int, nthread: int, device: str, persistent: bool) -> Any:
    from mujoco.batch import Batch

    return Batch(model, nsim, nthread, persistent=persistent)


def _warp_batch(model: Any, nsim: int, nthread: int, device: str, persistent: bool) -> Any:
    from lowdim.envs.warp_physics import WarpBatch

    return WarpBatch(model, nsim, device)  # nthread unused: the worlds run on the device


def _warp_rollout(*args: Any, **kwargs: Any) -> Any:
    from lowdim.envs.warp_rollout import device_rollout

    return device_rollout(*args, **kwargs)


def _warp_available() -> bool:
    from lowdim.envs import warp_physics

    return warp_physics.warp_available()


def _warp_device_problem(device: str) -> str | None:
    from lowdim.envs import warp_physics

    if device != "cuda" or not warp_physics.warp_available():
        return None  # the CPU device is always there; a missing Warp is said elsewhere
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        wp, _ = warp_physics.require_warp()  # its "no CUDA driver" warning: said below
        present = wp.is_cuda_available()
    if present:
        return None
    return (
        "--device cuda: Warp finds no CUDA device here (no NVIDIA driver or GPU); use "
        "--device cpu (slow) or run on a machine with an NVIDIA GPU"
    )


register_physics(
    Physics(
        name=DEFAULT_PHYSICS,
        summary="mujoco.batch, float64, CPU threads",
        make_batch=_mujoco_batch,
        gym_ids=True,
    )
)
register_physics(
    Physics(
        name="warp",
        summary="MuJoCo Warp, float32, many worlds on a GPU; pip install 'lowdim[warp]'",
        make_batch=_warp_batch,
        devices=("cpu", "cuda"),
        float_type="float32",
        derived_fields=False,
        rollout=_warp_rollout,
        available=_warp_available,
        install=INSTALL_LINE,
        device_problem=_warp_device_problem,
    )
)

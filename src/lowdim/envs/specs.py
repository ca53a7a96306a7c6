"""What each locomotion task is: Gymnasium v5's HalfCheetah, Hopper and Walker2d, as data.

Every number here is a default of Gymnasium 1.4.0's ``half_cheetah_v5.py``, ``hopper_v5.py`` or
``walker2d_v5.py``; the physics comes from the XML files installed with Gymnasium, loaded from
the package (nothing copied, nothing downloaded). One control step is ``frame_skip`` MuJoCo steps,
so ``dt = timestep * frame_skip``; the observation is ``qpos[1:]`` (the x position is left out)
followed by ``qvel``, clipped to ``[-10, 10]`` for Hopper and Walker2d; the reward is

    forward_reward_weight * (x_after - x_before) / dt + healthy_reward * is_healthy
    - ctrl_cost_weight * sum(action**2)

and Hopper and Walker2d terminate as soon as they are unhealthy (HalfCheetah never does).
"""

from __future__ import annotations

import importlib.util
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

ENV_NAMES: tuple[str, ...] = ("HalfCheetah", "Hopper", "Walker2d")


@dataclass(frozen=True)
class EnvSpec:
    """One task's constants (Gymnasium v5 defaults); ``dt`` is the control step in seconds."""

    name: str
    xml_file: str
    obs_dim: int
    act_dim: int
    frame_skip: int
    timestep: float
    torso_body: str
    terminates: bool
    forward_reward_weight: float
    ctrl_cost_weight: float
    healthy_reward: float
    reset_noise_scale: float
    qvel_noise: str  # "normal" (HalfCheetah: scale * N(0, 1)) or "uniform" (U(-scale, scale))
    obs_qvel_clip: float | None  # observation clips qvel to [-clip, clip]; None: no clipping
    healthy_z_range: tuple[float, float] | None
    healthy_angle_range: tuple[float, float] | None
    healthy_state_range: tuple[float, float] | None  # on state_vector()[2:] (Hopper only)

    @property
    def dt(self) -> float:
        """Seconds per control step, computed as Gymnasium does (``timestep * frame_skip``)."""
        return self.timestep * self.frame_skip

    @property
    def gymnasium_id(self) -> str:
        """The Gymnasium id these semantics are taken from, e.g. ``"Hopper-v5"``."""
        return f"{self.name}-v5"


_SPECS: dict[str, EnvSpec] = {
    "HalfCheetah": EnvSpec(
        name="HalfCheetah",
        xml_file="half_cheetah.xml",
        obs_dim=17,
        act_dim=6,
        frame_skip=5,
        timestep=0.01,
        torso_body="torso",
        terminates=False,
        forward_reward_weight=1.0,
        ctrl_cost_weight=0.1,
        healthy_reward=0.0,
        reset_noise_scale=0.1,
        qvel_noise="normal",
        obs_qvel_clip=None,
        healthy_z_range=None,
        healthy_angle_range=None,
        healthy_state_range=None,
    ),
    "Hopper": EnvSpec(
        name="Hopper",
        xml_file="hopper.xml",
        obs_dim=11,
        act_dim=3,
        frame_skip=4,
        timestep=0.002,
        torso_body="torso",
        terminates=True,
        forward_reward_weight=1.0,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        reset_noise_scale=5e-3,
        qvel_noise="uniform",
        obs_qvel_clip=10.0,
        healthy_z_range=(0.7, float("inf")),
        healthy_angle_range=(-0.2, 0.2),
        healthy_state_range=(-100.0, 100.0),
    ),
    "Walker2d": EnvSpec(
        name="Walker2d",
        xml_file="walker2d_v5.xml",
        obs_dim=17,
        act_dim=6,
        frame_skip=4,
        timestep=0.002,
        torso_body="torso",
        terminates=True,
        forward_reward_weight=1.0,
        ctrl_cost_weight=1e-3,
        healthy_reward=1.0,
        reset_noise_scale=5e-3,
        qvel_noise="uniform",
        obs_qvel_clip=10.0,
        healthy_z_range=(0.8, 2.0),
        healthy_angle_range=(-1.0, 1.0),
        healthy_state_range=None,
    ),
}


def canonical_env_name(name: str) -> str:
    """``"hopper-v5"`` -> ``"Hopper"``: case-insensitive, optional ``-v5`` suffix.

    Raises ``ValueError`` listing the valid names for anything else.
    """
    text = str(name).strip()
    key = text.lower().removesuffix("-v5")
    for valid in ENV_NAMES:
        if valid.lower() == key:
            return valid
    raise ValueError(
        f"unknown environment {text!r}; valid names are {', '.join(ENV_NAMES)} "
        "(case-insensitive, an optional '-v5' suffix is accepted)"
    )


def env_spec(name: str) -> EnvSpec:
    """The :class:`EnvSpec` of ``name`` (any spelling :func:`canonical_env_name` accepts)."""
    return _SPECS[canonical_env_name(name)]


def asset_path(spec: EnvSpec) -> Path:
    """Path of the task's XML inside the installed Gymnasium package (not imported)."""
    found = importlib.util.find_spec("gymnasium")
    if found is None or not found.submodule_search_locations:
        raise ImportError("gymnasium is not installed; it provides the environments' XML files")
    root = Path(next(iter(found.submodule_search_locations)))
    path = root / "envs" / "mujoco" / "assets" / spec.xml_file
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: reinstall gymnasium>=1.4.0")
    return path


@contextmanager
def known_mujoco_warnings_dropped() -> Iterator[None]:
    """Drop MuJoCo's deprecation warning about ``settotalmass`` while compiling a model.

    Gymnasium's ``half_cheetah.xml`` uses that compiler attribute, which MuJoCo 4 reports on
    stderr and appends to ``MUJOCO_LOG.TXT`` in the working folder at every load. Any other
    MuJoCo warning raised meanwhile is re-raised as a Python ``RuntimeWarning``.
    """
    import mujoco

    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
        for message in messages:
            if "settotalmass" not in message:
                warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=3)


def load_model(spec: EnvSpec):  # -> mujoco.MjModel (mujoco imported lazily)
    """Compile the task's model from Gymnasium's XML, exactly as Gymnasium does."""
    import mujoco

    with known_mujoco_warnings_dropped():
        model = mujoco.MjModel.from_xml_path(str(asset_path(spec)))
    if model.opt.timestep != spec.timestep or model.nu != spec.act_dim:
        raise RuntimeError(
            f"{spec.xml_file} does not match lowdim's {spec.name} spec (timestep "
            f"{model.opt.timestep}, {model.nu} actuators): is gymnasium 1.4.x installed?"
        )
    return model

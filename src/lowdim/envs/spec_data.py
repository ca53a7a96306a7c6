"""What each locomotion task is: Gymnasium's HalfCheetah, Hopper, Walker2d (v5 and v4) and
Swimmer, Ant, Humanoid (v5), as data (:class:`EnvSpec`, one per task and version), and its model
compiled from Gymnasium's XML (:func:`load_model`). This module imports nothing of lowdim: the
registry of tasks (:mod:`lowdim.envs.task_registry`) is built on it, and finding a task's spec
by name (:func:`lowdim.envs.specs.env_spec`) above both.

Every number here is a default of Gymnasium 1.4.0's ``<task>_v5.py`` (or ``*_v4.py``); the
physics comes from the XML files installed with Gymnasium, loaded from the package (nothing
copied, nothing downloaded). One control step is ``frame_skip`` MuJoCo steps, so ``dt =
timestep * frame_skip``.

The paper's three tasks (:data:`ENV_NAMES`). The observation is ``qpos[1:]`` (the x position
is left out) followed by ``qvel``, clipped to ``[-10, 10]`` for Hopper and Walker2d; the reward
is the sum of three named terms,

    forward_reward = forward_reward_weight * (x_after - x_before) / dt
    healthy_reward = spec.healthy_reward * is_healthy     (v4: every step, healthy or not)
    ctrl_cost      = ctrl_cost_weight * sum(action**2)    (the action as given, even if MuJoCo
                                                           clamps it to the control range)
    reward = forward_reward + healthy_reward - ctrl_cost

and Hopper and Walker2d terminate as soon as they are unhealthy (HalfCheetah never does).

Swimmer, Ant and Humanoid (v5 only; :data:`TASK_NAMES` lists all six). Their observation
leaves out ``qpos[0:2]`` (x and y) and does not clip ``qvel``; Ant and Humanoid append fields
of MuJoCo's data after the step (``obs_extras``, each without the world body's row, and
``qfrc_actuator`` without the free joint's six dofs):

- Swimmer: ``qpos[2:], qvel`` (8); ``reward = forward_reward - ctrl_cost`` with x from
  ``qpos[0]``; never terminates.
- Ant: ``qpos[2:], qvel, clip(cfrc_ext, -1, 1)[1:]`` (105); x is the torso's ``xpos``;
  healthy while ``qpos``/``qvel`` are finite and ``0.2 <= z <= 1`` (bounds included);
- Humanoid: ``qpos[2:], qvel, cinert[1:], cvel[1:], qfrc_actuator[6:], cfrc_ext[1:]`` (348);
  x is the centre of mass (``body_mass``-weighted ``xipos``); healthy while ``1 < z < 2``;

where z is ``qpos[2]``, and both terminate when unhealthy, with

    forward_reward = forward_reward_weight * (x_after - x_before) / dt
    healthy_reward = spec.healthy_reward * is_healthy
    ctrl_cost      = ctrl_cost_weight * sum(action**2)    (Humanoid: of data.ctrl, the same
                                                           numbers: MuJoCo does not clamp it)
    contact_cost   = contact_cost_weight * sum(forces**2) (forces: Ant's clipped cfrc_ext, all
                                                           bodies; Humanoid's cfrc_ext, the
                                                           cost then clipped to at most 10)
    reward = (forward_reward + healthy_reward) - (ctrl_cost + contact_cost)

summed in that order. As in Gymnasium, these derived quantities are those MuJoCo's data holds
after ``mj_step`` (computed before its last integration; all three XMLs integrate with RK4, so
at the last Runge-Kutta stage) and, for ``cfrc_ext``, after ``mj_rnePostConstraint``, which
Gymnasium calls after every step (see :mod:`lowdim.envs.batch_env`). All three XMLs give the
actuators a control range of ``[-1, 1]`` but Humanoid's, which is ``[-0.4, 0.4]``.

Two versions. The plain name (``"Hopper"``, or ``"Hopper-v5"``) is v5, lowdim's default;
``"Hopper-v4"`` is v4, the semantics of the v2-era models the paper's authors trained on
(``--profile authors``), offered for the paper's three tasks only. v4 differs
from v5 in exactly two ways here:

- the healthy reward of Hopper and Walker2d is paid on every step, the terminating one included
  (``float(is_healthy or terminate_when_unhealthy)``; v5 fixed that, Gymnasium #526);
- Walker2d-v4 loads ``walker2d.xml``, whose right foot (``foot_geom``) has friction 0.9 and left
  foot 1.9; v5's ``walker2d_v5.xml`` gives both feet 1.9.

Everything else (XMLs of HalfCheetah and Hopper, frame skips, reset noise, health ranges,
observation clipping, control costs) is the same, so HalfCheetah-v4 steps exactly as v5.
"""

from __future__ import annotations

import importlib.util
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

ENV_NAMES: tuple[str, ...] = ("HalfCheetah", "Hopper", "Walker2d")  # the paper's three tasks
TASK_NAMES: tuple[str, ...] = (*ENV_NAMES, "Swimmer", "Ant", "Humanoid")  # every task, v5
VERSIONS: tuple[int, ...] = (5, 4)  # Gymnasium versions offered; the first is the default
V4_TASKS: tuple[str, ...] = ENV_NAMES  # the built-in tasks offered in v4 too (others: v5 only)


@dataclass(frozen=True)
class EnvSpec:
    """One task's constants in one Gymnasium version; ``dt`` is the control step in seconds.

    ``name`` is the canonical name, which :func:`env_spec` maps back to this spec: the task for
    v5 (``"Hopper"``), the task and version otherwise (``"Hopper-v4"``); ``task`` is the task
    alone and ``version`` the Gymnasium version.
    """

    name: str
    task: str
    version: int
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
    healthy_reward_every_step: bool  # v4: paid even on the unhealthy (terminating) step
    # Swimmer, Ant and Humanoid; the defaults are the values of the paper's three tasks
    obs_skip_qpos: int = 1  # leading qpos left out of the observation (x; or x and y)
    obs_extras: tuple[str, ...] = ()  # MjData fields after qvel (module docstring)
    forward_position: str = "qpos"  # x of the forward reward: "qpos" (qpos[0]), "xpos" (the
    # torso's, Ant), "mass_center" (Humanoid)
    healthy_z_index: int = 1  # the qpos entry healthy_z_range bounds (Ant, Humanoid: 2)
    healthy_closed: bool = False  # z range with its bounds included (Ant); else strict
    healthy_finite: bool = False  # healthy only while qpos and qvel are finite (Ant)
    contact_cost_weight: float = 0.0  # 0: no contact cost
    contact_force_range: tuple[float, float] | None = None  # Ant: cfrc_ext clipped to it
    contact_cost_max: float | None = None  # Humanoid: the contact cost clipped to at most it

    @property
    def dt(self) -> float:
        """Seconds per control step, computed as Gymnasium does (``timestep * frame_skip``)."""
        return self.timestep * self.frame_skip

    @property
    def needs_cfrc_ext(self) -> bool:
        """Whether a step reads ``cfrc_ext`` (``mj_rnePostConstraint``): Ant, Humanoid."""
        return "cfrc_ext" in self.obs_extras or self.contact_cost_weight != 0.0

    @property
    def needs_derived(self) -> bool:
        """Whether a step reads fields MuJoCo derives from the state (not only qpos, qvel)."""
        return bool(self.obs_extras) or self.forward_position != "qpos" or self.needs_cfrc_ext

    @property
    def gymnasium_id(self) -> str:
        """The Gymnasium id these semantics are taken from, e.g. ``"Hopper-v5"``."""
        return f"{self.task}-v{self.version}"


_V5: dict[str, EnvSpec] = {  # by task
    "HalfCheetah": EnvSpec(
        name="HalfCheetah",
        task="HalfCheetah",
        version=5,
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
        healthy_reward_every_step=False,
    ),
    "Hopper": EnvSpec(
        name="Hopper",
        task="Hopper",
        version=5,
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
        healthy_reward_every_step=False,
    ),
    "Walker2d": EnvSpec(
        name="Walker2d",
        task="Walker2d",
        version=5,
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
        healthy_reward_every_step=False,
    ),
    "Swimmer": EnvSpec(
        name="Swimmer",
        task="Swimmer",
        version=5,
        xml_file="swimmer.xml",
        obs_dim=8,
        act_dim=2,
        frame_skip=4,
        timestep=0.01,
        torso_body="torso",
        terminates=False,
        forward_reward_weight=1.0,
        ctrl_cost_weight=1e-4,
        healthy_reward=0.0,
        reset_noise_scale=0.1,
        qvel_noise="uniform",
        obs_qvel_clip=None,
        healthy_z_range=None,
        healthy_angle_range=None,
        healthy_state_range=None,
        healthy_reward_every_step=False,
        obs_skip_qpos=2,
    ),
    "Ant": EnvSpec(
        name="Ant",
        task="Ant",
        version=5,
        xml_file="ant.xml",
        obs_dim=105,
        act_dim=8,
        frame_skip=5,
        timestep=0.01,
        torso_body="torso",  # Gymnasium's main_body (body 1)
        terminates=True,
        forward_reward_weight=1.0,
        ctrl_cost_weight=0.5,
        healthy_reward=1.0,
        reset_noise_scale=0.1,
        qvel_noise="normal",
        obs_qvel_clip=None,
        healthy_z_range=(0.2, 1.0),
        healthy_angle_range=None,
        healthy_state_range=None,
        healthy_reward_every_step=False,
        obs_skip_qpos=2,
        obs_extras=("cfrc_ext",),
        forward_position="xpos",
        healthy_z_index=2,
        healthy_closed=True,
        healthy_finite=True,
        contact_cost_weight=5e-4,
        contact_force_range=(-1.0, 1.0),
    ),
    "Humanoid": EnvSpec(
        name="Humanoid",
        task="Humanoid",
        version=5,
        xml_file="humanoid.xml",
        obs_dim=348,
        act_dim=17,
        frame_skip=5,
        timestep=0.003,
        torso_body="torso",
        terminates=True,
        forward_reward_weight=1.25,
        ctrl_cost_weight=0.1,
        healthy_reward=5.0,
        reset_noise_scale=1e-2,
        qvel_noise="uniform",
        obs_qvel_clip=None,
        healthy_z_range=(1.0, 2.0),
        healthy_angle_range=None,
        healthy_state_range=None,
        healthy_reward_every_step=False,
        obs_skip_qpos=2,
        obs_extras=("cinert", "cvel", "qfrc_actuator", "cfrc_ext"),
        forward_position="mass_center",
        healthy_z_index=2,
        contact_cost_weight=5e-7,
        contact_cost_max=10.0,
    ),
}


# v4 = v5 but for the healthy reward's bug and Walker2d's v2-era feet (module docstring)
_V4: dict[str, EnvSpec] = {
    task: replace(
        _V5[task],
        name=f"{task}-v4",
        version=4,
        healthy_reward_every_step=_V5[task].terminates,  # HalfCheetah has no healthy reward
        xml_file="walker2d.xml" if task == "Walker2d" else _V5[task].xml_file,
    )
    for task in V4_TASKS
}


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

"""The experiment of ``lowdim reproduce`` as a TOML file: what to train, evaluate and disturb.

A config is read with the standard library's :mod:`tomllib` and checked completely before any
work starts: every unknown key, wrong type, out-of-range number and missing dependency is a
:class:`ConfigError` that names the key (``train.scratch_epochs must be an integer >= 0, got
-1``), so a bad config writes nothing. Every key has a default (the paper's protocol at the
paper's size), so a config names only what it changes.

The schema is the dataclasses below: each field is a key, with its default and the
:class:`~lowdim.params.Rule` that checks it (:func:`setting`), the rule of the library code that
uses the value (``robustness.push_rate`` is :data:`lowdim.envs.disturbances.PUSH_RATE`,
``evaluation.episodes`` :data:`lowdim.evaluate.EPISODES`, ``[ars]`` the fields of
:class:`lowdim.ars.ARSConfig`, ...), so the TOML loader, the commands and the Python API refuse
the same values with the same message, each naming the value as its user gave it. The listing
here and the paper preset (``presets/paper.toml``) are tested against the dataclasses
(tests/test_params.py)::

    envs = ["HalfCheetah", "Hopper", "Walker2d"]   # any registered tasks (-v5/-v4 suffix ok)
    posts = ["identity", "madogram", "variogram", "lower-mesh", "upper-mesh"]
    seeds = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]          # distinct integers >= 0

    [env_posts]                    # optional: an env's own posts instead of `posts`, e.g.
    Hopper = ["madogram", "lower-mesh"]   # its mesh runs' baseline without identity's runs

    [profile]                      # or profile = "paper" | "authors" (a preset, no overrides)
    name = "paper"                 # plus any switch of lowdim.profile.Profile as an override;
    failure = "final-x"            # the default: Table 4's rule (HalfCheetah cannot fail by
                                   # termination)

    [ars]                          # lowdim.ars.ARSConfig: step_size, noise, directions, top,
    directions = 50                # rollout_steps, bias, transient; directions defaults to the
    top = 20                       # profile's (paper 50, authors 60)

    [train]
    scratch_epochs = 750           # identity, madogram, variogram: trained from scratch
    mesh_epochs = 250              # lower-mesh, upper-mesh: continue from MESH_INIT_POST[env]'s
                                   # policy of the same seed (Hopper: madogram, else identity)
    shipped_identity = false       # identity runs (and each env's baseline post, Hopper:
                                   # madogram) use the package's shipped policy
                                   # data/<env>-<post>-seed<k>.npz where one exists
    checkpoint_every = 10
    lockstep = false               # true: the runs of an env that are ready train together,
                                   # one batched rollout per epoch (lowdim.lockstep; each run's
                                   # result is the one it has alone); lowdim's tasks only
    physics = "mujoco"             # the runs' back end (TrainConfig.physics): "mujoco", or
                                   # "warp" (float32 MuJoCo Warp: other runs; its tasks only)

    [evaluation]                   # every trained policy, undisturbed
    episodes = 5                   # rollouts per policy, simulated as one batch
    steps = 10000                  # dimensions over the whole rollout after `transient` states
    return_steps = 1000            # returns over the first 1000 steps
    transient = 200
    seed = 0                       # evaluation seed = seed + the policy's training seed
    table2 = true                  # also under the paper's Table 2 noise (1000-step rollouts)

    [robustness]                   # per env: calibrate on MESH_INIT_POST[env]'s policies, then
    disturbances = ["action", "obs", "push"]   # measure every post; [] skips the stage
    target = 0.2                   # failure rate sought on the baseline group ...
    tolerance = 0.05               # ... within this
    episodes = 10
    steps = 10000
    push_rate = 0.2                # pushes: probability per step (the level is the magnitude)
    seed = 0
    paper_levels = true            # also measure at the paper's Table 4 levels
    max_probes = 12                # the search stops after this many levels

    [mesh_analysis]                # beyond the paper: lowdim.analysis.mesh_mfpt
    enabled = false                # (these settings, not its defaults) of each baseline
    box_sizes = [4.0]              # (identity; Hopper: madogram) and lower-mesh policy:
                                   # reachable-mesh cells and MFPT at each box size
    pushes = 8                     # K push directions (the disturbance set of the mesh)
    magnitude = 150.0              # push force (N); leave it out for the task's default
    max_cells = 5000               # mesh cap: a capped mesh's MFPT is a lower bound
    samples_per_cell = 32          # states expanded per cell (Ulam averaging, cost x this);
                                   # left out: the task's default (lowdim mesh-analysis's)
    refine_rounds = 10             # occupation-weighted redraws of each cell's samples (0: the
                                   # first states to arrive); left out: the task's default
    min_failures = 50              # rounds are added until the rows cover this many failures
                                   # (their transitions / the MFPT) ...
    max_transitions = 400000       # ... or the mesh made this many step-map evaluations
    section = "gait"               # the task's Poincare section; "time": every section_steps
    section_steps = 20             # control steps (any policy, one that stands still too)
    monte_carlo = true             # also the Monte Carlo MFPT (and its interval) of each policy
    mc_episodes = 200
    mc_max_steps = 2000
    seed = 0                       # push directions and Monte Carlo draws

The mesh-analysis stage is off unless ``mesh_analysis.enabled``; a config that does not name the
table has the same :meth:`ExperimentConfig.to_dict` (and so the same store marker) as before
the table existed. Likewise ``train.lockstep`` and ``train.physics`` are in
:meth:`ExperimentConfig.to_dict` only when not their defaults.

``train.lockstep`` changes how the runs are scheduled, never what they
produce: the local back end trains every run of an env whose deps are done in one child
process, with :func:`lowdim.lockstep.train_lockstep` (one rollout of all their perturbed
policies per epoch, so a GPU back end sees thousands of worlds), and each run's policy and
metrics are bit for bit those of training it alone. ``train.physics = "warp"`` trains on MuJoCo
Warp (float32: other policies than ``"mujoco"``'s, and another run ``config.json``); shipped
runs stay the mujoco runs that made them, and evaluations and robustness simulate on MuJoCo.

An env may be ``gym:<id>`` (any Gymnasium environment with 1-D Box spaces, on
the general path, :mod:`lowdim.envs.gym_env`). Its baseline post is ``identity``, no policy
ships for it (``train.shipped_identity`` trains it from scratch), the paper has no numbers for
it, and its store folder is ``gym.<escaped id>`` (:func:`lowdim.experiment.store.env_folder`).
What needs a lowdim task is refused naming the key, before anything runs: ``push`` in
``robustness.disturbances`` (a task names its push body; ``lowdim evaluate --push-body`` pushes
a MujocoEnv's named body), ``mesh_analysis.enabled`` (a task's Poincare section, push body and
initial states), a profile whose ``env_version`` is not v5, and, for an environment that is not
a MujocoEnv (no x), ``profile.failure = "final-x"`` with disturbances: use ``"termination"``.
So a Pendulum config names ``profile.failure = "termination"`` and
``robustness.disturbances = ["action", "obs"]`` (or ``[]``).

The robustness stage needs a failure rule that can fail every env: HalfCheetah never terminates,
so with it use ``profile.failure = "final-x"`` (the authors' rule, which Table 4 used).

Dependencies checked here, per env on the posts it runs (``env_posts`` or ``posts``): a mesh
post needs its init post (Hopper's mesh runs need ``madogram``), the robustness stage needs each
env's baseline post, and mesh posts need ``ars.rollout_steps >= ars.transient + 3``.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import Field, asdict, dataclass, field, fields, replace
from importlib.resources import files
from pathlib import Path
from typing import Any

from lowdim.ars import ARSConfig
from lowdim.disturbance_registry import PAPER_DISTURBANCES
from lowdim.envs.disturbances import PUSH_MAGNITUDE, PUSH_RATE
from lowdim.envs.physics import DEFAULT_PHYSICS, get_physics, physics_names
from lowdim.envs.specs import ENV_NAMES
from lowdim.envs.tasks import task_names, v4_task_names
from lowdim.evaluate import EPISODES, RETURN_STEPS, STEPS, TRANSIENT
from lowdim.limits import CHECKPOINT_EVERY, EPOCHS, MAX_CONFIG_KEY_PARTS, SEED
from lowdim.params import ParamError, Rule, check_field, ruled
from lowdim.postprocess import continued_posts, postprocessor_names
from lowdim.profile import Profile
from lowdim.robustness import DISTURBANCE, DISTURBANCES, PROBES, TARGET, TOLERANCE

PRESET_NAMES: tuple[str, ...] = ("smoke", "demo", "study", "paper")
ALL_POSTS: tuple[str, ...] = postprocessor_names()
"""The built-in post-processors (the default ``posts``); a config may name any registered one
(:func:`lowdim.postprocess.register`), and those trained from the seed's baseline policy are
the ones whose registry entry says so (``continues_baseline``: the mesh posts, as in the paper's
Table 1 footnote, and correlation and mle beyond the paper)."""
ROBUSTNESS_DISTURBANCES = DISTURBANCES
"""Every registered disturbance (a live view of :mod:`lowdim.disturbance_registry`'s registry); a
config's ``robustness.disturbances`` may name any, and names the paper's three by default."""
CONFIG_MAX_BYTES = 1 << 20
"""A config file larger than this is not a config (ours are well under 5 kB)."""

# The rules of the keys only the protocol has (lowdim.params); every other key's rule is the
# one its library code checks with, imported from where it lives (see the dataclasses below).
ENV = Rule(
    "env",
    str,
    meaning=f"a registered task: {', '.join(task_names())} or one a module registers "
    f"(lowdim.envs.register_task); a -v5 suffix is accepted, -v4 for {', '.join(v4_task_names())}"
    "; or gym:<id>, a Gymnasium environment with 1-D Box spaces",
)
POST = Rule("post", str, choices=postprocessor_names, meaning="a registered post-processor")
SHIPPED_IDENTITY = Rule(
    "shipped_identity",
    bool,
    meaning="identity runs (and each env's baseline post) use the package's shipped policy",
)
TABLE2 = Rule("table2", bool, meaning="also evaluate under the paper's Table 2 noise")
PAPER_LEVELS = Rule("paper_levels", bool, meaning="also measure at the paper's Table 4 levels")
ENABLED = Rule("enabled", bool, meaning="run the mesh-analysis stage (beyond the paper)")
MONTE_CARLO = Rule("monte_carlo", bool, meaning="also the Monte Carlo MFPT of each policy")
LOCKSTEP = Rule(
    "lockstep",
    bool,
    meaning="train the ready runs of each env together, one batched rollout per epoch",
)
PHYSICS = Rule(
    "physics",
    str,
    choices=physics_names,
    meaning="the training runs' physics back end: a registered one (lowdim.envs.physics)",
)
_METASTABILITY = "lowdim.analysis.metastability"  # imports scipy: its rules are read on use
_MESH = "lowdim.analysis.mesh"


def setting(default: Any, rule: Rule | str, *, many: bool = False, min_items: int = 0) -> Any:
    """A config key: its default and the rule that checks it (:func:`lowdim.params.ruled`;
    ``many``: a TOML list of such values, at least ``min_items``, each once)."""
    if isinstance(default, tuple | list):
        return field(default=tuple(default), metadata=ruled(rule, many=many, min_items=min_items))
    return field(default=default, metadata=ruled(rule, many=many, min_items=min_items))


DEFAULT_PROFILE: dict[str, Any] = {"name": "paper", "failure": "final-x"}
"""The profile of a config that names none: the paper's, with Table 4's failure rule (the
authors' final-x; termination cannot fail HalfCheetah), as in the paper preset."""


class ConfigError(ValueError):
    """A config that cannot run; the message names the key and says what to do. ``rule``: the
    :class:`~lowdim.params.Rule` the key's value broke, when it was one key's rule."""

    rule: Rule | None = None

    @classmethod
    def of(cls, message: str, rule: Rule | None) -> ConfigError:
        error = cls(message)
        error.rule = rule
        return error


@dataclass(frozen=True)
class TrainSettings:
    scratch_epochs: int = setting(750, EPOCHS)
    mesh_epochs: int = setting(250, EPOCHS)
    shipped_identity: bool = setting(False, SHIPPED_IDENTITY)
    checkpoint_every: int = setting(10, CHECKPOINT_EVERY)
    lockstep: bool = setting(False, LOCKSTEP)
    physics: str = setting(DEFAULT_PHYSICS, PHYSICS)

    def to_dict(self) -> dict[str, Any]:
        """Plain data; ``lockstep`` and ``physics`` are left out at their defaults (so stores
        made before they existed still match)."""
        out = asdict(self)
        for key, default in (("lockstep", False), ("physics", DEFAULT_PHYSICS)):
            if out[key] == default:
                del out[key]
        return out


@dataclass(frozen=True)
class EvaluationSettings:
    episodes: int = setting(5, EPISODES)
    steps: int = setting(10_000, STEPS)
    return_steps: int = setting(1000, RETURN_STEPS)
    transient: int = setting(200, TRANSIENT)
    seed: int = setting(0, SEED)
    table2: bool = setting(True, TABLE2)


@dataclass(frozen=True)
class RobustnessSettings:
    disturbances: tuple[str, ...] = setting(PAPER_DISTURBANCES, DISTURBANCE, many=True)
    target: float = setting(0.2, TARGET)
    tolerance: float = setting(0.05, TOLERANCE)
    episodes: int = setting(10, EPISODES)
    steps: int = setting(10_000, STEPS)
    push_rate: float = setting(0.2, PUSH_RATE)
    seed: int = setting(0, SEED)
    paper_levels: bool = setting(True, PAPER_LEVELS)
    max_probes: int = setting(12, PROBES)


@dataclass(frozen=True)
class MeshAnalysisSettings:
    """The optional mesh-analysis stage (module docstring; :mod:`lowdim.analysis`)."""

    enabled: bool = setting(False, ENABLED)
    # lowdim mesh-analysis's default (every task)
    box_sizes: tuple[float, ...] = setting((4.0,), f"{_MESH}:BOX_SIZE", many=True, min_items=1)
    pushes: int = setting(8, f"{_METASTABILITY}:PUSHES")
    # None: the task's default (lowdim.analysis.ENV_DEFAULTS); the rule MeshOptions checks with
    magnitude: float | None = setting(None, PUSH_MAGNITUDE)
    max_cells: int = setting(5_000, f"{_MESH}:CELL_CAP")
    samples_per_cell: int | None = setting(None, f"{_MESH}:SAMPLES_PER_CELL")  # None: as magnitude
    refine_rounds: int | None = setting(None, f"{_MESH}:REFINE_ROUNDS")  # None: as magnitude
    min_failures: int = setting(50, f"{_MESH}:MIN_FAILURES")
    max_transitions: int = setting(400_000, f"{_MESH}:TRANSITION_BUDGET")
    section: str = setting("gait", f"{_METASTABILITY}:SECTION")
    section_steps: int = setting(20, f"{_METASTABILITY}:SECTION_STEPS")
    monte_carlo: bool = setting(True, MONTE_CARLO)
    mc_episodes: int = setting(200, f"{_METASTABILITY}:MC_EPISODES")
    mc_max_steps: int = setting(2000, f"{_METASTABILITY}:MC_MAX_STEPS")
    seed: int = setting(0, SEED)

    def to_dict(self) -> dict[str, Any]:
        """Plain data; ``magnitude``, ``samples_per_cell`` and ``refine_rounds`` are left out
        when they are the task's defaults (TOML has no null), ``section`` and
        ``section_steps``, ``min_failures`` and ``max_transitions`` at theirs (so stores made
        before they existed still match)."""
        out = {**asdict(self), "box_sizes": list(self.box_sizes)}
        for key in ("magnitude", "samples_per_cell", "refine_rounds"):
            if out[key] is None:
                del out[key]
        for key, default in (
            ("section", "gait"),
            ("section_steps", 20),
            ("min_failures", 50),
            ("max_transitions", 400_000),
        ):
            if out[key] == default:  # stores made before the key existed still match
                del out[key]
        return out


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment (see the module docstring); build it with :func:`load_config`,
    :func:`parse_config` or :meth:`from_dict`, never by hand without :meth:`validate`."""

    envs: tuple[str, ...] = setting(ENV_NAMES, ENV, many=True, min_items=1)  # the paper's
    posts: tuple[str, ...] = setting(ALL_POSTS, POST, many=True, min_items=1)
    seeds: tuple[int, ...] = setting(tuple(range(10)), SEED, many=True, min_items=1)
    profile: Profile = field(default_factory=lambda: Profile(**DEFAULT_PROFILE))
    ars: ARSConfig = field(default_factory=ARSConfig)
    train: TrainSettings = field(default_factory=TrainSettings)
    evaluation: EvaluationSettings = field(default_factory=EvaluationSettings)
    robustness: RobustnessSettings = field(default_factory=RobustnessSettings)
    mesh_analysis: MeshAnalysisSettings = field(default_factory=MeshAnalysisSettings)
    env_posts: tuple[tuple[str, tuple[str, ...]], ...] = ()
    """(env, posts) pairs: those envs run their own posts instead of ``posts``."""

    def posts_for(self, env: str) -> tuple[str, ...]:
        """The posts trained, evaluated and disturbed on ``env``."""
        return dict(self.env_posts).get(env, self.posts)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists, not tuples) that :meth:`from_dict` turns back into this config;
        the profile and ARS tables list every switch and hyper-parameter. ``mesh_analysis``
        and ``env_posts`` are there only when not the default, nor ``train.lockstep`` and
        ``train.physics`` (so older stores' markers still match)."""
        out = {
            "envs": list(self.envs),
            "posts": list(self.posts),
            "seeds": list(self.seeds),
            "profile": self.profile.to_dict(),
            "ars": self.ars.to_dict(),
            "train": self.train.to_dict(),
            "evaluation": asdict(self.evaluation),
            "robustness": {
                **asdict(self.robustness),
                "disturbances": list(self.robustness.disturbances),
            },
        }
        if self.mesh_analysis != MeshAnalysisSettings():
            out["mesh_analysis"] = self.mesh_analysis.to_dict()
        if self.env_posts:
            out["env_posts"] = {env: list(posts) for env, posts in self.env_posts}
        return out

    @classmethod
    def from_dict(cls, data: Any) -> ExperimentConfig:
        """The config ``data`` (a parsed TOML document) describes; :class:`ConfigError`
        naming the first bad key."""
        return _parse(data)

    def to_toml(self) -> str:
        """This config as TOML that parses back to it (every key spelled out)."""
        data = self.to_dict()
        lines = [f"{k} = {_toml_value(data[k])}" for k in ("envs", "posts", "seeds")]
        sections = ("env_posts", "profile", "ars", "train", "evaluation", "robustness")
        for section in (*sections, "mesh_analysis"):
            if section not in data:
                continue
            lines += ["", f"[{section}]"]
            lines += [f"{k} = {_toml_value(v)}" for k, v in data[section].items()]
        return "\n".join(lines) + "\n"

    def mesh_init_post(self, env: str) -> str:
        """The post whose policy ``env``'s mesh runs continue from (paper Table 1 footnote)."""
        from lowdim.envs import baseline_post

        return baseline_post(env)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


# ---------------------------------------------------------------------------------- parsing


def _check_keys(table: Any, allowed: set[str], where: str) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise ConfigError(f"{where or 'the config'} must be a table, got {table!r}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        key = f"{where}.{unknown[0]}" if where else unknown[0]
        raise ConfigError(
            f"unknown config key {key!r}; the keys{' of [' + where + ']' if where else ''} are: "
            f"{', '.join(sorted(allowed))}"
        )
    return table


def _checked(f: Field, value: Any, key: str) -> Any:
    """``value`` of config key ``key`` by field ``f``'s rule, refused naming the key."""
    try:
        return check_field(f, value, key)
    except ParamError as exc:
        raise ConfigError.of(str(exc), exc.rule) from None


def _field(cls: type, name: str) -> Field:
    return next(f for f in fields(cls) if f.name == name)


def _parse_section(cls: type, value: Any, where: str) -> Any:
    """Table ``[where]`` as a ``cls``: each key it gives checked by its field's rule."""
    table = _check_keys(value, {f.name for f in fields(cls)}, where)
    by_name = {f.name: f for f in fields(cls)}
    return cls(**{key: _checked(by_name[key], raw, f"{where}.{key}") for key, raw in table.items()})


def _parse_envs(value: Any) -> tuple[str, ...]:
    from lowdim.envs import canonical_env_name
    from lowdim.envs.gym_env import is_gym_name
    from lowdim.experiment.store import env_folder

    envs = []
    for i, item in enumerate(_checked(_field(ExperimentConfig, "envs"), value, "envs")):
        if is_gym_name(item):  # the general path (gym_env); its id's own message
            try:
                name = canonical_env_name(item)
                env_folder(name)  # a store folder for it (one safe path component)
            except ValueError as exc:
                raise ConfigError(f"envs[{i}]: {exc}") from None
            envs.append(name)
            continue
        try:
            envs.append(canonical_env_name(item))
        except ValueError:
            raise ConfigError(
                f"envs[{i}]: unknown environment {item[:40]!r}; choose from "
                f"{', '.join(task_names())} (or a task that a module you import registers)"
            ) from None
    if len(set(envs)) < len(envs):
        raise ConfigError(f"envs names {next(e for e in envs if envs.count(e) > 1)} twice")
    return tuple(envs)


def _parse_posts(value: Any, key: str = "posts") -> tuple[str, ...]:
    return _checked(_field(ExperimentConfig, "posts"), value, key)


def _parse_env_posts(value: Any, envs: tuple[str, ...]) -> tuple[tuple[str, tuple[str, ...]], ...]:
    from lowdim.envs import canonical_env_name

    if not isinstance(value, dict):
        raise ConfigError("env_posts must be a table of env = [posts], e.g. Hopper = [...]")
    pairs = []
    for key, posts in value.items():
        try:
            env = canonical_env_name(key)
        except ValueError:
            env = None
        if env not in envs:
            raise ConfigError(
                f"env_posts.{str(key)[:40]}: not one of envs ({', '.join(envs)}); name an env "
                "the config runs"
            )
        if any(env == seen for seen, _ in pairs):
            raise ConfigError(f"env_posts: {env} is named twice")
        pairs.append((env, _parse_posts(posts, f"env_posts.{env}")))
    return tuple(sorted(pairs, key=lambda pair: envs.index(pair[0])))


def _parse_profile(value: Any) -> Profile:
    switches = {f.name for f in fields(Profile)}
    if isinstance(value, str):
        value = {"name": value}
    table = _check_keys(value, switches, "profile")
    table = dict(table)
    table.setdefault("name", "paper")
    if "mesh_d0" in table and isinstance(table["mesh_d0"], int) and table["mesh_d0"] is not True:
        table["mesh_d0"] = float(table["mesh_d0"])
    try:
        return Profile(**table)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"profile: {exc}") from None


def _parse_ars(value: Any, profile: Profile) -> ARSConfig:
    """``[ars]`` as an :class:`~lowdim.ars.ARSConfig`, checked by its own
    :meth:`~lowdim.ars.ARSConfig.validate` (its fields' rules), the keys named ``ars.KEY``."""
    table = dict(_check_keys(value, {f.name for f in fields(ARSConfig)}, "ars"))
    table.setdefault("directions", profile.directions)
    try:
        return ARSConfig(**table).validate()
    except ParamError as exc:
        raise ConfigError.of(str(exc.named(lambda name: f"ars.{name}")), exc.rule) from None


def _parse(data: Any) -> ExperimentConfig:
    top = {f.name for f in fields(ExperimentConfig)}
    data = _check_keys(data, top, "")
    defaults = ExperimentConfig()
    profile = _parse_profile(data.get("profile", DEFAULT_PROFILE))
    train = _parse_section(TrainSettings, data.get("train", {}), "train")
    evaluation = _parse_section(EvaluationSettings, data.get("evaluation", {}), "evaluation")
    robustness = _parse_section(RobustnessSettings, data.get("robustness", {}), "robustness")
    mesh_analysis = _parse_section(
        MeshAnalysisSettings, data.get("mesh_analysis", {}), "mesh_analysis"
    )
    if mesh_analysis.section != "time":  # section_steps means nothing on a gait section
        mesh_analysis = replace(mesh_analysis, section_steps=MeshAnalysisSettings.section_steps)
    envs = _parse_envs(data["envs"]) if "envs" in data else defaults.envs
    seeds = defaults.seeds
    if "seeds" in data:
        seeds = _checked(_field(ExperimentConfig, "seeds"), data["seeds"], "seeds")
    config = ExperimentConfig(
        envs=envs,
        posts=_parse_posts(data["posts"]) if "posts" in data else defaults.posts,
        seeds=seeds,
        profile=profile,
        ars=_parse_ars(data.get("ars", {}), profile),
        train=train,
        evaluation=evaluation,
        robustness=robustness,
        mesh_analysis=mesh_analysis,
        env_posts=_parse_env_posts(data.get("env_posts", {}), envs),
    )
    return validate(config)


def validate(config: ExperimentConfig) -> ExperimentConfig:
    """Check what involves several keys at once; :class:`ConfigError` naming the key."""
    for env in config.envs:
        posts = config.posts_for(env)
        for post in posts:
            init = config.mesh_init_post(env)
            if post in continued_posts() and init not in posts:
                key = _posts_key(config, env)
                raise ConfigError(
                    f"{key}: {post} on {env} continues from the seed's {init} policy (paper "
                    f"Table 1 footnote), but {key} does not list {init!r}; add it to {key}"
                )
    for post in continued_posts():
        if not any(post in config.posts_for(env) for env in config.envs):
            continue
        if config.ars.rollout_steps < config.ars.transient + 3:
            raise ConfigError(
                f"ars.rollout_steps ({config.ars.rollout_steps}) must be at least ars.transient "
                f"+ 3 ({config.ars.transient + 3}): {post} measures the states after the "
                "transient"
            )
    ev = config.evaluation
    if ev.steps < ev.transient + 3:
        raise ConfigError(
            f"evaluation.steps ({ev.steps}) must be at least evaluation.transient + 3 "
            f"({ev.transient + 3}): dimensions are measured on the states after the transient"
        )
    if ev.table2 and ev.transient + 3 > 1000:
        raise ConfigError(
            f"evaluation.transient ({ev.transient}) leaves nothing of Table 2's 1000-step "
            "rollouts; use a smaller transient or table2 = false"
        )
    _check_gym_envs(config)
    _check_training_backend(config)
    rb = config.robustness
    if rb.disturbances:
        from lowdim.robustness import can_fail

        for env in config.envs:
            if not can_fail(env, config.profile):
                raise ConfigError(
                    f"robustness.disturbances: {env} never terminates, so under the failure "
                    f"rule {config.profile.failure!r} it cannot fail; set profile.failure = "
                    '"final-x" (the authors\' rule, which Table 4 used) or '
                    "robustness.disturbances = []"
                )
        for env in config.envs:
            base = config.mesh_init_post(env)
            if base not in config.posts_for(env):
                key = _posts_key(config, env)
                raise ConfigError(
                    f"robustness.disturbances: {env}'s robustness baseline is its {base} "
                    f"policies, but {key} does not list {base!r}; add it or set "
                    "robustness.disturbances = []"
                )
    ma = config.mesh_analysis
    if ma.enabled and not any(mesh_analysis_posts(config, env) for env in config.envs):
        raise ConfigError(
            "mesh_analysis.enabled: the stage compares each env's baseline post (identity; "
            "Hopper: madogram) with lower-mesh, but posts lists neither; add one or set "
            "mesh_analysis.enabled = false"
        )
    if ma.monte_carlo and ma.mc_episodes == 0:
        raise ConfigError(
            "mesh_analysis.mc_episodes = 0 runs no Monte Carlo; set mesh_analysis.monte_carlo "
            "= false for none, or give at least 1 episode"
        )
    return config


GYM_REFUSED_DISTURBANCES = ("push",)
"""Disturbances a reproduce refuses on a ``gym:<id>`` env: pushes need a push body, which only
a registered task names (``lowdim evaluate --push-body`` pushes a MujocoEnv's named body)."""


def _check_gym_envs(config: ExperimentConfig) -> None:
    """What a ``gym:<id>`` env (the general path) cannot run in a reproduce, refused naming the
    key: pushes (no task names its push body), the mesh-analysis stage (it needs a task's
    Poincare section, push body and initial states), a profile other than the paper's
    Gymnasium v5 (checked by the profile itself), and the final-x failure rule on an
    environment that has no x (not a MujocoEnv)."""
    from lowdim.envs.gym_env import gym_spec, is_gym_name

    for env in config.envs:
        if not is_gym_name(env):
            continue
        try:
            config.profile.env_id(env)
        except ValueError as exc:
            raise ConfigError(f"profile: {exc}") from None
        refused = [d for d in config.robustness.disturbances if d in GYM_REFUSED_DISTURBANCES]
        if refused:
            raise ConfigError(
                f"robustness.disturbances: {refused[0]} needs a lowdim task's push body; {env} "
                "is a Gymnasium environment on the general path (lowdim evaluate --push-body "
                'pushes one of its bodies): use ["action", "obs"] for it'
            )
        if config.mesh_analysis.enabled:
            raise ConfigError(
                f"mesh_analysis.enabled: the mesh analysis needs a lowdim task's Poincare "
                f"section, push body and initial states, which {env} (a Gymnasium environment "
                "on the general path) has not; set mesh_analysis.enabled = false"
            )
        if config.robustness.disturbances and config.profile.failure == "final-x":
            if not gym_spec(env).mujoco:
                raise ConfigError(
                    f"robustness.disturbances: {env} is not a MuJoCo environment, so it has no "
                    "final x and the failure rule 'final-x' (the config's default) can never "
                    'fail it; set profile.failure = "termination" or robustness.disturbances '
                    "= []"
                )


def _check_training_backend(config: ExperimentConfig) -> None:
    """``train.physics`` can simulate every env, and ``train.lockstep`` runs only on lowdim's
    tasks (a Gymnasium environment cannot start at given states with its reset noise)."""
    from lowdim.envs.gym_env import is_gym_name

    backend = get_physics(config.train.physics)
    for env in config.envs:
        env_id = config.profile.env_id(env)
        if not backend.simulates(env_id):
            able = [n for n in task_names() if backend.simulates(n)]
            others = [f'"{n}"' for n in physics_names() if get_physics(n).simulates(env_id)]
            raise ConfigError(
                f"train.physics = {backend.name!r} simulates {', '.join(able)}, not {env}; set "
                f"train.physics = {' or '.join(others) or repr(DEFAULT_PHYSICS)}"
            )
    if config.train.lockstep:
        for env in config.envs:
            if is_gym_name(env):
                raise ConfigError(
                    f"train.lockstep: lockstep training runs lowdim's own batched tasks, not "
                    f"{env} (a Gymnasium environment cannot start at given states with its "
                    "reset noise); set train.lockstep = false"
                )


def mesh_analysis_posts(config: ExperimentConfig, env: str) -> list[str]:
    """The posts the mesh-analysis stage analyses on ``env``: its baseline
    (its task's ``baseline_post``: identity; Hopper: madogram) and lower-mesh, those in
    ``posts``."""
    wanted = [config.mesh_init_post(env), "lower-mesh"]
    return [p for p in wanted if p in config.posts_for(env)]


def only_env(config: ExperimentConfig, env: str, where: str = "env") -> ExperimentConfig:
    """``config`` restricted to ``env``, one of its envs (``lowdim reproduce --env``): its
    posts are the env's own (``env_posts`` folded into ``posts``). ``where`` names the value
    in the refusal (the CLI: ``--env``)."""
    from lowdim.envs import canonical_env_name

    try:
        name = canonical_env_name(env)
    except ValueError:
        name = None
    if name not in config.envs:
        raise ConfigError(
            f"{where} {str(env)[:40]!r} is not one of the config's envs "
            f"({', '.join(config.envs)}); name one of them"
        )
    return validate(replace(config, envs=(name,), posts=config.posts_for(name), env_posts=()))


def _posts_key(config: ExperimentConfig, env: str) -> str:
    """The key that lists ``env``'s posts (for messages)."""
    return f"env_posts.{env}" if env in dict(config.env_posts) else "posts"


# ---------------------------------------------------------------------------------- loading


def preset_path(name: str) -> Path:
    """The shipped TOML file of preset ``name``."""
    if name not in PRESET_NAMES:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESET_NAMES)}")
    return Path(str(files("lowdim.experiment") / "presets" / f"{name}.toml"))


def preset_text(name: str) -> str:
    return preset_path(name).read_text(encoding="utf-8")


# A run of MAX_CONFIG_KEY_PARTS dots joining bare or quoted key parts (a float list like
# "0.1, 0.2" never chains: each dot is followed by digits and then a comma or a bracket).
# Anchored at the start of a bare run and possessive, so no input makes it backtrack (a plain
# version took seconds on a 20 kB run of letters); quoted parts may hold escaped quotes.
_LONG_DOTTED_KEY = re.compile(
    r"""(?<![A-Za-z0-9_-])(?:(?:[A-Za-z0-9_-]++|"(?:[^"\\\n]|\\.)*+"|'[^'\n]*+')"""
    r"[ \t]*+\.[ \t]*+)" + f"{{{MAX_CONFIG_KEY_PARTS}}}"
)


def parse_config(text: str, where: str = "the config") -> ExperimentConfig:
    """Parse TOML ``text``; errors name ``where`` and the key."""
    if _LONG_DOTTED_KEY.search(text):
        raise ConfigError(
            f"{where} has a dotted key of more than {MAX_CONFIG_KEY_PARTS} parts; "
            "lowdim's keys have at most 2 (for example robustness.episodes)"
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where} is not valid TOML ({exc})") from None
    except RecursionError:  # arrays nested thousands deep: no config looks like that
        raise ConfigError(f"{where} nests arrays or tables too deeply to be a config") from None
    try:
        return _parse(data)
    except ConfigError as exc:
        raise ConfigError.of(f"{where}: {exc}", exc.rule) from None


def load_config(path: str | Path, where: str | None = None) -> ExperimentConfig:
    """The config in TOML file ``path``; errors start with ``where`` (default: ``config
    'PATH'``; ``lowdim reproduce`` may name its option, ``--config 'PATH'``)."""
    path = Path(path)
    where = where or f"config {str(path)!r}"
    try:
        if not path.is_file():
            raise ConfigError(f"{where} is not a file")
        if path.stat().st_size > CONFIG_MAX_BYTES:
            raise ConfigError(f"{where} is too large to be a config")
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where} cannot be read ({exc})") from None
    return parse_config(text, where)


def load_preset(name: str) -> ExperimentConfig:
    return parse_config(preset_text(name), f"preset {name!r}")

"""The experiment of ``lowdim reproduce`` as a TOML file: what to train, evaluate and disturb.

A config is read with the standard library's :mod:`tomllib` and checked completely before any
work starts: every unknown key, wrong type, out-of-range number and missing dependency is a
:class:`ConfigError` that names the key (``train.scratch_epochs must be an integer >= 0, got
-1``), so a bad config writes nothing. Every key has a default (the paper's protocol at the
paper's size), so a config names only what it changes. The schema::

    envs = ["HalfCheetah", "Hopper", "Walker2d"]   # any of these (a -v5/-v4 suffix is accepted)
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

    [mesh_analysis]                # beyond the paper (issue 11): lowdim.analysis.mesh_mfpt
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
    section = "gait"               # the task's Poincare section; "time": every section_steps
    section_steps = 20             # control steps (any policy, one that stands still too)
    monte_carlo = true             # also the Monte Carlo MFPT (and its interval) of each policy
    mc_episodes = 200
    mc_max_steps = 2000
    seed = 0                       # push directions and Monte Carlo draws

The mesh-analysis stage is off unless ``mesh_analysis.enabled``; a config that does not name the
table has the same :meth:`ExperimentConfig.to_dict` (and so the same store marker) as before
the table existed.

The robustness stage needs a failure rule that can fail every env: HalfCheetah never terminates,
so with it use ``profile.failure = "final-x"`` (the authors' rule, which Table 4 used).

Dependencies checked here, per env on the posts it runs (``env_posts`` or ``posts``): a mesh
post needs its init post (Hopper's mesh runs need ``madogram``), the robustness stage needs each
env's baseline post, and mesh posts need ``ars.rollout_steps >= ars.transient + 2``.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from importlib.resources import files
from pathlib import Path
from typing import Any

from lowdim.ars import ARSConfig
from lowdim.limits import (
    MAX_ARS_NOISE,
    MAX_CELLS,
    MAX_CONFIG_KEY_PARTS,
    MAX_DIRECTIONS,
    MAX_EPISODES,
    MAX_EPOCHS,
    MAX_MC_EPISODES,
    MAX_MC_MAX_STEPS,
    MAX_PROBES,
    MAX_PUSHES,
    MAX_REFINE_ROUNDS,
    MAX_ROLLOUT_STEPS,
    MAX_SAMPLES_PER_CELL,
    MAX_SEED,
    MAX_STEPS,
    short_int,
)
from lowdim.profile import MESH_INIT_POST, Profile

PRESET_NAMES: tuple[str, ...] = ("smoke", "demo", "study", "paper")
ALL_POSTS: tuple[str, ...] = (
    "identity",
    "madogram",
    "variogram",
    "lower-mesh",
    "upper-mesh",
    "correlation",
    "mle",
)
CONTINUED_POSTS: tuple[str, ...] = ("lower-mesh", "upper-mesh", "correlation", "mle")
"""Posts trained for ``train.mesh_epochs`` from the seed's baseline policy (the paper's Table 1
footnote for the mesh posts; correlation and mle, beyond the paper, the same way), measured on
the states after ``ars.transient``."""
ROBUSTNESS_DISTURBANCES: tuple[str, ...] = ("action", "obs", "push")
CONFIG_MAX_BYTES = 1 << 20
"""A config file larger than this is not a config (ours are well under 5 kB)."""


DEFAULT_PROFILE: dict[str, Any] = {"name": "paper", "failure": "final-x"}
"""The profile of a config that names none: the paper's, with Table 4's failure rule (the
authors' final-x; termination cannot fail HalfCheetah), as in the paper preset."""


class ConfigError(ValueError):
    """A config that cannot run; the message names the key and says what to do."""


@dataclass(frozen=True)
class TrainSettings:
    scratch_epochs: int = 750
    mesh_epochs: int = 250
    shipped_identity: bool = False
    checkpoint_every: int = 10


@dataclass(frozen=True)
class EvaluationSettings:
    episodes: int = 5
    steps: int = 10_000
    return_steps: int = 1000
    transient: int = 200
    seed: int = 0
    table2: bool = True


@dataclass(frozen=True)
class RobustnessSettings:
    disturbances: tuple[str, ...] = ROBUSTNESS_DISTURBANCES
    target: float = 0.2
    tolerance: float = 0.05
    episodes: int = 10
    steps: int = 10_000
    push_rate: float = 0.2
    seed: int = 0
    paper_levels: bool = True
    max_probes: int = 12


@dataclass(frozen=True)
class MeshAnalysisSettings:
    """The optional mesh-analysis stage (module docstring; :mod:`lowdim.analysis`)."""

    enabled: bool = False
    box_sizes: tuple[float, ...] = (4.0,)  # lowdim mesh-analysis's default (every task)
    pushes: int = 8
    magnitude: float | None = None  # None: the task's default (lowdim.analysis.ENV_DEFAULTS)
    max_cells: int = 5_000
    samples_per_cell: int | None = None  # None: the task's default, as magnitude
    refine_rounds: int | None = None  # None: the task's default, as magnitude
    section: str = "gait"
    section_steps: int = 20
    monte_carlo: bool = True
    mc_episodes: int = 200
    mc_max_steps: int = 2000
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Plain data; ``magnitude``, ``samples_per_cell`` and ``refine_rounds`` are left out
        when they are the task's defaults (TOML has no null), ``section`` and
        ``section_steps`` at theirs (so stores made before they existed still match)."""
        out = {**asdict(self), "box_sizes": list(self.box_sizes)}
        for key in ("magnitude", "samples_per_cell", "refine_rounds"):
            if out[key] is None:
                del out[key]
        for key, default in (("section", "gait"), ("section_steps", 20)):
            if out[key] == default:  # stores made before the key existed still match
                del out[key]
        return out


@dataclass(frozen=True)
class ExperimentConfig:
    """One experiment (see the module docstring); build it with :func:`load_config`,
    :func:`parse_config` or :meth:`from_dict`, never by hand without :meth:`validate`."""

    envs: tuple[str, ...] = ("HalfCheetah", "Hopper", "Walker2d")
    posts: tuple[str, ...] = ALL_POSTS
    seeds: tuple[int, ...] = tuple(range(10))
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
        and ``env_posts`` are there only when not the default (so older stores' markers still
        match)."""
        out = {
            "envs": list(self.envs),
            "posts": list(self.posts),
            "seeds": list(self.seeds),
            "profile": self.profile.to_dict(),
            "ars": self.ars.to_dict(),
            "train": asdict(self.train),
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
        return MESH_INIT_POST[_task(env)]


def _task(env: str) -> str:
    return env.split("-v")[0]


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


def _int(value: Any, key: str, low: int, high: int | None = None) -> int:
    """An integer ``>= low`` and, given ``high`` (a bound of :mod:`lowdim.limits`), at most it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{key} must be an integer >= {low}, got {value!r}")
    if high is not None and value > high:
        raise ConfigError(f"{key} must be at most {high}, got {short_int(value)}")
    return value


def _count(low: int, high: int) -> Any:
    """The check of a count key: an integer from ``low`` to ``high``."""
    return lambda v, k: _int(v, k, low, high)


def _float(value: Any, key: str, low: float, high: float = math.inf, *, open_low=False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{key} must be a number, got {value!r}")
    value = float(value)
    ok = math.isfinite(value) and (value > low if open_low else value >= low) and value <= high
    if not ok:
        bound = f"> {low}" if open_low else f">= {low}"
        upper = f" and <= {high}" if high < math.inf else ""
        raise ConfigError(f"{key} must be a finite number {bound}{upper}, got {value!r}")
    return value


def _bool(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{key} must be true or false, got {value!r}")
    return value


def _list(value: Any, key: str) -> list[Any]:
    if not isinstance(value, list):
        raise ConfigError(f"{key} must be a list, got {value!r}")
    return value


def _unique(items: list[Any], key: str) -> None:
    seen = set()
    for item in items:
        if item in seen:
            raise ConfigError(f"{key} lists {item!r} twice")
        seen.add(item)


def _parse_envs(value: Any) -> tuple[str, ...]:
    from lowdim.envs import ENV_NAMES, canonical_env_name

    envs = []
    for item in _list(value, "envs"):
        if not isinstance(item, str):
            raise ConfigError(f"envs must list environment names, got {item!r}")
        try:
            name = canonical_env_name(item)
        except ValueError:
            raise ConfigError(
                f"envs: unknown environment {item!r}; choose from {', '.join(ENV_NAMES)}"
            ) from None
        envs.append(name)
    if not envs:
        raise ConfigError("envs is empty; name at least one environment")
    _unique(envs, "envs")
    return tuple(envs)


def _parse_posts(value: Any, key: str = "posts") -> tuple[str, ...]:
    posts = []
    for item in _list(value, key):
        if item not in ALL_POSTS:
            raise ConfigError(
                f"{key}: unknown post-processor {str(item)[:40]!r}; choose from "
                f"{', '.join(ALL_POSTS)}"
            )
        posts.append(item)
    if not posts:
        raise ConfigError(f"{key} is empty; name at least one post-processor")
    _unique(posts, key)
    return tuple(posts)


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


def _parse_seeds(value: Any) -> tuple[int, ...]:
    # < 2**31: results.csv and the report keep seeds as int32 (lowdim.limits.MAX_SEED)
    seeds = [_int(s, "seeds (each)", 0, MAX_SEED) for s in _list(value, "seeds")]
    if not seeds:
        raise ConfigError("seeds is empty; give at least one seed")
    _unique(seeds, "seeds")
    return tuple(seeds)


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
    names = {f.name for f in fields(ARSConfig)}
    table = dict(_check_keys(value, names, "ars"))
    for name, high in (("step_size", math.inf), ("noise", MAX_ARS_NOISE)):
        if name in table:
            table[name] = _float(table[name], f"ars.{name}", 0.0, high, open_low=True)
    for name, high in (
        ("directions", MAX_DIRECTIONS),
        ("top", MAX_DIRECTIONS),
        ("rollout_steps", MAX_ROLLOUT_STEPS),
    ):
        if name in table:
            table[name] = _int(table[name], f"ars.{name}", 1, high)
    if "transient" in table:
        table["transient"] = _int(table["transient"], "ars.transient", 0, MAX_ROLLOUT_STEPS)
    if "bias" in table:
        _bool(table["bias"], "ars.bias")
    table.setdefault("directions", profile.directions)
    top = table.get("top", ARSConfig.top)
    if top > table["directions"]:
        raise ConfigError(f"ars.top ({top}) must be at most ars.directions ({table['directions']})")
    try:
        return ARSConfig(**table).validate()
    except ValueError as exc:
        raise ConfigError(f"ars: {exc}") from None


def _parse_section(cls: type, value: Any, where: str, checks: dict[str, Any]) -> Any:
    table = _check_keys(value, {f.name for f in fields(cls)}, where)
    parsed = {}
    for key, raw in table.items():
        parsed[key] = checks[key](raw, f"{where}.{key}")
    return cls(**parsed)


def _parse_disturbances(value: Any, key: str) -> tuple[str, ...]:
    items = _list(value, key)
    for item in items:
        if item not in ROBUSTNESS_DISTURBANCES:
            raise ConfigError(
                f"{key}: unknown disturbance {item!r}; choose from "
                f"{', '.join(ROBUSTNESS_DISTURBANCES)} (or [] to skip the stage)"
            )
    _unique(items, key)
    return tuple(items)


def _parse_section_kind(value: Any, key: str) -> str:
    if value not in ("gait", "time"):
        raise ConfigError(f'{key} must be "gait" or "time", got {str(value)[:40]!r}')
    return value


def _parse_samples_per_cell(value: Any, key: str) -> int:
    return _int(value, key, 1, MAX_SAMPLES_PER_CELL)


def _parse_refine_rounds(value: Any, key: str) -> int:
    return _int(value, key, 0, MAX_REFINE_ROUNDS)


MAX_SECTION_STEPS = 400
"""The longest time-section step: 3 section states in each undisturbed episode's 800 steps
after the transient (``lowdim.analysis.MeshOptions`` checks the same)."""


def _parse_section_steps(value: Any, key: str) -> int:
    steps = _int(value, key, 1)
    if steps > MAX_SECTION_STEPS:
        raise ConfigError(f"{key} must be at most {MAX_SECTION_STEPS}, got {steps}")
    return steps


def _parse_box_sizes(value: Any, key: str) -> tuple[float, ...]:
    from lowdim.limits import MIN_BOX_SIZE

    sizes = [_float(v, f"{key} (each)", MIN_BOX_SIZE) for v in _list(value, key)]
    if not sizes:
        raise ConfigError(f"{key} is empty; give at least one box size (e.g. [1.4])")
    _unique(sizes, key)
    return tuple(sizes)


def _parse(data: Any) -> ExperimentConfig:
    top = {f.name for f in fields(ExperimentConfig)}
    data = _check_keys(data, top, "")
    defaults = ExperimentConfig()
    profile = _parse_profile(data.get("profile", DEFAULT_PROFILE))
    train = _parse_section(
        TrainSettings,
        data.get("train", {}),
        "train",
        {
            "scratch_epochs": _count(0, MAX_EPOCHS),
            "mesh_epochs": _count(0, MAX_EPOCHS),
            "shipped_identity": _bool,
            "checkpoint_every": _count(1, MAX_EPOCHS),
        },
    )
    evaluation = _parse_section(
        EvaluationSettings,
        data.get("evaluation", {}),
        "evaluation",
        {
            "episodes": _count(1, MAX_EPISODES),
            "steps": _count(1, MAX_STEPS),
            "return_steps": _count(1, MAX_STEPS),
            "transient": _count(0, MAX_STEPS),
            "seed": _count(0, MAX_SEED),
            "table2": _bool,
        },
    )
    robustness = _parse_section(
        RobustnessSettings,
        data.get("robustness", {}),
        "robustness",
        {
            "disturbances": _parse_disturbances,
            "target": lambda v, k: _float(v, k, 0.0, 0.999, open_low=True),
            "tolerance": lambda v, k: _float(v, k, 0.0, 1.0, open_low=True),
            "episodes": _count(1, MAX_EPISODES),
            "steps": _count(1, MAX_STEPS),
            "push_rate": lambda v, k: _float(v, k, 0.0, 1.0, open_low=True),
            "seed": _count(0, MAX_SEED),
            "paper_levels": _bool,
            "max_probes": _count(1, MAX_PROBES),
        },
    )
    mesh_analysis = _parse_section(
        MeshAnalysisSettings,
        data.get("mesh_analysis", {}),
        "mesh_analysis",
        {
            "enabled": _bool,
            "box_sizes": _parse_box_sizes,
            "pushes": _count(1, MAX_PUSHES),
            "magnitude": lambda v, k: _float(v, k, 0.0),
            "max_cells": _count(1, MAX_CELLS),
            "samples_per_cell": _parse_samples_per_cell,
            "refine_rounds": _parse_refine_rounds,
            "section": _parse_section_kind,
            "section_steps": _parse_section_steps,
            "monte_carlo": _bool,
            "mc_episodes": _count(1, MAX_MC_EPISODES),
            "mc_max_steps": _count(1, MAX_MC_MAX_STEPS),
            "seed": _count(0, MAX_SEED),
        },
    )
    if mesh_analysis.section != "time":  # section_steps means nothing on a gait section
        mesh_analysis = replace(mesh_analysis, section_steps=MeshAnalysisSettings.section_steps)
    envs = _parse_envs(data["envs"]) if "envs" in data else defaults.envs
    config = ExperimentConfig(
        envs=envs,
        posts=_parse_posts(data["posts"]) if "posts" in data else defaults.posts,
        seeds=_parse_seeds(data["seeds"]) if "seeds" in data else defaults.seeds,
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
            if post in CONTINUED_POSTS and init not in posts:
                key = _posts_key(config, env)
                raise ConfigError(
                    f"{key}: {post} on {env} continues from the seed's {init} policy (paper "
                    f"Table 1 footnote), but {key} does not list {init!r}; add it to {key}"
                )
    for post in CONTINUED_POSTS:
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
    rb = config.robustness
    if rb.disturbances:
        try:
            from lowdim.robustness import can_fail
        except ImportError:  # reported by the back end's check_ready, before any work
            can_fail = None
        for env in config.envs:
            if can_fail is not None and not can_fail(env, config.profile):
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
    if config.mesh_analysis.enabled and not any(
        mesh_analysis_posts(config, env) for env in config.envs
    ):
        raise ConfigError(
            "mesh_analysis.enabled: the stage compares each env's baseline post (identity; "
            "Hopper: madogram) with lower-mesh, but posts lists neither; add one or set "
            "mesh_analysis.enabled = false"
        )
    return config


def mesh_analysis_posts(config: ExperimentConfig, env: str) -> list[str]:
    """The posts the mesh-analysis stage analyses on ``env``: its baseline
    (``MESH_INIT_POST``: identity; Hopper: madogram) and lower-mesh, those in ``posts``."""
    wanted = [config.mesh_init_post(env), "lower-mesh"]
    return [p for p in wanted if p in config.posts_for(env)]


def only_env(config: ExperimentConfig, env: str) -> ExperimentConfig:
    """``config`` restricted to ``env``, one of its envs (``lowdim reproduce --env``): its
    posts are the env's own (``env_posts`` folded into ``posts``)."""
    from lowdim.envs import canonical_env_name

    try:
        name = canonical_env_name(env)
    except ValueError:
        name = None
    if name not in config.envs:
        raise ConfigError(
            f"--env {str(env)[:40]!r} is not one of the config's envs ({', '.join(config.envs)})"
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
        raise ConfigError(f"{where}: {exc}") from None


def load_config(path: str | Path) -> ExperimentConfig:
    """The config in TOML file ``path``."""
    path = Path(path)
    try:
        if not path.is_file():
            raise ConfigError(f"--config {str(path)!r} is not a file")
        if path.stat().st_size > CONFIG_MAX_BYTES:
            raise ConfigError(f"--config {str(path)!r} is too large to be a config")
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"--config {str(path)!r} cannot be read ({exc})") from None
    return parse_config(text, f"--config {str(path)!r}")


def load_preset(name: str) -> ExperimentConfig:
    return parse_config(preset_text(name), f"preset {name!r}")

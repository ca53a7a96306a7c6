"""Two profiles: the method as the paper writes it, and as its authors' released code ran it.

The paper's numbers (Tables 1-4, the learning curves) come from the authors' code
(sgillen/fractal_rl, 2020), which differs from the paper's text at a dozen points. Each point is
one named switch of :class:`Profile`; two presets fix them all at once::

    Profile("paper")    # the default: the paper's equations, Gymnasium v5
    Profile("authors")  # what their code did, switch by switch (to reproduce their tables)

Every command that trains, evaluates or measures takes ``--profile paper|authors``; the name is
recorded in every ``config.json`` and result. A switch only ever selects between two documented
behaviours; nothing else about a run depends on the profile. The README's paper-versus-authors
table has one row per field below.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

from lowdim.limits import MIN_MESH_D0

PROFILE_NAMES: tuple[str, ...] = ("paper", "authors")

TABLE2_ACTION_STD = 0.01
"""Table 2's action noise (std), on 1000-step rollouts. The caption swaps the two levels; the
authors' code used 0.01 on actions and 0.001 on observations."""
TABLE2_OBS_STD = 0.001
"""Table 2's observation noise (std), on 1000-step rollouts (see :data:`TABLE2_ACTION_STD`)."""


class _BaselinePosts(Mapping[str, str]):
    """Task -> its baseline post, read from the task registry at each use."""

    def _posts(self) -> dict[str, str]:
        from lowdim.envs.tasks import TASKS

        return {name: task.baseline_post for name, task in TASKS.items()}

    def __getitem__(self, task: str) -> str:
        return self._posts()[task]

    def __iter__(self) -> Iterator[str]:
        return iter(self._posts())

    def __len__(self) -> int:
        return len(self._posts())


MESH_INIT_POST: Mapping[str, str] = _BaselinePosts()
"""Which seed's policy the mesh post-processors continue from, by task (paper Table 1 footnote:
Hopper's mesh runs start from its madogram policies): each registered task's ``baseline_post``
(:func:`lowdim.envs.baseline_post`; identity unless its entry says otherwise). The same in both
profiles: it is the protocol."""


@dataclass(frozen=True)
class Profile:
    """The switches where the paper's text and the authors' code differ (one switch each).

    ``Profile("paper")`` and ``Profile("authors")`` are the presets; a switch given by keyword
    overrides its preset's value for an ablation (``Profile("paper", push_hold=True)``), and
    ``to_dict()`` records every switch, so a result always says exactly what ran.
    """

    name: str = "paper"

    ars_step: Literal["paper", "authors"] | None = None
    """1. ARS update. paper: ``alpha / (b * sigma_R) * sum_top (r+ - r-) delta`` with sigma_R the
    population std of the 2b kept returns. authors: ``alpha / (N * sigma_R + 1e-6) * ...`` with N
    the number of directions and sigma_R the sample std (ddof 1): about 3x smaller at N 60, b 20."""

    directions: int | None = None
    """1. Default ARS directions N: the paper's appendix says 50; the authors' runs used 60."""

    normalizer: Literal["chan", "authors"] | None = None
    """2. Running mean/std merge. chan: the exact pairwise formula (Chan et al.). authors:
    ``mean = (n m_batch + N m_old)/(n + N)``, ``var = (n v_batch + N v_old)/(n + N)`` (no term for
    the means moving apart); a column whose batch variance is below 1e-6 (or NaN) keeps its old
    variance; and the first epoch of a run (from scratch or ``--init``) weighs the old statistics
    0, so it replaces a loaded policy's normaliser."""

    train_clip_actions: bool | None = None
    """3. Control cost in training. True: the policy's action is clipped to [-1, 1] before the
    environment sees it. False (authors): the unclipped output goes to the environment, MuJoCo
    clamps the control, but the reward's control cost is charged on the unclipped action."""

    action_noise_before_clip: bool | None = None
    """4. Action noise. False: clip the action, then add the noise (MuJoCo clamps the sum).
    True (authors): add the noise to the unclipped action, then clip."""

    record_noisy_obs: bool | None = None
    """5. Observation noise. False: dimensions are measured on the true states. True (authors):
    on the noisy observations the policy saw."""

    push_hold: bool | None = None
    """6. Pushes. False: a push lasts one control step. True (authors): the force stays in the
    torso's ``xfrc_applied`` until the next push replaces it."""

    failure: Literal["termination", "final-x"] | None = None
    """7. What ``failure_rate`` counts under a disturbance. termination: the episode ended early
    (the paper's text). final-x (authors): its final x after the long rollout is below 0.85 x the
    mean final x of undisturbed runs (the only rule under which HalfCheetah can fail). Both are
    always reported; this picks the one called ``failure_rate``."""

    mesh_d0: float | None = None
    """8. Starting box size of Algorithm 2 for the evaluation's mesh dimensions. The authors'
    mesh tables used 1e-6 (training and the variation table used 1e-2 in both)."""

    returns_past_termination: bool | None = None
    """9. Evaluation returns. False: Gymnasium's episode return (rewards until termination or
    1000 steps). True (authors): the sum of all 1000 steps' rewards, as their loops ignored
    ``done``."""

    env_version: Literal["v5", "v4"] | None = None
    """10. Environments. v5: Gymnasium's v5 models. v4 (authors): the v2-era XMLs (e.g. Walker2d's
    right foot friction 0.9), with v4's reward and termination rules."""

    variation_norm: Literal["euclidean", "authors"] | None = None
    """Madogram/variogram. euclidean: the paper's equation (Euclidean norm raised to p). authors:
    their code's L1 norm, never raised to p (its "variogram" is 2 - H/2)."""

    def __post_init__(self) -> None:
        if self.name not in PRESETS:
            raise ValueError(
                f"unknown profile {self.name!r}; choose one of {', '.join(PROFILE_NAMES)}"
            )
        for key, value in PRESETS[self.name].items():
            if getattr(self, key) is None:  # not given: the preset's value
                object.__setattr__(self, key, value)
        for key, allowed in _CHOICES.items():
            value = getattr(self, key)
            if allowed == (True, False) and not isinstance(value, bool):
                raise ValueError(f"profile switch {key} must be true or false, got {value!r}")
            if value not in allowed:
                raise ValueError(
                    f"profile switch {key} must be one of {allowed}, got {getattr(self, key)!r}"
                )
        if isinstance(self.directions, bool) or not (
            isinstance(self.directions, int) and self.directions >= 1
        ):
            raise ValueError(
                f"profile switch directions must be an int >= 1, got {self.directions!r}"
            )
        if not (isinstance(self.mesh_d0, float) and MIN_MESH_D0 <= self.mesh_d0 < float("inf")):
            raise ValueError(
                f"profile switch mesh_d0 must be a finite float >= {MIN_MESH_D0:g} (the first "
                f"box size of Algorithm 2), got {self.mesh_d0!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Every switch by name (what ``config.json`` and results record)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> Profile:
        """The profile a ``config.json`` recorded; unknown or mistyped switches are errors."""
        if isinstance(data, str):
            return cls(data)
        if not isinstance(data, dict) or not isinstance(data.get("name"), str):
            raise ValueError(f"a profile is a name or an object with a 'name', got {data!r}")
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown profile switches {sorted(unknown)}")
        return cls(**data)

    def env_id(self, env: str) -> str:
        """The environment this profile runs ``env`` as: ``"Walker2d"`` (v5) or
        ``"Walker2d-v4"``. A name that says ``-v4`` is always v4, whatever the profile."""
        from lowdim.envs import canonical_env_name

        try:
            name = canonical_env_name(env)
        except ValueError:
            if self.env_version == "v5":  # a caller's own environment (tests' toy systems)
                return env
            raise
        from lowdim.envs.gym_env import is_gym_name

        if is_gym_name(name) and self.env_version != "v5":
            raise ValueError(
                f"{name} runs as Gymnasium registers it: the {self.name} profile's "
                f"env_version {self.env_version} selects the v2-era models of lowdim's tasks, "
                "which a gym: id has not; use --profile paper (or env_version v5)"
            )
        if name.endswith("-v4") or self.env_version == "v5" or is_gym_name(name):
            return name
        return f"{name}-{self.env_version}"


PRESETS: dict[str, dict[str, Any]] = {}
"""Each preset's value of every switch."""
PRESETS["paper"] = {
    "ars_step": "paper",
    "directions": 50,
    "normalizer": "chan",
    "train_clip_actions": True,
    "action_noise_before_clip": False,
    "record_noisy_obs": False,
    "push_hold": False,
    "failure": "termination",
    "mesh_d0": 1e-2,
    "returns_past_termination": False,
    "env_version": "v5",
    "variation_norm": "euclidean",
}
PRESETS["authors"] = {
    "ars_step": "authors",
    "directions": 60,
    "normalizer": "authors",
    "train_clip_actions": False,
    "action_noise_before_clip": True,
    "record_noisy_obs": True,
    "push_hold": True,
    "failure": "final-x",
    "mesh_d0": 1e-6,
    "returns_past_termination": True,
    "env_version": "v4",
    "variation_norm": "authors",
}
_CHOICES: dict[str, tuple[Any, ...]] = {
    "ars_step": ("paper", "authors"),
    "normalizer": ("chan", "authors"),
    "train_clip_actions": (True, False),
    "action_noise_before_clip": (True, False),
    "record_noisy_obs": (True, False),
    "push_hold": (True, False),
    "failure": ("termination", "final-x"),
    "returns_past_termination": (True, False),
    "env_version": ("v5", "v4"),
    "variation_norm": ("euclidean", "authors"),
}


def get_profile(profile: str | Profile | None) -> Profile:
    """``profile`` as a :class:`Profile` (a name, a profile, or None for the default, paper)."""
    if profile is None:
        return Profile()
    if isinstance(profile, Profile):
        return profile
    return Profile(str(profile))

"""Any policy file lowdim reads, by kind: a Stable-Baselines3 ``.zip`` or an MLP ``.npz``
(an :class:`~lowdim.deep.MLPPolicy`: :mod:`lowdim.sb3`, :func:`lowdim.deep.load_mlp_npz`) or a
linear policy (:func:`lowdim.policy.load_policy`), and VecNormalize statistics exported to an
``.npz``. ``lowdim evaluate``, ``robustness`` and ``mesh-analysis`` read their policies here."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from lowdim.deep import (
    MAX_LAYERS,
    MAX_PARAMETERS,
    MLPPolicy,
    _number,
    _vector,
    is_mlp_npz,
    load_mlp_npz,
)


def read_obs_rms(path: str | os.PathLike[str], n_obs: int) -> dict[str, Any]:
    """VecNormalize statistics exported to an ``.npz`` (``mean``, ``var``; optional
    ``clip_obs``, ``epsilon``), as :class:`MLPPolicy` keyword arguments."""
    from lowdim._npz import read_npz

    path = Path(path)
    data = read_npz(path)
    keys = set(data)
    if not {"mean", "var"} <= keys or keys - {"mean", "var", "clip_obs", "epsilon", "count"}:
        raise ValueError(
            f"{str(path)!r} has members {sorted(keys)[:6]}; observation statistics are an .npz "
            "with mean, var and optionally clip_obs, epsilon (see the README's export snippet)"
        )
    out: dict[str, Any] = {
        "obs_mean": _vector(data["mean"], path, "mean"),
        "obs_var": _vector(data["var"], path, "var"),
    }
    for name, key in (("obs_clip", "clip_obs"), ("obs_eps", "epsilon")):
        if key in data:
            out[name] = _number(data[key], path, key)
    for name in ("obs_mean", "obs_var"):
        if out[name].shape != (n_obs,):
            raise ValueError(
                f"{str(path)!r}: {name[4:]} has shape {out[name].shape}; the policy takes "
                f"{n_obs} observations"
            )
    return out


def load_deep_policy(
    path: str | os.PathLike[str], *, env: str | None = None, obs_rms: str | None = None
) -> MLPPolicy:
    """An SB3 ``.zip`` or an MLP ``.npz`` as an :class:`MLPPolicy`, checked against ``env``
    (its observation and action sizes, and for an SB3 model its action bounds) when given;
    ``obs_rms``: VecNormalize statistics to apply (:func:`read_obs_rms`)."""
    from dataclasses import replace

    path = Path(path)
    if is_sb3_file(path):
        from lowdim.sb3 import load_sb3

        policy = load_sb3(path)
    else:
        policy = load_mlp_npz(path)
    if obs_rms is not None:
        try:
            policy = replace(policy, **read_obs_rms(obs_rms, policy.n_obs))
        except ValueError as exc:
            raise ValueError(f"--obs-rms: {exc}") from None
    if env is not None:
        policy = check_for_env(policy, env, path)
    return policy


def check_for_env(policy: MLPPolicy, env: str, path: Path) -> MLPPolicy:
    """``policy`` for ``env``: sizes equal, an SB3 model's bounds the env's action space."""
    from lowdim.envs import canonical_env_name, env_spec

    name = canonical_env_name(env)
    spec = env_spec(name)
    if (policy.n_obs, policy.n_act) != (spec.obs_dim, spec.act_dim):
        raise ValueError(
            f"policy {str(path)!r} takes {policy.n_obs} observations and gives {policy.n_act} "
            f"actions but {name} has obs_dim {spec.obs_dim} and act_dim {spec.act_dim}; is it a "
            f"policy for {name}?"
        )
    if policy.env and policy.env != name:
        from lowdim.policy import _task_of

        if _task_of(policy.env) != _task_of(name):
            raise ValueError(
                f"policy {str(path)!r} was made for {policy.env} but is used on {name}"
            )
    return policy.with_env(name)


def is_sb3_file(path: Path) -> bool:
    """Whether ``path`` is to be read as a Stable-Baselines3 model: its name ends in ``.zip``
    (an ``.npz`` is a zip too, read as lowdim's own format)."""
    return path.suffix.lower() == ".zip"


def load_any_policy(
    path: str | os.PathLike[str], *, env: str | None = None, obs_rms: str | None = None
) -> Any:
    """Any policy file lowdim reads: an SB3 ``.zip`` or an MLP ``.npz`` (an
    :class:`MLPPolicy`), else a linear policy (:func:`lowdim.policy.load_policy`: lowdim's
    ``.npz`` or a reference ``lin_policy_plus.npz``), checked against ``env`` when given.
    ``obs_rms`` (VecNormalize statistics) is for networks only."""
    from lowdim._npz import NpzLimits, read_npz
    from lowdim.policy import load_policy

    path = Path(path)
    if not is_sb3_file(path) and not path.exists():
        return load_policy(path, env=env)  # its message says what is missing
    if not is_sb3_file(path) and path.is_file():
        try:
            names = read_npz(
                path,
                NpzLimits(max_elements=MAX_PARAMETERS, max_members=2 * MAX_LAYERS + 16),
                object_members=("arr_0",),
            )
        except ValueError:
            names = {}  # load_policy says what is wrong with it
        if not is_mlp_npz(list(names)):
            if obs_rms is not None:
                raise ValueError(
                    "--obs-rms is for network policies (an SB3 .zip or an MLP .npz); a linear "
                    "policy carries its own mean and std"
                )
            return load_policy(path, env=env)
    return load_deep_policy(path, env=env, obs_rms=obs_rms)

"""Stable-Baselines3 models as :class:`~lowdim.deep.MLPPolicy`, read without torch or pickle.

An SB3 ``model.save("m.zip")`` archive holds (among others)::

    data        JSON: the model's attributes. Those JSON cannot hold (the policy class, spaces,
                schedules, policy_kwargs with classes in it) are a cloudpickle in a
                ":serialized:" field, next to the object's attributes written as text
                ("low": "[-1. -1. -1.]", "activation_fn": "<class '...ReLU'>").
    policy.pth  torch.save(policy.state_dict()): a pickle plus raw storages.

Reading it never unpickles: ``data`` is parsed with :mod:`json` and only plain fields are used
(no ":serialized:" field is ever decoded): the action space's ``_shape``, ``dtype``, ``low``
and ``high`` (numpy's text of the arrays, parsed number by number: exact for the bounds
environments use, and checked against the environment's own action space before a rollout,
:func:`lowdim.deep.rollout_mlp`), the observation space's ``_shape``, ``use_sde`` and the
``policy_kwargs`` text fields ``activation_fn``, ``squash_output`` and
``features_extractor_class``. ``policy.pth`` is read by :mod:`lowdim._torchzip` (a whitelist
walk over the pickle's opcodes, tensors cut from the raw storages). Which algorithm made the
model is read off the state dict's keys:

- PPO, A2C (``mlp_extractor.policy_net.*``, ``action_net``): the deterministic action is the
  Gaussian's mean, ``action_net(policy_net(obs))``, clipped to the action bounds as
  ``predict`` does; hidden activation ``activation_fn`` (default tanh).
- SAC (``actor.latent_pi.*``, ``actor.mu``): ``tanh(mu(latent_pi(obs)))`` rescaled from
  ``[-1, 1]`` to the bounds; default ReLU.
- TD3, DDPG (``actor.mu.<i>``): the actor's tanh output, rescaled; default ReLU.

Observations are cast to float32 before the network, as SB3 does. Observation normalisation
(``VecNormalize``, which the RL Zoo saves as ``vecnormalize.pkl``, a pickle) is not read from a
pickle: export its statistics once, where SB3 is installed and the file is trusted (the README
shows the three lines), and pass the ``.npz`` (``--obs-rms`` of ``lowdim evaluate``;
:func:`lowdim.deep.load_deep_policy`'s ``obs_rms``).
"""

from __future__ import annotations

import json
import os
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from lowdim.deep import MAX_LAYERS, MLPPolicy

MAX_FILE_BYTES = 512 * 2**20
MAX_MEMBERS = 64
MAX_DATA_BYTES = 16 * 2**20
MAX_POLICY_BYTES = 256 * 2**20

_ACTIVATIONS = {
    "ReLU": "relu",
    "Tanh": "tanh",
    "ELU": "elu",
    "LeakyReLU": "leaky_relu",
    "Sigmoid": "sigmoid",
    "SiLU": "silu",
    "Identity": "identity",
}
# family, the key that tells it, its hidden layers' Sequential, its head Linear (None: the
# Sequential's last layer), default activation, output, action transform
_ACTORS = (
    (
        "PPO/A2C",
        "action_net.weight",
        "mlp_extractor.policy_net.",
        "action_net",
        "tanh",
        "identity",
        "clip",
    ),
    ("SAC", "actor.mu.weight", "actor.latent_pi.", "actor.mu", "relu", "tanh", "rescale"),
    ("TD3", "actor.mu.0.weight", "actor.mu.", None, "relu", "tanh", "rescale"),
)
_CLASS_TEXT = re.compile(r"<class '([A-Za-z0-9_.]+)'>")
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*(?:e[-+]?\d+)?|\.\d+(?:e[-+]?\d+)?|inf)", re.IGNORECASE)


def load_sb3(path: str | os.PathLike[str]) -> MLPPolicy:
    """The deterministic actor of the SB3 model ``path`` (module docstring); any defect is a
    one-line ``ValueError`` naming the file."""
    from lowdim._io import open_regular
    from lowdim._npz import _zip_entry_count

    path = Path(path)
    where = repr(str(path))
    if not path.exists():
        raise ValueError(f"model file {where} does not exist")
    if not path.is_file():
        raise ValueError(f"model {where} is not a regular file")
    try:
        file = os.fdopen(open_regular(path, follow_links=True), "rb")
    except OSError as err:
        raise ValueError(f"cannot read {where}: {err.strerror or err}") from None
    with file:
        size = os.fstat(file.fileno()).st_size
        if size > MAX_FILE_BYTES:
            raise ValueError(f"{where} is {size:,} bytes; no policy lowdim reads is that large")
        entries = _zip_entry_count(file)
        if entries is not None and entries > MAX_MEMBERS:
            raise ValueError(f"{where} holds {entries} members; an SB3 model holds about 7")
        try:
            with zipfile.ZipFile(file) as archive:
                data, state = _read_members(archive, where)
        except zipfile.BadZipFile as err:
            raise ValueError(
                f"{where} is not a Stable-Baselines3 model (not a zip archive: {err})"
            ) from None
        except (OSError, EOFError, RuntimeError, NotImplementedError) as err:
            raise ValueError(f"cannot read {where} ({' '.join(str(err).split())[:120]})") from None
    return _policy(data, state, where)


def _read_members(
    archive: zipfile.ZipFile, where: str
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    from lowdim._torchzip import read_state_dict

    infos = {info.filename: info for info in archive.infolist()}
    missing = [name for name in ("data", "policy.pth") if name not in infos]
    if missing:
        raise ValueError(
            f"{where} lacks {' and '.join(missing)}; a Stable-Baselines3 model.save() zip "
            "holds data and policy.pth"
        )
    if infos["data"].file_size > MAX_DATA_BYTES:
        raise ValueError(f"{where}: its data member is {infos['data'].file_size:,} bytes")
    if infos["policy.pth"].file_size > MAX_POLICY_BYTES:
        raise ValueError(f"{where}: its policy.pth is {infos['policy.pth'].file_size:,} bytes")
    try:
        data = json.loads(archive.read("data").decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise ValueError(f"{where}: its data member is not JSON ({err})"[:200]) from None
    if not isinstance(data, dict):
        raise ValueError(f"{where}: its data member is not a JSON object")
    state = read_state_dict(archive.read("policy.pth"), f"{where} member policy.pth")
    return data, state


def _policy(data: dict[str, Any], state: dict[str, np.ndarray], where: str) -> MLPPolicy:
    n_obs = _space_size(data, "observation_space", where)
    n_act, low, high = _action_space(data, where)
    kwargs = data.get("policy_kwargs")
    kwargs = kwargs if isinstance(kwargs, dict) else {}
    extractor = kwargs.get("features_extractor_class")
    if extractor is not None and "FlattenExtractor" not in str(extractor):
        raise ValueError(
            f"{where} uses the features extractor {ascii(str(extractor))[:80]}; lowdim reads "
            "MLP policies on flat observations (FlattenExtractor)"
        )
    if kwargs.get("squash_output") is True:
        raise ValueError(f"{where} squashes its Gaussian (gSDE squash_output); not supported")
    if data.get("use_sde") is True:
        raise ValueError(f"{where} uses gSDE exploration; lowdim reads models trained without")
    actor = next((a for a in _ACTORS if a[1] in state), None)
    if actor is None:
        raise ValueError(
            f"{where}: its policy.pth holds none of the actors lowdim reads (PPO, A2C: "
            "action_net; SAC: actor.mu; TD3, DDPG: actor.mu.0)"
        )
    family, _, prefix, head, default, output, action = actor
    activation = _activation(kwargs.get("activation_fn"), default, where)
    weights, biases = _sequential(state, prefix, where)
    if head is not None:
        for key in (f"{head}.weight", f"{head}.bias"):
            if key not in state:
                raise ValueError(f"{where}: its policy.pth lacks {key}")
        weights.append(state[f"{head}.weight"])
        biases.append(state[f"{head}.bias"])
    elif not weights:
        raise ValueError(f"{where}: its actor.mu has no layers")
    for i, w in enumerate(weights):
        if w.dtype.kind != "f":
            raise ValueError(f"{where}: layer {i} holds {w.dtype} numbers, not floats")
    try:
        policy = MLPPolicy(
            tuple(weights),
            tuple(biases),
            (activation,) * (len(weights) - 1),
            output=output,
            action=action,
            low=low,
            high=high,
            float32_input=True,
            source=f"sb3:{family}",
        )
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    if (policy.n_obs, policy.n_act) != (n_obs, n_act):
        raise ValueError(
            f"{where}: its network takes {policy.n_obs} inputs and gives {policy.n_act} actions "
            f"but its spaces say {n_obs} observations and {n_act} actions; the file is damaged"
        )
    return policy


def _sequential(
    state: dict[str, np.ndarray], prefix: str, where: str
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The Linear layers of an ``nn.Sequential`` at ``prefix``: indices 0, 2, 4, ... (an
    activation module, without parameters, between each pair)."""
    indices = sorted(
        {
            int(m.group(1))
            for key in state
            if (m := re.fullmatch(re.escape(prefix) + r"(\d{1,3})\.(weight|bias)", key))
        }
    )
    if len(indices) > MAX_LAYERS or indices != list(range(0, 2 * len(indices), 2)):
        raise ValueError(
            f"{where}: the layers {prefix}{indices[:8]} are not an MLP of Linear layers with "
            "an activation between each"
        )
    weights, biases = [], []
    for i in indices:
        for name, out in (("weight", weights), ("bias", biases)):
            key = f"{prefix}{i}.{name}"
            if key not in state:
                raise ValueError(f"{where}: its policy.pth lacks {key} (a layer without bias?)")
            out.append(state[key])
    return weights, biases


def _activation(value: Any, default: str, where: str) -> str:
    if value is None:
        return default
    match = _CLASS_TEXT.fullmatch(str(value))
    name = match.group(1).rsplit(".", 1)[-1] if match else None
    if name not in _ACTIVATIONS or not match.group(1).startswith("torch.nn."):  # type: ignore[union-attr]
        raise ValueError(
            f"{where} uses the activation {ascii(str(value))[:80]}; lowdim reads "
            f"{', '.join(sorted(_ACTIVATIONS))} from torch.nn"
        )
    return _ACTIVATIONS[name]


def _space(data: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    space = data.get(key)
    kind = str(space.get(":type:", "")) if isinstance(space, dict) else ""
    if kind not in ("<class 'gymnasium.spaces.box.Box'>", "<class 'gym.spaces.box.Box'>"):
        raise ValueError(
            f"{where}: its {key} is not a Box; lowdim reads policies on Box observations and "
            "actions"
        )
    return space


def _space_size(data: dict[str, Any], key: str, where: str) -> int:
    shape = _space(data, key, where).get("_shape")
    if not (
        isinstance(shape, list)
        and len(shape) == 1
        and isinstance(shape[0], int)
        and 0 < shape[0] <= 100_000
    ):
        raise ValueError(f"{where}: its {key} has shape {ascii(shape)[:40]}; expected (n,)")
    return shape[0]


def _action_space(data: dict[str, Any], where: str) -> tuple[int, np.ndarray, np.ndarray]:
    space = _space(data, "action_space", where)
    n = _space_size(data, "action_space", where)
    dtype = space.get("dtype")
    if dtype not in ("float32", "float64"):
        raise ValueError(f"{where}: its action space has dtype {ascii(dtype)[:20]}")
    bounds = []
    for key in ("low", "high"):
        values = _numbers(space.get(key), n, f"{where}: its action space's {key}")
        bounds.append(values.astype(dtype).astype(np.float64))  # the space's own rounding
    return n, bounds[0], bounds[1]


def _numbers(text: Any, n: int, what: str) -> np.ndarray:
    """numpy's text of a vector of ``n`` numbers, ``"[-1. -1.  1.]"``, parsed strictly."""
    if not isinstance(text, str) or len(text) > 64 * n + 16:
        raise ValueError(f"{what} is not the text of {n} numbers")
    body = text.strip()
    if not (body.startswith("[") and body.endswith("]")):
        raise ValueError(f"{what} is not the text of {n} numbers ({ascii(text)[:40]})")
    tokens = body[1:-1].split()
    if len(tokens) != n or not all(_NUMBER.fullmatch(t) for t in tokens):
        raise ValueError(
            f"{what} is not the text of {n} numbers ({ascii(text)[:40]}); the action bounds "
            "are read from it"
        )
    values = np.array([float(t) for t in tokens])
    if not np.isfinite(values).all():
        raise ValueError(f"{what} is not finite; actions need finite bounds")
    return values

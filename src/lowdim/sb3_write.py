"""A refined network written back into a Stable-Baselines3 ``.zip``, where torch is installed.

:func:`write_sb3` copies the model the network came from member by member and replaces only
its ``policy.pth``: the state dict is read with ``torch.load(weights_only=True)`` (torch's own
loader of tensors, which builds no other objects), the actor's layers (the ones
:mod:`lowdim.sb3` reads: PPO/A2C ``mlp_extractor.policy_net.*`` and ``action_net``, SAC
``actor.latent_pi.*`` and ``actor.mu``, TD3 ``actor.mu.*``) get the refined weights in their
own dtype (float32: SB3's ``predict`` then differs from the MLP ``.npz`` by float32 rounding,
~1e-7), and ``torch.save`` writes the dict back. ``data`` (with its cloudpickled fields), the
optimizer state and the other members are copied as bytes, never read. A TD3 model's
``actor_target`` gets the same weights as its actor. SB3's ``load`` reads the result.
"""

from __future__ import annotations

import importlib.util
import io
import os
import zipfile
from pathlib import Path

import numpy as np

from lowdim._io import atomic_write_bytes
from lowdim.deep import MLPPolicy


def torch_available() -> bool:
    """Whether torch can be imported here (it is never required)."""
    return importlib.util.find_spec("torch") is not None


def actor_keys(state: dict, n_layers: int) -> list[tuple[str, str]]:
    """The ``(weight, bias)`` keys of the actor's ``n_layers`` Linear layers in ``state``, in
    order; ``ValueError`` for a state dict of another shape of actor."""
    from lowdim.sb3 import _ACTORS

    actor = next((a for a in _ACTORS if a[1] in state), None)
    if actor is None:
        raise ValueError("its policy.pth holds none of the actors lowdim reads")
    _, _, prefix, head, *_ = actor
    hidden = n_layers - (head is not None)
    keys = [(f"{prefix}{2 * i}.weight", f"{prefix}{2 * i}.bias") for i in range(hidden)]
    if head is not None:
        keys.append((f"{head}.weight", f"{head}.bias"))
    missing = [k for pair in keys for k in pair if k not in state]
    if missing:
        raise ValueError(f"its policy.pth lacks {missing[:4]}")
    return keys


def write_sb3(
    policy: MLPPolicy,
    source: str | os.PathLike[str],
    path: str | os.PathLike[str],
    *,
    root: str | os.PathLike[str] | None = None,
) -> Path:
    """Write ``policy`` (refined from the SB3 model ``source``) as an SB3 ``.zip`` at
    ``path``, atomically; ``ValueError`` when ``source`` does not hold a network of
    ``policy``'s shapes, ``ImportError`` without torch."""
    import torch

    from lowdim.sb3 import load_sb3

    source = Path(source)
    original = load_sb3(source)  # checked the lowdim way before torch sees anything
    if original.sizes != policy.sizes:
        raise ValueError(
            f"{str(source)!r} holds a network of sizes {original.sizes}, not {policy.sizes}"
        )
    with zipfile.ZipFile(source) as archive:
        members = [(info, archive.read(info.filename)) for info in archive.infolist()]
    blob = dict((info.filename, data) for info, data in members)["policy.pth"]
    state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    keys = actor_keys(state, len(policy.weights))
    for (wk, bk), w, b in zip(keys, policy.weights, policy.biases, strict=True):
        for key, value in ((wk, w), (bk, b)):
            old = state[key]
            if tuple(old.shape) != value.shape:
                raise ValueError(f"{key} has shape {tuple(old.shape)}, not {value.shape}")
            new = torch.from_numpy(np.ascontiguousarray(value)).to(old.dtype)
            state[key] = new
            target = key.replace("actor.", "actor_target.", 1)
            if key.startswith("actor.") and target in state:  # TD3's target actor
                state[target] = new.clone()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive:
        for info, data in members:
            archive.writestr(info, buffer.getvalue() if info.filename == "policy.pth" else data)
    return atomic_write_bytes(path, out.getvalue(), root=root)

"""The argument checks every simulation path shares (:class:`~lowdim.envs.BatchEnv`,
:class:`~lowdim.envs.GymEnv`, the host and device rollouts): a positive count, a generator, a
read-only view of a flag array. NumPy only, so any module of :mod:`lowdim.envs` may use them.
"""

from __future__ import annotations

import numpy as np


def read_only(array: np.ndarray) -> np.ndarray:
    """A read-only view of ``array`` (the simulations' flags, which only the env may set)."""
    view = array.view()
    view.flags.writeable = False
    return view


def positive_int(value: object, what: str) -> int:
    """``value`` as an ``int``; ``ValueError`` naming ``what`` unless a positive integer."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{what} must be a positive integer, got {value!r}")
    return int(value)


def check_rng(rng: object) -> np.random.Generator:
    """``rng``; ``TypeError`` unless a ``numpy.random.Generator``."""
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng)}"
        )
    return rng

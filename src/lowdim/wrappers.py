"""Gymnasium wrapper: train with a dimension post-processor in any RL library.

The post-processed return of Section 3.1 is a function of a *whole* episode,
``R_* = sum_t r_t / D(s)``. :class:`PostProcessReward` passes every reward through unchanged and,
at the episode's last step (terminated or truncated), adds the difference ``R_* - sum_t r_t``.
The rewards of an episode therefore sum to ``R_*`` exactly, which is all an episodic learner
needs::

    import gymnasium as gym
    from lowdim.wrappers import PostProcessReward

    env = PostProcessReward(gym.make("Hopper-v5"), "lower-mesh")
    # e.g. stable_baselines3.PPO("MlpPolicy", env).learn(1_000_000)

The states measured are the observations the agent acted on (the reset observation and every
observation until the last step), normalised as ARS does: by default with a running mean/std of
all observations of earlier episodes (``normalizer="running"``); ``normalizer=(mean, std)``
fixes the statistics, ``normalizer=None`` measures raw observations. ``info`` of the last step
carries ``post_return``, ``return`` and ``dimension``.

The wrapper records its constructor arguments the Gymnasium way (``RecordConstructorArgs``), so
``env.spec.make()`` recreates it and ``gymnasium.utils.env_checker.check_env`` accepts it; a
recreated wrapper starts with a fresh running normaliser, as a new one would.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from lowdim.policy import RunningStats
from lowdim.postprocess import PostProcessor, make_postprocessor


class PostProcessReward(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Pays ``R_* - sum(r)`` at the last step of each episode (see the module docstring)."""

    def __init__(
        self,
        env: gym.Env,
        post: str | PostProcessor = "lower-mesh",
        *,
        normalizer: str | tuple[np.ndarray, np.ndarray] | None = "running",
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, post=post, normalizer=normalizer)
        gym.Wrapper.__init__(self, env)
        self.post = make_postprocessor(post)
        shape = env.observation_space.shape
        if shape is None or len(shape) != 1:
            raise ValueError(f"PostProcessReward needs a flat Box observation, got shape {shape}")
        self._dim = int(shape[0])
        self._stats: RunningStats | None = None
        self._fixed: tuple[np.ndarray, np.ndarray] | None = None
        if normalizer == "running":
            self._stats = RunningStats(self._dim)
        elif isinstance(normalizer, tuple):
            mean, std = (np.asarray(a, dtype=np.float64) for a in normalizer)
            if mean.shape != (self._dim,) or std.shape != (self._dim,):
                raise ValueError(
                    f"normalizer mean/std have shapes {mean.shape}/{std.shape}; the observation "
                    f"needs ({self._dim},)"
                )
            self._fixed = (mean, std)
        elif normalizer is not None:
            raise ValueError(
                f"normalizer must be 'running', (mean, std) or None, got {normalizer!r}"
            )
        self._states: list[np.ndarray] = []
        self._total = 0.0

    def reset(self, **kwargs: Any):
        obs, info = self.env.reset(**kwargs)
        self._states = [np.asarray(obs, dtype=np.float64).copy()]
        self._total = 0.0
        return obs, info

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._total += float(reward)
        if not (terminated or truncated):
            self._states.append(np.asarray(obs, dtype=np.float64).copy())
            return obs, reward, terminated, truncated, info
        states = np.array(self._states)
        dimension = float(self.post.dimension(self._normalize(states), bool(terminated)))
        post_return = self._total / dimension
        if self._stats is not None:
            self._stats.update(states)  # after measuring: the next episode sees these states
        info = {**info, "post_return": post_return, "return": self._total, "dimension": dimension}
        return obs, float(reward) + (post_return - self._total), terminated, truncated, info

    def _normalize(self, states: np.ndarray) -> np.ndarray:
        if self._stats is not None:
            return (states - self._stats.mean) / self._stats.std
        if self._fixed is not None:
            return (states - self._fixed[0]) / self._fixed[1]
        return states

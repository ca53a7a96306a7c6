"""lowdim's ARS beside Stable-Baselines3-contrib's on one task: same algorithm, same budget.

Both run ARS V2-t (Mania et al. 2018; the paper's Section 3) with the same number of directions
``N``, top directions ``b``, step size and exploration noise, from a zero linear policy, for the
same number of env-steps (``epochs * 2N`` rollouts of 1,000 steps), then the policy each
reached is scored on the same noiseless 1,000-step episodes:

- **lowdim** (:func:`lowdim.run.train`, identity post): the ``2N`` perturbed policies of an
  epoch are one ``mujoco.batch`` rollout across every core; observations normalised by the
  running statistics of the visited states (V2), actions clipped to the control range.
- **sb3-contrib** (``sb3_contrib.ARS("LinearPolicy", ...)``): one Gymnasium environment
  (``<Task>-v5``) stepped in Python, one rollout after another; observations normalised by
  ``VecNormalize`` (V2, as the RL Zoo configures ARS), actions squashed by ``tanh`` (its
  linear policy's output).

With ``policy="mlp"`` both search over a ``tanh``-squashed MLP of the same hidden sizes (ReLU,
sb3-contrib's default ``[64, 64]``): sb3-contrib's ``"MlpPolicy"`` from its own initialisation,
``lowdim refine`` (:mod:`lowdim.refine`, identity post) from a network of the same shape drawn
from the seed (LeCun-normal weights, zero biases); lowdim's epoch also rolls out the unperturbed
network (``2N + 1`` rollouts), counted in its env-steps.

The rates are env-steps per second of each training alone (evaluation excluded), measured in
one process one after the other, so their ratio is what this machine says; the returns are the
trained policies' mean over ``eval_episodes`` episodes from Gymnasium's reset noise. sb3-contrib
(and torch) are not lowdim dependencies: :func:`compare_ars` raises ``ImportError`` with the
command that installs them.
"""

from __future__ import annotations

import itertools
import time
from typing import Any

import numpy as np

INSTALL_HINT = "pip install sb3-contrib (it brings Stable-Baselines3 and torch)"
EPISODE_STEPS = 1000


def lowdim_ars(
    env: str, *, directions: int, top: int, step_size: float, noise: float, epochs: int,
    seed: int, threads: int | None = None, eval_episodes: int = 5,
) -> dict[str, Any]:  # fmt: skip
    """Train with lowdim (identity post, no files) and score the result: env-steps, wall
    seconds of training, env-steps/s, mean return of the trained policy."""
    from lowdim.ars import ARSConfig
    from lowdim.evaluate import mean_return
    from lowdim.run import TrainConfig, train

    ars = ARSConfig(
        step_size=step_size, noise=noise, directions=directions, top=top,
        rollout_steps=EPISODE_STEPS, bias=True,
    )  # fmt: skip
    config = TrainConfig(env=env, post="identity", epochs=epochs, seed=seed, ars=ars)
    start = time.perf_counter()
    state = train(config, threads=threads)
    wall = time.perf_counter() - start
    score = mean_return(state.policy, env, episodes=eval_episodes, steps=EPISODE_STEPS, seed=seed)
    return _summary(state.timesteps, wall, score)


def lowdim_mlp_ars(
    env: str, *, directions: int, top: int, step_size: float, noise: float, epochs: int,
    seed: int, hidden: tuple[int, ...] = (64, 64), threads: int | None = None,
    eval_episodes: int = 5,
) -> dict[str, Any]:  # fmt: skip
    """``lowdim refine`` (identity post, no files kept) of a fresh MLP of ``hidden`` sizes
    and its score, as :func:`lowdim_ars` for a linear policy."""
    import tempfile
    from pathlib import Path

    from lowdim.ars import ARSConfig
    from lowdim.deep import MLPPolicy
    from lowdim.envs import env_spec
    from lowdim.evaluate import mean_return
    from lowdim.refine import RefineConfig, refine

    spec = env_spec(env)
    sizes = (spec.obs_dim, *hidden, spec.act_dim)
    rng = np.random.default_rng(seed)
    start_policy = MLPPolicy(
        weights=tuple(
            rng.standard_normal((n_out, n_in)) / np.sqrt(n_in)
            for n_in, n_out in itertools.pairwise(sizes)
        ),
        biases=tuple(np.zeros(n) for n in sizes[1:]),
        activations=("relu",) * len(hidden),
        output="tanh",
        action="clip",
        low=-np.ones(spec.act_dim),
        high=np.ones(spec.act_dim),
        env=env,
    )
    ars = ARSConfig(
        step_size=step_size, noise=noise, directions=directions, top=top,
        rollout_steps=EPISODE_STEPS,
    )  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="lowdim-bench-ars-") as tmp:
        path = start_policy.save(Path(tmp) / "start.npz")
        config = RefineConfig(policy=str(path), env=env, epochs=epochs, seed=seed, ars=ars)
        start = time.perf_counter()
        state = refine(config, threads=threads)
        wall = time.perf_counter() - start
    score = mean_return(state.policy, env, episodes=eval_episodes, steps=EPISODE_STEPS, seed=seed)
    return _summary(state.timesteps, wall, score)


def sb3_contrib_ars(
    env: str, *, directions: int, top: int, step_size: float, noise: float, epochs: int,
    seed: int, eval_episodes: int = 5, policy: str = "linear", hidden: tuple[int, ...] = (64, 64),
) -> dict[str, Any]:  # fmt: skip
    """Train sb3-contrib's ARS for the same env-steps as :func:`lowdim_ars` and score it on
    Gymnasium's ``<env>-v5``; ``ImportError`` (with :data:`INSTALL_HINT`) without sb3-contrib."""
    try:
        from sb3_contrib import ARS
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize
    except ImportError as exc:
        raise ImportError(f"sb3-contrib is not installed ({exc}); {INSTALL_HINT}") from None
    gym_id = f"{env}-v5"
    train_env = VecNormalize(
        make_vec_env(gym_id, n_envs=1, seed=seed), norm_obs=True, norm_reward=False
    )
    mlp = policy == "mlp"
    model = ARS(
        "MlpPolicy" if mlp else "LinearPolicy", train_env, n_delta=directions, n_top=top,
        learning_rate=step_size, delta_std=noise, zero_policy=not mlp, n_eval_episodes=1,
        seed=seed, device="cpu", policy_kwargs={"net_arch": list(hidden)} if mlp else None,
    )  # fmt: skip
    start = time.perf_counter()
    model.learn(total_timesteps=epochs * 2 * directions * EPISODE_STEPS)
    wall = time.perf_counter() - start
    score = _sb3_return(model, train_env, gym_id, seed, eval_episodes, VecNormalize, make_vec_env)
    return _summary(int(model.num_timesteps), wall, score)


def _sb3_return(model: Any, train_env: Any, gym_id: str, seed: int, episodes: int,
                VecNormalize: Any, make_vec_env: Any) -> float:  # fmt: skip
    """Mean return of ``model``'s deterministic actions over ``episodes`` episodes, with the
    training run's observation statistics frozen."""
    totals = []
    for episode in range(episodes):
        env = VecNormalize(
            make_vec_env(gym_id, n_envs=1, seed=seed + 1000 + episode),
            norm_obs=True, norm_reward=False, training=False,
        )  # fmt: skip
        env.obs_rms = train_env.obs_rms
        obs, total, done = env.reset(), 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, dones, _ = env.step(action)
            total += float(reward[0])  # norm_reward=False: the environment's own reward
            done = bool(dones[0])
        totals.append(total)
    return float(np.mean(totals))


def _summary(steps: int, wall: float, score: float) -> dict[str, Any]:
    return {
        "env_steps": int(steps),
        "train_wall_s": round(wall, 3),
        "env_steps_per_s": round(steps / wall, 1) if wall > 0 else None,
        "return": round(score, 2),
    }


def compare_ars(
    env: str = "HalfCheetah", *, directions: int = 16, top: int = 8, step_size: float = 0.02,
    noise: float = 0.03, epochs: int = 10, seed: int = 0, threads: int | None = None,
    eval_episodes: int = 5, policy: str = "linear", hidden: tuple[int, ...] = (64, 64),
) -> dict[str, Any]:  # fmt: skip
    """Both trainings on ``env`` with the same settings (module docstring), sb3-contrib first
    (so a missing install fails before any work); their rates' ratio. ``policy``: ``linear``
    or ``mlp`` (of ``hidden`` sizes)."""
    if policy not in ("linear", "mlp"):
        raise ValueError(f"policy must be linear or mlp, got {policy!r}")
    shared = dict(directions=directions, top=top, step_size=step_size, noise=noise,
                  epochs=epochs, seed=seed, eval_episodes=eval_episodes)  # fmt: skip
    try:
        import sb3_contrib  # noqa: F401
    except ImportError as exc:
        raise ImportError(f"sb3-contrib is not installed ({exc}); {INSTALL_HINT}") from None
    if policy == "mlp":
        peer = sb3_contrib_ars(env, policy="mlp", hidden=hidden, **shared)
        ours = lowdim_mlp_ars(env, hidden=hidden, threads=threads, **shared)
    else:
        peer = sb3_contrib_ars(env, **shared)
        ours = lowdim_ars(env, threads=threads, **shared)
    ratio = None
    if ours["env_steps_per_s"] and peer["env_steps_per_s"]:
        ratio = round(ours["env_steps_per_s"] / peer["env_steps_per_s"], 2)
    return {
        "env": env,
        "policy": policy if policy == "linear" else f"mlp {'-'.join(map(str, hidden))}",
        **{k: v for k, v in shared.items() if k != "eval_episodes"},
        "eval_episodes": eval_episodes,
        "lowdim": ours,
        "sb3_contrib": peer,
        "speed_ratio": ratio,
    }

"""Make the Stable-Baselines3 fixtures of tests/test_deep_policy.py (tests/data/sb3/).

Run with a Python that has torch (CPU), stable-baselines3 and gymnasium[mujoco]; lowdim itself
never needs them::

    python3.11 -m venv /tmp/sb3-venv
    /tmp/sb3-venv/bin/pip install "torch==2.13.0+cpu" stable-baselines3 "gymnasium[mujoco]"
    /tmp/sb3-venv/bin/python tools/make_sb3_fixtures.py [OUT_DIR]

Each algorithm trains a few hundred steps with small networks (the weights only have to be
some weights: the test is that lowdim computes SB3's deterministic action, not that the agent
is good), then ``NAME.zip`` is saved beside ``NAME.npz``, which holds ``obs`` (1,000
observations, float64: states the env visited under random actions, and as many wide Gaussian
ones that drive actions past the bounds) and ``actions``, SB3's ``predict(obs,
deterministic=True)`` on them. PPO's and A2C's mean head is scaled by 10 after training, so
that their actions reach the bounds and ``predict``'s clip is tested.
``ppo_pendulum_vecnorm`` trains under ``VecNormalize``; its statistics are exported to
``ppo_pendulum_vecnorm.obs_rms.npz`` with the snippet the README shows (the one place where a
pickle is loaded: SB3's own file, on the machine that made it), and its ``actions`` are those
of the raw observations normalised as ``VecNormalize`` does.
Same seeds, same library builds: the same files.
"""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import stable_baselines3 as sb3
import torch
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

N_OBS = 1000

# name: (algorithm, env id, policy_kwargs, training steps, extra algorithm arguments)
FIXTURES = {
    "ppo_hopper": ("PPO", "Hopper-v5", {"net_arch": [32, 32]}, 256, {"n_steps": 128}),
    "a2c_hopper_relu": (
        "A2C",
        "Hopper-v5",
        {"net_arch": [32, 16], "activation_fn": torch.nn.ReLU},
        200,
        {"n_steps": 8},
    ),
    "sac_hopper": ("SAC", "Hopper-v5", {"net_arch": [24, 24]}, 300, {"learning_starts": 100}),
    "td3_hopper": ("TD3", "Hopper-v5", {"net_arch": [24, 24]}, 300, {"learning_starts": 100}),
    "sac_pendulum": ("SAC", "Pendulum-v1", {"net_arch": [16, 16]}, 300, {"learning_starts": 100}),
    "ppo_pendulum_vecnorm": ("PPO", "Pendulum-v1", {"net_arch": [16]}, 256, {"n_steps": 128}),
}


def observations(env_id: str, seed: int) -> np.ndarray:
    """Half visited states (random actions, resets on termination), half wide Gaussian ones."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    visited = []
    while len(visited) < N_OBS // 2:
        visited.append(np.asarray(obs, dtype=np.float64))
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    visited = np.array(visited)
    scale = 3.0 * (visited.std(axis=0) + 0.1)
    wide = visited.mean(axis=0) + scale * rng.standard_normal((N_OBS - len(visited), scale.size))
    return np.concatenate([visited, wide])


def make(name: str, out: Path, seed: int = 0) -> None:
    algo, env_id, policy_kwargs, steps, extra = FIXTURES[name]
    cls = getattr(sb3, algo)
    vecnorm = name.endswith("_vecnorm")
    env = DummyVecEnv([lambda: gym.make(env_id)])
    if vecnorm:
        env = VecNormalize(env, norm_obs=True, norm_reward=True, clip_obs=5.0)
    model = cls("MlpPolicy", env, seed=seed, policy_kwargs=policy_kwargs, verbose=0, **extra)
    model.learn(steps)
    if algo in ("PPO", "A2C"):
        # A few hundred steps leave the mean head near its 0.01-gain initialisation, whose
        # actions never reach the bounds; scaled up, predict's clip is exercised too.
        with torch.no_grad():
            model.policy.action_net.weight.mul_(10.0)
    model.save(out / f"{name}.zip")
    obs = observations(env_id, seed + 1)
    seen = obs
    if vecnorm:
        env.save(str(out / f"{name}.vecnormalize.pkl"))
        # The README's export snippet, on the file just written:
        with open(out / f"{name}.vecnormalize.pkl", "rb") as f:
            vn = pickle.load(f)
        np.savez(
            out / f"{name}.obs_rms.npz",
            mean=vn.obs_rms.mean,
            var=vn.obs_rms.var,
            clip_obs=vn.clip_obs,
            epsilon=vn.epsilon,
        )
        (out / f"{name}.vecnormalize.pkl").unlink()
        seen = env.normalize_obs(obs)
    loaded = cls.load(out / f"{name}.zip", device="cpu")
    actions, _ = loaded.predict(seen, deterministic=True)
    np.savez(
        out / f"{name}.npz",
        obs=obs,
        actions=np.asarray(actions),
        env=np.array(env_id),
        algorithm=np.array(algo),
    )
    size = (out / f"{name}.zip").stat().st_size
    print(f"{name}: {algo} on {env_id}, {steps} steps, {size / 1024:.0f} KiB")


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("tests/data/sb3")
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    for name in FIXTURES:
        make(name, out)
    print(
        f"stable-baselines3 {sb3.__version__}, torch {torch.__version__}, "
        f"gymnasium {gym.__version__}"
    )


if __name__ == "__main__":
    main()

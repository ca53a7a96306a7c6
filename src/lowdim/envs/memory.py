"""What a batch of simulations of one task takes in memory, before it is built.

``mujoco.batch.Batch`` keeps each simulation's integration state as one row of ``nstate``
float64 (time, qpos, qvel, warm start, ctrl, applied forces, ...) and one ``MjData`` per
thread (its buffer and arena, ``model.narena``: megabytes) to step rows in; :class:`BatchEnv`
adds a few buffers per simulation (observation, action squares, flags). Measured on mujoco 4.1:
0.8 kB (Hopper) to 1.2 kB (HalfCheetah, Walker2d) per simulation; :func:`simulation_bytes`
counts about 1.4 times that, and the per-thread data in full.
"""

from __future__ import annotations

from functools import lru_cache


@lru_cache(maxsize=16)
def _sizes(name: str) -> tuple[int, int]:
    """(bytes per simulation, bytes per thread) of task ``name``."""
    import mujoco

    from lowdim.envs.specs import env_spec, load_model

    spec = env_spec(name)
    model = load_model(spec)
    nstate = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_INTEGRATION)
    per_sim = 8 * (2 * nstate + spec.obs_dim + spec.act_dim) + 64
    data = mujoco.MjData(model)
    per_thread = int(model.narena) + int(data.nbuffer) + int(model.nbuffer)
    return per_sim, per_thread


def simulation_bytes(name: str, nsim: int, nthread: int | None = None) -> float:
    """Memory of ``BatchEnv(name, nsim, nthread)`` (``nthread`` None: every core)."""
    from lowdim.envs.batch_env import available_cores
    from lowdim.envs.gym_env import SIM_BYTES, is_gym_name

    if is_gym_name(name):  # the general path: one Python env per simulation, no threads
        return float(nsim) * SIM_BYTES
    per_sim, per_thread = _sizes(name)
    threads = available_cores() if nthread is None else nthread
    return float(nsim) * per_sim + min(int(threads), int(nsim)) * per_thread

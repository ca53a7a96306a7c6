"""``lowdim bench rollout``: batched rollouts against raw ``mujoco.batch`` and Gymnasium."""

from __future__ import annotations

import typer

from lowdim.commands._common import bench_app, emit, env_help, exit_on_signals, fail

ENV_HELP = env_help()


@bench_app.command("rollout")
def bench_rollout(
    env: str = typer.Option("HalfCheetah", "--env", help=ENV_HELP),
    policies: int = typer.Option(100, "--policies", help="Linear policies, one simulation each."),
    steps: int = typer.Option(1000, "--steps", help="Control steps per rollout."),
    threads: int | None = typer.Option(
        None, "--threads", help="mujoco.batch threads (default: all cores)."
    ),
    gym_policies: int = typer.Option(
        10, "--gym-policies", help="Policies run in the (slow) Gymnasium loop."
    ),
    repeats: int = typer.Option(1, "--repeats", help="Time each loop this often; keep the best."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Env-steps/s of (a) lowdim's rollout, (b) raw mujoco.batch stepping, (c) Gymnasium v5.

    Policies: W ~ N(0, 0.1^2) (seed 0), b = 0, mean = 0, std = 1; terminated simulations stop.
    """
    from lowdim.envs import canonical_env_name
    from lowdim.envs.bench import bench_rollout as run

    try:
        name = canonical_env_name(env)
    except ValueError as error:
        fail(str(error))
    for value, option in ((policies, "--policies"), (steps, "--steps"), (repeats, "--repeats")):
        if value < 1:
            fail(f"{option} must be >= 1, got {value}")
    if threads is not None and threads < 1:
        fail(f"--threads must be >= 1, got {threads}")
    if gym_policies < 1:
        fail(f"--gym-policies must be >= 1, got {gym_policies}")
    with exit_on_signals("benchmark stopped"):
        result = run(name, policies, steps, threads, min(gym_policies, policies), repeats)
    emit(result, as_json, title=f"lowdim bench rollout: {name}")

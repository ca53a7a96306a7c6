"""``lowdim bench rollout``: batched rollouts against raw ``mujoco.batch`` and Gymnasium."""

from __future__ import annotations

import typer

from lowdim.commands._common import (
    DEVICE_HELP,
    bench_app,
    check_backend,
    emit,
    env_help,
    example,
    exit_on_signals,
    fail,
)
from lowdim.envs.physics import DEFAULT_PHYSICS, get_physics, physics_names

ENV_HELP = env_help()


@bench_app.command("rollout", epilog=example("lowdim bench rollout --env Hopper --json"))
def bench_rollout(
    env: str = typer.Option("HalfCheetah", "--env", help=ENV_HELP),
    policies: int = typer.Option(100, "--policies", help="Linear policies, one simulation each."),
    steps: int | None = typer.Option(
        None, "--steps", help="Control steps per rollout [1000; 100 with --physics]."
    ),
    threads: int | None = typer.Option(
        None, "--threads", help="mujoco.batch threads (default: all cores)."
    ),
    gym_policies: int = typer.Option(
        10, "--gym-policies", help="Policies run in the (slow) Gymnasium loop."
    ),
    repeats: int = typer.Option(1, "--repeats", help="Time each loop this often; keep the best."),
    physics: str = typer.Option(
        DEFAULT_PHYSICS,
        "--physics",
        help=f"Another back end than {DEFAULT_PHYSICS} ({', '.join(physics_names()[1:])}, or "
        "one a module registers): sweep --worlds on it beside the default (--steps default "
        "100).",
    ),
    device: str = typer.Option("cpu", "--device", help=DEVICE_HELP),
    worlds: str = typer.Option(
        "128,1024,4096,16384", "--worlds", help="With --physics: world counts to sweep."
    ),
    policy: str = typer.Option(
        "linear",
        "--policy",
        help="linear, or mlp: perturbed copies of an MLP (--hidden) against linear policies "
        "of the same input and output sizes (mlp_over_linear).",
    ),
    hidden: str = typer.Option("64,64", "--hidden", help="With --policy mlp: hidden widths."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Env-steps/s of (a) lowdim's rollout, (b) raw mujoco.batch stepping, (c) Gymnasium v5;
    with --physics (e.g. warp), of (a) on that back end at each world count beside the default;
    with --policy mlp, of batched MLPs beside linear policies.

    Policies: W ~ N(0, 0.1^2) (seed 0), b = 0, mean = 0, std = 1; terminated simulations stop.
    """
    from lowdim.envs import canonical_env_name
    from lowdim.envs.bench import bench_rollout as run

    check_backend(physics, device)
    if physics != DEFAULT_PHYSICS:  # the world-count sweep of another back end
        _bench_sweep(
            env, physics, worlds, 100 if steps is None else steps, threads, device, repeats,
            as_json,
        )  # fmt: skip
        return
    steps = 1000 if steps is None else steps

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
    if policy not in ("linear", "mlp"):
        fail(f"--policy must be linear or mlp, got {policy!r}")
    _check_rollout_memory(name, policies, threads)
    if policy == "mlp":
        _bench_mlp(name, policies, steps, hidden, threads, repeats, as_json)
        return
    with exit_on_signals("benchmark stopped"):
        result = run(name, policies, steps, threads, min(gym_policies, policies), repeats)
    emit(result, as_json, title=f"lowdim bench rollout: {name}")


def _check_rollout_memory(name: str, policies: int, threads: int | None) -> None:
    """Refuse, before anything is allocated, a --policies count whose simulations and linear
    policies (W, b, mean, std per simulation) do not fit in memory."""
    from lowdim.envs import env_spec
    from lowdim.envs.memory import simulation_bytes
    from lowdim.params import ParamError, check_memory

    spec = env_spec(name)
    per_policy = 8.0 * (spec.act_dim * spec.obs_dim + spec.act_dim + 2 * spec.obs_dim)
    nbytes = simulation_bytes(name, policies, threads) + per_policy * policies
    try:
        check_memory(nbytes, f"{policies} simulations of {name}", "use fewer {policies}",
                     ("policies",))  # fmt: skip
    except ParamError as exc:
        fail(exc.named({"policies": "--policies"}))


def _bench_mlp(
    name: str,
    policies: int,
    steps: int,
    hidden: str,
    threads: int | None,
    repeats: int,
    js: bool,
) -> None:
    """``bench rollout --policy mlp``: batched MLPs beside linear policies."""
    from lowdim.deep import MAX_WIDTH, bench_mlp_rollout

    try:
        widths = tuple(int(part) for part in hidden.split(","))
    except ValueError:
        widths = ()
    if not widths or min(widths) < 1 or max(widths) > MAX_WIDTH or len(widths) > 8:
        fail(
            f"--hidden must be 1 to 8 comma-separated widths from 1 to {MAX_WIDTH}, got {hidden!r}"
        )
    with exit_on_signals("benchmark stopped"):
        result = bench_mlp_rollout(name, policies, steps, widths, threads, repeats)
    emit(result, js, title=f"lowdim bench rollout --policy mlp: {name}")


def _bench_sweep(
    env: str,
    physics: str,
    worlds: str,
    steps: int,
    threads: int | None,
    device: str,
    repeats: int,
    js: bool,
) -> None:
    """``bench rollout --physics NAME``: the world-count sweep of that back end."""
    from lowdim.envs import canonical_env_name
    from lowdim.envs.bench import bench_physics

    try:
        name = canonical_env_name(env)
        get_physics(physics).check_task(name)
    except ValueError as error:
        fail(error)
    try:
        counts = tuple(int(part) for part in worlds.split(","))
    except ValueError:
        counts = ()
    if not counts or min(counts) < 1 or max(counts) > 1_000_000:
        fail(f"--worlds must be comma-separated counts from 1 to 1000000, got {worlds!r}")
    for value, option in ((steps, "--steps"), (repeats, "--repeats")):
        if value < 1:
            fail(f"{option} must be >= 1, got {value}")
    with exit_on_signals("benchmark stopped"):
        result = bench_physics(name, physics, counts, steps, threads, device, repeats)
    if not js:  # one row per world count: env-steps/s on each back end and their ratio
        shown = {k: v for k, v in result.items() if k != "sweep"}
        ref = DEFAULT_PHYSICS
        for row in result["sweep"]:
            n = row["worlds"]
            shown[f"{n} worlds: {physics} steps/s"] = row[f"{physics}_steps_per_s"]
            shown[f"{n} worlds: {ref} steps/s"] = row[f"{ref}_steps_per_s"]
            shown[f"{n} worlds: {physics} / {ref}"] = row[f"{physics}_over_{ref}"]
        result = shown
    emit(result, js, title=f"lowdim bench rollout --physics {physics}: {name}")

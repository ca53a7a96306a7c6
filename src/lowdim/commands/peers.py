"""``lowdim bench ars``: lowdim's ARS beside sb3-contrib's, same settings, same env-steps
(:mod:`lowdim.ars_peer`)."""

from __future__ import annotations

import typer

from lowdim.commands._common import bench_app, emit, example, exit_on_signals, fail
from lowdim.commands.learn import _env_name


@bench_app.command(
    "ars", epilog=example("lowdim bench ars --env HalfCheetah --epochs 10 --directions 16 --top 8")
)
def bench_ars(
    env: str = typer.Option("HalfCheetah", help="A task Gymnasium has as TASK-v5."),
    epochs: int = typer.Option(10, help="ARS epochs (each 2N rollouts of 1,000 steps)."),
    directions: int = typer.Option(16, help="ARS directions N."),
    top: int = typer.Option(8, help="ARS top directions b."),
    step_size: float = typer.Option(0.02, help="ARS step size alpha."),
    noise: float = typer.Option(0.03, help="ARS exploration noise nu."),
    seed: int = typer.Option(0, help="Seed of both trainings and of the scoring episodes."),
    threads: int | None = typer.Option(None, help="lowdim's simulation threads [all cores]."),
    eval_episodes: int = typer.Option(5, help="Episodes each trained policy is scored on."),
    policy: str = typer.Option(
        "linear", help="linear, or mlp: both search over an MLP (--hidden), lowdim by refine."
    ),
    hidden: str = typer.Option("64,64", help="With --policy mlp: hidden widths."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Env-steps/s and return of lowdim's ARS and sb3-contrib's ARS, same N, b, step size,
    noise and env-steps (needs sb3-contrib: pip install sb3-contrib)."""
    from lowdim.ars import ARSConfig
    from lowdim.ars_peer import compare_ars
    from lowdim.limits import MAX_EPISODES, MAX_EPOCHS, MAX_SEED, THREADS, check_count
    from lowdim.run import check_epoch_fits_in_memory

    name = _env_name(env)
    try:
        check_count(epochs, "epochs", 1, MAX_EPOCHS)
        check_count(seed, "seed", 0, MAX_SEED)
        check_count(eval_episodes, "eval_episodes", 1, MAX_EPISODES)
        if threads is not None:
            THREADS.check(threads)
        ars = ARSConfig(step_size=step_size, noise=noise, directions=directions, top=top)
        ars.validate()
        check_epoch_fits_in_memory(name, ars, threads)
        if policy not in ("linear", "mlp"):
            raise ValueError(f"--policy must be linear or mlp, got {policy!r}")
        widths = _widths(hidden)
    except ValueError as exc:
        fail(exc)
    import gymnasium

    if f"{name}-v5" not in gymnasium.envs.registry:
        fail(f"{name}: bench ars compares on a task that Gymnasium has as {name}-v5")
    try:
        with exit_on_signals("benchmark stopped"):
            result = compare_ars(
                name, directions=directions, top=top, step_size=step_size, noise=noise,
                epochs=epochs, seed=seed, threads=threads, eval_episodes=eval_episodes,
                policy=policy, hidden=widths,
            )  # fmt: skip
    except ImportError as exc:
        fail(str(exc))
    emit(_flat(result), as_json, title=f"lowdim bench ars: {name}")


def _widths(text: str) -> tuple[int, ...]:
    """``--hidden`` as 1 to 8 widths from 1 to 4,096."""
    try:
        widths = tuple(int(part) for part in text.split(","))
    except ValueError:
        widths = ()
    if not 1 <= len(widths) <= 8 or not all(1 <= w <= 4096 for w in widths):
        raise ValueError(
            f"--hidden must be 1 to 8 comma-separated widths from 1 to 4096, got {text!r}"
        )
    return widths


def _flat(result: dict) -> dict:
    """The nested result as one level of keys (``lowdim_env_steps_per_s``, ...)."""
    out = {k: v for k, v in result.items() if not isinstance(v, dict)}
    for side in ("lowdim", "sb3_contrib"):
        out.update({f"{side}_{k}": v for k, v in result[side].items()})
    return out

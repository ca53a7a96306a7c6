"""``lowdim reproduce``: the paper's whole experiment from one command, resumable, then the report.

The command parses and validates (the config, ``--out``, the options) before any work, so a bad
config writes nothing; then :func:`lowdim.experiment.local.run_local` (``--backend ray``:
:func:`lowdim.experiment.ray_backend.run_ray`) runs what is not finished yet and
:func:`lowdim.report.write_report` writes the report. The protocol, the grid and the store are
documented in :mod:`lowdim.experiment`.
"""

from __future__ import annotations

from pathlib import Path

import typer

from lowdim._text import plain_text, terminal_safe
from lowdim.commands._common import (
    DEVICE_HELP,
    app,
    check_backend,
    emit,
    example,
    exit_on_signals,
    fail,
    print_note,
    stderr,
)


def _config(preset: str | None, config: Path | None, env: str | None = None):
    from lowdim.experiment.config import ConfigError, load_config, load_preset, only_env

    if preset is not None and config is not None:
        fail("give --preset or --config, not both")
    try:
        if config is not None:
            experiment = load_config(config, where=f"--config {str(config)!r}")
        else:
            experiment = load_preset(preset or "smoke")
        return experiment if env is None else only_env(experiment, env, "--env")
    except ConfigError as exc:
        fail(str(exc))


def _report(out: Path) -> str | None:
    """Write the report; on any failure one line says so and how to retry, and None."""
    try:
        from lowdim.report import write_report
    except ImportError:
        print_note(
            "the report is not available in this installation; once it is, run "
            f"`lowdim report {out}`"
        )
        return None
    try:
        path = write_report(out)
    except Exception as exc:  # the results are kept whatever the report does
        reason = " ".join(str(exc).split()) or type(exc).__name__
        print_note(
            f"the report failed ({reason}); the results are kept, run "
            f"`lowdim report {out}` to try again"
        )
        return None
    return str(path) if path is not None else str(out / "report")


@app.command(
    epilog=example(
        "lowdim reproduce --preset paper --backend ray --out paper-output",
        "the paper's size on a Ray cluster; the same command again continues it",
    )
)
def reproduce(
    preset: str | None = typer.Option(
        None,
        help="smoke (toy size, minutes), demo (HalfCheetah, make demo), study (10 seeds, "
        "3 tasks, docs/results) or paper [smoke].",
    ),
    config: Path | None = typer.Option(
        None, help="An experiment TOML file (see --show-config --preset paper for every key)."
    ),
    env: str | None = typer.Option(
        None,
        help="Run only this one of the config's envs (its own store; e.g. the study preset "
        "one env at a time) [all].",
    ),
    show_config: bool = typer.Option(
        False, "--show-config", help="Print the config (a preset's file as shipped) and exit."
    ),
    out: Path | None = typer.Option(
        None, help="The results store: a new or empty folder, or one reproduce made (continued)."
    ),
    backend: str = typer.Option(
        "local", help="Where the grid runs: local (this machine) or ray (a Ray cluster)."
    ),
    address: str | None = typer.Option(
        None, help="--backend ray: the cluster, HEAD:6379 [RAY_ADDRESS, ray start's, or a new one]."
    ),
    cpus_per_run: int | None = typer.Option(
        None, help="--backend ray: CPUs per task [widest stage at once on the cluster]."
    ),
    jobs: int | None = typer.Option(
        None, help="Training runs side by side [the widest stage's runs, up to the cores]."
    ),
    threads: int | None = typer.Option(
        None, help="Simulation threads per training run [cores / jobs]."
    ),
    device: str = typer.Option(
        "cpu",
        help=DEVICE_HELP.replace("--physics", "train.physics ="),
    ),
    progress: bool = typer.Option(True, help="Show the progress display on stderr."),
    report: bool = typer.Option(True, help="Write the report (lowdim report) at the end."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Run the paper's protocol (train, evaluate, robustness) into a results store, skipping
    what is finished, then write the report (paper Sections 3.4 and 4)."""
    from lowdim.experiment.config import preset_text

    experiment = _config(preset, config, env)
    if show_config:
        if as_json:
            emit(experiment.to_dict(), True)
        elif config is None and env is None:
            typer.echo(preset_text(preset or "smoke"), nl=False)
        else:
            source = terminal_safe(config) if config is not None else f"preset {preset or 'smoke'}"
            if env is not None:
                source += f", --env {experiment.envs[0]}"
            typer.echo(f"# {source}, every key resolved\n" + experiment.to_toml(), nl=False)
        return
    if out is None:
        fail("--out is required (the folder of the results store)")
    if backend not in ("local", "ray"):
        fail(f"--backend must be local or ray, got {backend!r}")
    for name, value in (("--jobs", jobs), ("--threads", threads), ("--cpus-per-run", cpus_per_run)):
        if value is not None and value < 1:
            fail(f"{name} must be >= 1, got {value}")
    check_backend(experiment.train.physics, device, key="train.physics =")
    if backend == "ray" and device != "cpu":
        fail("--device is a --backend local option")
    if backend == "local" and (address is not None or cpus_per_run is not None):
        fail("--address and --cpus-per-run are --backend ray options")
    if backend == "ray":
        if jobs is not None or threads is not None:
            fail("--jobs and --threads are --backend local options; use --cpus-per-run")
        from lowdim.experiment.ray_cluster import RayUnavailable, require_ray

        try:
            require_ray()
        except RayUnavailable as exc:
            fail(str(exc))
    from lowdim.experiment import store
    from lowdim.experiment.local import run_local
    from lowdim.experiment.scheduler import StageFailed

    note = f"stopped; what finished is kept in {out}: run the same command again to continue"
    try:
        with exit_on_signals(note):
            if backend == "ray":
                from lowdim.experiment.ray_backend import run_ray

                summary = run_ray(
                    experiment,
                    out,
                    address=address,
                    cpus=cpus_per_run,
                    progress=progress,
                    console=stderr,
                )
            else:
                summary = run_local(
                    experiment,
                    out,
                    jobs=jobs,
                    threads=threads,
                    progress=progress,
                    console=stderr,
                    device=device,
                )
    except StageFailed as exc:
        fail(f"{exc}; what finished is kept in {out}", code=1)
    except (ValueError, OSError) as exc:  # another reproduce holds the store, disk full, ...
        fail(str(exc))
    report_path = None
    if report:
        with exit_on_signals("report stopped; the results are kept"):
            report_path = _report(out)
    result = {
        "out": str(out),
        "runs": summary.runs,
        "runs_trained": summary.runs_trained,
        "evaluations": summary.evaluations,
        "robustness_tasks": summary.robustness,
        "mesh_analysis_tasks": summary.mesh_analysis,
        "wall_s": summary.wall_s,
        "env_steps": summary.env_steps,
        "env_steps_per_s": summary.env_steps_per_s,
        "train_env_steps_per_s": (
            summary.stage_env_steps["train"] / summary.stage_wall_s["train"]
            if summary.stage_wall_s["train"] > 0
            else 0.0
        ),
        "backend": backend,
        "jobs": summary.jobs,
        "threads": summary.threads,
        "results": str(out / store.RESULTS_NAME),
        "manifest": str(out / store.MANIFEST_NAME),
        "report": report_path,
    }
    if not as_json:
        stderr.print(plain_text(f"results in {out / store.RESULTS_NAME}"))
    emit(result, as_json, title="lowdim reproduce")

"""``lowdim mesh-analysis``: a policy's MFPT from its reachable mesh, against Monte Carlo.

Parses and checks every option before any simulation (one line ``lowdim: error: ...``, exit 2),
then runs :func:`lowdim.analysis.analyze` and prints a table, or one JSON object with
``--json`` (keys ``cells``, ``mfpt_mesh``, ``mfpt_monte_carlo``, ``mfpt_monte_carlo_ci`` and
more). The section, the push model and the failure set are documented in
:mod:`lowdim.analysis.section`; the two MFPT forms in :mod:`lowdim.analysis.markov`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import typer

from lowdim.commands._common import app, emit, env_help, example, exit_on_signals, fail, stderr

PLOT_SUFFIXES = (".png", ".pdf", ".svg")


def _per_task(field: str, others: str) -> str:
    """``HalfCheetah 4, Hopper 4, Walker2d 4; <others>``: each registered task's calibrated
    mesh default (:attr:`lowdim.envs.Task.mesh_defaults`), then what the other tasks get."""
    from lowdim.envs.tasks import TASKS, UNCALIBRATED

    stated = ", ".join(
        f"{name} {getattr(task.mesh_defaults, field):g}"
        for name, task in TASKS.items()
        if task.mesh_defaults is not None
    )
    if any(task.mesh_defaults is None for task in TASKS.values()):
        value = getattr(UNCALIBRATED, field)
        stated += "; " + others.format(value if value is None else f"{value:g}")
    return stated


def _sections() -> str:
    """``HalfCheetah gait phase, Hopper/Walker2d apex``: the registry's sections by kind."""
    from lowdim.envs.tasks import TASKS

    kinds: dict[str, list[str]] = {}
    for name, task in TASKS.items():
        if task.section is not None:
            kinds.setdefault(task.section.description.split(":")[0], []).append(name)
    text = ", ".join(f"{'/'.join(names)} {kind}" for kind, names in kinds.items())
    without = [name for name, task in TASKS.items() if task.section is None]
    if without:
        text += f"; none for {', '.join(without)}: use time"
    return text


def _plot_sizes(text: str, d: float) -> list[float]:
    """``--plot-sizes``: comma-separated multiples of the box size, e.g. ``4,2,1``."""
    try:
        factors = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        fail(
            f"--plot-sizes must be comma-separated numbers (multiples of --box-size), got {text!r}"
        )
    if not factors or not all(math.isfinite(f) and f > 0 for f in factors):
        fail(f"--plot-sizes must be positive multiples of --box-size, got {text!r}")
    return sorted({f * d for f in factors})


@app.command(
    "mesh-analysis", epilog=example("lowdim mesh-analysis runs/hc-lower-mesh --plot mfpt.png")
)
def mesh_analysis(
    policy: Path = typer.Argument(..., help="Policy .npz, lin_policy_plus.npz or run folder."),
    env: str | None = typer.Option(None, help=env_help("the one saved with the policy")),
    box_size: float | None = typer.Option(
        None,
        help="Box size d of the mesh, in policy-normalised units "
        f"[{_per_task('box_size', 'other tasks {}')}, halved up to 3 times while the mesh has "
        "fewer than 10 cells].",
    ),
    pushes: int = typer.Option(
        8, show_default=False, help="K: push angles, one per sector of the circle [8]."
    ),
    magnitude: float | None = typer.Option(
        None,
        help="Push force on the torso in N "
        f"[{_per_task('magnitude', 'required for other tasks')}].",
    ),
    section: str = typer.Option(
        "gait",
        show_default=False,
        help=f"gait: the task's Poincare section ({_sections()}); "
        "time: every --section-steps control steps, for any policy (one that stands still "
        "too) [gait].",
    ),
    section_steps: int = typer.Option(
        20, show_default=False, help="Control steps per section step with --section time [20]."
    ),
    push_steps: int = typer.Option(
        1,
        show_default=False,
        help="Control steps each push is held, from the section crossing [1].",
    ),
    max_cells: int = typer.Option(
        5_000,
        show_default=False,
        help="Cap on mesh cells; a capped mesh's MFPT is a lower bound [5000].",
    ),
    samples_per_cell: int | None = typer.Option(
        None,
        help="States kept and expanded per cell, on average (refinement shares them among "
        "the cells by how much each moves the MFPT); a cell's transitions average them (Ulam's "
        "method), which shrinks a coarse mesh's bias at up to that many times the simulation "
        f"[{_per_task('samples_per_cell', 'other tasks {}')}; at most 1024].",
    ),
    refine_rounds: int | None = typer.Option(
        None,
        help="Rounds that redraw each cell's samples from the chain's own occupation measure, "
        "so that a cell's row averages the states the walker actually visits there (0: the "
        "first states to arrive, biased towards the undisturbed gait) [10].",
    ),
    min_failures: int = typer.Option(
        50,
        show_default=False,
        help="Failures the refined rows must cover (their transitions over the mesh MFPT): "
        "rounds, each with twice the samples, are added until they do, so that a long-lived "
        "policy's rare transitions are measured, not guessed (relative error about 1/sqrt of "
        "it); 0 adds none [50].",
    ),
    max_transitions: int = typer.Option(
        400_000,
        show_default=False,
        help="Step-map evaluations after which no round is added for --min-failures; a mesh "
        "stopped by it is reported unresolved [400000].",
    ),
    mc_episodes: int = typer.Option(
        200, show_default=False, help="Monte Carlo episodes, one batch; 0 skips Monte Carlo [200]."
    ),
    mc_max_steps: int = typer.Option(
        2000,
        show_default=False,
        help="Monte Carlo censoring: section steps per episode at most [2000].",
    ),
    seed: int = typer.Option(
        0, show_default=False, help="Seed of the undisturbed run, push angles and Monte Carlo [0]."
    ),
    threads: int | None = typer.Option(None, help="Simulation threads [all cores]."),
    plot: Path | None = typer.Option(
        None, "--plot", help="Write MFPT (mesh) against box size with the Monte Carlo band."
    ),
    plot_sizes: str = typer.Option(
        "1,1.41,2,2.83,4",
        show_default=False,
        help="Box sizes of the plot, as multiples of --box-size [1,1.41,2,2.83,4].",
    ),
    progress: bool = typer.Option(True, help="Show progress on stderr."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Mesh-based metastability: MFPT of the reachable mesh vs Monte Carlo (Byl & Tedrake 2009)."""
    from lowdim.analysis import MeshOptions
    from lowdim.analysis.metastability import (
        check_analysis_options,
        mesh_defaults,
    )
    from lowdim.commands.learn import _load_for_eval

    # every option first, so a typo costs nothing; the policy file after (it names the env)
    counts = dict(
        max_cells=max_cells,
        samples_per_cell=samples_per_cell,
        mc_episodes=mc_episodes,
        mc_max_steps=mc_max_steps,
        refine_rounds=refine_rounds,
        min_failures=min_failures,
        max_transitions=max_transitions,
    )
    try:
        options, _ = check_analysis_options(
            MeshOptions(
                env=env or "HalfCheetah",
                pushes=pushes,
                magnitude=magnitude,
                push_steps=push_steps,
                section=section,
                section_steps=section_steps,
                seed=seed,
                threads=threads,
            ),
            box_size,
            **counts,
            memory=False,  # the policy names the env: its memory is checked once it is read
        )
    except ValueError as exc:
        fail(exc)
    if plot is not None:
        if plot.suffix.lower() not in PLOT_SUFFIXES:
            fail(f"--plot {str(plot)!r}: name a {', '.join(PLOT_SUFFIXES)} file")
        if plot.is_dir() or not plot.parent.is_dir():
            fail(f"--plot {str(plot)!r}: not a file in an existing folder")
    loaded, name = _load_for_eval(policy, env)
    try:
        options, _ = check_analysis_options(
            MeshOptions(**{**options.__dict__, "env": name, "magnitude": magnitude}),
            box_size,
            **counts,
        )
    except ValueError as exc:
        fail(exc)
    d = mesh_defaults(name).box_size if box_size is None else box_size
    sizes = _plot_sizes(plot_sizes, d) if plot is not None else []

    from lowdim.analysis import analyze

    def stage(text: str) -> None:
        if progress:
            stderr.print(f"mesh-analysis: {text}")

    def sweep(k: int, cells: int, frontier: int) -> None:
        if progress:
            stderr.print(f"  sweep {k}: {cells} cells, expanding {frontier} states")

    try:
        with exit_on_signals("mesh analysis stopped, nothing was written"):
            result = analyze(
                loaded,
                options,
                d,
                max_cells=max_cells,
                samples_per_cell=samples_per_cell,
                mc_episodes=mc_episodes,
                mc_max_steps=mc_max_steps,
                refine_rounds=refine_rounds,
                min_failures=min_failures,
                max_transitions=max_transitions,
                curve_box_sizes=sizes,
                on_stage=stage,
                on_sweep=sweep,
            )
    except ValueError as exc:  # a policy that falls undisturbed, a gait with no section
        fail(exc, code=1)
    summary = result.summary()
    if plot is not None:
        from lowdim.analysis.figure import plot_mfpt_curve

        try:
            plot_mfpt_curve(result, plot)
        except OSError as exc:
            fail(exc)
        summary["plot"] = str(plot)
    for note in _notes(result, summary, max_cells, min_failures, max_transitions):
        stderr.print(note, soft_wrap=True, markup=False, highlight=False)
    if not as_json:
        summary.pop("curve", None)
    emit(summary, as_json, title=f"lowdim mesh-analysis {policy}")


def _notes(
    result: Any, summary: dict[str, Any], max_cells: int, min_failures: int, max_transitions: int
) -> list[str]:
    """The notes that qualify a mesh analysis's numbers (an incomplete, uninformative or
    unresolved mesh, simulations that blew up, a mesh MFPT outside the Monte Carlo interval),
    one line each."""
    from lowdim.analysis.metastability import MIN_INFORMATIVE_CELLS

    notes: list[str] = []
    if not result.mesh.complete:
        notes.append(
            f"lowdim: note: the mesh reached --max-cells {max_cells}; "
            f"{result.mesh.outside} transitions left it and count as failures, so mfpt_mesh is "
            "a lower bound (raise --max-cells or --box-size)",
        )
    if not summary["informative"]:
        notes.append(
            f"lowdim: note: the mesh has {result.mesh.cells} cell(s), fewer than "
            f"{MIN_INFORMATIVE_CELLS}: its MFPT is a survival time that agrees with Monte Carlo "
            "by construction and says nothing about the states' structure (pass a smaller "
            "--box-size)",
        )
    if not result.mesh.resolved:
        notes.append(
            f"lowdim: note: the mesh's rows cover {result.mesh.coverage:.3g} failures, fewer "
            f"than --min-failures {min_failures}, after --max-transitions {max_transitions}: "
            "mfpt_mesh is unresolved, a guess and mostly too long (raise --max-transitions: a "
            "policy of MFPT T needs about min_failures x T transitions)",
        )
    note = result.instability_note()
    if note is not None:  # one line, instead of MuJoCo's line per blown-up simulation
        notes.append(note)
    if (
        result.agreement() is False
        and result.mesh.complete
        and result.mesh.resolved
        and not result.beyond_model
    ):
        low, high = result.monte_carlo.interval  # type: ignore[union-attr]
        mesh_mfpt = result.mesh.summary.mfpt_linear
        side = "above" if mesh_mfpt > high else "below"
        notes.append(
            f"lowdim: note: the mesh MFPT {mesh_mfpt:.4g} is {side} the Monte "
            f"Carlo interval [{low:.4g}, {high:.4g}]: the mesh's rows rest on too few states "
            "(more --samples-per-cell or --refine-rounds bring it closer; a 95% interval also "
            "misses 1 time in 20, and the mesh has its own sampling error)",
        )
    return notes

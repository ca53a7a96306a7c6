"""``lowdim refine``: random search (ARS V2-t) over a network policy's parameters
(:mod:`lowdim.refine`), into a resumable folder, with a Rich progress bar on stderr."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import typer

from lowdim._text import terminal_safe
from lowdim.commands._common import (
    EpochProgress,
    app,
    emit,
    env_help,
    example,
    exit_on_signals,
    fail,
)
from lowdim.postprocess import postprocessor_names

REFINE_KEYS = ("policy_return", "policy_post_return", "policy_dim")
"""The metrics the progress bar shows: the unperturbed network's, logged every epoch."""


@app.command(
    epilog=example(
        "lowdim refine ppo_hopper.zip --env Hopper --post lower-mesh --epochs 50 "
        "--out runs/hopper-refined",
        "refine a Stable-Baselines3 agent with the lower-mesh reward",
    )
)
def refine(
    policy: Path | None = typer.Argument(
        None, help="The network to refine: a Stable-Baselines3 .zip or an MLP .npz."
    ),
    env: str | None = typer.Option(None, help=env_help("the one saved with the policy")),
    post: str | None = typer.Option(None, help=f"{', '.join(postprocessor_names())} [identity]."),
    epochs: int | None = typer.Option(None, help="Epochs of random search in total [100]."),
    seed: int | None = typer.Option(None, help="Random seed [0]."),
    out: Path = typer.Option(
        ..., help="Refine folder (config.json, metrics.csv, policy.npz, checkpoint.npz)."
    ),
    params: str | None = typer.Option(
        None, help="Parameters to refine: all (every layer) or last-layer (its W and b) [all]."
    ),
    obs_rms: Path | None = typer.Option(
        None,
        "--obs-rms",
        help="VecNormalize statistics of the network, exported to an .npz (kept fixed).",
    ),
    resume: bool = typer.Option(False, help="Continue the interrupted refinement in --out."),
    threads: int | None = typer.Option(None, help="Simulation threads [all cores]."),
    step_size: float | None = typer.Option(None, help="ARS step size alpha [0.02]."),
    noise: float | None = typer.Option(None, help="ARS exploration noise sigma [0.025]."),
    directions: int | None = typer.Option(None, help="ARS directions N [50]."),
    top: int | None = typer.Option(None, help="ARS top directions b [20]."),
    rollout_steps: int | None = typer.Option(None, help="Steps per rollout [1000]."),
    transient: int | None = typer.Option(None, help="Tr: states left out by mesh posts [200]."),
    checkpoint_every: int | None = typer.Option(None, help="Checkpoint every K epochs [10]."),
    progress: bool = typer.Option(True, help="Show the progress bar on stderr."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Refine a network policy (SB3 or MLP) with random search and a dimension post-processor."""
    from dataclasses import replace

    from lowdim._io import check_writable_folder
    from lowdim.ars import ARSConfig, TrainingDiverged
    from lowdim.limits import THREADS
    from lowdim.refine import RefineConfig, RefineFolder, check_refine, starting_policy
    from lowdim.refine import refine as run_refine
    from lowdim.run import TrainingInterrupted, resolve_policy_path

    folder = RefineFolder(out)
    try:
        check_writable_folder(out, "--out")
        if threads is not None:
            THREADS.check(threads)
    except ValueError as exc:
        fail(exc)
    ars_given = {
        "step_size": step_size,
        "noise": noise,
        "directions": directions,
        "top": top,
        "rollout_steps": rollout_steps,
        "transient": transient,
    }
    ars_given = {k: v for k, v in ars_given.items() if v is not None}
    if resume:
        if not folder.exists():
            fail(f"--resume: {str(out)!r} holds no refinement (no config.json); start one")
        try:
            config = folder.read_config()
        except ValueError as exc:
            fail(f"--resume: {folder.config_path} is damaged ({exc}); start again in another --out")
        given: dict[str, Any] = {"post": post, "seed": seed, "params": params}
        given.update({f"ars.{k}": v for k, v in ars_given.items()})
        for key, value in given.items():
            saved = getattr(config.ars, key[4:]) if key.startswith("ars.") else getattr(config, key)
            if value is not None and value != saved:
                fail(f"--resume: the refinement in {str(out)!r} has {key}={saved!r}, not {value!r}")
        if env is not None or policy is not None or obs_rms is not None:
            fail("--resume continues from the checkpoint: give no POLICY, --env or --obs-rms")
        changes: dict[str, Any] = {}
        if epochs is not None:
            changes["epochs"] = epochs
        if checkpoint_every is not None:  # how often to save does not change the result
            changes["checkpoint_every"] = checkpoint_every
        config = replace(config, **changes)
    else:
        if policy is None:
            fail("POLICY is required: a Stable-Baselines3 .zip or an MLP .npz to refine")
        if folder.exists():
            fail(f"{str(out)!r} already holds a run; pass --resume to continue it or a new --out")
        try:
            path = resolve_policy_path(policy)
            ars = ARSConfig(**ars_given).validate()
            if env is None:
                from lowdim.policies import load_any_policy

                env = load_any_policy(path, obs_rms=None if obs_rms is None else str(obs_rms)).env
                if not env:
                    fail(f"{str(path)!r} does not say which environment it is for; pass --env")
            config = RefineConfig(
                policy=str(path),
                env=env,
                post=post or "identity",
                epochs=100 if epochs is None else epochs,
                seed=0 if seed is None else seed,
                params=params or "all",
                ars=ars,
                obs_rms=None if obs_rms is None else str(obs_rms),
            )
            if checkpoint_every is not None:
                config = replace(config, checkpoint_every=checkpoint_every)
        except ValueError as exc:
            fail(exc)
    done = 0
    try:  # everything that can be refused, before anything is built or written
        config = config.validate()
        if resume and folder.checkpoint_path.is_file():
            state = folder.load_checkpoint()
            network, done = state.policy, state.epoch
        else:
            network = starting_policy(config)
        check_refine(config, network, threads)
    except ValueError as exc:
        fail(f"--resume: cannot continue the refinement: {exc}" if resume else exc)
    if done > config.epochs:
        fail(
            f"--resume --epochs {config.epochs}: the refinement in {str(out)!r} already has "
            f"{done} epochs; give at least that many"
        )
    try:
        with (
            exit_on_signals("stopped"),
            EpochProgress(config.epochs, done, progress, task="refine", keys=REFINE_KEYS) as bar,
        ):
            state = run_refine(config, out, resume=resume, threads=threads, on_epoch=bar)
    except ValueError as exc:
        fail(exc)
    except OSError as exc:  # lowdim._io.WriteError: disk full, permissions, ...
        fail(exc)
    except TrainingDiverged as exc:
        fail(str(exc), code=1)
    except TrainingInterrupted as exc:
        typer.echo(f"lowdim: {terminal_safe(exc)}", err=True)
        raise typer.Exit(code=128 + exc.signum) from None
    sb3_zip = _write_sb3(config, state.policy, folder)
    first = state.metrics[0] if state.metrics else {}
    last = state.metrics[-1] if state.metrics else {}
    emit(
        {
            "out": str(out),
            "policy": str(folder.policy_path),
            "sb3_zip": sb3_zip,
            "env": config.env,
            "post": config.post,
            "params": config.params,
            "epochs": state.epoch,
            "timesteps": state.timesteps,
            "wall_s": state.wall_s,
            "first_policy_return": first.get("policy_return", math.nan),
            "policy_return": last.get("policy_return", math.nan),
            "policy_post_return": last.get("policy_post_return", math.nan),
            "policy_dim": last.get("policy_dim", math.nan),
            "return_mean": last.get("return_mean", math.nan),
        },
        as_json,
        title="lowdim refine",
    )


def _write_sb3(config: Any, policy: Any, folder: Any) -> str | None:
    """``policy.zip`` beside ``policy.npz`` when the refinement started from an SB3 model and
    torch is installed (:mod:`lowdim.sb3_write`); None otherwise (a note says why)."""
    from lowdim.commands._common import print_note
    from lowdim.policies import is_sb3_file
    from lowdim.sb3_write import torch_available, write_sb3

    if not is_sb3_file(Path(config.policy)):
        return None
    if not torch_available():
        print_note("torch is not installed: the refined network is saved as policy.npz only")
        return None
    try:
        return str(write_sb3(policy, config.policy, folder.path / "policy.zip", root=folder.path))
    except (ValueError, OSError) as exc:  # the source moved or changed since the start
        print_note(f"no policy.zip written: {exc}")
        return None

"""``lowdim train``, ``lowdim evaluate`` and ``lowdim bench learn``.

``train`` runs ARS V2-t with a post-processor into a run folder (lowdim.run) with a Rich progress
bar on stderr; ``evaluate`` measures a policy (lowdim.evaluate); ``bench learn`` checks learning
quality (paper hyper-parameters, final returns) and what the mesh post-processor costs per epoch.
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import Any

import typer

from lowdim._text import terminal_safe
from lowdim.commands._common import (
    DEVICE_HELP,
    PHYSICS_HELP,
    EpochProgress,
    app,
    bench_app,
    check_backend,
    emit,
    env_help,
    example,
    exit_on_signals,
    fail,
    one_of,
    stderr,
)
from lowdim.envs.physics import DEFAULT_PHYSICS
from lowdim.postprocess import postprocessor_names


def _env_name(env: str) -> str:
    from lowdim.envs import canonical_env_name

    try:
        return canonical_env_name(env)
    except ValueError as exc:
        fail(exc)


PROFILE_HELP = (
    "paper (the paper's equations, Gymnasium v5) or authors (their released code: step rule, "
    "normaliser, noise order, held pushes, v4 models, ...) [paper]."
)


def _profile(name: str):
    from lowdim.profile import Profile

    try:
        return Profile(name)
    except ValueError as exc:
        fail(exc)


def _check_post(post: str) -> str:
    from lowdim.postprocess import make_postprocessor

    try:
        return make_postprocessor(post).name
    except ValueError as exc:
        fail(exc)


@app.command(
    epilog=example(
        "lowdim train --env HalfCheetah --post lower-mesh --epochs 100 --seed 0 "
        "--init runs/hc-identity --out runs/hc-lower-mesh",
        "continue an identity run with the lower-mesh post-processor",
    )
)
def train(
    env: str | None = typer.Option(None, help=env_help(gym=True)),
    post: str | None = typer.Option(
        None,
        help=f"{one_of(postprocessor_names())} [identity].",
    ),
    epochs: int | None = typer.Option(None, help="Epochs to train in total [100]."),
    seed: int | None = typer.Option(None, help="Random seed [0]."),
    out: Path = typer.Option(..., help="Run folder (config.json, metrics.csv, policy.npz)."),
    init: str | None = typer.Option(
        None, help="Start from a run folder or policy .npz (e.g. the seed's identity run)."
    ),
    resume: bool = typer.Option(False, help="Continue the interrupted run in --out exactly."),
    threads: int | None = typer.Option(None, help="Simulation threads [all cores]."),
    step_size: float | None = typer.Option(None, help="ARS step size alpha [0.02]."),
    noise: float | None = typer.Option(None, help="ARS exploration noise sigma [0.025]."),
    directions: int | None = typer.Option(
        None, help="ARS directions N [50; 60 with --profile authors]."
    ),
    top: int | None = typer.Option(None, help="ARS top directions b [20]."),
    rollout_steps: int | None = typer.Option(None, help="Steps per training rollout [1000]."),
    bias: bool | None = typer.Option(None, "--bias/--no-bias", help="Policy bias term [on]."),
    transient: int | None = typer.Option(None, help="Tr: states left out by mesh posts [200]."),
    checkpoint_every: int | None = typer.Option(None, help="Checkpoint every K epochs [10]."),
    profile: str | None = typer.Option(None, help=PROFILE_HELP),
    physics: str | None = typer.Option(None, help=PHYSICS_HELP),
    device: str = typer.Option("cpu", help=DEVICE_HELP),
    progress: bool = typer.Option(True, help="Show the progress bar on stderr."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Train a linear policy with ARS V2-t and a dimension post-processor (paper Section 3)."""
    from dataclasses import replace

    from lowdim._io import check_writable_folder
    from lowdim.ars import ARSConfig, TrainingDiverged
    from lowdim.run import RunFolder, TrainConfig, TrainingInterrupted
    from lowdim.run import train as run_training

    check_backend(physics or DEFAULT_PHYSICS, device)
    folder = RunFolder(out)
    try:
        check_writable_folder(out, "--out")
    except ValueError as exc:
        fail(exc)
    ars_given = {
        "step_size": step_size,
        "noise": noise,
        "directions": directions,
        "top": top,
        "rollout_steps": rollout_steps,
        "bias": bias,
        "transient": transient,
    }
    ars_given = {k: v for k, v in ars_given.items() if v is not None}
    if resume:
        if not folder.exists():
            fail(
                f"--resume: {str(out)!r} holds no run (no config.json); start one without --resume"
            )
        try:
            config = folder.read_config()
        except (ValueError, TypeError) as exc:  # bad JSON, wrong types, unknown names
            fail(
                f"--resume: {folder.config_path} is damaged ({exc}); "
                "start a new run in another --out"
            )
        given = {"env": env and _env_name(env), "post": post and _check_post(post), "seed": seed}
        given["init"] = init  # the checkpoint, not --init, is where a resumed run continues
        given["profile"] = profile and _profile(profile)
        given["physics"] = physics
        given.update({f"ars.{k}": v for k, v in ars_given.items()})
        for key, value in given.items():
            saved = getattr(config.ars, key[4:]) if key.startswith("ars.") else getattr(config, key)
            if key == "profile" and value is not None:
                value, saved = value.name, saved.name
            if value is not None and value != saved:
                fail(f"--resume: the run in {str(out)!r} has {key}={saved!r}, not {value!r}")
        if epochs is not None:
            config = replace(config, epochs=epochs)
        if checkpoint_every is not None:  # how often to save does not change the result
            config = replace(config, checkpoint_every=checkpoint_every)
    else:
        if env is None:
            from lowdim.envs import task_names

            fail(f"--env is required ({one_of(task_names())}, or gym:ID)")
        if folder.exists():
            fail(
                f"{str(out)!r} already holds a run; pass --resume to continue it "
                "or pick a new --out"
            )
        chosen = _profile(profile or "paper")
        ars_given.setdefault("directions", chosen.directions)
        try:
            ars = ARSConfig(**ars_given).validate()
        except ValueError as exc:
            fail(exc)
        config = TrainConfig(
            env=_env_name(env),
            post=_check_post(post or "identity"),
            epochs=100 if epochs is None else epochs,
            seed=0 if seed is None else seed,
            init=init,
            ars=ars,
            profile=chosen,
            physics=physics or DEFAULT_PHYSICS,
        )
        if checkpoint_every is not None:
            config = replace(config, checkpoint_every=checkpoint_every)
    from lowdim.limits import CHECKPOINT_EVERY, EPOCHS, SEED, THREADS
    from lowdim.run import check_epoch_fits_in_memory

    try:  # the rules, and one epoch's memory, before anything is built or written
        EPOCHS.check(config.epochs)
        CHECKPOINT_EVERY.check(config.checkpoint_every)
        SEED.check(config.seed)
        if threads is not None:
            THREADS.check(threads)
        check_epoch_fits_in_memory(config.env, config.ars, threads)
    except ValueError as exc:
        fail(exc)
    done = _check_start(config, folder, resume)
    if done > config.epochs:
        fail(
            f"--resume --epochs {config.epochs}: the run in {str(out)!r} already has {done} "
            "epochs; give at least that many (a finished run cannot be shortened)"
        )
    try:
        with exit_on_signals("stopped"), EpochProgress(config.epochs, done, progress) as bar:
            state = run_training(
                config, out, resume=resume, threads=threads, on_epoch=bar, device=device
            )
    except ValueError as exc:  # found only once the simulation exists (rare)
        fail(exc)
    except OSError as exc:  # lowdim._io.WriteError: disk full, permissions, ...
        fail(exc)
    except TrainingDiverged as exc:
        fail(str(exc), code=1)
    except TrainingInterrupted as exc:
        typer.echo(f"lowdim: {terminal_safe(exc)}", err=True)
        raise typer.Exit(code=128 + exc.signum) from None
    last = state.metrics[-1] if state.metrics else {}
    emit(
        {
            "out": str(out),
            "env": config.env,
            "post": config.post,
            "profile": config.profile.name,
            "physics": config.physics,
            "epochs": state.epoch,
            "timesteps": state.timesteps,
            "wall_s": state.wall_s,
            "return_mean": last.get("return_mean", math.nan),
            "post_return_mean": last.get("post_return_mean", math.nan),
            "dim_mean": last.get("dim_mean", math.nan),
        },
        as_json,
        title="lowdim train",
    )


def _check_start(config: Any, folder: Any, resume: bool) -> int:
    """Check, before any work, everything ``lowdim train`` will read: the config's fields, the
    checkpoint of a resumed run (against config.json's environment) or else the ``--init``
    policy it starts from. Returns the epochs already done; exits 2 with one line on any problem."""
    from lowdim.envs import env_spec
    from lowdim.run import initial_policy

    try:
        config.validate()
        spec = env_spec(config.env)
        shape = (spec.act_dim, spec.obs_dim)
        if resume and folder.checkpoint_path.is_file():
            return folder.load_checkpoint(env=config.env, shape=shape).epoch
        # A new run, or a resumed one killed before its first checkpoint: it starts from --init.
        initial_policy(config, spec.obs_dim, spec.act_dim)
    except ValueError as exc:
        where = "--resume: cannot continue the run: " if resume else ""
        fail(f"{where}{exc}")
    return 0


def _load_for_eval(policy_path: Path, env: str | None, obs_rms: Path | None = None):
    """The policy (linear, or a network: an SB3 .zip, an MLP .npz) and its environment."""
    from lowdim.policies import load_any_policy
    from lowdim.run import resolve_policy_path

    rms = None if obs_rms is None else str(obs_rms)
    try:
        path = resolve_policy_path(policy_path)
        if env is None:
            policy = load_any_policy(path, obs_rms=rms)
            if not policy.env:
                fail(f"{str(path)!r} does not say which environment it is for; pass --env")
            env = policy.env
        name = _env_name(env)
        return load_any_policy(path, env=name, obs_rms=rms), name
    except ValueError as exc:
        fail(exc)


@app.command(
    epilog=example(
        "lowdim evaluate runs/hc-lower-mesh --episodes 5 --steps 10000 --action-std 0.01",
        "under action noise",
    )
)
def evaluate(
    policy: Path = typer.Argument(
        ...,
        help="Policy .npz, lin_policy_plus.npz, run folder, Stable-Baselines3 .zip or MLP .npz.",
    ),
    env: str | None = typer.Option(None, help=env_help("the one saved with the policy", gym=True)),
    obs_rms: Path | None = typer.Option(
        None,
        "--obs-rms",
        help="VecNormalize statistics of a network policy, exported to an .npz (mean, var, "
        "clip_obs, epsilon; see the README).",
    ),
    episodes: int = typer.Option(5, help="Episodes, simulated as one batch."),
    steps: int = typer.Option(10_000, help="Steps per episode (dimensions use all of them)."),
    return_steps: int = typer.Option(1000, help="Returns sum rewards over the first K steps."),
    action_std: float = typer.Option(0.0, help="Std of Gaussian noise added to actions."),
    obs_std: float = typer.Option(0.0, help="Std of Gaussian noise added to observations."),
    push_magnitude: float | None = typer.Option(None, help="Push force on the torso (N)."),
    push_rate: float | None = typer.Option(None, help="Probability of a push at each step."),
    push_body: str | None = typer.Option(
        None,
        help="Body the pushes act on, for a gym:ID MuJoCo environment (e.g. torso) [a task: "
        "its torso].",
    ),
    seed: int = typer.Option(0, help="Seed of initial states and disturbances."),
    push_hold: bool | None = typer.Option(
        None,
        "--push-hold/--no-push-hold",
        help="Keep each push applied until the next one, as the authors' code did "
        "[on with --profile authors].",
    ),
    keep_stepping: bool = typer.Option(
        True, help="Keep stepping after termination, as the authors' long rollouts did."
    ),
    profile: str = typer.Option("paper", show_default=False, help=PROFILE_HELP),
    d0: float | None = typer.Option(
        None, help="First box size of the mesh dimensions [1e-2; 1e-6 with --profile authors]."
    ),
    threads: int | None = typer.Option(None, help="Simulation threads [all cores]."),
    physics: str = typer.Option(DEFAULT_PHYSICS, show_default=False, help=PHYSICS_HELP),
    device: str = typer.Option("cpu", help=DEVICE_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Returns, mesh and variation dimensions, and failures of a policy (paper Section 3.4)."""
    from dataclasses import replace

    check_backend(physics, device)

    from lowdim.evaluate import check_evaluation_options, evaluate_policy

    chosen = _profile(profile)
    if push_hold is not None:
        chosen = replace(chosen, push_hold=push_hold)
    options = dict(
        episodes=episodes,
        steps=steps,
        return_steps=return_steps,
        seed=seed,
        action_std=action_std,
        obs_std=obs_std,
        push_magnitude=push_magnitude,
        push_rate=push_rate,
        threads=threads,
        d0=d0,
        push_body=push_body,
    )
    try:
        check_evaluation_options(**options)
    except ValueError as exc:
        fail(exc)
    loaded, name = _load_for_eval(policy, env, obs_rms)
    scale = getattr(loaded, "obs_scale", None)  # a network's VecNormalize statistics
    stats = {} if scale is None else {"state_mean": loaded.obs_mean, "state_std": scale}
    try:
        check_evaluation_options(**options, n_obs=loaded.n_obs, env=chosen.env_id(name))
        from lowdim.envs.physics import get_physics

        get_physics(physics).check_task(chosen.env_id(name))
    except ValueError as exc:
        fail(exc)
    push = None
    if push_magnitude is not None and push_rate is not None:
        from lowdim.envs import Push

        push = Push(magnitude=push_magnitude, rate=push_rate, hold=chosen.push_hold)
    try:
        with exit_on_signals("evaluation stopped, nothing was written"):
            result = evaluate_policy(
                loaded,
                name,
                episodes=episodes,
                steps=steps,
                return_steps=return_steps,
                seed=seed,
                action_std=action_std,
                obs_std=obs_std,
                push=push,
                continue_after_termination=keep_stepping,
                profile=chosen,
                d0=d0,
                threads=threads,
                set_dimensions=True,
                push_body=push_body,
                physics=physics,
                device=device,
                **stats,
            )
    except ValueError as exc:
        fail(exc)
    from lowdim.envs.batch_env import instability_note

    note = instability_note(
        [(result.unstable_episodes, result.episodes, "episodes")], "this disturbance or policy"
    )
    if note is None and result.unstable_warnings:  # the undisturbed reference run blew up
        note = (
            f"lowdim: note: MuJoCo warned {result.unstable_warnings} times that a simulation "
            "was unstable and reset it; the results describe a disturbance or policy beyond "
            "what the model can integrate"
        )
    if note is not None:  # one line, instead of MuJoCo's line per warning
        typer.echo(note, err=True)
    emit(result.summary(), as_json, title=f"lowdim evaluate {policy}")


@bench_app.command(
    "learn", epilog=example("lowdim bench learn --env HalfCheetah --epochs 5 --seeds 2")
)
def bench_learn(
    env: str = typer.Option("HalfCheetah", help=env_help()),
    epochs: int = typer.Option(100, help="Training epochs per seed."),
    seeds: int = typer.Option(3, help="Seeds 0..K-1."),
    directions: int = typer.Option(50, help="ARS directions N (paper: 50)."),
    top: int = typer.Option(20, help="ARS top directions b (paper: 20)."),
    rollout_steps: int = typer.Option(1000, help="Steps per rollout (paper: 1000)."),
    timing_epochs: int = typer.Option(3, help="Epochs timed per post-processor."),
    threads: int | None = typer.Option(None, help="Simulation threads [all cores]."),
    save: Path | None = typer.Option(None, help="Also save each seed's policy as DIR/seedK.npz."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Learning quality (final returns, paper hyper-parameters) and lower-mesh epoch cost."""
    from lowdim._io import check_writable_folder
    from lowdim.ars import ARSConfig, TrainingDiverged, ars_epoch, epoch_rng, prepare_postprocessor
    from lowdim.envs import make_env
    from lowdim.envs.batch_env import available_cores
    from lowdim.evaluate import mean_return
    from lowdim.postprocess import make_postprocessor, start_workers
    from lowdim.run import TrainConfig, TrainingInterrupted, check_epoch_fits_in_memory
    from lowdim.run import train as run_training

    # Everything is checked before the first epoch: a bad option must not cost the training.
    name = _env_name(env)
    from lowdim.limits import MAX_EPOCHS, MAX_SEED, THREADS, check_count

    try:
        check_count(epochs, "epochs", 1, MAX_EPOCHS)
        check_count(seeds, "seeds", 1, MAX_SEED)
        check_count(timing_epochs, "timing_epochs", 1, MAX_EPOCHS)
        if threads is not None:
            THREADS.check(threads)
        ars = ARSConfig(directions=directions, top=top, rollout_steps=rollout_steps).validate()
        check_epoch_fits_in_memory(name, ars, threads)
        if save is not None:
            check_writable_folder(save, "--save")
    except ValueError as exc:
        fail(exc)
    try:  # the timing epochs after training run lower-mesh: its rollouts must be long enough
        posts = {
            p: prepare_postprocessor(make_postprocessor(p), ars) for p in ("identity", "lower-mesh")
        }
    except ValueError as exc:
        fail(f"bench learn also times lower-mesh epochs: {exc}")
    # Fork the dimension workers before MuJoCo's threads; no more than rollouts per epoch.
    start_workers(min(threads or available_cores(), 2 * directions))
    batch = make_env(name, 2 * directions, threads)  # BatchEnv; GymEnv for gym:<id>
    started = time.perf_counter()
    finals, policies = [], []
    for seed in range(seeds):
        config = TrainConfig(env=name, post="identity", epochs=epochs, seed=seed, ars=ars)
        try:
            with exit_on_signals("benchmark stopped"):
                state = run_training(config, None, env=batch, threads=threads)
                ret = mean_return(state.policy, name, episodes=5, steps=1000, seed=10_000 + seed)
        except TrainingInterrupted as exc:
            typer.echo(f"lowdim: {terminal_safe(exc)}", err=True)
            raise typer.Exit(code=128 + exc.signum) from None
        except TrainingDiverged as exc:
            fail(str(exc), code=1)
        finals.append(ret)
        policies.append(state.policy)
        if save is not None:
            try:
                state.policy.save(save / f"seed{seed}.npz")
            except OSError as exc:  # lowdim._io.WriteError: disk full, permissions, ...
                fail(exc)
        last = state.metrics[-1]["return_mean"]
        stderr.print(
            f"seed {seed}: final return {ret:.1f} (last epoch's mean {last:.1f}, "
            f"{state.wall_s:.0f} s)"
        )
    train_s = time.perf_counter() - started
    # Epoch cost: same policy, same epoch rng, so both post-processors run identical rollouts.
    times: dict[str, list[float]] = {p: [] for p in posts}
    post_threads = threads or available_cores()
    with exit_on_signals("benchmark stopped"):
        for k in range(timing_epochs):
            for p, post in posts.items():
                t0 = time.perf_counter()
                ars_epoch(policies[0], batch, post, ars, epoch_rng(0, k), threads=post_threads)
                times[p].append(time.perf_counter() - t0)
    identity_s = statistics.median(times["identity"])
    mesh_s = statistics.median(times["lower-mesh"])
    emit(
        {
            "env": name,
            "epochs": epochs,
            "seeds": seeds,
            "final_returns": finals,
            "return_mean": statistics.fmean(finals),
            "return_min": min(finals),
            "train_wall_s": train_s,
            "epoch_s_identity": identity_s,
            "epoch_s_lower_mesh": mesh_s,
            "epoch_time_ratio": mesh_s / identity_s,
        },
        as_json,
        title="lowdim bench learn",
    )

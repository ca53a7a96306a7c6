"""``lowdim robustness``: the Table 4 study for policies from anywhere (paper Section 4).

Calibrates each disturbance on the ``--baseline`` group (the level where it fails about
``--target`` of the time, :func:`lowdim.robustness.calibrate`), then measures the
``--candidate`` group at that level; both with 95% intervals, beside Table 4's level and rates.
The work lives in :mod:`lowdim.robustness`; this module parses, validates and prints.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import typer
from typer.core import TyperCommand

from lowdim.commands._common import (
    app,
    emit,
    env_help,
    example,
    exit_on_signals,
    fail,
    stderr,
    stdout,
)

LIST_OPTIONS = ("--baseline", "--candidate")


class ListOptionsCommand(TyperCommand):
    """Lets ``--baseline A.npz B.npz --candidate C.npz`` mean ``--baseline A.npz --baseline
    B.npz --candidate C.npz``: Click options take one value each, so the words after a list
    option, up to the next option, are rewritten as repetitions of it before parsing. Repeated
    flags work as they are."""

    def parse_args(self, ctx: Any, args: list[str]) -> list[str]:
        rewritten: list[str] = []
        current: str | None = None
        taken = 0
        for i, arg in enumerate(args):
            if arg == "--":  # everything after it is positional, as usual
                rewritten.extend(args[i:])
                break
            if arg.startswith("-") and arg != "-":
                name = arg.split("=", 1)[0]
                current = name if name in LIST_OPTIONS else None
                # "--baseline=A.npz" already carries its value; "--baseline A.npz" does not.
                taken = 1 if "=" in arg else 0
                rewritten.append(arg)
                continue
            if current is not None and taken >= 1:
                rewritten.append(current)
            rewritten.append(arg)
            taken += 1
        return super().parse_args(ctx, rewritten)


def _load_group(paths: list[Path], env: str, option: str) -> list[Any]:
    from lowdim.policies import load_any_policy  # linear, or a network (SB3 .zip, MLP .npz)
    from lowdim.run import resolve_policy_path

    policies = []
    for path in paths:
        try:
            policies.append(load_any_policy(resolve_policy_path(path), env=env))
        except ValueError as exc:
            fail(f"{option}: {exc}")
    return policies


def disturbance_help() -> str:
    """``--disturbance``'s help: the disturbance registry's names and what their level is
    (:mod:`lowdim.disturbance_registry`, at import time)."""
    from lowdim.disturbance_registry import DISTURBANCE_REGISTRY

    known = ", ".join(f"{name} ({entry.meaning})" for name, entry in DISTURBANCE_REGISTRY.items())
    return f"{known}, or a disturbance a module registers (lowdim --import MODULE) [all]."


def _fmt_interval(interval: Any) -> str:
    return f"[{interval[0]:.2f}, {interval[1]:.2f}]"


@app.command(
    cls=ListOptionsCommand,
    epilog=example(
        "lowdim robustness --env HalfCheetah --baseline runs/id0 runs/id1 runs/id2 "
        "--candidate runs/lm0 runs/lm1 runs/lm2 --disturbance push"
    ),
)
def robustness(
    env: str = typer.Option(..., help=env_help(gym=True)),
    baseline: list[Path] = typer.Option(
        None,
        help="Baseline policies (.npz or run folders), space-separated or repeated; the "
        "level is calibrated on them (paper: identity; Hopper: madogram).",
    ),
    candidate: list[Path] = typer.Option(
        None,
        help="Candidate policies, space-separated or repeated, measured at the calibrated "
        "level (paper: lower-mesh).",
    ),
    disturbance: str | None = typer.Option(None, help=disturbance_help()),
    target: float = typer.Option(0.2, help="Baseline failure rate to calibrate to."),
    tolerance: float = typer.Option(0.05, help="Stop when |rate - target| <= this."),
    episodes: int = typer.Option(10, help="Episodes per policy and level."),
    steps: int = typer.Option(10_000, help="Steps per episode."),
    push_rate: float = typer.Option(0.2, help="Probability of a push at each step."),
    push_body: str | None = typer.Option(
        None, help="Body pushes act on, for a gym:ID MuJoCo environment (e.g. torso)."
    ),
    profile: str = typer.Option(
        "paper",
        help="paper (failure = early termination) or authors (final x < 0.85 x undisturbed "
        "mean, their code's rule; the only one that can fail HalfCheetah).",
    ),
    level: float | None = typer.Option(
        None, help="Skip calibration and measure both groups at this level (needs --disturbance)."
    ),
    seed: int = typer.Option(0, help="Policy i runs with seed + i at every level."),
    max_probes: int = typer.Option(12, help="Most levels the calibration tries."),
    threads: int | None = typer.Option(None, help="Simulation threads [all cores]."),
    progress: bool = typer.Option(True, help="Print a line per probe on stderr."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Calibrate a disturbance on baseline policies (about 20% failures), compare candidates."""
    from lowdim.commands.learn import _env_name, _profile
    from lowdim.envs.gym_env import GymEnvError
    from lowdim.evaluate import check_evaluation_options
    from lowdim.robustness import (
        DISTURBANCE_NAMES,
        DISTURBANCES,
        LEVEL,
        check_calibration_options,
        check_can_fail,
        check_disturbance,
    )

    # Everything is checked before the first simulation: a typo must not cost a calibration.
    # The checks are the library's (lowdim.params rules); fail() names their options.
    try:
        chosen = [check_disturbance(disturbance)] if disturbance else list(DISTURBANCES)
        check_calibration_options(
            target=target, tolerance=tolerance, max_probes=max_probes, push_rate=push_rate
        )
        if level is not None:
            LEVEL.check(level)
    except ValueError as exc:
        fail(exc)
    if level is not None and disturbance is None:
        fail(
            "--level needs --disturbance: a level is "
            + " or ".join(f"a {DISTURBANCE_NAMES[d]}" for d in DISTURBANCES)
        )
    if not baseline:
        fail("no --baseline policies; give at least one (e.g. --baseline A.npz B.npz)")
    name = _env_name(env)
    chosen_profile = _profile(profile)
    try:
        check_can_fail(name, chosen_profile)
        check_evaluation_options(
            episodes=episodes,
            steps=steps,
            return_steps=min(1000, steps),
            seed=seed,
            threads=threads,
        )
    except ValueError as exc:
        fail(exc)
    base = _load_group(list(baseline), name, "--baseline")
    cand = _load_group(list(candidate or []), name, "--candidate")
    try:
        check_evaluation_options(
            episodes=episodes,
            steps=steps,
            return_steps=min(1000, steps),
            threads=threads,
            n_obs=base[0].n_obs,
            env=chosen_profile.env_id(name),
        )
    except ValueError as exc:
        fail(exc)
    if "push" in chosen:  # the body pushes act on (a gym: id's --push-body), before simulating
        try:
            check_evaluation_options(
                episodes=episodes,
                steps=steps,
                return_steps=min(1000, steps),
                push_magnitude=1.0,
                push_rate=push_rate,
                env=chosen_profile.env_id(name),
                push_body=push_body,
            )
        except ValueError as exc:
            fail(exc, options={"push_magnitude": "the push disturbance (--disturbance)"})
    elif push_body is not None:
        fail("--push-body names the body pushes act on; it needs the push disturbance")

    options = dict(
        profile=chosen_profile,
        episodes=episodes,
        steps=steps,
        seed=seed,
        push_rate=push_rate,
        threads=threads,
        push_body=push_body,
    )
    results: dict[str, dict[str, Any]] = {}
    try:
        with exit_on_signals("robustness study stopped, nothing was written"):
            for dist in chosen:
                results[dist] = _study(
                    dist, name, base, cand, level, target, tolerance, max_probes, options, progress
                )
    except GymEnvError as exc:  # a gym: environment that broke its contract: bad input
        fail(exc)
    except ValueError as exc:  # found only once simulating (a disturbance that blows it up)
        fail(exc, code=1)

    out: dict[str, Any] = {
        "env": name,
        "profile": chosen_profile.name,
        "failure_rule": chosen_profile.failure,
        "episodes": episodes,
        "steps": steps,
        "seed": seed,
        "baseline": [str(p) for p in baseline],
        "candidate": [str(p) for p in candidate or []],
    }
    if len(chosen) == 1:  # one disturbance: its fields at the top level, for scripts
        out.update(results[chosen[0]])
    out["results"] = results
    if as_json:
        emit(out, True)
    else:
        _print_table(out, results)


def _study(
    dist: str,
    env: str,
    base: list[Any],
    cand: list[Any],
    level: float | None,
    target: float,
    tolerance: float,
    max_probes: int,
    options: dict[str, Any],
    progress: bool,
) -> dict[str, Any]:
    from lowdim.disturbance_registry import DISTURBANCE_REGISTRY
    from lowdim.envs.batch_env import instability_note
    from lowdim.robustness import (
        DISTURBANCE_NAMES,
        calibrate,
        failures,
        paper_failure_rates,
        paper_level,
        summarize_failures,
    )

    started = time.perf_counter()
    last = [started]

    def on_probe(k: int, at: float, failed: Any) -> None:
        now = time.perf_counter()
        if progress:
            stderr.print(
                f"{dist} probe {k}: level {at:.4g} -> baseline fails "
                f"{failed.mean():.3f} ({int(failed.sum())}/{failed.size}), {now - last[0]:.1f} s",
                highlight=False,
            )
        last[0] = now

    if level is None:
        cal = calibrate(
            base,
            env,
            dist,
            target=target,
            tolerance=tolerance,
            max_probes=max_probes,
            on_probe=on_probe,
            **options,
        )
        at, base_failed, base_unstable = cal.level, cal.failed, cal.unstable
        probes, converged = [list(p) for p in cal.probes], cal.converged
    else:
        at, probes, converged = float(level), [], None
        blown_up: list[Any] = []
        base_failed = failures(base, env, dist, at, unstable_out=blown_up, **options)
        base_unstable = blown_up[0] if blown_up else None
        on_probe(1, at, base_failed)
    row: dict[str, Any] = {
        "disturbance": dist,
        "level": at,
        "calibrated": level is None,
        "converged": converged,
        "probes": probes,
        "target": target,
        "tolerance": tolerance,
        "push_rate": options["push_rate"] if DISTURBANCE_REGISTRY[dist].needs_torso else None,
    }
    row.update(summarize_failures(base_failed).to_dict("baseline_"))
    # episodes whose simulation blew up (counted as failed), and how many episodes ran
    unstable = 0 if base_unstable is None else int(base_unstable.sum())
    runs = int(base_failed.size)
    row["baseline_unstable"] = unstable
    if cand:
        blown_up = []
        cand_failed = failures(cand, env, dist, at, unstable_out=blown_up, **options)
        row["candidate_unstable"] = int(blown_up[0].sum()) if blown_up else 0
        unstable, runs = unstable + row["candidate_unstable"], runs + int(cand_failed.size)
        if progress:
            stderr.print(
                f"{dist} candidates at level {at:.4g}: fail {cand_failed.mean():.3f} "
                f"({int(cand_failed.sum())}/{cand_failed.size})",
                highlight=False,
            )
        row.update(summarize_failures(cand_failed).to_dict("candidate_"))
    else:
        row.update({"candidate_failure_rate": None, "candidate_failure_rate_ci": None})
        row["candidate_unstable"] = 0
    row["unstable"] = unstable
    note = instability_note([(unstable, runs, "episodes")], f"{DISTURBANCE_NAMES[dist]} {at:g}")
    if note is not None:  # one line, instead of MuJoCo's line per warning
        stderr.print(note, soft_wrap=True, markup=False, highlight=False)
    paper = paper_failure_rates(env, dist)
    row["paper_level"] = paper_level(env, dist)
    row["paper_failure_rates"] = (
        {"identity": paper[0], "lower_mesh": paper[1]} if paper is not None else None
    )
    row["wall_s"] = time.perf_counter() - started
    return row


def _print_table(out: dict[str, Any], results: dict[str, dict[str, Any]]) -> None:
    from rich.table import Table

    from lowdim._text import plain_text
    from lowdim.robustness import DISTURBANCE_NAMES

    table = Table(
        title=plain_text(
            f"lowdim robustness {out['env']} (profile {out['profile']}: failure = "
            f"{out['failure_rule']}; 95% intervals)"
        ),
        header_style="bold",
    )
    for column in ("disturbance", "level", "search", "baseline", "candidate", "paper"):
        table.add_column(column, justify="left" if column == "disturbance" else "right")
    for dist, row in results.items():
        if row["calibrated"]:
            search = f"{len(row['probes'])} probes, " + (
                "converged" if row["converged"] else "NOT within tolerance"
            )
        else:
            search = "given"
        cand = (
            f"{row['candidate_failure_rate']:.2f} {_fmt_interval(row['candidate_failure_rate_ci'])}"
            if row["candidate_failure_rate"] is not None
            else "-"
        )
        paper = row["paper_failure_rates"]
        paper_text = (
            f"{paper['identity']:.2f} / {paper['lower_mesh']:.2f} at {row['paper_level']:g}"
            if paper
            else "-"
        )
        table.add_row(
            dist,
            f"{row['level']:.4g}",
            search,
            f"{row['baseline_failure_rate']:.2f} {_fmt_interval(row['baseline_failure_rate_ci'])}",
            cand,
            paper_text,
        )
    stdout.print(table)
    units = "; ".join(f"{dist}: {DISTURBANCE_NAMES[dist]}" for dist in results)
    rates = {row["push_rate"] for row in results.values() if row["push_rate"] is not None}
    push = f" at push rate {rates.pop():g}" if rates else ""
    stdout.print(
        f"level = {units}{push}. paper = Table 4's identity / lower-mesh failure rates at its "
        "level. Intervals: the envelope of a Wilson interval over episodes and a bootstrap "
        "over policies.",
        highlight=False,
    )

"""``lowdim demo``: the paper's idea end to end in about a minute, written up as a report.

The embedded default (:data:`DEMO`) is the paper's mesh protocol in miniature on HalfCheetah
(Section 3.4: the mesh post-processors continue from a working identity policy):

1. start from the embedded identity policy, ``data/halfcheetah-identity-seed0.npz``, made by
   ``lowdim train --env HalfCheetah --post identity --epochs 100 --seed 0`` (plain ARS with the
   paper's hyper-parameters). Training is deterministic on one machine and library build; on
   another CPU the same command gives another policy (floating point differs in the last bits
   and the locomotion tasks amplify it), so the file is shipped rather than retrained;
2. continue it for a few epochs with the lower-mesh-dimension post-processor (Section 3.1);
3. evaluate both policies on long noiseless rollouts: return, lower/upper mesh dimension,
   madogram and variogram;
4. write ``report.md`` (+ ``report.json``), the mesh-size curves of both policies and the
   training curve into ``--out``.

Few epochs with few directions make this a demonstration, not the paper's statistics (10
seeds, 250 epochs of N = 50); ``lowdim train`` and ``lowdim evaluate`` with their defaults are
the real thing.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import numpy as np
import typer

from lowdim.commands._common import app, emit, exit_on_signals, fail, stderr

DEMO: dict[str, Any] = {
    "env": "HalfCheetah",
    "seed": 0,
    "start_policy": "halfcheetah-identity-seed0.npz",
    "mesh_epochs": 20,
    "directions": 16,
    "top": 8,
    "eval_episodes": 3,
    "eval_steps": 5000,
}
"""The embedded default experiment (about a minute on two cores)."""


MARKER = ".lowdim-demo.json"
"""Written first into ``--out``: the only proof that a folder is the demo's own. The demo writes
into an empty (or new) folder or one holding this marker, and never removes anything."""

DEMO_FILES = (
    "runs/lower-mesh/config.json",
    "runs/lower-mesh/metrics.csv",
    "runs/lower-mesh/policy.npz",
    "runs/lower-mesh/checkpoint.npz",
    "mesh_sizes.png",
    "training.png",
    "report.md",
    "report.json",
)
"""Every file the demo writes (besides :data:`MARKER`); a rerun replaces these and nothing else."""


def _is_demo_folder(out: Path) -> bool:
    marker = out / MARKER
    if marker.is_symlink() or not marker.is_file() or marker.stat().st_size > 65536:
        return False
    try:
        content = json.loads(marker.read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(content, dict) and content.get("written_by") == "lowdim demo"


def claim_output_folder(out: Path) -> None:
    """Make ``out`` the demo's own, or raise ``ValueError`` (before anything is written).

    A new or empty folder is claimed by writing :data:`MARKER`; a non-empty one must already
    hold the marker. The folders the demo writes into must be real folders, not links that
    would send its files elsewhere.
    """
    from lowdim._io import atomic_write_json, check_writable_folder

    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {str(out)!r} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()) and not _is_demo_folder(out):
        raise ValueError(
            f"--out {str(out)!r} is not empty and was not made by lowdim demo (it has no valid "
            f"{MARKER}); the demo writes only into a new or empty folder, or one it made: "
            "pick another --out"
        )
    for sub in (out / "runs", out / "runs" / "lower-mesh"):
        if sub.is_symlink() or (sub.exists() and not sub.is_dir()):
            raise ValueError(f"--out {str(out)!r}: {str(sub)!r} is not a plain folder")
    check_writable_folder(out, "--out")
    atomic_write_json(
        out / MARKER, {"written_by": "lowdim demo", "files": list(DEMO_FILES), "settings": DEMO}
    )


def embedded_policy_path() -> Path:
    """The identity policy shipped with the package (see the module docstring)."""
    from importlib.resources import files

    return Path(str(files("lowdim") / "data" / DEMO["start_policy"]))


def _train_lower_mesh(init: Path, out: Path) -> Any:
    from lowdim.ars import ARSConfig
    from lowdim.commands.learn import _EpochProgress
    from lowdim.run import TrainConfig, train

    config = TrainConfig(
        env=DEMO["env"],
        post="lower-mesh",
        epochs=DEMO["mesh_epochs"],
        seed=DEMO["seed"],
        init=str(init),
        ars=ARSConfig(directions=DEMO["directions"], top=DEMO["top"]),
    )
    # A previous demo's run is replaced file by file (train starts over, it does not resume).
    stderr.print(
        f"training: {config.epochs} epochs of ARS (N={DEMO['directions']}) with the "
        "lower-mesh post-processor, from the embedded identity policy"
    )
    with _EpochProgress(config.epochs, 0, True) as bar:
        return train(config, out, on_epoch=bar)


def _evaluate(policy_path: Path) -> Any:
    from lowdim.evaluate import evaluate_policy
    from lowdim.policy import load_policy

    policy = load_policy(policy_path)
    evaluation = evaluate_policy(
        policy,
        DEMO["env"],
        episodes=DEMO["eval_episodes"],
        steps=DEMO["eval_steps"],
        seed=DEMO["seed"],
        keep_states=True,
    )
    return evaluation, policy


def _figure() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(6, 4))


def _save_figure(fig: Any, path: Path) -> None:
    import io

    import matplotlib.pyplot as plt

    from lowdim._io import atomic_write_bytes

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def _plot_mesh_curves(curves: dict[str, Any], path: Path) -> None:
    fig, ax = _figure()
    for label, mesh in curves.items():
        ax.plot(np.log(mesh.box_sizes), np.log(mesh.mesh_sizes), "o-", ms=3, label=label)
    ax.set_xlabel("log box size d")
    ax.set_ylabel("log mesh size")
    ax.set_title(f"{DEMO['env']}: mesh size over box size (first episode)")
    ax.legend()
    _save_figure(fig, path)


def _plot_training(rows: list[dict[str, Any]], path: Path) -> None:
    fig, ax = _figure()
    epochs = [int(r["epoch"]) for r in rows]
    ax.plot(epochs, [float(r["return_mean"]) for r in rows], color="C0", label="return")
    ax.set_xlabel("epoch (lower-mesh post-processor)")
    ax.set_ylabel("mean training return", color="C0")
    dims = ax.twinx()
    dims.plot(epochs, [float(r["dim_mean"]) for r in rows], color="C1")
    dims.set_ylabel("mean clipped lower mesh dimension D", color="C1")
    ax.set_title(f"{DEMO['env']}: ARS with the lower-mesh post-processor")
    _save_figure(fig, path)


def _report_markdown(rows: list[dict[str, Any]], seconds: float) -> str:
    columns = ["policy", "return", "lower mesh dim", "upper mesh dim", "madogram", "variogram"]
    header = "| " + " | ".join([*columns, "failures"]) + " |"
    lines = [
        f"# lowdim demo: {DEMO['env']}",
        "",
        "The paper's mesh protocol in miniature (Gillen & Byl 2020, Sections 3.1 and 3.4): a",
        "working identity policy (plain ARS, 100 epochs, seed 0, shipped with lowdim), trained",
        f"{DEMO['mesh_epochs']} epochs more with the lower-mesh-dimension post-processor.",
        "Settings: " + ", ".join(f"{k} {v}" for k, v in DEMO.items()) + f"; {seconds:.0f} s.",
        "",
        f"Evaluation: {DEMO['eval_episodes']} noiseless rollouts of {DEMO['eval_steps']} steps;",
        "returns over the first 1000 steps, dimensions after the first 200 states, on states",
        "normalised with each policy's statistics.",
        "",
        header,
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['return_mean']:.0f} ± {r['return_std']:.0f} "
            f"| {r['lower_mean']:.2f} | {r['upper_mean']:.2f} | {r['madogram_mean']:.3f} "
            f"| {r['variogram_mean']:.3f} | {r['failure_rate']:.0%} |"
        )
    lines += [
        "",
        "![mesh sizes](mesh_sizes.png)",
        "",
        "![training](training.png)",
        "",
        "One seed, few epochs and 16 directions make this a demonstration, not the paper's",
        "statistics (10 seeds, 250 epochs, N = 50): run `lowdim train` with its defaults.",
        "",
    ]
    return "\n".join(lines)


def _run(out: Path) -> tuple[list[dict[str, Any]], float]:
    """Train, evaluate, plot and write the report into ``out`` (already claimed)."""
    import time

    from lowdim._io import atomic_write_json, atomic_write_text
    from lowdim.dims import mesh_dimension

    started = time.perf_counter()
    identity_policy = embedded_policy_path()
    mesh_run = out / "runs" / "lower-mesh"
    mesh = _train_lower_mesh(identity_policy, mesh_run)
    rows, curves = [], {}
    for label, path in (("identity", identity_policy), ("lower-mesh", mesh_run / "policy.npz")):
        stderr.print(f"evaluating the {label} policy")
        evaluation, policy = _evaluate(path)
        rows.append({"policy": label, **evaluation.summary()})
        first = policy.normalize(evaluation.states[0])[200:]
        curves[label] = mesh_dimension(first)
    seconds = time.perf_counter() - started
    _plot_mesh_curves(curves, out / "mesh_sizes.png")
    _plot_training(mesh.metrics, out / "training.png")
    atomic_write_text(out / "report.md", _report_markdown(rows, seconds))
    atomic_write_json(out / "report.json", {"settings": DEMO, "policies": rows})
    return rows, seconds


@app.command()
def demo(
    out: Path = typer.Option(Path("demo-output"), "--out", help="Folder for the demo's files."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Run a short end-to-end experiment on the embedded default and write a report.

    Continues the embedded HalfCheetah identity policy with the lower-mesh-dimension
    post-processor, evaluates both and writes report.md, report.json and two figures into --out.
    --out must be new, empty, or an earlier demo's folder (it holds .lowdim-demo.json); the
    demo replaces only its own files there and removes nothing.
    """
    from lowdim.ars import TrainingDiverged
    from lowdim.run import TrainingInterrupted

    try:
        claim_output_folder(out)
    except (ValueError, OSError) as exc:
        fail(str(exc))
    again = f"run lowdim demo --out {str(out)!r} again to start over"
    try:
        with exit_on_signals(f"demo stopped; {again}"):
            rows, seconds = _run(out)
    except TrainingInterrupted as exc:
        name = signal.Signals(exc.signum).name
        typer.echo(f"lowdim: {name} received: demo stopped during training; {again}", err=True)
        raise typer.Exit(code=128 + exc.signum) from None
    except TrainingDiverged as exc:
        fail(str(exc), code=1)
    except (ValueError, OSError) as exc:  # lowdim._io.WriteError: disk full, permissions, ...
        fail(str(exc))
    summary: dict[str, Any] = {"report": str(out / "report.md"), "wall_s": round(seconds, 1)}
    for r in rows:
        for key in ("return_mean", "lower_mean", "upper_mean"):
            summary[f"{r['policy']}.{key}"] = r[key]
    emit(summary, as_json, title="lowdim demo")

"""``lowdim demo``: the paper's idea end to end in about a minute, written up as a report.

The embedded default (:data:`DEMO`) is the paper's protocol in miniature on HalfCheetah:

1. train a policy with plain ARS (the identity post-processor) from zero;
2. continue it with the lower-mesh-dimension post-processor (Section 3.1), as the paper does
   for the mesh post-processors (Section 3.4);
3. evaluate both policies on long noiseless rollouts: return, lower/upper mesh dimension,
   madogram and variogram;
4. write ``report.md`` (+ ``report.json``), the mesh-size curves of both policies and the
   training curve into ``--out``.

Numbers from so few epochs and directions are a smoke test of the pipeline, not the paper's
results; ``lowdim train`` and ``lowdim evaluate`` with their defaults are the real thing.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import numpy as np
import typer

from lowdim.commands._common import app, emit, fail, stderr

DEMO: dict[str, Any] = {
    "env": "HalfCheetah",
    "seed": 0,
    "identity_epochs": 30,
    "mesh_epochs": 15,
    "directions": 8,
    "top": 4,
    "eval_episodes": 3,
    "eval_steps": 5000,
}
"""The embedded default experiment (small enough for a laptop in about a minute)."""


def _train(name: str, post: str, epochs: int, init: Path | None, out: Path) -> Any:
    from lowdim.ars import ARSConfig
    from lowdim.commands.learn import _EpochProgress
    from lowdim.run import TrainConfig, train

    config = TrainConfig(
        env=DEMO["env"],
        post=post,
        epochs=epochs,
        seed=DEMO["seed"],
        init=None if init is None else str(init),
        ars=ARSConfig(directions=DEMO["directions"], top=DEMO["top"]),
    )
    if out.exists():  # a previous demo's run: the demo always starts over
        shutil.rmtree(out)
    stderr.print(f"[bold]{name}[/bold]: {epochs} epochs of ARS with the {post} post-processor")
    with _EpochProgress(epochs, 0, True) as bar:
        return train(config, out, on_epoch=bar)


def _evaluate(policy_path: Path) -> Any:
    from lowdim.evaluate import evaluate_policy
    from lowdim.policy import load_policy

    policy = load_policy(policy_path)
    return evaluate_policy(
        policy,
        DEMO["env"],
        episodes=DEMO["eval_episodes"],
        steps=DEMO["eval_steps"],
        seed=DEMO["seed"],
        keep_states=True,
    ), policy


def _plot_mesh_curves(curves: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lowdim._io import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, mesh in curves.items():
        ax.plot(np.log(mesh.box_sizes), np.log(mesh.mesh_sizes), "o-", ms=3, label=label)
    ax.set_xlabel("log box size d")
    ax.set_ylabel("log mesh size")
    ax.set_title(f"{DEMO['env']}: mesh size over box size (first episode)")
    ax.legend()
    fig.tight_layout()
    _save_figure(fig, path, atomic_write_bytes)
    plt.close(fig)


def _plot_training(runs: dict[str, list[dict[str, Any]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lowdim._io import atomic_write_bytes

    fig, ax = plt.subplots(figsize=(6, 4))
    offset = 0
    for label, rows in runs.items():
        epochs = [offset + int(r["epoch"]) for r in rows]
        ax.plot(epochs, [float(r["return_mean"]) for r in rows], label=label)
        offset = epochs[-1] if epochs else offset
    ax.set_xlabel("epoch")
    ax.set_ylabel("mean training return")
    ax.set_title(f"{DEMO['env']}: ARS training")
    ax.legend()
    fig.tight_layout()
    _save_figure(fig, path, atomic_write_bytes)
    plt.close(fig)


def _save_figure(fig: Any, path: Path, writer: Any) -> None:
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    writer(path, buf.getvalue())


def _report_markdown(rows: list[dict[str, Any]], seconds: float) -> str:
    columns = ["policy", "return", "lower mesh dim", "upper mesh dim", "madogram", "variogram"]
    header = "| " + " | ".join([*columns, "failures"]) + " |"
    lines = [
        f"# lowdim demo: {DEMO['env']}",
        "",
        "The paper's protocol in miniature (Gillen & Byl 2020, Sections 3.1 and 3.4): plain ARS,",
        "then the same policy trained further with the lower-mesh-dimension post-processor.",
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
        "A handful of epochs with 8 directions is a smoke test of the pipeline, not the paper's",
        "numbers: run `lowdim train` with its defaults (the paper's hyper-parameters) for those.",
        "",
    ]
    return "\n".join(lines)


@app.command()
def demo(
    out: Path = typer.Option(Path("demo-output"), "--out", help="Folder for the demo's files."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Run a short end-to-end experiment on the embedded default and write a report.

    Trains HalfCheetah with plain ARS, continues with the lower-mesh-dimension post-processor,
    evaluates both and writes report.md, report.json and two figures into --out.
    """
    import time

    from lowdim._io import atomic_write_json, atomic_write_text
    from lowdim.dims import mesh_dimension

    if out.exists() and not out.is_dir():
        fail(f"--out {str(out)!r} is a file, not a folder")
    started = time.perf_counter()
    runs = out / "runs"
    identity = _train("1/2 identity", "identity", DEMO["identity_epochs"], None, runs / "identity")
    mesh = _train(
        "2/2 lower-mesh",
        "lower-mesh",
        DEMO["mesh_epochs"],
        runs / "identity" / "policy.npz",
        runs / "lower-mesh",
    )
    rows, curves = [], {}
    for label in ("identity", "lower-mesh"):
        stderr.print(f"evaluating the {label} policy")
        evaluation, policy = _evaluate(runs / label / "policy.npz")
        rows.append({"policy": label, **evaluation.summary()})
        first = policy.normalize(evaluation.states[0])[200:]
        curves[label] = mesh_dimension(first)
    seconds = time.perf_counter() - started
    _plot_mesh_curves(curves, out / "mesh_sizes.png")
    _plot_training({"identity": identity.metrics, "lower-mesh": mesh.metrics}, out / "training.png")
    atomic_write_text(out / "report.md", _report_markdown(rows, seconds))
    atomic_write_json(out / "report.json", {"settings": DEMO, "policies": rows})
    summary: dict[str, Any] = {"report": str(out / "report.md"), "wall_s": round(seconds, 1)}
    for r in rows:
        for key in ("return_mean", "lower_mean", "upper_mean"):
            summary[f"{r['policy']}.{key}"] = r[key]
    emit(summary, as_json, title="lowdim demo")

"""``lowdim dim FILE`` and ``lowdim bench meshdim``: fractional dimensions from the shell.

``lowdim dim`` loads a trajectory (``.npy`` or ``.csv``, one state per row), optionally drops a
transient and z-scores the columns, and prints the lower and upper mesh dimensions
(Algorithm 2) and the madogram and variogram (Appendix). ``--plot`` draws the mesh curve.

``lowdim bench meshdim`` times :func:`lowdim.dims.mesh_dimension` on a 10,000 x 17
quasi-periodic trajectory against the straightforward per-point dict mesh of Algorithm 1
over the same box sizes, in the same process.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import typer

from lowdim.commands._common import app, bench_app, emit, fail

_VARIATION_NORMS = ("euclidean", "authors")


def load_trajectory(path: Path) -> np.ndarray:
    """Read a ``.npy`` or ``.csv`` trajectory (a CSV may start with one header line).

    Raises ``ValueError`` with a one-line reason when the file is missing or unreadable.
    """
    if not path.exists():
        raise ValueError(f"no such file: {path}")
    if not path.is_file():
        raise ValueError(f"not a file: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            with path.open("rb") as f:
                if f.read(6) != b"\x93NUMPY":
                    raise ValueError("not a NumPy .npy file (no .npy header)")
            return np.load(path, allow_pickle=False)
        if suffix == ".csv":
            return _load_csv(path)
    except (OSError, ValueError, EOFError, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read {path}: {err}") from None
    raise ValueError(f"unsupported file type {suffix or '(none)'!r} for {path}; use .npy or .csv")


def _load_csv(path: Path) -> np.ndarray:
    lines = path.read_text(encoding="utf-8").splitlines()
    lines = [line for line in lines if line.strip()]
    if not lines:
        raise ValueError("the file is empty")
    try:
        [float(cell) for cell in lines[0].split(",")]
    except ValueError:
        lines = lines[1:]  # a header line
    if not lines:
        return np.empty((0, 0))
    return np.loadtxt(io.StringIO("\n".join(lines)), delimiter=",", ndmin=2)


def zscore(states: np.ndarray) -> np.ndarray:
    """Each column minus its mean over its std (constant columns are only centred)."""
    std = states.std(axis=0)
    return (states - states.mean(axis=0)) / np.where(std > 0, std, 1.0)


@app.command("dim")
def dim_command(
    file: Path = typer.Argument(..., help="Trajectory: .npy or .csv, one state per row."),
    skip: int = typer.Option(0, "--skip", help="Drop the first N states (a transient)."),
    normalize: bool = typer.Option(False, "--normalize", help="Z-score each column first."),
    variation_norm: str = typer.Option(
        "euclidean",
        "--variation-norm",
        help="'euclidean' (the paper's equation) or 'authors' (their code: L1, not raised to p).",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    plot: Path | None = typer.Option(
        None, "--plot", help="Write the mesh curve (log mesh size over log box size) as a PNG."
    ),
) -> None:
    """Lower/upper mesh dimensions, madogram and variogram of a trajectory file."""
    from lowdim.dims import as_trajectory, madogram, mesh_dimension, variogram

    if skip < 0:
        fail(f"--skip must be >= 0, got {skip}")
    if variation_norm not in _VARIATION_NORMS:
        fail(f"--variation-norm must be 'euclidean' or 'authors', got {variation_norm!r}")
    try:
        states = as_trajectory(load_trajectory(file), min_states=3, name=str(file))[skip:]
        if states.shape[0] < 3:
            fail(f"{file} has {states.shape[0]} states after --skip {skip}; need at least 3")
        if normalize:
            states = zscore(states)
        mesh = mesh_dimension(states)
        result: dict[str, Any] = {
            "n_states": int(states.shape[0]),
            "n_dims": int(states.shape[1]),
            "lower": mesh.lower,
            "upper": mesh.upper,
            "madogram": madogram(states, norm=variation_norm),
            "variogram": variogram(states, norm=variation_norm),
            "skip": skip,
            "normalized": normalize,
            "variation_norm": variation_norm,
            "box_sizes": mesh.box_sizes.tolist(),
            "mesh_sizes": mesh.mesh_sizes.tolist(),
        }
    except ValueError as err:
        fail(str(err))
    if plot is not None:
        try:
            plot_mesh_curve(mesh, plot, title=file.name)
        except OSError as err:
            fail(f"cannot write {plot}: {err}")
        result["plot"] = str(plot)
    emit(result, as_json, title=f"dimensions of {file}")


def plot_mesh_curve(mesh: Any, out: Path, title: str = "") -> Path:
    """PNG of log mesh size over log box size, the lower fit line and the upper segment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lowdim._io import atomic_write_bytes

    log_d = np.log10(mesh.box_sizes)
    log_m = np.log10(mesh.mesh_sizes)
    fit = slice(mesh.fit_start, None)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(log_d, log_m, "o", color="0.6", label="mesh sizes")
    ax.plot(log_d[fit], log_m[fit], "o", color="C0", label="fit region")
    # The fit is in natural logs; the same line in log10: log10 m = -lower log10 d + b/ln 10.
    fit_line = -mesh.lower * log_d[fit] + mesh.lower_intercept / np.log(10)
    ax.plot(log_d[fit], fit_line, "-", color="C0", label=f"lower = {mesh.lower:.3f}")
    if mesh.upper_segment is not None:
        seg = slice(mesh.upper_segment, mesh.upper_segment + 2)
        ax.plot(log_d[seg], log_m[seg], "-", lw=3, color="C3", label=f"upper = {mesh.upper:.3f}")
    ax.set_xlabel("log10 box size d")
    ax.set_ylabel("log10 mesh size m")
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())


def quasi_periodic_trajectory(
    n_states: int = 10_000, n_dims: int = 17, seed: int = 0, dt: float = 0.01
) -> np.ndarray:
    """States on a 2-torus: each column mixes two incommensurate frequencies (1 and sqrt 2)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_states)[:, None] * dt
    amp_a, amp_b = rng.normal(size=(2, n_dims))
    phase_a, phase_b = rng.uniform(0, 2 * np.pi, size=(2, n_dims))
    return amp_a * np.sin(t + phase_a) + amp_b * np.cos(np.sqrt(2) * t + phase_b)


def dict_mesh_size(x: np.ndarray, d: float) -> int:
    """Algorithm 1 the straightforward way: round all states, then insert per point in a dict."""
    mesh: dict[tuple, int] = {}
    for key in np.rint(x / d):
        key = tuple(key)
        mesh[key] = mesh.get(key, 0) + 1
    return len(mesh)


def dict_mesh_size_tolist(x: np.ndarray, d: float) -> int:
    """The same with keys converted to Python floats first (the fastest pure-Python form)."""
    mesh: dict[tuple, int] = {}
    for key in map(tuple, np.rint(x / d).tolist()):
        mesh[key] = mesh.get(key, 0) + 1
    return len(mesh)


def _best_ms(fn: Callable[[], Any], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best * 1e3


@bench_app.command("meshdim")
def bench_meshdim(
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    repeats: int = typer.Option(5, "--repeats", help="Timing repeats (best is reported)."),
) -> None:
    """Time mesh_dimension against a per-point dict mesh on a 10,000 x 17 trajectory."""
    from lowdim.dims import mesh_dimension

    if repeats < 1:
        fail(f"--repeats must be >= 1, got {repeats}")
    x = quasi_periodic_trajectory()
    result = mesh_dimension(x)
    box_sizes = result.box_sizes
    meshdim_ms = _best_ms(lambda: mesh_dimension(x), repeats)
    dict_repeats = max(1, min(repeats, 2))  # the baseline is slow; its spread is small
    dict_ms = _best_ms(lambda: [dict_mesh_size(x, d) for d in box_sizes], dict_repeats)
    tolist_ms = _best_ms(lambda: [dict_mesh_size_tolist(x, d) for d in box_sizes], dict_repeats)
    dict_sizes = [dict_mesh_size_tolist(x, d) for d in box_sizes]
    emit(
        {
            "meshdim_ms": meshdim_ms,
            "dict_ms": dict_ms,
            "ratio": dict_ms / meshdim_ms,
            "dict_tolist_ms": tolist_ms,
            "ratio_tolist": tolist_ms / meshdim_ms,
            "n_states": int(x.shape[0]),
            "n_dims": int(x.shape[1]),
            "n_box_sizes": len(box_sizes),
            "mesh_sizes_match": bool(np.array_equal(dict_sizes, result.mesh_sizes)),
            "lower": result.lower,
            "upper": result.upper,
            "repeats": repeats,
        },
        as_json,
        title="mesh dimension vs per-point dict mesh (10,000 x 17)",
    )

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


# Measuring a trajectory holds its states as float64 several times over (the checked copy, the
# mesh search's transposed columns, keys and chunk codes, the increments of the variation
# estimators): a peak of 1.5 to 4 extra copies was measured, so 5 copies are budgeted.
_WORKING_COPIES = 5


def _check_memory(path: Path, n_values: int, read_bytes: int) -> None:
    """Refuse, before reading, a file whose measurement would not fit in memory."""
    from lowdim._npz import available_memory, format_bytes

    need = read_bytes + n_values * 8 * _WORKING_COPIES
    available = available_memory()
    if available is not None and need > available:
        raise ValueError(
            f"{path} holds {n_values:,} values; measuring them takes about "
            f"{format_bytes(need)} of memory but only {format_bytes(available)} is available; "
            "pass a shorter part of the trajectory"
        )


def load_trajectory(path: Path) -> np.ndarray:
    """Read a ``.npy`` or ``.csv`` trajectory (a CSV may start with one header line).

    The file is untrusted: a ``.npy`` header is checked before anything is allocated (numeric
    dtype, at most 2 dimensions, exactly the declared bytes present, and the memory the
    measurement would take available), a CSV's values are counted before it is parsed, and
    nothing is ever unpickled. Raises ``ValueError`` with a one-line reason when the file is
    missing, unreadable, or would not fit.
    """
    from lowdim._npz import npy_header, read_npy

    if not path.exists():
        raise ValueError(f"no such file: {path}")
    if not path.is_file():
        raise ValueError(f"not a file: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            header = npy_header(path)
            if header.dtype.hasobject:
                raise ValueError(
                    "it holds Python objects (dtype object), not numbers; lowdim never "
                    "unpickles a file: save the states as a float array"
                )
            if len(header.shape) > 2:
                raise ValueError(
                    f"it holds a {len(header.shape)}-D array of shape {header.shape}; a "
                    "trajectory is 2-D (n_states, n_dims)"
                )
            _check_memory(path, header.size, header.nbytes)
            return read_npy(path, kinds="biuf", max_ndim=2)
        if suffix == ".csv":
            return _load_csv(path)
    except (OSError, ValueError, EOFError, UnicodeDecodeError) as err:
        reason = str(err).removeprefix(f"{path} ")
        raise ValueError(f"cannot read {path}: {reason}") from None
    if suffix == ".npz":
        raise ValueError(
            f"{path} is an .npz archive; save the trajectory alone with "
            "numpy.save('states.npy', states) or as a .csv"
        )
    raise ValueError(f"unsupported file type {suffix or '(none)'!r} for {path}; use .npy or .csv")


def _count_cells(path: Path) -> int:
    """An upper bound on the values of a CSV: every value ends with ',' a newline or the end."""
    cells = 1
    with path.open("rb") as f:
        while chunk := f.read(2**22):
            cells += chunk.count(b",") + chunk.count(b"\n")
    return cells


def _load_csv(path: Path) -> np.ndarray:
    _check_memory(path, _count_cells(path), 2 * path.stat().st_size)
    # The first non-blank line is a header when some cell is not a number.
    data_start = 0
    with path.open(encoding="utf-8") as f:
        for line in f:
            if line.strip():
                break
            data_start += 1
        else:
            raise ValueError("the file is empty")
    try:
        [float(cell) for cell in line.split(",")]
    except ValueError:
        data_start += 1  # a header line
    if not any(line.strip() for line in _lines_after(path, data_start)):
        return np.empty((0, 0))
    return np.loadtxt(path, delimiter=",", ndmin=2, skiprows=data_start, encoding="utf-8")


def _lines_after(path: Path, skip: int):
    """Lines of ``path`` after the first ``skip`` (lazily: the file may be large)."""
    with path.open(encoding="utf-8") as f:
        for i, line in enumerate(f):
            if i >= skip:
                yield line


def zscore(states: np.ndarray) -> np.ndarray:
    """Each column minus its mean over its std (constant columns are only centred).

    Z-scores do not change when a column is scaled, so a column whose mean or std overflows
    (values near 1e300) or whose std underflows to 0 while it moves (values near 1e-200) is
    divided by its largest magnitude first; other columns are computed directly, as before.
    """
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        mean = states.mean(axis=0)
        std = states.std(axis=0)
    moving = (states != states[:1]).any(axis=0)
    extreme = ~np.isfinite(mean) | ~np.isfinite(std) | (moving & ~(std >= _TINY))
    if extreme.any():
        columns = states[:, extreme]
        scale = np.abs(columns).max(axis=0)
        scaled = columns / np.where(scale > 0, scale, 1.0)
        mean = mean.copy()
        std = std.copy()
        mean[extreme] = scaled.mean(axis=0)
        std[extreme] = scaled.std(axis=0)
        states = states.copy()
        states[:, extreme] = scaled
    std = np.where(moving & (std > 0), std, 1.0)
    return (states - mean) / std


_TINY = float(np.finfo(np.float64).tiny)


@app.command("dim")
def dim_command(
    file: Path = typer.Argument(..., help="Trajectory: .npy or .csv, one state per row."),
    skip: int = typer.Option(0, "--skip", help="Drop the first N states (a transient)."),
    normalize: bool = typer.Option(False, "--normalize", help="Z-score each column first."),
    profile: str = typer.Option(
        "paper",
        "--profile",
        show_default=False,
        help="paper (the paper's equations) or authors (their code: mesh d0 1e-6, L1 variation "
        "norm) [paper].",
    ),
    d0: float | None = typer.Option(
        None, "--d0", help="First box size of Algorithm 2 [1e-2; 1e-6 with --profile authors]."
    ),
    variation_norm: str | None = typer.Option(
        None,
        "--variation-norm",
        help="'euclidean' (the paper's equation) or 'authors' (their code: L1, not raised to p) "
        "[the profile's].",
    ),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    plot: Path | None = typer.Option(
        None, "--plot", help="Write the mesh curve (log mesh size over log box size) as a PNG."
    ),
) -> None:
    """Lower/upper mesh dimensions, madogram and variogram of a trajectory file."""
    import math

    from lowdim.dims import as_trajectory, madogram, mesh_dimension, variogram
    from lowdim.profile import Profile

    if skip < 0:
        fail(f"--skip must be >= 0, got {skip}")
    try:
        chosen = Profile(profile)
    except ValueError as err:
        fail(str(err))
    d0 = chosen.mesh_d0 if d0 is None else d0
    if not (math.isfinite(d0) and d0 > 0):
        fail(f"--d0 must be a positive number, got {d0}")
    variation_norm = chosen.variation_norm if variation_norm is None else variation_norm
    if variation_norm not in _VARIATION_NORMS:
        fail(f"--variation-norm must be 'euclidean' or 'authors', got {variation_norm!r}")
    try:
        states = as_trajectory(load_trajectory(file), min_states=3, name=str(file))[skip:]
        if states.shape[0] < 3:
            fail(f"{file} has {states.shape[0]} states after --skip {skip}; need at least 3")
        if normalize:
            states = zscore(states)
        mesh = mesh_dimension(states, d0=d0)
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
            "profile": chosen.name,
            "d0": d0,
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
    from lowdim._text import terminal_safe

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
    # A file name is text, not mathtext: "$" in it must not be parsed (an unknown "\cmd" would
    # fail the save); control characters in it are shown escaped.
    ax.set_title(terminal_safe(title), parse_math=False)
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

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

from lowdim.commands._common import app, bench_app, emit, example, fail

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


@app.command("dim", epilog=example("lowdim dim states.npy --skip 200 --json"))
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
    """Lower/upper mesh dimensions, madogram, variogram, correlation and MLE dimensions of a
    trajectory file."""
    import math

    from lowdim.dims import MeshDimension, SetDimensions, as_trajectory
    from lowdim.dims.registry import measure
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
        values, shared = measure(states, {"d0": d0, "variation_norm": variation_norm})
        mesh = next(r for r in shared.values() if isinstance(r, MeshDimension))
        found = next(r for r in shared.values() if isinstance(r, SetDimensions))
        result: dict[str, Any] = {
            "n_states": int(states.shape[0]),
            "n_dims": int(states.shape[1]),
            **values,  # every registered estimator, by name (lowdim.dims.registry)
            # whether the trajectory comes back to its own states, and within what distance:
            # a converged gait, whose mesh boxes (down to 1e-9) fall below that scale
            "revisits": found.revisits,
            "revisit_scale": found.revisit_scale,
            "revisit_lag": found.revisit_lag,
            "mesh_below_revisit_scale": bool(
                found.revisits and float(mesh.box_sizes[0]) < found.revisit_scale
            ),
            "scale_low": found.scale_low,
            "scale_high": found.scale_high,
            "capped": bool(found.capped or mesh.capped),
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


@bench_app.command("meshdim", epilog=example("lowdim bench meshdim --json"))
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


# --- lowdim bench estimators ---------------------------------------------------------------

_SUITE_PLOT_SUFFIXES = (".png", ".pdf", ".svg")
_SHORT = {"box": "box", "correlation": "corr", "graph": "graph"}
_BIAS_TICKS = (-5, -2, -1, -0.5, -0.25, 0, 0.25, 0.5, 1, 2, 5, 10)


def _comma_list(text: str, option: str, convert: Callable[[str], Any], what: str) -> list[Any]:
    """A comma-separated option value, each part converted; ``fail`` names the bad part."""
    parts = [part.strip() for part in text.split(",")]
    if not all(parts):
        fail(f"{option} must be a comma-separated list of {what}, got {text!r}")
    try:
        return [convert(part) for part in parts]
    except ValueError:
        fail(f"{option} must be a comma-separated list of {what}, got {text!r}")


def _names(text: str, option: str, known: list[str], kind: str) -> tuple[str, ...]:
    if text.strip().lower() == "all":
        return tuple(known)
    names = _comma_list(text, option, str, f"{kind} names")
    for name in names:
        if name not in known:
            fail(f"{option}: unknown {kind} {name!r}; choose from all, {', '.join(known)}")
    if len(set(names)) < len(names):
        fail(f"{option}: a {kind} is named twice in {text!r}")
    return tuple(names)


def _realisations_at(text: str, sizes: tuple[int, ...]) -> tuple[tuple[int, int], ...]:
    """``--realisations-at 10000=10,2000=20``: realisations for the sizes named."""
    if not text.strip():
        return ()
    pairs = []
    for part in _comma_list(text, "--realisations-at", str, "SIZE=COUNT pairs"):
        size, sep, count = part.partition("=")
        try:
            if not sep:
                raise ValueError
            pair = int(size), int(count)
        except ValueError:
            fail(f"--realisations-at must be SIZE=COUNT pairs such as 10000=10, got {part!r}")
        if pair[0] not in sizes:
            fail(f"--realisations-at names size {pair[0]}, which is not in --sizes")
        pairs.append(pair)
    return tuple(pairs)


def _print_speed(as_json: bool) -> None:
    from lowdim.dims.suite import speed_ratios

    rows = speed_ratios()
    if as_json:
        emit({"speed": rows}, True)
        return
    for row in rows:
        typer.echo(
            f"n = {row['n']:>6}: mesh {row['mesh_ms']:.3g} ms, correlation and MLE "
            f"{row['correlation_and_mle_ms']:.3g} ms: {row['ratio']:.1f}x the mesh"
        )


@bench_app.command("estimators", epilog=example("lowdim bench estimators --quick"))
def bench_estimators(
    realisations: int | None = typer.Option(
        None,
        "--realisations",
        show_default=False,
        help="Independent sets per system, size and noise level [30; 2 with --quick].",
    ),
    sizes: str | None = typer.Option(
        None,
        "--sizes",
        show_default=False,
        help="Comma-separated numbers of states per set [800,2000,10000; 800 with --quick].",
    ),
    noise: str = typer.Option(
        "0,0.01",
        "--noise",
        show_default=False,
        help="Comma-separated standard deviations of the Gaussian noise added to the z-scored "
        "states [0,0.01].",
    ),
    systems: str = typer.Option(
        "all",
        "--systems",
        show_default=False,
        help="Comma-separated reference systems, all, or gaits (the last seven): limit-cycle, "
        "torus-2, torus-3, henon, lorenz, rossler, sierpinski, fbm-0.3, fbm-0.5, fbm-0.7, "
        "periodic-20, periodic-100, periodic-200, drifting-99.01, van-der-pol, "
        "fixed-point-below, fixed-point-above [all].",
    ),
    estimator_names: str = typer.Option(
        "all",
        "--estimators",
        show_default=False,
        help="Comma-separated estimators, or all: lower-mesh, upper-mesh, correlation, mle, "
        "madogram, variogram; with --peers also skdim-corrint, skdim-mle, skdim-twonn, "
        "skdim-mom, nolds-corr-dim [all].",
    ),
    peers: bool = typer.Option(
        False,
        "--peers",
        help="Add the peer estimators of scikit-dimension and nolds (pip install 'lowdim[peers]').",
    ),
    seed: int = typer.Option(0, "--seed", show_default=False, help="Seed of every set [0]."),
    realisations_at: str = typer.Option(
        "",
        "--realisations-at",
        show_default=False,
        help="Fewer (or more) realisations for some sizes, as SIZE=COUNT pairs, e.g. 10000=10 "
        "[none].",
    ),
    jobs: int = typer.Option(
        1,
        "--jobs",
        show_default=False,
        help="Processes over realisations: the same numbers, other timings [1].",
    ),
    quick: bool = typer.Option(
        False, "--quick", help="A small suite (n = 800, 2 realisations): seconds."
    ),
    speed: bool = typer.Option(
        False,
        "--speed",
        help="Only the speed ratio: correlation and MLE (one call) over the mesh dimension's "
        "time on the same gait, at 800 and 10,000 states (run with one thread, e.g. "
        "OMP_NUM_THREADS=1, for the issue's measure).",
    ),
    plot: Path | None = typer.Option(
        None,
        "--plot",
        help="Write a figure (.png, .pdf or .svg): bias and std per estimator per system vs n.",
    ),
    markdown: bool = typer.Option(False, "--markdown", help="Print the tables as Markdown."),
    progress: bool = typer.Option(True, help="Show a progress bar on stderr."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Validate the dimension estimators on sets of known dimension: bias, std and time.

    Every reference system (quasi-periodic orbits on a circle and on 2- and 3-tori, the Henon
    map, the Lorenz and Rossler attractors, the Sierpinski triangle, all in 17 dimensions, and
    fractional Brownian motion with H = 0.3, 0.5, 0.7; and the gaits: closed curves repeating
    exactly every 20, 100 or 200 samples or drifting at 99.01, the van der Pol limit cycle,
    fixed points with jitter below and above the mesh's resolution) is drawn at each size and
    noise level (the fixed points at noise 0 only), and every applicable estimator is run on
    each realisation: the mesh dimensions against the box-counting dimension, correlation and
    MLE (and the --peers) against the correlation dimension, madogram and variogram against
    the graph dimension. See docs/estimators.md.
    """
    from lowdim.dims.reference import SYSTEMS
    from lowdim.dims.suite import FULL, QUICK, SuiteConfig, check_config, estimators, run_suite

    if speed:
        _print_speed(as_json)
        return

    base = QUICK if quick else FULL
    if as_json and markdown:
        fail("--json and --markdown exclude each other")
    if realisations is not None and realisations < 1:
        fail(f"--realisations must be >= 1, got {realisations}")
    from lowdim.dims.suite import MAX_JOBS

    if not 1 <= jobs <= MAX_JOBS:
        fail(f"--jobs must be from 1 to {MAX_JOBS} processes, got {jobs}")
    if seed < 0:
        fail(f"--seed must be >= 0, got {seed}")
    size_list = base.sizes if sizes is None else tuple(_comma_list(sizes, "--sizes", int, "sizes"))
    if len(set(size_list)) < len(size_list):
        fail(f"--sizes: a size is named twice in {sizes!r}")
    noises = tuple(_comma_list(noise, "--noise", float, "numbers"))
    try:
        table = estimators(peers)
    except ImportError as err:
        fail(f"--peers: {err}")
    if systems.strip().lower() == "gaits":
        system_names = tuple(s for s in SYSTEMS if SYSTEMS[s].family == "gait")
    else:
        system_names = _names(systems, "--systems", list(SYSTEMS), "system")
    if not peers:
        from lowdim.dims.suite import PEERS

        for name in _comma_list(estimator_names, "--estimators", str, "estimator names"):
            if name in PEERS:
                fail(f"--estimators: {name!r} is a peer estimator: add --peers")
    config = SuiteConfig(
        systems=system_names,
        sizes=size_list,
        noises=noises,
        realisations=base.realisations if realisations is None else realisations,
        estimator_names=_names(estimator_names, "--estimators", list(table), "estimator"),
        seed=seed,
        realisations_at=_realisations_at(realisations_at, size_list),
        peers=peers,
    )
    if plot is not None:
        if plot.suffix.lower() not in _SUITE_PLOT_SUFFIXES:
            fail(f"--plot {str(plot)!r}: name a {', '.join(_SUITE_PLOT_SUFFIXES)} file")
        if plot.is_dir() or (plot.parent != Path() and not plot.parent.is_dir()):
            fail(f"--plot {str(plot)!r}: not a file in an existing folder")
    try:
        config = check_config(config)
    except ValueError as err:
        fail(str(err))

    from lowdim.commands._common import exit_on_signals, stderr

    with exit_on_signals("estimator suite stopped, nothing was written"):
        with _SuiteProgress(progress) as bar:
            result = run_suite(config, jobs=jobs, on_progress=bar)
    out = result.to_dict()
    if plot is not None:
        try:
            plot_suite(result, plot)
        except OSError as err:
            fail(f"cannot write {plot}: {err}")
        out["plot"] = str(plot)
    if as_json:
        emit(out, True)
        return
    if markdown:
        from lowdim.dims.suite import markdown_tables

        typer.echo(markdown_tables(result), nl=False)
    else:
        _print_suite_tables(result)
    failed = out["failed_estimates"]
    stderr.print(
        f"{out['total_estimates']} estimates ({failed} failed) in {result.wall_s:.1f} s with "
        f"{jobs} process{'es' if jobs > 1 else ''}; seed {seed}",
        highlight=False,
    )


class _SuiteProgress:
    """Rich progress bar on stderr: realisations done of all, elapsed and remaining time."""

    def __init__(self, enabled: bool) -> None:
        from lowdim.commands._common import timed_progress

        self.progress = timed_progress("realisations", enabled)
        self.task = self.progress.add_task("suite", total=None)

    def __enter__(self) -> _SuiteProgress:
        self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.stop()

    def __call__(self, done: int, total: int) -> None:
        self.progress.update(self.task, completed=done, total=total, refresh=True)


def _print_suite_tables(result: Any) -> None:
    from rich.table import Table

    from lowdim._text import plain_text
    from lowdim.commands._common import stdout
    from lowdim.dims.suite import bias_table, time_table

    config = result.config
    counts = ", ".join(f"{config.realisations_for(n)} at n = {n}" for n in config.sizes)
    for title, (header, lines), left in (
        (f"bias (mean - known) ± std over realisations ({counts})", bias_table(result), 2),
        ("mean time per call (ms)", time_table(result), 1),
    ):
        table = Table(title=plain_text(title), header_style="bold")
        for i, column in enumerate(header):
            # names stay whole; on a narrow terminal the other cells fold, never cut short
            table.add_column(
                plain_text(column),
                justify="left" if i < left else "right",
                no_wrap=i == 0,
                overflow="fold",
            )
        for line in lines:
            table.add_row(*(plain_text(cell) for cell in line))
        stdout.print(table)


def plot_suite(result: Any, out: Path) -> Path:
    """Figure of the suite: one panel per system, bias ± std of each estimator against n
    (log axis), solid without noise, dashed with; the y axis is linear within ±0.5 and
    logarithmic beyond (the upper mesh dimension errs by several units)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lowdim._io import atomic_write_bytes
    from lowdim.dims.reference import SYSTEMS

    config = result.config
    names = list(config.chosen_estimators())
    by_key = {(r["system"], r["n"], r["noise"], r["estimator"]): r for r in result.rows}
    systems = [s for s in config.systems if any(r["system"] == s for r in result.rows)]
    ncols = min(5, len(systems))
    nrows = -(-len(systems) // ncols)
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(3.2 * ncols, 2.9 * nrows), squeeze=False, sharex=True
    )
    colors = {e: f"C{i}" for i, e in enumerate(names)}
    styles = ["-", "--", ":", "-."]
    sizes = np.array(config.sizes, dtype=float)
    for ax, s in zip(axes.flat, systems, strict=False):
        for i, e in enumerate(names):
            for j, level in enumerate(config.noises):
                rows = [by_key.get((s, n, level, e)) for n in config.sizes]
                if all(r is None for r in rows):
                    continue
                bias = np.array([np.nan if r is None else r["bias"] for r in rows])
                std = np.array([np.nan if r is None else r["std"] for r in rows])
                # a small shift per estimator and noise level keeps the error bars apart
                shift = 1.0 + 0.025 * (i - len(names) / 2) + 0.012 * j
                ax.errorbar(
                    sizes * shift,
                    bias,
                    yerr=np.nan_to_num(std),
                    color=colors[e],
                    ls=styles[j % len(styles)],
                    marker="os^v"[j % 4],
                    ms=3,
                    lw=1,
                    capsize=2,
                    label=f"{e}, noise {level:g}",
                )
        known = ", ".join(f"{_SHORT[k]} {v:.3g}" for k, v in SYSTEMS[s].known.items())
        ax.axhline(0.0, color="0.3", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks(sizes, [f"{n:g}" for n in sizes])
        ax.minorticks_off()
        ax.set_yscale("symlog", linthresh=0.5, linscale=1.5)
        low, high = ax.get_ylim()
        ax.set_ylim(min(low, -0.5), max(high, 0.5))
        low, high = ax.get_ylim()
        shown = [t for t in _BIAS_TICKS if low <= t <= high]
        ax.set_yticks(shown, [f"{t:g}" for t in shown])
        ax.set_title(f"{s} ({known})", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(systems) :]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel("n (states)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("bias ± std", fontsize=8)
    handles, labels = {}, []
    for ax in axes.flat:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in handles:
                handles[label] = handle
                labels.append(label)
    fig.legend(
        [handles[k] for k in labels],
        labels,
        loc="lower center",
        ncol=min(len(labels), 6),
        fontsize=7,
        frameon=False,
    )
    fig.suptitle(
        "Estimator bias (mean - known) ± std over realisations; seed "
        f"{config.seed}; y linear within ±0.5, logarithmic beyond",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.04 + 0.02 * (len(labels) // 6), 1, 0.97))
    buf = io.BytesIO()
    fig.savefig(buf, format=out.suffix.lower().lstrip("."), dpi=120)
    plt.close(fig)
    return atomic_write_bytes(out, buf.getvalue())

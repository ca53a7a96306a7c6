"""Reading a results store (``lowdim reproduce --out DIR``) for the report, as untrusted input.

The store's layout is :mod:`lowdim.experiment.store`. The report reads nothing else, so what
it prints is exactly what the store holds. A store can be damaged (a disk filled up, someone
edited the CSV) or hostile (a file handed over by someone else), so everything is checked
before it is used and any defect is a :class:`StoreError` whose one-line message names the file,
the row or key, and what to do:

- ``manifest.json`` and ``results.csv`` must both be regular files (not links, FIFOs or
  devices), not larger than :data:`MAX_MANIFEST_BYTES` / :data:`MAX_RESULTS_BYTES` (checked
  before reading); the folders the report reads or writes (:data:`REPORT_TREES`) must hold only
  real folders and regular files, so nothing is read or written through a link;
- ``results.csv`` must have exactly the columns :data:`~lowdim.experiment.store.RESULT_COLUMNS`,
  numbers where numbers belong (finite), and only the known environments, post-processors,
  disturbances and metrics (so no text from the file reaches the Markdown unchecked);
- the manifest must be a JSON object; its fields are read defensively (a missing or mistyped
  field is reported as unknown, not trusted).

Run folders and mesh curves are optional extras for the figures, and the mesh-analysis files
(``DIR/mesh_analysis``, :func:`read_mesh_analyses`) for Table 5: a missing or damaged one is left
out with a note, never a failure of the whole report.
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from lowdim._io import check_inside, read_regular
from lowdim.envs.gym_env import is_gym_name
from lowdim.envs.tasks import store_env_names, task_names, v4_task_names
from lowdim.experiment.store import (
    DISTURBANCES,
    EVALS_DIR,
    KNOWN_METRICS,
    MANIFEST_NAME,
    MESH_ANALYSIS_DIR,
    MESH_CURVES_NAME,
    REPORT_DIR,
    RESULT_COLUMNS,
    RESULTS_NAME,
    RUNS_DIR,
    env_folder,
    folder_env,
    read_mesh_analysis,
)
from lowdim.limits import MAX_RESULT_MAGNITUDE, MAX_SEED
from lowdim.postprocess import REGISTERED_POSTS

MAX_RESULTS_BYTES = 512 * 2**20
"""Largest results.csv read. The paper's whole grid (3 tasks x 5 posts x 10 seeds, evaluation
and robustness) is some tens of MB; a file past this is not a reproduce store's."""
MAX_MANIFEST_BYTES = 16 * 2**20
MAX_METRICS_BYTES = 64 * 2**20
REPORT_TREES = (RUNS_DIR, EVALS_DIR, MESH_ANALYSIS_DIR, REPORT_DIR)
"""The store's folders the report reads (runs, evaluations, mesh analyses) or writes (report)."""
MAX_INDEX = MAX_SEED
"""Largest seed or episode number: :data:`lowdim.limits.MAX_SEED`, the bound training and the
config also keep (a larger one is damage)."""

POSTS = REGISTERED_POSTS
"""Post-processors a store may hold, in the order the report lists them: every registered one
(lowdim.postprocess's registry, read at each use)."""


class _StoreEnvs:
    """The environment names a store may hold, from the task registry at each use: every
    registered task, with an optional ``-v5``, and ``-v4`` where the task offers it (exact
    case, as lowdim writes them); anything else is damage."""

    def fullmatch(self, name: object) -> bool:
        if not isinstance(name, str):
            return False
        if is_gym_name(name):  # the general path: gym:<id> in Gymnasium's id grammar
            return bool(_GYM_NAME.fullmatch(name)) and _has_folder(name)
        return name in store_env_names()

    def __contains__(self, name: object) -> bool:
        return self.fullmatch(name)

    def describe(self) -> str:
        offered = v4_task_names()
        v4 = f", -v4 for {', '.join(offered)}" if offered else ""
        return (
            f"a registered task ({', '.join(task_names())}; -v5 accepted{v4}) or gym:<id>, "
            "a Gymnasium id"
        )


_GYM_NAME = re.compile(r"gym:(?:[\w:.-]+/)?[\w:.-]+")
"""``gym:`` and an id in Gymnasium's grammar (``[namespace/]name[-vN]``), as lowdim writes it."""


def _has_folder(name: str) -> bool:
    try:
        env_folder(name)
    except ValueError:
        return False
    return True


def store_env(folder: str) -> str | None:
    """The environment of store folder ``folder`` (:func:`~lowdim.experiment.store.env_folder`
    inverted), or None when it is not the folder of a name a store may hold."""
    env = folder_env(folder)
    return env if env is not None and ENV_PATTERN.fullmatch(env) else None


ENV_PATTERN = _StoreEnvs()
"""Environment names a store may hold (``ENV_PATTERN.fullmatch(name)``: a registered task's,
:func:`lowdim.envs.tasks.store_env_names`)."""

_INT_COLUMNS = ("seed", "episode")
_FLOAT_COLUMNS = ("level", "value")
_TEXT_CHOICES = {
    "post": POSTS,
    "disturbance": DISTURBANCES,
    "metric": KNOWN_METRICS,  # and the estimators a plugin registers
}


class StoreError(ValueError):
    """The folder is not a results store, or the store is damaged; the message says which."""


@dataclass
class Store:
    """A checked results store: its folder, manifest and results table."""

    root: Path
    manifest: dict[str, Any]
    results: pd.DataFrame  # RESULT_COLUMNS; seed/episode int64, level/value float64
    notes: list[str] = field(default_factory=list)  # what was left out, and why

    @property
    def envs(self) -> list[str]:
        """Environments in the order they first appear in results.csv."""
        return list(dict.fromkeys(self.results["env"]))

    def posts(self, env: str) -> list[str]:
        """The post-processors present for ``env``, in :data:`POSTS` order."""
        present = set(self.results.loc[self.results["env"] == env, "post"])
        return [p for p in POSTS if p in present]

    def robustness(self) -> dict[str, dict[str, dict[str, Any]]]:
        """The manifest's calibrations, ``env -> disturbance -> dict`` (only well-formed ones:
        a known environment and disturbance, a finite level; other entries are left out, so no
        text of theirs reaches the report, and a note says how many)."""
        raw = self.manifest.get("robustness")
        out: dict[str, dict[str, dict[str, Any]]] = {}
        if not isinstance(raw, dict):
            return out
        left_out = 0
        for env, by_dist in raw.items():
            if not isinstance(by_dist, dict) or not ENV_PATTERN.fullmatch(str(env)):
                left_out += len(by_dist) if isinstance(by_dist, dict) else 1
                continue
            for dist, cal in by_dist.items():
                if (
                    dist in DISTURBANCES
                    and isinstance(cal, dict)
                    and _finite_number(cal.get("level"))
                ):
                    out.setdefault(str(env), {})[str(dist)] = cal
                else:
                    left_out += 1
        note = (
            f"manifest.json: {left_out} robustness calibration entries left out (an unknown "
            "environment or disturbance, or no finite level)"
        )
        if left_out and note not in self.notes:
            self.notes.append(note)
        return out


def is_store(root: Path) -> bool:
    """Does ``root`` look like a results store (both files present)?"""
    return (root / MANIFEST_NAME).is_file() and (root / RESULTS_NAME).is_file()


def load_store(root: str | Path) -> Store:
    """Read and check the store at ``root``; raises :class:`StoreError`."""
    from lowdim._io import check_inside, check_tree

    root = Path(root)
    if not root.is_dir():
        raise StoreError(
            f"{str(root)!r} is not a folder; give the --out folder of a lowdim reproduce"
        )
    try:  # no link, FIFO or device where the store's own files are: refused, never followed
        for name in (MANIFEST_NAME, RESULTS_NAME):
            check_inside(root, root / name)
    except ValueError as exc:
        raise StoreError(str(exc)) from None
    missing = [n for n in (MANIFEST_NAME, RESULTS_NAME) if not (root / n).is_file()]
    if missing:
        raise StoreError(
            f"{str(root)!r} is not a reproduce store (no {' or '.join(missing)}); give the --out "
            f"folder of a lowdim reproduce, or run lowdim reproduce --out {str(root)!r} first"
        )
    try:
        for name in REPORT_TREES:
            check_tree(root, root / name)
    except ValueError as exc:
        raise StoreError(str(exc)) from None
    try:
        manifest = read_manifest(root / MANIFEST_NAME)
        results = read_results(root / RESULTS_NAME)
    except OSError as exc:  # permissions, a file vanishing under us
        raise StoreError(f"cannot read the store {str(root)!r}: {exc.strerror or exc}") from None
    return Store(root=root, manifest=manifest, results=results)


def _check_size(path: Path, limit: int) -> None:
    if path.is_symlink() or (path.exists() and not path.is_file()):
        kind = "a symbolic link" if path.is_symlink() else "not a regular file"
        raise StoreError(
            f"refusing {str(path)!r}: it is {kind}; the report reads only the store's own files"
        )
    size = path.stat().st_size
    if size > limit:
        raise StoreError(
            f"{str(path)!r} is {size / 2**20:.0f} MiB, more than a reproduce store's "
            f"{limit / 2**20:.0f} MiB at most; it is not a results file lowdim wrote"
        )


def read_manifest(path: Path) -> dict[str, Any]:
    """``manifest.json`` as a dict (a JSON object), size-checked before reading."""
    _check_size(path, MAX_MANIFEST_BYTES)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise StoreError(
            f"{str(path)!r} is not valid JSON ({type(exc).__name__}); the store is damaged: "
            "run lowdim reproduce again with the same --out to rewrite it"
        ) from None
    if not isinstance(data, dict):
        raise StoreError(f"{str(path)!r} holds a JSON {type(data).__name__}, not an object")
    return data


def read_results(path: Path) -> pd.DataFrame:
    """``results.csv`` as a checked DataFrame (module docstring lists the checks)."""
    _check_size(path, MAX_RESULTS_BYTES)
    where = str(path)
    try:
        data = read_regular(path, limit=MAX_RESULTS_BYTES)  # one read, never through a link
        first_line = data[: data.find(b"\n") + 1 or len(data)].decode("utf-8")
        header = next(csv.reader(io.StringIO(first_line, newline="")), [])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise StoreError(f"cannot read {where!r}: {exc}") from None
    if tuple(header) != RESULT_COLUMNS:
        shown = ",".join(header)[:120]
        raise StoreError(
            f"{where!r} has columns {shown!r}, not {','.join(RESULT_COLUMNS)!r}; "
            "it is not a results.csv of lowdim reproduce"
        )
    try:
        # Everything as text first: pandas' own type guessing would turn a damaged number into
        # an object column silently; the conversions below say which row is wrong.
        # index_col=False: a row with an extra field is an error, not a silent index column.
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)
            table = pd.read_csv(
                io.BytesIO(data),
                dtype=str,
                keep_default_na=False,
                na_filter=False,
                index_col=False,
                engine="c",
            )
    except pd.errors.ParserWarning:
        raise StoreError(
            f"{where!r} has a row with more fields than its header; the store is damaged: "
            "run lowdim reproduce again with the same --out"
        ) from None
    except (ValueError, pd.errors.ParserError, UnicodeDecodeError, OSError) as exc:
        message = " ".join(str(exc).split())[:160]
        raise StoreError(f"{where!r} is not a well-formed CSV: {message}") from None
    if list(table.columns) != list(RESULT_COLUMNS):
        raise StoreError(f"{where!r} has a damaged header (duplicate or blank columns)")
    if table.empty:
        raise StoreError(f"{where!r} has no rows: the reproduce did not evaluate anything yet")

    bad_env = ~table["env"].map(ENV_PATTERN.fullmatch).astype(bool)
    _refuse_rows(where, table, bad_env, "env", ENV_PATTERN.describe())
    for column, choices in _TEXT_CHOICES.items():
        _refuse_rows(where, table, ~table[column].isin(list(choices)), column, ", ".join(choices))
    for column in _INT_COLUMNS:
        numbers = pd.to_numeric(table[column], errors="coerce")
        bad = numbers.isna() | (numbers < 0) | (numbers > MAX_INDEX)
        bad |= numbers != np.floor(numbers)
        _refuse_rows(where, table, bad, column, f"a whole number from 0 to {MAX_INDEX}")
        table[column] = numbers.astype(np.int64)
    for column in _FLOAT_COLUMNS:
        numbers = pd.to_numeric(table[column], errors="coerce")
        magnitude = np.abs(numbers.to_numpy(dtype=np.float64, na_value=np.nan))
        bad = ~(magnitude <= MAX_RESULT_MAGNITUDE)  # NaN and inf too
        want = f"a finite number of magnitude at most {MAX_RESULT_MAGNITUDE:g}"
        _refuse_rows(where, table, pd.Series(bad, index=table.index), column, want)
        table[column] = numbers.astype(np.float64)
    repeated = table.duplicated(subset=list(RESULT_COLUMNS[:-1]), keep="first")
    if bool(repeated.any()):
        first = int(np.flatnonzero(repeated.to_numpy())[0])
        raise StoreError(
            f"{where!r} row {first + 2} (and {int(repeated.sum()) - 1} more) repeats an earlier "
            "row's env, post, seed, episode, disturbance, level and metric (one rollout counted "
            "twice); the store is damaged: run lowdim reproduce again with the same --out"
        )
    failed = table["metric"] == "failed"
    _refuse_rows(
        where, table, failed & ~table["value"].isin([0.0, 1.0]), "value", "0 or 1 for 'failed'"
    )
    return table


def _refuse_rows(where: str, table: pd.DataFrame, bad: pd.Series, column: str, want: str) -> None:
    if not bool(bad.any()):
        return
    first = int(np.flatnonzero(bad.to_numpy())[0])
    value = str(table[column].iloc[first])
    shown = value if len(value) <= 40 else value[:40] + "..."
    advice = "the store is damaged: run lowdim reproduce again with the same --out"
    registrable = (
        (column == "post" and re.fullmatch(r"[a-z0-9][a-z0-9-]{0,39}", value))
        or (column == "env" and re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,39}(-v[45])?", value))
        or (column == "disturbance" and re.fullmatch(r"[a-z][a-z0-9-]{0,31}", value))
    )
    if registrable:
        advice = (
            "if a module of yours registers it, name that module: lowdim --import MODULE "
            f"report ...; else {advice}"
        )
    raise StoreError(
        f"{where!r} row {first + 2} (and {int(bad.sum()) - 1} more): {column} is {shown!r}, "
        f"expected {want}; {advice}"
    )


def _finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def read_metrics(run: Path) -> pd.DataFrame | None:
    """A run folder's ``metrics.csv`` (epoch and the numeric columns), or None when absent or
    unreadable (the learning-curve figure then leaves that run out)."""
    path = run / "metrics.csv"
    try:
        if not path.is_file():
            return None
        # never through a link or from a FIFO (load_store checked the tree; this holds anyway)
        table = pd.read_csv(io.BytesIO(read_regular(path, limit=MAX_METRICS_BYTES)))
    except (OSError, ValueError, pd.errors.ParserError, UnicodeDecodeError):
        return None
    if "epoch" not in table.columns:
        return None
    numeric = table.apply(pd.to_numeric, errors="coerce")
    return numeric.dropna(subset=["epoch"])


def run_init(run: Path) -> str | None:
    """The ``init`` of a run's ``config.json`` (the policy it continued from), or None."""
    try:
        path = run / "config.json"
        if not path.is_file():
            return None
        text = read_regular(path, limit=MAX_MANIFEST_BYTES).decode("utf-8")
        init = json.loads(text).get("init")
    except (OSError, ValueError, AttributeError, RecursionError):
        return None
    return init if isinstance(init, str) and init else None


def run_folders(store: Store) -> dict[tuple[str, str, int], Path]:
    """``(env, post, seed) -> runs/<env>/<post>/seed<k>`` for every folder that exists."""
    out: dict[tuple[str, str, int], Path] = {}
    base = store.root / RUNS_DIR
    if not base.is_dir():
        return out
    for env_dir in sorted(base.iterdir()):
        env = store_env(env_dir.name)
        if not (env_dir.is_dir() and env is not None):
            continue
        for post_dir in sorted(env_dir.iterdir()):
            if not (post_dir.is_dir() and post_dir.name in POSTS):
                continue
            for seed_dir in sorted(post_dir.iterdir()):
                match = re.fullmatch(r"seed(\d{1,9})", seed_dir.name)
                if match and seed_dir.is_dir():
                    out[(env, post_dir.name, int(match.group(1)))] = seed_dir
    return out


@dataclass(frozen=True)
class MeshCurves:
    """One evaluation's saved mesh curves: ``box_sizes (n,)``, ``mesh_sizes (episodes, n)``."""

    box_sizes: np.ndarray
    mesh_sizes: np.ndarray
    n_states: np.ndarray | None  # (episodes,) trajectory lengths, when the file says


def read_mesh_curves(store: Store, env: str, post: str, seed: int) -> MeshCurves | None:
    """``evals/<env>/<post>/seed<k>/mesh_curves.npz`` checked (read without unpickling), or
    None when absent or malformed."""
    from lowdim._npz import NpzLimits, read_npz

    path = store.root / EVALS_DIR / env_folder(env) / post / f"seed{seed}" / MESH_CURVES_NAME
    if not path.is_file():
        return None
    try:
        check_inside(store.root, path)  # the store's own file, not a link it holds
        data = read_npz(path, NpzLimits(max_elements=10**7, max_member_bytes=128 * 2**20))
        box = np.asarray(data["box_sizes"], dtype=np.float64)
        sizes = np.asarray(data["mesh_sizes"], dtype=np.float64)
        n_states = (
            np.atleast_1d(np.asarray(data["n_states"], dtype=np.int64))
            if "n_states" in data
            else None
        )
    except (ValueError, KeyError, TypeError, OverflowError) as exc:
        store.notes.append(f"{path.relative_to(store.root)} left out: {exc}")
        return None
    if sizes.ndim == 1:
        sizes = sizes[None, :]
    if box.ndim != 1 or sizes.ndim != 2 or sizes.shape[1] != box.shape[0] or box.size < 2:
        store.notes.append(
            f"{path.relative_to(store.root)} left out: box_sizes {box.shape} and mesh_sizes "
            f"{sizes.shape} do not match (expected (n,) and (episodes, n))"
        )
        return None
    if n_states is not None and n_states.shape != (sizes.shape[0],):
        n_states = None  # a length per episode, or nothing: the figure then infers it
    return MeshCurves(box, sizes, n_states)


@dataclass(frozen=True)
class MeshAnalysisRow:
    """One policy's mesh analysis at one box size (a checked entry of a mesh-analysis file).

    ``mfpt_mesh`` and the Monte Carlo numbers are ``math.inf`` where the file says infinite
    (``null``), None where it has no Monte Carlo; ``error`` is the analysis's refusal (then
    the numbers are None)."""

    env: str
    post: str
    seed: int
    box_size: float | None
    cells: int | None
    mfpt_mesh: float | None
    capped: bool
    mc_mean: float | None
    mc_low: float | None
    mc_high: float | None
    pushes: int
    magnitude: float | None
    error: str | None
    samples_per_cell: int = 1  # absent from files written before it existed
    section: str = "gait"  # or "time K" (every K control steps); absent before it existed
    # False: the mesh's rows hold fewer than min_failures failures (its MFPT is unresolved);
    # absent from files written before it existed
    resolved: bool = True


def read_mesh_analyses(store: Store) -> list[MeshAnalysisRow] | None:
    """Every ``mesh_analysis/<env>/<post>/seed<k>.json`` of the store as checked rows (one per
    box size; one row with ``error`` for a refused policy), or None when the store has no
    mesh-analysis stage. A damaged file is left out with a note in ``store.notes``."""
    base = store.root / MESH_ANALYSIS_DIR
    if base.is_symlink() or not base.is_dir():
        return None
    rows: list[MeshAnalysisRow] = []
    for path in sorted(base.glob("*/*/seed*.json")):
        env, post, name = store_env(path.parent.parent.name), path.parent.name, path.stem
        match = re.fullmatch(r"seed(\d{1,9})", name)
        where = str(path.relative_to(store.root))
        if not (env is not None and post in POSTS and match):
            store.notes.append(f"{where} left out: not a mesh-analysis file name")
            continue
        content = read_mesh_analysis(path)
        try:
            if content is None:
                raise ValueError("not a whole mesh-analysis file")
            rows += _mesh_analysis_rows(content, env, post, int(match.group(1)))
        except (ValueError, TypeError, KeyError) as exc:
            store.notes.append(f"{where} left out: {exc}")
    return rows


def _mesh_analysis_rows(content: dict, env: str, post: str, seed: int) -> list[MeshAnalysisRow]:
    def number(value: Any, what: str, *, none_is: float | None = math.inf) -> float | None:
        if value is None:
            return none_is
        if not _finite_number(value) or value < 0:
            raise ValueError(f"{what} is {str(value)[:40]!r}, not a number >= 0 or null")
        return float(value)

    if content.get("env") != env or content.get("post") != post or content.get("seed") != seed:
        raise ValueError("its env, post or seed does not match its path")
    pushes = content.get("pushes")
    if isinstance(pushes, bool) or not isinstance(pushes, int) or pushes < 1:
        raise ValueError(f"pushes is {str(pushes)[:40]!r}, not an integer >= 1")
    magnitude = number(content.get("magnitude"), "magnitude", none_is=None)
    samples = content.get("samples_per_cell", 1)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise ValueError(f"samples_per_cell is {str(samples)[:40]!r}, not an integer >= 1")
    section = content.get("section", "gait")
    if not (
        section == "gait" or (isinstance(section, str) and re.fullmatch(r"time \d{1,6}", section))
    ):
        raise ValueError(f"section is {str(section)[:40]!r}, not gait or time K")
    error = content.get("error")
    if error is not None:
        if not isinstance(error, str):
            raise ValueError("error is not text")
        text = " ".join(error.split()).replace("|", "/").replace("`", "'")[:200]
        return [
            MeshAnalysisRow(
                env, post, seed, None, None, None, False, None, None, None, pushes, magnitude,
                text, samples, section,
            )
        ]  # fmt: skip
    mc = content.get("monte_carlo")
    mc_mean = mc_low = mc_high = None
    if mc is not None:
        if not isinstance(mc, dict) or not isinstance(mc.get("ci"), list) or len(mc["ci"]) != 2:
            raise ValueError("monte_carlo is not {mean, ci: [low, high], ...}")
        mc_mean = number(mc.get("mean"), "monte_carlo.mean")
        mc_low = number(mc["ci"][0], "monte_carlo.ci[0]")
        mc_high = number(mc["ci"][1], "monte_carlo.ci[1]")
    out = []
    for entry in content["meshes"]:
        if not isinstance(entry, dict):
            raise ValueError("a meshes entry is not an object")
        box = number(entry.get("box_size"), "box_size", none_is=None)
        cells = entry.get("cells")
        if isinstance(cells, bool) or not isinstance(cells, int) or cells < 0 or box is None:
            raise ValueError(f"a mesh entry has box_size {box!r} and cells {str(cells)[:40]!r}")
        capped = entry.get("capped")
        if not isinstance(capped, bool):
            raise ValueError("capped is not true or false")
        mfpt = number(entry.get("mfpt_mesh"), "mfpt_mesh")
        resolved = entry.get("resolved", True)
        if not isinstance(resolved, bool):
            raise ValueError("resolved is not true or false")
        out.append(
            MeshAnalysisRow(
                env, post, seed, box, cells, mfpt, capped, mc_mean, mc_low, mc_high, pushes,
                magnitude, None, samples, section, resolved,
            )
        )  # fmt: skip
    return out

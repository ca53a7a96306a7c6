"""The results store of one ``lowdim reproduce --out DIR`` (DESIGN.md).

Everything ``lowdim report`` reads lives here, so a report is regenerated without re-running
anything. The layout (the names below are the contract between reproduce and report)::

    DIR/manifest.json                       what ran: config, profile, versions, CPU, wall times,
                                            robustness calibrations (see MANIFEST_KEYS)
    DIR/results.csv                         one tidy row per (env, post, seed, episode,
                                            disturbance, level, metric): RESULT_COLUMNS
    DIR/runs/<env>/<post>/seed<k>/          a lowdim.run folder (config.json, metrics.csv,
                                            policy.npz, checkpoint.npz)
    DIR/evals/<env>/<post>/seed<k>/<name>.json
                                            one finished evaluation's rows (skipped on resume)
    DIR/evals/<env>/<post>/seed<k>/mesh_curves.npz
                                            box_sizes (n_sizes,), mesh_sizes (episodes, n_sizes)
                                            of the undisturbed evaluation, for the report's
                                            mesh-size figure
    DIR/robustness/<env>/<disturbance>.json one robustness task's rows (metric ``failed`` of
                                            every post, seed and episode at the calibrated level
                                            and the paper's) and its ``calibration``
    DIR/mesh_analysis/<env>/<post>/seed<k>.json
                                            the optional mesh-analysis stage: cells
                                            and MFPT of one policy's reachable mesh per box size,
                                            and its Monte Carlo MFPT (see MESH_ANALYSIS_KEYS)
    <env> above is the environment's folder (:func:`env_folder`): a registered task's name
    itself, ``gym.<escaped id>`` for ``gym:<id>`` (``gym.Pendulum-v1``); the ``env`` column of
    the rows keeps the name (``gym:Pendulum-v1``)
    DIR/.lowdim-reproduce.json              the marker: this folder is reproduce's own store
    DIR/report/                             written by ``lowdim report`` only
    DIR/logs/  DIR/.locks/  DIR/.lowdim-reproduce.lock
                                            the local back end's child logs and locks

Each rows file (``evals/...json``, ``robustness/...json``) is a JSON object with ``columns``
(= RESULT_COLUMNS), ``rows`` (lists in that order) and what the task measured about itself
(``env_steps``, ``wall_s``; evaluations also ``terminated`` and ``unstable_warnings``). The
evaluation files are named after their disturbance: ``none.json`` and ``table2.json``.
``mesh_curves.npz`` also holds, per episode, ``lower``, ``upper``, ``lower_intercept`` (the lower
fit is ``log m = -lower * log d + lower_intercept``), ``fit_min_box_size`` (the fit region is the
box sizes from it up) and ``n_states``; mesh sizes are counted on one shared box-size axis, the
union of every episode's Algorithm 2 search.

A mesh-analysis file is a JSON object (not a rows file: its numbers are per policy, not per
episode) with the keys :data:`MESH_ANALYSIS_KEYS`. ``meshes`` holds one entry per box size:
``box_size``, ``cells``, ``samples`` (states expanded: ``samples_per_cell`` or fewer per cell),
``mfpt_mesh`` (``-1/log(lambda2)`` in section steps; ``null`` when infinite, i.e. no failure
reachable in the mesh), ``capped`` (the mesh hit ``max_cells``: its MFPT is then a lower
bound), ``wall_s``. Files also record ``samples_per_cell`` (absent in files written before it
existed: 1), ``section`` and ``env_steps`` (control steps simulated, the undisturbed run's
included). ``monte_carlo`` is ``null`` or ``mean``, ``ci`` (95%;
an upper end ``null`` is infinite), ``episodes``, ``censored``, ``max_steps``, ``wall_s``.
A policy the analysis refuses (one that does not keep a gait undisturbed) has ``error`` (the
message) and empty ``meshes``, so one such policy does not fail the grid.

A shipped run (``train.shipped_identity``) has ``config.json`` (with a ``shipped`` object: file,
command), ``policy.npz`` and the ``metrics.csv`` of the run that made it where the package ships
one, but no checkpoint: it was not trained by this reproduce.

Every path of the store is lowdim's own: no symbolic link, FIFO, device or socket may stand in
place of one of its files or folders (:data:`OWN_FILES`, :data:`OWN_DIRS` and everything in
those folders). :func:`check_store_paths` refuses a store holding one before any work, and every
write and open below checks again (:func:`lowdim._io.check_inside`), so nothing is read or written
through a link the store did not make (a store is a folder people download and share, and a
tarball keeps links).

``disturbance`` is ``none``, ``action`` (action noise std = level), ``obs`` (observation noise
std = level), ``push`` (push magnitude = level, at the config's push rate), any disturbance a
module registers (:func:`lowdim.disturbance_registry.register_disturbance`) or ``table2`` (the
paper's Table 2 noise: action std 0.01 and observation std 0.001 on 1000-step rollouts; level =
the action std). ``metric`` is ``return``, ``lower``, ``upper``, ``madogram``, ``variogram``,
``correlation``, ``mle`` (the correlation and maximum-likelihood dimensions, beyond the paper;
absent in stores written before them) or ``failed`` (1.0 / 0.0 under the profile's failure
rule). An episode too short to measure (a blow-up stopped it) has no dimension rows.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lowdim.disturbance_registry import RESULT_DISTURBANCES

RESULT_COLUMNS = ("env", "post", "seed", "episode", "disturbance", "level", "metric", "value")
DISTURBANCES = RESULT_DISTURBANCES
"""The ``disturbance`` column's values: ``none``, every registered disturbance
(:mod:`lowdim.disturbance_registry`), ``table2`` (a live view)."""
METRICS = (
    "return",
    "lower",
    "upper",
    "madogram",
    "variogram",
    "correlation",
    "mle",
    "failed",
    "revisit_scale",  # within it the trajectory returns to its own states (0: it does not)
    "still",  # the share of steps that barely move the state (lowdim.evaluate.still_share)
)
MANIFEST_NAME = "manifest.json"
RESULTS_NAME = "results.csv"
RUNS_DIR = "runs"
EVALS_DIR = "evals"
REPORT_DIR = "report"
MESH_CURVES_NAME = "mesh_curves.npz"
MESH_ANALYSIS_DIR = "mesh_analysis"
MESH_ANALYSIS_KEYS = (
    "task",  # ["mesh_analysis", env, post, seed]
    "env",
    "post",
    "seed",
    "pushes",
    "magnitude",  # the push force used (N): the config's, or the task's default
    "max_cells",
    "meshes",  # [{"box_size", "cells", "mfpt_mesh", "capped", "wall_s"}, ...]
    "monte_carlo",  # None or {"mean", "ci", "episodes", "censored", "max_steps", "wall_s"}
    "error",  # None, or why the analysis refused the policy
    "wall_s",
)
MANIFEST_KEYS = (
    "lowdim_version",  # str
    "config",  # the whole experiment config as a dict (ExperimentConfig.to_dict())
    "profile",  # Profile.to_dict()
    "libraries",  # {"numpy": "2.x", "mujoco": ..., "gymnasium": ..., "scipy": ..., "pandas": ...}
    "cpu",  # {"model": str, "cores": int, "machine": str}
    "wall_s",  # {"train": float, "evaluate": float, "robustness": float,
    #            "mesh_analysis": float, "total": float}
    "env_steps",  # {"train": int, ...}: env-steps simulated per stage (for aggregate steps/s)
    "robustness",  # {env: {disturbance: {"level": float, "baseline_failure_rate": float,
    #                "probes": [[level, rate], ...], "target": float, "tolerance": float,
    #                "converged": bool, "baseline_post": str, "paper_level": float | None}}}
    "complete",  # bool: every stage finished
)


DIMENSION_METRICS = ("lower", "upper", "madogram", "variogram", "correlation", "mle")
"""The built-in dimension metrics of an evaluation, in the order its rows list them (after
``return``); an estimator a plugin registers (:mod:`lowdim.dims.registry`) follows them."""


class _KnownMetrics(tuple):
    """:data:`METRICS` and every estimator registered since (read at each use)."""

    def __contains__(self, name: object) -> bool:
        from lowdim.dims.registry import estimator_names

        return tuple.__contains__(self, name) or name in estimator_names()

    def __iter__(self):
        from lowdim.dims.registry import estimator_names

        names = tuple.__iter__(self)
        return iter([*names, *(n for n in estimator_names() if not tuple.__contains__(self, n))])


@dataclass(frozen=True)
class Store:
    """A results store: its folder and the experiment config it holds (the marker's). Every
    task of the grid reads and writes through one (:mod:`lowdim.experiment.stages`)."""

    root: Path
    config: Any  # lowdim.experiment.config.ExperimentConfig


def result_rows(
    env: str, post: str, seed: int, disturbance: str, level: float, metrics: dict[str, Any]
) -> list[list]:
    """Rows in RESULT_COLUMNS order: for each episode, one row per metric of ``metrics``
    (metric -> one value per episode), in the dict's order; a value that is not finite (an
    episode too short to measure) has no row."""
    import math

    episodes = len(next(iter(metrics.values()))) if metrics else 0
    rows = []
    for episode in range(episodes):
        for metric, values in metrics.items():
            value = float(values[episode])
            if math.isfinite(value):
                rows.append([env, post, seed, episode, disturbance, level, metric, value])
    return rows


GYM_FOLDER_PREFIX = "gym."
"""A ``gym:<id>`` folder: this prefix and the id, escaped (:func:`env_folder`)."""
GYM_FOLDER_MAX = 200
"""The longest folder name a ``gym:`` id may have (file systems allow 255 bytes)."""
_FOLDER_SAFE = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_.-")


def env_folder(env: str) -> str:
    """The one path component that stands for ``env`` in the store (``<env>`` in the layout).

    A registered task's name (letters, digits, ``_`` and ``-v4``/``-v5``) is its own folder, as
    it always was. A ``gym:<id>`` name holds ``:`` and maybe ``/`` (``gym:mypkg/MyEnv-v0``),
    and a Gymnasium id may be ``..``: its folder is ``gym.`` and the id with every character but
    ASCII letters, digits, ``_``, ``.`` and ``-`` written as ``+XX`` per UTF-8 byte
    (``gym:Pendulum-v1`` -> ``gym.Pendulum-v1``, ``gym:mypkg/MyEnv-v0`` ->
    ``gym.mypkg+2FMyEnv-v0``, ``gym:../x`` -> ``gym...+2Fx``). That is one component (never
    ``.`` or ``..``, no separator), distinct for distinct ids (``+`` is always escaped), and
    distinct from every task's folder (no task name holds a ``.``). Raises ``ValueError`` for
    any other name, and for an id whose folder would be longer than :data:`GYM_FOLDER_MAX`."""
    from lowdim.envs.gym_env import GYM_PREFIX, is_gym_name

    if not isinstance(env, str):
        raise ValueError(f"an environment name is a string, got {env!r}")
    if not is_gym_name(env):
        if not env or "/" in env or "\\" in env or env in (".", "..") or "\0" in env:
            raise ValueError(f"{env[:60]!r} is not an environment name a store can hold")
        return env
    env_id = env[len(GYM_PREFIX) :]
    if not env.startswith(GYM_PREFIX) or not env_id:
        raise ValueError(f"{env[:60]!r}: the store holds gym:<id> as lowdim spells it")
    escaped = "".join(
        c if c in _FOLDER_SAFE else "".join(f"+{b:02X}" for b in c.encode("utf-8", "replace"))
        for c in env_id
    )
    folder = GYM_FOLDER_PREFIX + escaped
    if len(folder) > GYM_FOLDER_MAX:
        raise ValueError(
            f"{env[:60]!r}...: the id is too long for the store (its folder would be "
            f"{len(folder)} characters, at most {GYM_FOLDER_MAX})"
        )
    return folder


def folder_env(folder: str) -> str | None:
    """The environment whose :func:`env_folder` is ``folder``, or None when no name maps to it
    (the name a ``gym.`` folder decodes to; any other folder's name is its own)."""
    if not folder.startswith(GYM_FOLDER_PREFIX):
        return folder
    raw, text = bytearray(), folder[len(GYM_FOLDER_PREFIX) :]
    i = 0
    while i < len(text):
        if text[i] == "+":
            try:
                raw.append(int(text[i + 1 : i + 3], 16))
            except ValueError:
                return None
            i += 3
        else:
            raw += text[i].encode("ascii", "replace")
            i += 1
    try:
        env = "gym:" + raw.decode("utf-8")
        return env if env_folder(env) == folder else None
    except ValueError:
        return None


def run_dir(out, env: str, post: str, seed: int):
    """``DIR/runs/<env>/<post>/seed<k>`` (``<env>``: :func:`env_folder`)."""

    return Path(out) / RUNS_DIR / env_folder(env) / post / f"seed{seed}"


def eval_dir(out, env: str, post: str, seed: int):
    """``DIR/evals/<env>/<post>/seed<k>`` (``<env>``: :func:`env_folder`)."""

    return Path(out) / EVALS_DIR / env_folder(env) / post / f"seed{seed}"


def evaluation_path(out, env: str, post: str, seed: int, kind: str) -> Path:
    """``DIR/evals/<env>/<post>/seed<k>/<kind>.json`` (kind ``none`` or ``table2``)."""
    return eval_dir(out, env, post, seed) / f"{kind}.json"


def mesh_curves_path(out, env: str, post: str, seed: int) -> Path:
    return eval_dir(out, env, post, seed) / MESH_CURVES_NAME


# ------------------------------------------------------------------------------------------
# Writing and reading the store (lowdim reproduce). Every file is written atomically
# (lowdim._io), so a reproduce killed at any moment leaves each file whole or absent.

MARKER_NAME = ".lowdim-reproduce.json"
"""Written first into ``--out``: the proof that a folder is reproduce's own store. Reproduce
writes only into a new or empty folder or one holding this marker, and never deletes anything
it did not write."""
LOCK_NAME = ".lowdim-reproduce.lock"
"""flock'ed while a reproduce writes the store (two at once would run the same tasks)."""
ROBUSTNESS_DIR = "robustness"
"""``DIR/robustness/<env>/<disturbance>.json``: one robustness task's rows (failed, per
candidate post, seed, episode and level) and its calibration (also copied into the manifest)."""
ROWS_MAX_BYTES = 256 << 20
"""A rows file larger than this is not one of ours."""
MANIFEST_MAX_BYTES = 16 << 20
"""A manifest larger than this is not one of ours (ours are some kB; the report's limit too)."""
LOGS_DIR = "logs"
"""``DIR/logs/<run>.log``: the output of the local back end's child processes."""
LOCKS_DIR = ".locks"
"""``DIR/.locks/<run>.lock``: flock'ed by the process training that run."""
OWN_FILES = (MARKER_NAME, LOCK_NAME, MANIFEST_NAME, RESULTS_NAME)
"""The store's own files at its top: each absent or a regular file."""
OWN_DIRS = (
    RUNS_DIR,
    EVALS_DIR,
    ROBUSTNESS_DIR,
    MESH_ANALYSIS_DIR,
    REPORT_DIR,
    LOGS_DIR,
    LOCKS_DIR,
)
"""The store's own folders: each absent or a real folder holding only folders and regular
files (lowdim makes no link, FIFO or device in them)."""


def check_store_paths(out, dirs=OWN_DIRS, files=OWN_FILES) -> None:
    """Refuse (:class:`lowdim._io.UnsafePathError`, a ``ValueError`` naming the path) a store
    with a link, FIFO, device or socket in place of one of its own ``files`` or in its own
    ``dirs`` (anywhere below them), or a manifest too large to be one of ours."""

    from lowdim._io import FileTooLarge, check_inside, check_tree

    out = Path(out)
    for name in files:
        check_inside(out, out / name)
    manifest = out / MANIFEST_NAME
    if manifest.is_file() and manifest.stat().st_size > MANIFEST_MAX_BYTES:
        raise FileTooLarge(manifest, manifest.stat().st_size, MANIFEST_MAX_BYTES)
    for name in dirs:
        check_tree(out, out / name)


def robustness_path(out, env: str, disturbance: str):
    """``DIR/robustness/<env>/<disturbance>.json``."""

    return Path(out) / ROBUSTNESS_DIR / env_folder(env) / f"{disturbance}.json"


def mesh_analysis_path(out, env: str, post: str, seed: int):
    """``DIR/mesh_analysis/<env>/<post>/seed<k>.json``."""

    return Path(out) / MESH_ANALYSIS_DIR / env_folder(env) / post / f"seed{seed}.json"


def _read_json_object(path) -> dict | None:
    """The JSON object in the regular file ``path`` (at most ``ROWS_MAX_BYTES``), or None when
    it is missing, a link, too large, unreadable or not an object: a task's file that is not
    whole means the task is done again."""
    import json

    from lowdim._io import read_regular

    try:
        content = json.loads(read_regular(path, limit=ROWS_MAX_BYTES).decode("utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return None
    return content if isinstance(content, dict) else None


def read_mesh_analysis(path) -> dict | None:
    """The mesh-analysis file at ``path`` (a JSON object with every key of
    :data:`MESH_ANALYSIS_KEYS`), or None when missing or not whole (the task is done again)."""
    content = _read_json_object(path)
    if content is None or any(k not in content for k in MESH_ANALYSIS_KEYS):
        return None
    return content if isinstance(content["meshes"], list) else None


def is_store(out) -> bool:
    """Whether ``out`` holds a valid :data:`MARKER_NAME` (a regular file, not a link)."""
    return read_marker(out) is not None


def read_marker(out) -> dict | None:
    content = _read_json_object(Path(out) / MARKER_NAME)
    if content is not None and content.get("written_by") == "lowdim reproduce":
        return content
    return None


def check_claim(out, config: dict) -> bool:
    """``ValueError`` unless ``out`` can be reproduce's store for ``config`` (a config dict);
    writes nothing. Returns True when it is an existing store to continue.

    A new or empty folder can be claimed; a non-empty one must hold the marker (so nothing
    lowdim did not create is ever overwritten) and the same config, or one that differs only
    where :func:`check_config_change` allows."""
    from lowdim._io import check_writable_folder

    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ValueError(f"--out {str(out)!r} is not a folder; pass a new or empty folder")
    check_writable_folder(out, "--out")
    existing = out.is_dir() and any(out.iterdir())
    if existing:
        marker = read_marker(out)
        if marker is None:
            raise ValueError(
                f"--out {str(out)!r} is not empty and is not a lowdim reproduce store (it has no "
                f"valid {MARKER_NAME}); reproduce writes only into a new or empty folder or one "
                "it made: pick another --out"
            )
        if marker.get("config") != config:
            check_config_change(out, marker.get("config") or {}, config)
    check_store_paths(out)
    return existing


def claim_store(out, config: dict) -> bool:
    """Make ``out`` reproduce's store for ``config`` (:func:`check_claim`, then the marker
    :data:`MARKER_NAME` in a new folder), or raise ``ValueError`` before writing anything.
    Returns True when it continues an existing store."""
    from lowdim._io import atomic_write_json

    existing = check_claim(out, config)
    if not existing:
        marker = {"written_by": "lowdim reproduce", "config": config}
        atomic_write_json(Path(out) / MARKER_NAME, marker, root=out)
    return existing


def claim_and_lock(out, config: dict):
    """:func:`claim_store`, then :func:`lock_store`; a changed config the store allows
    (:func:`check_config_change`) becomes the store's only once the lock is held, so a
    reproduce refused by the lock never changes the store of the one that holds it. Returns
    the open lock file."""

    from lowdim._io import atomic_write_json

    out = Path(out)
    claim_store(out, config)
    lock = lock_store(out)
    try:
        saved = (read_marker(out) or {}).get("config") or {}
        if saved != config:
            check_config_change(out, saved, config)  # again, now that no one else writes
            marker = {"written_by": "lowdim reproduce", "config": config}
            atomic_write_json(out / MARKER_NAME, marker, root=out)
    except BaseException:
        lock.close()
        raise
    return lock


STAGE_SECTIONS = (
    ("evaluation", (EVALS_DIR, "*/*/seed*/*")),
    ("robustness", (ROBUSTNESS_DIR, "*/*.json")),
    ("mesh_analysis", (MESH_ANALYSIS_DIR, "*/*/seed*.json")),
)
"""The config sections of the measuring stages, in stage order, and the files each stage
writes: a section may change in a store as long as neither its stage nor a later one has
written a file (a stage that failed on a value its check could not foresee is then rerun with
a corrected config, and the training is kept)."""


def check_config_change(out, saved: dict, given: dict) -> None:
    """``ValueError`` unless ``given`` differs from the store's ``saved`` config only in the
    sections of stages that have written nothing yet (nor has any later stage)."""

    out = Path(out)
    changed = sorted(k for k in set(saved) | set(given) if saved.get(k) != given.get(k))
    changeable: list[str] = []
    started = False
    for section, (folder, pattern) in reversed(STAGE_SECTIONS):
        started = started or any((out / folder).glob(pattern))
        if not started:
            changeable.insert(0, section)
    fixed = [k for k in changed if k not in changeable]
    if not fixed:
        return
    may = (
        f"only {', '.join(changeable)} may still change (no results of that stage yet)"
        if changeable
        else "no key may change once the evaluation has results"
    )
    raise ValueError(
        f"--out {str(out)!r} holds a reproduce of another config (it differs in "
        f"{', '.join(fixed)}; {may}); continue it with the same config (its manifest.json "
        "has it) or pick another --out"
    )


def lock_store(out):
    """Hold an exclusive lock on the store; ``ValueError`` when another reproduce holds it.
    Returns the open lock file (the lock lasts while it is open)."""
    import fcntl

    from lowdim._io import open_regular

    # O_NOFOLLOW | O_NONBLOCK and a regular file only: a link is never followed (nor its target
    # made), a FIFO never blocks.
    fd = open_regular(Path(out) / LOCK_NAME, os.O_WRONLY | os.O_CREAT | os.O_APPEND, root=out)
    handle = os.fdopen(fd, "ab", buffering=0)  # kept open: it is the lock
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        raise ValueError(
            f"another lowdim reproduce is writing {str(out)!r}; wait for it to finish"
        ) from None
    return handle


def write_rows_file(path, rows: list, extra: dict, *, root=None) -> None:
    """One finished task's result rows (lists in RESULT_COLUMNS order) plus ``extra`` keys;
    ``root``: the store (the path is checked to stay inside it, see :mod:`lowdim._io`)."""
    from lowdim._io import atomic_write_json

    content = {**extra, "columns": list(RESULT_COLUMNS), "rows": rows}
    atomic_write_json(path, content, root=root)


def read_rows_file(path) -> dict | None:
    """The rows file at ``path``, or None when it is missing or not a whole rows file (a task
    whose file is damaged is simply done again)."""
    content = _read_json_object(path)
    if content is None or content.get("columns") != list(RESULT_COLUMNS):
        return None
    rows = content.get("rows")
    if not isinstance(rows, list) or not rows_are_valid(rows, _expected_by_path(path)):
        return None
    return content


def _expected_by_path(path) -> dict[str, object]:
    """What the rows of the file at ``path`` must say: the env (and for an evaluation the post
    and seed, for robustness the disturbance) its place in the store names."""

    path = Path(path)
    parts = path.parts
    if len(parts) >= 5 and parts[-5] == EVALS_DIR and parts[-2].startswith("seed"):
        seed = parts[-2][4:]
        env = folder_env(parts[-4])
        return {"env": env, "post": parts[-3], "seed": int(seed) if seed.isdigit() else -1}
    if len(parts) >= 3 and parts[-3] == ROBUSTNESS_DIR:
        return {"env": folder_env(parts[-2]), "disturbance": path.stem}
    return {}


def rows_are_valid(rows: list, expected: dict[str, object] | None = None) -> bool:
    """Whether every row is ``[env, post, seed, episode, disturbance, level, metric, value]``
    as lowdim writes them (known names, whole seeds and episodes from 0 to MAX_SEED, finite
    numbers of magnitude at most MAX_RESULT_MAGNITUDE, ``failed`` 0 or 1), agrees with
    ``expected`` (column -> value), and no two rows share every column but ``value`` (a repeated
    row would count one rollout twice)."""
    from lowdim.limits import MAX_RESULT_MAGNITUDE, MAX_SEED
    from lowdim.postprocess import postprocessor_names

    posts = set(postprocessor_names())
    index = {name: i for i, name in enumerate(RESULT_COLUMNS)}
    seen = set()
    for row in rows:
        if not isinstance(row, list) or len(row) != len(RESULT_COLUMNS):
            return False
        env, post, seed, episode, disturbance, level, metric, value = row
        if not (isinstance(env, str) and post in posts and disturbance in DISTURBANCES):
            return False
        if metric not in KNOWN_METRICS:
            return False
        for count in (seed, episode):
            if isinstance(count, bool) or not isinstance(count, int) or not 0 <= count <= MAX_SEED:
                return False
        for number in (level, value):
            if isinstance(number, bool) or not isinstance(number, int | float):
                return False
            if not abs(number) <= MAX_RESULT_MAGNITUDE:  # also false for NaN
                return False
        if metric == "failed" and value not in (0, 1):
            return False
        if any(row[index[column]] != want for column, want in (expected or {}).items()):
            return False
        key = tuple(row[:-1])
        if key in seen:
            return False
        seen.add(key)
    return True


def write_evaluation(out, path, rows: list, extra: dict, curves: dict | None) -> None:
    """One evaluation's mesh curves (undisturbed ones; written first, since the rows file is
    what marks the evaluation done) and rows file."""
    if curves is not None:
        write_mesh_curves(Path(path).parent / MESH_CURVES_NAME, curves, root=out)
    write_rows_file(path, rows, extra, root=out)


@contextmanager
def run_lock(out, name: str):
    """Hold ``DIR/.locks/<name>.lock`` exclusively while training that run: waits for another
    process still training it (an orphan of a killed reproduce, another back end), so a run
    folder is trained by one process at a time. The lock is never a link or a FIFO."""
    import fcntl

    from lowdim._io import open_regular, safe_dir

    lock = Path(out) / LOCKS_DIR / f"{name}.lock"
    safe_dir(out, lock.parent)
    fd = open_regular(lock, os.O_WRONLY | os.O_CREAT | os.O_APPEND, root=out)
    with os.fdopen(fd, "ab", buffering=0) as handle:  # the lock lasts while the file is open
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def write_mesh_curves(path, curves: dict, *, root=None) -> None:
    from lowdim._io import atomic_save_npz

    atomic_save_npz(path, root=root, **curves)


def rows_files(out) -> list:
    """Every evaluation and robustness rows file of the store, in a fixed order."""

    from lowdim._io import check_inside

    out = Path(out)
    found = sorted((out / EVALS_DIR).glob("*/*/seed*/*.json"))
    found += sorted((out / ROBUSTNESS_DIR).glob("*/*.json"))
    for path in found:  # glob follows links to folders: refuse what one reached
        check_inside(out, path)
    return found


def assemble_results(out):
    """``results.csv`` from every rows file (pandas), sorted so that the same results give the
    same file whatever order tasks finished in; returns the DataFrame."""

    import pandas as pd

    from lowdim._io import atomic_write_text

    frames = []
    for path in rows_files(out):
        content = read_rows_file(path)
        if content is not None and content["rows"]:
            frames.append(pd.DataFrame(content["rows"], columns=list(RESULT_COLUMNS)))
    if frames:
        table = pd.concat(frames, ignore_index=True)
    else:
        table = pd.DataFrame(columns=list(RESULT_COLUMNS))
    table = table.astype({"seed": "int64", "episode": "int64", "level": "float64"})
    table["value"] = table["value"].astype("float64")
    table = table.sort_values(
        ["env", "post", "seed", "disturbance", "level", "metric", "episode"], kind="stable"
    ).reset_index(drop=True)
    atomic_write_text(Path(out) / RESULTS_NAME, table.to_csv(index=False), root=out)
    return table


def check_run_config(folder, wanted) -> None:
    """``ValueError`` when ``folder`` holds a run whose config is not ``wanted`` (a
    :class:`lowdim.run.TrainConfig`); where its ``--init`` points does not matter."""
    from lowdim.run import RunFolder

    run = RunFolder(folder)
    if not run.exists():
        return
    try:
        saved = run.read_config()
    except (ValueError, TypeError) as exc:
        raise ValueError(
            f"{run.config_path} is damaged ({exc}); move that run folder away"
        ) from None
    a, b = saved.to_dict(), wanted.to_dict()
    for d in (a, b):
        d.pop("init", None)
        d.pop("checkpoint_every", None)
    if a != b:
        keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise ValueError(
            f"{run.path} holds a run with another config (it differs in {', '.join(keys)}); "
            "it was not made by this reproduce: move it away"
        )


def run_finished(folder, wanted) -> bool:
    """Whether the run in ``folder`` has all ``wanted.epochs`` epochs and its ``policy.npz`` is
    the final checkpoint's policy (a run killed between the two writes is not finished). A
    shipped run is finished once installed."""
    import json

    import numpy as np

    from lowdim._io import read_regular
    from lowdim.policy import load_policy
    from lowdim.run import CONFIG_MAX_BYTES, RunFolder

    run = RunFolder(folder)
    if not run.exists() or not run.policy_path.is_file():
        return False
    try:
        config = read_regular(run.config_path, limit=CONFIG_MAX_BYTES)  # never through a link
        if json.loads(config.decode("utf-8")).get("shipped"):
            return True
        state = run.load_checkpoint(env=wanted.env)
        if state.epoch < wanted.epochs:
            return False
        policy = load_policy(run.policy_path)
    except (OSError, ValueError, UnicodeDecodeError, AttributeError):
        return False
    final = state.policy
    return all(
        np.array_equal(getattr(policy, k), getattr(final, k)) for k in ("W", "b", "mean", "std")
    )


def run_timesteps(folder) -> int:
    """Env-steps the run's metrics record (0 when it has none, e.g. a shipped run)."""
    from lowdim.run import RunFolder

    try:
        rows = RunFolder(folder).read_metrics()
    except ValueError:
        return 0
    return int(rows[-1]["timesteps"]) if rows else 0


def install_shipped_run(
    folder, config, policy_file, command: str, metrics_file=None, *, root=None
) -> None:
    """A run folder holding a policy shipped with the package: ``policy.npz`` (a byte copy),
    the ``metrics.csv`` of the run that made it where one is shipped (``metrics_file``; its
    learning curve), and a ``config.json`` whose ``shipped`` says where it came from and which
    command made it (no checkpoint: it was not trained here). ``root``: the store."""

    from lowdim._io import atomic_write_bytes, atomic_write_json
    from lowdim.policy import load_policy
    from lowdim.run import RunFolder

    folder = Path(folder)
    load_policy(policy_file, env=config.env)  # checked like any policy
    atomic_write_bytes(folder / "policy.npz", Path(policy_file).read_bytes(), root=root)
    if metrics_file is not None:
        atomic_write_bytes(folder / "metrics.csv", Path(metrics_file).read_bytes(), root=root)
        rows = RunFolder(folder).read_metrics()  # checked like any run's metrics
        if len(rows) != config.epochs:
            (folder / "metrics.csv").unlink()
            raise ValueError(
                f"shipped {Path(metrics_file).name} holds {len(rows)} epochs, not {config.epochs}"
            )
    atomic_write_json(
        folder / "config.json",
        {
            **config.to_dict(),
            "shipped": {
                "file": f"lowdim/data/{Path(policy_file).name}",
                "command": command,
                "note": "installed from the package's data, not trained by this reproduce; "
                "bit-for-bit what the command gave on the machine that made it",
            },
        },
        root=root,
    )


def library_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("numpy", "scipy", "mujoco", "gymnasium", "pandas", "matplotlib"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def lowdim_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lowdim")
    except PackageNotFoundError:
        return "unknown (not installed)"


def cpu_info() -> dict:
    import os
    import platform

    model = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count() or 1
    return {"model": model or "unknown", "cores": cores, "machine": platform.machine()}


def read_manifest(out) -> dict | None:
    """The store's manifest, or None when it is missing or not a JSON object. A link or special
    file in its place, or one larger than :data:`MANIFEST_MAX_BYTES`, is refused
    (``ValueError``): it is not one lowdim wrote, and is never read."""
    import json

    from lowdim._io import read_regular

    path = Path(out) / MANIFEST_NAME
    try:
        data = read_regular(path, limit=MANIFEST_MAX_BYTES, root=out)
    except FileNotFoundError:
        return None
    except OSError as exc:
        if isinstance(exc, ValueError):  # UnsafePathError: a link, FIFO or device
            raise
        return None
    try:
        content = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None
    return content if isinstance(content, dict) else None


def write_manifest(out, manifest: dict) -> None:
    from lowdim._io import atomic_write_json

    missing = [k for k in MANIFEST_KEYS if k not in manifest]
    if missing:
        raise ValueError(f"manifest lacks {missing}")
    atomic_write_json(Path(out) / MANIFEST_NAME, manifest, root=out)


KNOWN_METRICS = _KnownMetrics(METRICS)
"""The metrics a row may name: :data:`METRICS` and the registered estimators' names."""

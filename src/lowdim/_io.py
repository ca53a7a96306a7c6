"""Atomic file writes: write to a temporary file in the same folder, then rename.

A crash (or Ctrl-C) therefore never leaves a half-written result behind: the destination holds
either the old content or the new one. The temporary file is ``.<name>.<8 random>.tmp`` next to
the destination (:data:`TEMPORARY_PATTERN`); it is removed on every failure we see, and a process
killed with SIGKILL mid-write leaves one behind, which :func:`remove_stale_temporaries` clears.

Files get the mode an ordinary ``open(path, "w")`` would give them (``0o666`` less the umask),
not ``mkstemp``'s private ``0o600``: results are meant to be shared.

Write failures (disk full, permission denied, read-only file system, a path under a file) raise
:class:`WriteError`, an ``OSError`` whose message names the path and what to do, so a command
reports it in one line.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import re
import tempfile
import threading
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

TEMPORARY_PATTERN = r"\.{name}\.[A-Za-z0-9_]{{8}}\.tmp"
"""``re`` pattern (formatted with the escaped file name) of this module's temporary files;
``tempfile.mkstemp`` draws 8 characters from letters, digits and ``_``."""

_HINTS = {
    errno.ENOSPC: "free some disk space or pick another folder",
    errno.EDQUOT: "free some disk space or pick another folder",
    errno.EACCES: "pick a folder you may write to",
    errno.EPERM: "pick a folder you may write to",
    errno.EROFS: "the file system is read-only; pick another folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EEXIST: "a part of the path is a file, not a folder",
    errno.EISDIR: "the path is a folder, not a file",
}


class WriteError(OSError):
    """A file could not be written; the message says which and what to do."""


def _write_error(exc: OSError, path: Path) -> WriteError:
    reason = exc.strerror or str(exc)
    hint = _HINTS.get(exc.errno or 0)
    message = f"cannot write {str(path)!r}: {reason}" + (f" ({hint})" if hint else "")
    error = WriteError(message)  # one argument: str(error) is the message, without "[Errno N]"
    error.errno = exc.errno
    return error


_umask_lock = threading.Lock()


def current_umask() -> int:
    """The process's umask. ``os.umask`` can only be read by setting it, so set and restore it
    under a lock (Linux >= 4.7 also shows it in /proc, which needs no change at all)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _umask_lock:
        mask = os.umask(0o077)
        os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (same-folder temporary file, fsync, rename).

    Raises :class:`WriteError` when the folder cannot be made or the file cannot be written;
    the temporary file never outlives a failure.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _write_error(exc, path) from exc
    try:
        # mkstemp makes the file 0600; give it the mode open() would have given it.
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(exc, OSError) and not isinstance(exc, WriteError):
            raise _write_error(exc, path) from exc
        raise
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def atomic_save_npz(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """Save arrays as an uncompressed ``.npz`` at ``path`` atomically."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_write_csv(
    path: str | os.PathLike[str], fieldnames: list[str], rows: Iterable[Mapping[str, Any]]
) -> Path:
    """Write ``rows`` (dicts) as CSV with a header to ``path`` atomically."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=fieldnames, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    return atomic_write_text(path, buf.getvalue())


def remove_stale_temporaries(folder: str | os.PathLike[str], names: Iterable[str]) -> list[Path]:
    """Remove the temporary files this module left in ``folder`` for the files ``names``
    (writes killed with SIGKILL); returns what was removed. Only regular files whose name
    matches :data:`TEMPORARY_PATTERN` exactly are touched: nothing a user could have made."""
    folder = Path(folder)
    patterns = [re.compile(TEMPORARY_PATTERN.format(name=re.escape(n))) for n in names]
    removed = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        if any(p.fullmatch(entry.name) for p in patterns) and entry.is_file():
            if entry.is_symlink():
                continue
            try:
                entry.unlink()
                removed.append(entry)
            except OSError:
                pass
    return removed


def check_writable_folder(folder: str | os.PathLike[str], option: str) -> Path:
    """Check, before any work, that ``folder`` is (or can be made) a folder we may write in.

    The nearest existing ancestor must be a folder in which a file can really be created (a
    probe file, removed at once: permission bits lie for root and on read-only mounts). Nothing
    is left behind. Raises ``ValueError`` naming ``option`` and what is wrong.
    """
    folder = Path(folder)
    existing = folder
    while not existing.exists() and existing != existing.parent:
        if existing.is_symlink():  # a dangling link: mkdir would fail on it
            raise ValueError(f"{option} {str(folder)!r}: {str(existing)!r} is a broken link")
        existing = existing.parent
    if not existing.is_dir():
        what = "is a file" if existing == folder else f"is under the file {str(existing)!r}"
        raise ValueError(f"{option} {str(folder)!r} {what}; pass a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".lowdim-probe.", suffix=".tmp", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or str(exc)
        hint = _HINTS.get(exc.errno or 0, "pick a folder you may write to")
        raise ValueError(
            f"{option} {str(folder)!r}: cannot write in {str(existing)!r} ({reason}); {hint}"
        ) from None
    return folder


def memory_bytes_available() -> int | None:
    """Memory this process could still get (MemAvailable), or None where the OS does not say."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def check_fits_in_memory(nbytes: float, what: str, remedy: str) -> None:
    """Raise ``ValueError`` before allocating when ``nbytes`` for ``what`` exceed the memory
    available (MemoryError tracebacks, or the OOM killer, are what the user would get)."""
    available = memory_bytes_available()
    if available is not None and nbytes > available:
        nbytes = min(nbytes, 1e300)  # a count typed as 10**400 is an int no float can hold
        raise ValueError(
            f"{what} would take {nbytes / 2**30:.3g} GiB but {available / 2**30:.3g} GiB of "
            f"memory are available; {remedy}"
        )


class SimulationWarnings:
    """What :func:`simulation_warnings_counted` caught: how many, and the first message."""

    def __init__(self) -> None:
        self.count = 0
        self.first: str | None = None

    def __call__(self, message: str) -> None:
        # Called by MuJoCo, possibly from its simulation threads: keep it to two assignments.
        self.count += 1
        if self.first is None:
            self.first = message


@contextmanager
def simulation_warnings_counted() -> Iterator[SimulationWarnings]:
    """Count, instead of printing, what a simulation warns about while the block runs.

    MuJoCo prints ``WARNING: Nan, Inf or huge value in QACC ...`` (and resets that simulation)
    for every unstable simulation, and numpy warns with two lines per overflow when a disturbance
    or a policy drives the states towards infinity. Those lines are noise on stderr where lowdim
    promises one-line errors; the caller reports the count (and checks its results are finite)
    instead. numpy's error state changes no value, only whether a warning is printed.
    """
    import mujoco

    caught = SimulationWarnings()
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(caught)
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            yield caught
    finally:
        mujoco.set_mju_user_warning(previous)

"""Finding and sizing the Ray cluster of ``lowdim reproduce --backend ray``.

:func:`connect` joins the cluster (refusing at once an address where nothing listens),
:func:`cpus_per_run` picks how many CPUs each task asks for, and :func:`pinned_runtime_env`
sizes a task's BLAS/OpenMP pools to them. Ray itself is imported only here and in
:mod:`lowdim.experiment.ray_backend`, never at module import: it is an optional extra.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
from typing import Any

from lowdim.experiment.grid import Grid

INSTALL_HINT = "pip install 'lowdim[ray]'"
"""How to get Ray (on the driver's machine and on every node of the cluster)."""

BLAS_THREAD_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "BLIS_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)
"""Read once, when NumPy's BLAS starts: set in the worker's environment (``runtime_env``) so a
K-CPU task's BLAS uses K threads, not one per core of the node."""


class RayUnavailable(ImportError):
    """Ray cannot be imported; the message says how to install it."""


def require_ray() -> Any:
    """The ``ray`` module, or :class:`RayUnavailable` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable(
            f"--backend ray needs Ray, which this installation cannot import ({exc}); install "
            f"it with {INSTALL_HINT} (on every node of the cluster)"
        ) from None
    return ray


def connect(address: str | None) -> bool:
    """Connect to the Ray cluster at ``address``, unless this process is connected already.
    None is Ray's default: ``RAY_ADDRESS``, else the cluster ``ray start`` made on this machine,
    else a new local Ray on this machine's cores. Returns whether it connected here (and so
    should disconnect at the end). ``ValueError`` when it cannot."""
    ray = require_ray()
    if ray.is_initialized():
        return False
    if address is not None:
        _check_reachable(address)
    else:
        _check_reachable(os.environ.get("RAY_ADDRESS"), "RAY_ADDRESS")
    # ray.init replaces the driver's SIGTERM handler with one that exits at once; keep the
    # command's own (the grid is stopped in order, runs checkpoint, the manifest is written).
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        # Workers' output stays in Ray's session logs: the driver's stderr is the progress.
        ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address!r}" if address else "a Ray cluster"
        reason = " ".join(str(exc).split())
        raise ValueError(
            f"cannot connect to {where} ({reason}); start one with `ray start --head` and pass "
            "--address auto on that node (or --address HEAD_IP:6379 elsewhere), or leave "
            "--address out to start Ray on this machine"
        ) from None
    finally:
        for signum, handler in handlers.items():
            if handler is not None:
                with contextlib.suppress(ValueError):  # not the main thread
                    signal.signal(signum, handler)
    return True


_PROBE_SECONDS = 5.0


def _check_reachable(address: str | None, source: str = "--address") -> None:
    """Refuse at once a ``HOST:PORT`` (or ``ray://HOST:PORT``) where nothing listens: Ray would
    retry for minutes, printing its connection warnings, before it gives up."""
    if not address or address in ("auto", "local"):
        return
    where = address.removeprefix("ray://")
    host, sep, port_text = where.rpartition(":")
    if "://" in where or not sep or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        raise ValueError(
            f"{source} {address!r} is not HOST:PORT (for example 10.0.0.5:6379), "
            "ray://HOST:PORT or auto"
        )
    try:
        with socket.create_connection((host.strip("[]"), int(port_text)), _PROBE_SECONDS):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ValueError(
            f"cannot connect to the Ray cluster at {address!r} ({source}): nothing answers at "
            f"{where} "
            f"({reason}); check the head node's address and that `ray start --head` runs there"
        ) from None


def node_cpus() -> list[int]:
    """Whole CPUs of each live node of the connected cluster."""
    import ray

    return [int(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes() if n.get("Alive", False)]


def cpus_per_run(grid: Grid, requested: int | None, nodes: list[int]) -> int:
    """K, the CPUs each training task asks for. Given: checked against the largest node (a task
    must fit on one). Not given: the largest K at which the widest training stage still runs
    all at once (``sum(node_cpus // K) >= width``), else 1."""
    largest = max(nodes, default=0)
    if largest < 1:
        raise ValueError(
            "the Ray cluster has no CPUs; start its nodes with `ray start` (without --num-cpus 0)"
        )
    if requested is not None:
        if requested > largest:
            raise ValueError(
                f"--cpus-per-run {requested}: the largest node of the Ray cluster has {largest} "
                f"CPUs and a task runs on one node; ask for at most {largest}"
            )
        return requested
    width = grid.width()
    for k in range(largest, 0, -1):
        if sum(c // k for c in nodes) >= width:
            return k
    return 1


def pinned_runtime_env(cpus: int, extra: dict[str, str] | None = None) -> dict[str, Any]:
    """The ``runtime_env`` of a ``cpus``-CPU task: BLAS/OpenMP sized to ``cpus`` before any
    import (and ``extra`` variables)."""
    env_vars = {v: str(cpus) for v in BLAS_THREAD_VARS}
    env_vars.update(extra or {})
    return {"env_vars": env_vars}

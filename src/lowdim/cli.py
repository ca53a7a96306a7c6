"""The ``lowdim`` console script (Typer + Rich).

Each area of the tool registers its commands on the shared app in its own module under
:mod:`lowdim.commands`; this module only gathers them. Run ``lowdim --help`` for the list.
"""

from __future__ import annotations

from lowdim.commands import demo as _demo  # noqa: F401  (registers commands)
from lowdim.commands import dims as _dims  # noqa: F401  (registers commands)
from lowdim.commands import envs as _envs  # noqa: F401  (bench rollout)
from lowdim.commands import learn as _learn  # noqa: F401  (train, evaluate, bench learn)
from lowdim.commands import mesh_analysis as _mesh_analysis  # noqa: F401  (mesh-analysis)
from lowdim.commands import peers as _peers  # noqa: F401  (bench ars)
from lowdim.commands import refine as _refine  # noqa: F401  (refine)
from lowdim.commands import report as _report  # noqa: F401  (report)
from lowdim.commands import reproduce as _reproduce  # noqa: F401  (reproduce)
from lowdim.commands import robustness as _robustness  # noqa: F401  (robustness)
from lowdim.commands._common import app


def main() -> None:
    """Entry point of the ``lowdim`` console script."""
    app()


if __name__ == "__main__":
    main()

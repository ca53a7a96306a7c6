"""``lowdim demo``: the paper's mesh effect on any machine, written up as a report.

``lowdim demo --out DIR`` is ``lowdim reproduce --preset demo --out DIR`` (what ``make demo``
runs; the preset is ``lowdim/experiment/presets/demo.toml``, printed by ``lowdim reproduce
--show-config --preset demo``). The preset is the paper's mesh protocol in miniature on
HalfCheetah (Section 3.4: the mesh post-processors continue from working identity policies):

1. four seeds start from the identity policies shipped with the package,
   ``data/halfcheetah-identity-seed<k>.npz``, each made by ``lowdim train --env HalfCheetah
   --post identity --epochs 100 --seed k`` (plain ARS, the paper's hyper-parameters). Training is
   deterministic on one machine and library build; on another CPU the same command gives another
   policy (floating point differs in the last bits and the locomotion tasks amplify it), so the
   files are shipped rather than retrained;
2. each continues with the lower-mesh-dimension post-processor (Section 3.1);
3. both groups are evaluated on long rollouts (returns, mesh and variation dimensions, also under
   Table 2's noise) and their robustness compared at a disturbance level calibrated on the
   identity policies (Section 4, Table 4);
4. ``DIR/report/index.md`` holds the tables with seed-level confidence intervals and tests, and
   the figures.

Four seeds and a few dozen epochs of N = 16 make this a demonstration, not the paper's
statistics (10 seeds, 250 epochs, N = 50): ``lowdim reproduce --preset paper`` is the real thing.
"""

from __future__ import annotations

from pathlib import Path

import typer

from lowdim.commands._common import app

DEMO_ENV = "HalfCheetah"
DEMO_SEEDS = (0, 1, 2, 3)


def embedded_policy_path(seed: int = 0) -> Path:
    """The identity policy of ``seed`` shipped with the package (see the module docstring)."""
    from importlib.resources import files

    return Path(str(files("lowdim") / "data" / f"halfcheetah-identity-seed{seed}.npz"))


@app.command()
def demo(
    out: Path = typer.Option(Path("demo-output"), help="The results store and its report."),
    progress: bool = typer.Option(True, help="Show the progress display on stderr."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Run the demo experiment (lowdim reproduce --preset demo) and write its report."""
    import inspect

    from lowdim.commands.reproduce import reproduce

    # Every other option of reproduce at its default (OptionInfo.default), so new options there
    # need no change here.
    options = {
        name: getattr(parameter.default, "default", parameter.default)
        for name, parameter in inspect.signature(reproduce).parameters.items()
    }
    options.update(preset="demo", out=out, progress=progress, as_json=as_json)
    reproduce(**options)

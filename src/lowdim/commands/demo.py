"""``lowdim demo``: the paper's mesh effect on any machine, written up as a report.

``lowdim demo --out DIR`` is ``lowdim reproduce --preset demo --out DIR`` (what ``make demo``
runs; the preset is ``lowdim/experiment/presets/demo.toml``, printed by ``lowdim reproduce
--show-config --preset demo``), then the lines that say where the report is and what the seeds
show. The preset is the paper's mesh protocol in miniature on HalfCheetah (Section 3.4: the mesh
post-processors continue from working identity policies):

1. ten seeds start from the identity policies shipped with the package,
   ``data/halfcheetah-identity-seed<k>.npz``, each made by ``lowdim train --env HalfCheetah
   --post identity --epochs 100 --seed k`` (plain ARS, the paper's hyper-parameters). Training is
   deterministic on one machine and library build; on another CPU the same command gives another
   policy (floating point differs in the last bits and the locomotion tasks amplify it), so the
   files are shipped rather than retrained;
2. each continues with the lower-mesh-dimension post-processor (Section 3.1), 50 epochs of N = 8;
3. both groups are evaluated on rollouts as long as training's (1,000 steps, the first 200
   dropped: the trajectories the post shaped; also under Table 2's noise) and their robustness
   to pushes compared at a level calibrated on the identity policies (Section 4, Table 4);
4. ``DIR/report/index.md`` holds the tables with seed-level confidence intervals and tests, and
   the figures; the last lines printed give the lower-mesh post's change of the lower mesh
   dimension with its 95% interval and paired p over the ten seeds
   (:func:`lowdim.report.summary.main_effect`).

Ten seeds of 50 short epochs make this a demonstration of the protocol, not the paper's
statistics. Measured on the 1,000-step rollouts they resolve the main effect (on this project's
2-core machine: 2.47 -> 1.50, 95% CI [-1.43, -0.51], paired p < 0.001); on the study's
10,000-step rollouts 60 such epochs did not (2.14 -> 1.70, p = 0.20). Robustness, the other
estimators and the other tasks are the study's (``lowdim reproduce --preset study``; ``--preset
paper`` is the paper's full size), and the closing lines say so.
"""

from __future__ import annotations

from pathlib import Path

import typer

from lowdim._text import terminal_safe
from lowdim.commands._common import app, example

DEMO_ENV = "HalfCheetah"
DEMO_SEEDS = tuple(range(10))


def embedded_policy_path(seed: int = 0) -> Path:
    """The identity policy of ``seed`` shipped with the package (see the module docstring)."""
    from importlib.resources import files

    return Path(str(files("lowdim") / "data" / f"halfcheetah-identity-seed{seed}.npz"))


@app.command(epilog=example("lowdim demo --out demo-output"))
def demo(
    out: Path = typer.Option(Path("demo-output"), help="The results store and its report."),
    progress: bool = typer.Option(True, help="Show the progress display on stderr."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
) -> None:
    """Run the demo experiment (lowdim reproduce --preset demo), write its report and say what
    its seeds show."""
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
    if not as_json:
        for line in closing_lines(out):
            typer.echo(line)


def closing_lines(out: Path) -> list[str]:
    """The demo's last lines: where the report is, what its seeds show (the lower-mesh post's
    change of the lower mesh dimension, with its 95% interval and paired p, from the store:
    :func:`lowdim.report.summary.main_effect`) and what they do not."""
    from lowdim.report.summary import main_effect

    index = out / "report" / "index.md"
    lines = [f"report: {terminal_safe(index)}" if index.is_file() else f"no report in {out}"]
    try:
        effect = main_effect(out)
    except Exception as exc:  # the results are kept whatever the summary does
        reason = terminal_safe(" ".join(str(exc).split()) or type(exc).__name__)
        return [*lines, f"no result line ({reason}); the report has the tables"]
    lines += effect
    lines.append(
        "Not settled by a demo: whether lower-mesh makes policies more robust (the report's "
        "Table 4 has these seeds' failure rates), whether other dimension estimators see the "
        "change, other tasks; the study (docs/findings.md) has the rest."
    )
    return lines

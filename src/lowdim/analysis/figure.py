"""The figure of ``lowdim mesh-analysis --plot``: mesh MFPT against box size, Monte Carlo band.

Two panels sharing the box-size axis (log scale, coarse boxes on the right): the mesh's MFPT
(both forms, :mod:`lowdim.analysis.markov`) over the Monte Carlo estimate's interval, and the
number of cells the mesh needed. As the boxes shrink, the mesh MFPT should settle into the band
while the cells grow as ``d**-D``: how small ``D`` is decides what a converged mesh costs.
"""

from __future__ import annotations

import io
from pathlib import Path

from lowdim._io import atomic_write_bytes
from lowdim.analysis.metastability import MeshAnalysis


def plot_mfpt_curve(analysis: MeshAnalysis, path: Path) -> Path:
    """Draw the figure into ``path`` (PNG, PDF or SVG by its suffix); returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meshes = analysis.curve or [analysis.mesh]
    d = [m.box_size for m in meshes]
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(6, 6), layout="constrained")
    mc = analysis.monte_carlo
    if mc is not None:
        low, high = mc.interval
        top.axhspan(low, min(high, 1e300), color="tab:gray", alpha=0.3,
                    label=f"Monte Carlo {mc.confidence:.0%} interval")  # fmt: skip
        top.axhline(mc.mean, color="tab:gray", lw=1, label=f"Monte Carlo ({mc.episodes} episodes)")
    top.plot(d, [m.summary.mfpt_eigen for m in meshes], "o-", label="mesh: -1/log(lambda2)")
    top.plot(d, [m.summary.mfpt_linear for m in meshes], "s--", label="mesh: (I-Q)t=1, start cells")
    capped = [m for m in meshes if not m.complete]
    if capped:
        top.plot([m.box_size for m in capped], [m.summary.mfpt_eigen for m in capped], "x",
                 color="red", ms=10, label="capped mesh (lower bound)")  # fmt: skip
    top.set_yscale("log")
    top.set_ylabel("MFPT (section steps)")
    o = analysis.options
    m = analysis.mesh.samples_per_cell
    top.set_title(
        f"{o.env}: pushes of {o.magnitude:g} N, K = {o.pushes}; "
        f"{m} sample{'s' if m > 1 else ''} per cell"
    )
    top.legend(fontsize="small")
    bottom.plot(d, [m.cells for m in meshes], "o-", color="tab:green")
    bottom.set_xscale("log")
    bottom.set_xticks(d, labels=[f"{x:.3g}" for x in d])  # the box sizes meshed, not 2x10^0
    bottom.minorticks_off()
    bottom.set_yscale("log")
    bottom.set_xlabel("box size d (policy-normalised units)")
    bottom.set_ylabel("mesh cells")
    path = Path(path)
    buffer = io.BytesIO()
    fig.savefig(buffer, format=path.suffix.lower().lstrip(".") or "png", dpi=120)
    plt.close(fig)
    return atomic_write_bytes(path, buffer.getvalue())  # no half-written figure on a crash

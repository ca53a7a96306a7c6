"""Fractional dimensions of trajectories: box meshes, mesh dimensions, variation estimators.

Pure NumPy/SciPy; nothing else from :mod:`lowdim` is imported here.

- :class:`BoxMesh`, :func:`mesh_sizes` — Algorithm 1 (paper Section 2.1).
- :func:`mesh_dimension` -> :class:`MeshDimension` — Algorithm 2, lower and upper mesh
  dimensions (Section 2.2).
- :func:`variation_dimension`, :func:`madogram`, :func:`variogram` — the variation estimators
  of the Appendix.
- :func:`correlation_dimension` — Grassberger-Procaccia correlation dimension with a Theiler
  window, exact pair counts from a k-d tree (:func:`pair_counts`, :func:`theiler_window`).
- :func:`mle_dimension` — maximum-likelihood dimension (Levina-Bickel's fixed-radius form,
  pooled as MacKay-Ghahramani advise, truncated to the scaling window as Ellner 1988).
- :func:`set_dimensions` -> :class:`SetDimensions` — both at once, with the scales they were
  read at and whether the trajectory revisits itself (a gait's period and revisit scale).
- :func:`as_trajectory` — the input check all of them share (same ``ValueError`` messages).
"""

from lowdim.dims.boxmesh import BoxMesh, as_trajectory, mesh_sizes
from lowdim.dims.correlation import correlation_dimension, pair_counts, theiler_window
from lowdim.dims.meshdim import MeshDimension, fit_mesh_curve, mesh_dimension
from lowdim.dims.mle import mle_dimension
from lowdim.dims.scaling import SetDimensions, set_dimensions
from lowdim.dims.variation import madogram, power_variation, variation_dimension, variogram

__all__ = [
    "BoxMesh",
    "MeshDimension",
    "SetDimensions",
    "as_trajectory",
    "correlation_dimension",
    "fit_mesh_curve",
    "madogram",
    "mesh_dimension",
    "mesh_sizes",
    "mle_dimension",
    "pair_counts",
    "power_variation",
    "set_dimensions",
    "theiler_window",
    "variation_dimension",
    "variogram",
]

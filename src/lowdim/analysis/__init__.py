"""Beyond the paper: mesh-based metastability analysis of a policy.

The paper argues (Sections 1-2) that low-dimensional closed-loop dynamics make mesh-based tools
feasible: mesh the states a disturbed walker reaches on a Poincare section, build the Markov
chain between cells with failure absorbing, and compute how many steps it survives, the mean
first passage time (MFPT; Byl & Tedrake 2009; Saglam & Byl 2015). Here:

- :mod:`~lowdim.analysis.markov`: absorbing chains; ``lambda2``, ``-1/log(lambda2)`` and the
  linear system ``(I - Q) t = 1`` (exact on small chains, sparse on large ones);
- :mod:`~lowdim.analysis.mesh`: growing the reachable box mesh of any disturbed step map
  (generic: the tests mesh a 1-D noisy linear map with it);
- :mod:`~lowdim.analysis.montecarlo`: steps to failure of the same map without the mesh, with
  an exact censored interval;
- :mod:`~lowdim.analysis.section`: the Poincare section, push model and failure set of the
  MuJoCo tasks under a linear policy;
- :mod:`~lowdim.analysis.metastability`: the study of one policy (:func:`analyze`,
  :func:`mesh_mfpt`), behind ``lowdim mesh-analysis``.
"""

from lowdim.analysis.markov import ChainSummary, summarize_chain
from lowdim.analysis.mesh import Mesh, StepOutcome, box_keys, grow_mesh
from lowdim.analysis.metastability import (
    ENV_DEFAULTS,
    MeshAnalysis,
    MeshOptions,
    PolicyMeshStudy,
    analyze,
    check_box_size,
    mesh_mfpt,
)
from lowdim.analysis.montecarlo import MonteCarlo, monte_carlo

__all__ = [
    "ENV_DEFAULTS",
    "ChainSummary",
    "Mesh",
    "MeshAnalysis",
    "MeshOptions",
    "MonteCarlo",
    "PolicyMeshStudy",
    "StepOutcome",
    "analyze",
    "box_keys",
    "check_box_size",
    "grow_mesh",
    "mesh_mfpt",
    "monte_carlo",
    "summarize_chain",
]

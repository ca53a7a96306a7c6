"""The paper's Tables 1-4 as data, transcribed from ``paper/paper.tex`` (Gillen & Byl, CoRL 2020).

The report prints each of these beside our number for the same cell, so a reader sees at once
where a run agrees with the paper and where it does not. The paper ran Gym's ``-v2`` MuJoCo
models (mujoco-py); lowdim runs Gymnasium v5 by default (``--profile authors``: v4, the same
models as v2 up to the simulator), so equal numbers are not expected, only the same direction.

Keys: environments as lowdim names them (``HalfCheetah``, ``Hopper``, ``Walker2d``; the paper's
``HalfCheetah-v2`` ...), post-processors as lowdim names them (``identity``, ``madogram``,
``variogram``, ``lower-mesh``, ``upper-mesh``) and metrics as ``results.csv`` names them
(``lower``, ``upper``, ``madogram``, ``variogram``, ``return``, ``failed``). A cell is
``(mean, std)`` (the paper prints mean +/- std over seeds x rollouts); Table 4 prints a failure
rate alone, so its cells are ``(rate, None)``.

Walker2d appears twice in the paper's Tables 1 and 2: over the seeds that kept walking and over
all 10 seeds. lowdim does not drop seeds, so the report compares with the "all seeds" rows
(:data:`WALKER2D_WALKING_SEEDS_*` keep the other rows for completeness).
"""

from __future__ import annotations

from collections.abc import Mapping

from lowdim.profile import MESH_INIT_POST

Cell = tuple[float, float | None]
"""(mean, std); std is None where the paper prints the mean alone."""

PaperTable = dict[str, dict[str, dict[str, Cell]]]
"""env -> post -> metric -> cell."""

# Table 1 (tab:mesh, first): "Mesh dimensions and returns for trajectories after training",
# noiseless. Hopper's baseline is the madogram policy (footnote *: ARS did not give 10 good
# identity seeds on Hopper, so the mesh post-processors continue from madogram policies).
TABLE1: PaperTable = {
    "HalfCheetah": {
        "identity": {"lower": (2.31, 0.71), "upper": (7.34, 1.56), "return": (5469, 823)},
        "lower-mesh": {"lower": (0.66, 0.51), "upper": (2.55, 1.52), "return": (4962, 598)},
        "upper-mesh": {"lower": (1.06, 1.13), "upper": (2.83, 1.27), "return": (4432, 539)},
    },
    "Hopper": {
        "madogram": {"lower": (1.62, 0.27), "upper": (4.68, 0.82), "return": (3461, 119)},
        "lower-mesh": {"lower": (1.13, 0.02), "upper": (3.54, 0.96), "return": (2941, 538)},
        "upper-mesh": {"lower": (1.27, 0.50), "upper": (2.98, 1.48), "return": (3020, 337)},
    },
    "Walker2d": {  # all seeds
        "identity": {"lower": (2.13, 0.31), "upper": (4.62, 1.03), "return": (3758, 1037)},
        "lower-mesh": {"lower": (1.04, 0.53), "upper": (4.45, 1.19), "return": (3034, 1086)},
        "upper-mesh": {"lower": (1.48, 0.67), "upper": (2.27, 0.95), "return": (2556, 1378)},
    },
}
WALKER2D_WALKING_SEEDS_TABLE1: dict[str, dict[str, Cell]] = {
    "identity": {"lower": (2.13, 0.31), "upper": (4.62, 1.03), "return": (3758, 1037)},
    "lower-mesh": {"lower": (1.21, 0.06), "upper": (4.09, 1.03), "return": (3339, 887)},
    "upper-mesh": {"lower": (1.89, 0.42), "upper": (3.10, 0.93), "return": (3359, 903)},
}

# Table 2 (tab:mesh, second): the same under zero-mean Gaussian noise. The caption says std
# .001 and .01 "to all actions and observations respectively"; lowdim's ``table2`` disturbance
# follows the authors' code (action 0.01, observation 0.001; lowdim.experiment.store).
TABLE2: PaperTable = {
    "HalfCheetah": {
        "identity": {"lower": (2.38, 0.43), "upper": (6.65, 1.90), "return": (5404, 1015)},
        "lower-mesh": {"lower": (1.51, 0.13), "upper": (3.03, 1.09), "return": (4952, 572)},
        "upper-mesh": {"lower": (1.76, 0.53), "upper": (3.54, 1.27), "return": (4222, 803)},
    },
    "Hopper": {
        "madogram": {"lower": (1.63, 0.14), "upper": (4.49, 0.75), "return": (3438, 185)},
        "lower-mesh": {"lower": (1.67, 0.22), "upper": (3.71, 0.89), "return": (2943, 535)},
        "upper-mesh": {"lower": (1.64, 0.16), "upper": (3.01, 1.36), "return": (3019, 337)},
    },
    "Walker2d": {  # all seeds
        "identity": {"lower": (2.10, 0.34), "upper": (4.42, 1.00), "return": (3743, 1034)},
        "lower-mesh": {"lower": (1.68, 0.70), "upper": (4.19, 1.25), "return": (3048, 1071)},
        "upper-mesh": {"lower": (1.48, 0.38), "upper": (2.98, 0.86), "return": (2558, 1373)},
    },
}
WALKER2D_WALKING_SEEDS_TABLE2: dict[str, dict[str, Cell]] = {
    "identity": {"lower": (2.13, 0.31), "upper": (4.62, 1.03), "return": (3758, 1037)},
    "lower-mesh": {"lower": (1.83, 0.34), "upper": (2.73, 0.75), "return": (3511, 872)},
    "upper-mesh": {"lower": (1.60, 0.33), "upper": (4.01, 1.18), "return": (3384, 903)},
}

# Table 3 (tab:dims, appendix): variation dimensions, lower mesh dimension and return of the
# variational post-processors (trained from scratch). The paper's variogram column comes from
# the authors' code (L1 norm, no power: 2 - H/2; DESIGN.md), i.e. ``--profile authors``.
# Hopper's identity row includes seeds that learned to stand still (footnote *).
TABLE3: PaperTable = {
    "HalfCheetah": {
        "identity": {
            "variogram": (1.71, 0.03),
            "madogram": (1.42, 0.05),
            "lower": (2.36, 0.61),
            "return": (5545, 593),
        },
        "variogram": {
            "variogram": (1.68, 0.01),
            "madogram": (1.36, 0.02),
            "lower": (2.06, 0.60),
            "return": (5136, 851),
        },
        "madogram": {
            "variogram": (1.65, 0.02),
            "madogram": (1.31, 0.04),
            "lower": (2.09, 0.64),
            "return": (5234, 950),
        },
    },
    "Hopper": {
        "identity": {
            "variogram": (1.61, 0.14),
            "madogram": (1.22, 0.28),
            "lower": (1.03, 0.71),
            "return": (2063, 1052),
        },
        "variogram": {
            "variogram": (1.51, 0.02),
            "madogram": (1.03, 0.04),
            "lower": (1.58, 0.54),
            "return": (3299, 711),
        },
        "madogram": {
            "variogram": (1.51, 0.002),
            "madogram": (1.02, 0.004),
            "lower": (1.57, 0.36),
            "return": (3449, 146),
        },
    },
    "Walker2d": {
        "identity": {
            "variogram": (1.68, 0.35),
            "madogram": (1.36, 0.71),
            "lower": (2.14, 0.29),
            "return": (3742, 1038),
        },
        "variogram": {
            "variogram": (1.54, 0.07),
            "madogram": (1.07, 0.01),
            "lower": (1.85, 0.54),
            "return": (3779, 894),
        },
        "madogram": {
            "variogram": (1.53, 0.01),
            "madogram": (1.06, 0.02),
            "lower": (1.99, 0.53),
            "return": (3414, 1025),
        },
    },
}

# Table 4 (tab:robust), its levels and failure rates, lives in the disturbance registry
# (lowdim.disturbance_registry: each entry's paper_levels and paper_failure_rates).

BASELINE_POST: Mapping[str, str] = MESH_INIT_POST
"""The post-processor each task's mesh post-processors continue from (paper Table 1): the task
registry's ``baseline_post`` (:mod:`lowdim.envs.tasks`), every registered task's."""


def task_of(env: str) -> str:
    """``"Hopper-v4"`` -> ``"Hopper"``: the paper's tables are keyed by task."""
    return env.split("-v")[0]


def paper_cell(table: PaperTable, env: str, post: str, metric: str) -> Cell | None:
    """The paper's (mean, std) for one cell, or None where the paper has no such cell."""
    return table.get(task_of(env), {}).get(post, {}).get(metric)

"""The results store of one ``lowdim reproduce --out DIR`` (DESIGN.md, issue 9 item 4).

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
    DIR/report/                             written by ``lowdim report`` only

``disturbance`` is ``none``, ``action`` (action noise std = level), ``obs`` (observation noise
std = level), ``push`` (push magnitude = level, at the config's push rate) or ``table2`` (the
paper's Table 2 noise: action std 0.01 and observation std 0.001 on 1000-step rollouts; level =
the action std). ``metric`` is ``return``, ``lower``, ``upper``, ``madogram``, ``variogram`` or
``failed`` (1.0 / 0.0 under the profile's failure rule).
"""

from __future__ import annotations

RESULT_COLUMNS = ("env", "post", "seed", "episode", "disturbance", "level", "metric", "value")
DISTURBANCES = ("none", "action", "obs", "push", "table2")
METRICS = ("return", "lower", "upper", "madogram", "variogram", "failed")
MANIFEST_NAME = "manifest.json"
RESULTS_NAME = "results.csv"
RUNS_DIR = "runs"
EVALS_DIR = "evals"
REPORT_DIR = "report"
MESH_CURVES_NAME = "mesh_curves.npz"
MANIFEST_KEYS = (
    "lowdim_version",  # str
    "config",  # the whole experiment config as a dict (ExperimentConfig.to_dict())
    "profile",  # Profile.to_dict()
    "libraries",  # {"numpy": "2.x", "mujoco": ..., "gymnasium": ..., "scipy": ..., "pandas": ...}
    "cpu",  # {"model": str, "cores": int, "machine": str}
    "wall_s",  # {"train": float, "evaluate": float, "robustness": float, "total": float}
    "env_steps",  # {"train": int, ...}: env-steps simulated per stage (for aggregate steps/s)
    "robustness",  # {env: {disturbance: {"level": float, "baseline_failure_rate": float,
    #                "probes": [[level, rate], ...], "target": float, "tolerance": float,
    #                "converged": bool, "baseline_post": str, "paper_level": float | None}}}
    "complete",  # bool: every stage finished
)


def run_dir(out, env: str, post: str, seed: int):
    """``DIR/runs/<env>/<post>/seed<k>``."""
    from pathlib import Path

    return Path(out) / RUNS_DIR / env / post / f"seed{seed}"


def eval_dir(out, env: str, post: str, seed: int):
    """``DIR/evals/<env>/<post>/seed<k>``."""
    from pathlib import Path

    return Path(out) / EVALS_DIR / env / post / f"seed{seed}"

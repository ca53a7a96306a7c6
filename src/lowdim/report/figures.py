"""The report's figures (PNG, Matplotlib's Agg back end: no display needed), from the store only.

- ``learning_curves.png``: per task (column) the return and the post-processed return (rows)
  per epoch, mean over seeds with a 95% t-interval band. Runs that continue another run's
  policy (the mesh post-processors, from identity; Hopper: from madogram) start where their
  parent stopped, so the curves read as the paper's protocol ran them.
- ``mesh_sizes.png``: per task, mesh size over box size (log-log) of the baseline and the
  lower-mesh policy (one seed's first evaluation rollout), with both of Algorithm 2's fits: the
  lower dimension's least-squares line over the fit region and the upper dimension's steepest
  segment. The fits are :func:`lowdim.dims.fit_mesh_curve`, the code ``mesh_dimension`` runs.
- ``failure_rates.png``: failure rate per disturbance and post-processor at the calibrated
  level, with the Table 4 interval (seed bootstrap, or a Wilson interval over rollouts when
  there are too few seeds; the caption says which).
- ``return_vs_lower.png``: return against lower mesh dimension, one point per seed and post.
- ``policies_<env>.png``: the per-policy analysis (:mod:`~lowdim.report.policies`) as a grid,
  rows disturbances and columns metrics, failure rate against the metric, one point per
  policy coloured by arm, degenerate policies hollow.

Each function returns the written path, or None (with a note in ``store.notes``) when the store
holds nothing to draw; a figure never stops the report.
"""

from __future__ import annotations

import io
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd

from lowdim._io import atomic_write_bytes
from lowdim.report.policies import Policies, metric_label
from lowdim.report.reader import (
    POSTS,
    MeshAnalysisRow,
    Store,
    read_mesh_analyses,
    read_mesh_curves,
    read_metrics,
    run_folders,
    run_init,
    store_env,
)
from lowdim.report.stats import wilson_interval
from lowdim.report.tables import Table, baseline_post

COLORS = {
    "identity": "tab:blue",
    "madogram": "tab:green",
    "variogram": "tab:olive",
    "lower-mesh": "tab:red",
    "upper-mesh": "tab:purple",
    "correlation": "tab:orange",
    "mle": "tab:brown",
}
"""The built-in posts' colours; a post registered beyond them gets one of Matplotlib's cycle."""


def _color(post: str) -> str:
    if post in COLORS:
        return COLORS[post]
    names = list(POSTS)
    return f"C{(names.index(post) if post in names else len(names)) % 10}"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)  # headless; the report never opens a window
    import matplotlib.pyplot as plt

    return plt


SUPTITLE_POINTS = 11


def _suptitle(fig, text: str) -> None:
    """A figure title wrapped to the figure's width: a line longer than a one-task figure is
    wide would be cut at both edges (constrained layout makes room above, never beside)."""
    import textwrap

    width_pt = fig.get_figwidth() * 72
    chars = max(20, int(width_pt / (0.6 * SUPTITLE_POINTS)))  # a DejaVu Sans letter: ~0.55 em
    lines = [textwrap.fill(line, chars) for line in text.splitlines()]
    fig.suptitle("\n".join(lines), fontsize=SUPTITLE_POINTS)


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _pyplot().close(fig)
    return atomic_write_bytes(path, buf.getvalue(), root=path.parent)  # never through a link


def _t_band(values: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and 95% t-interval over the columns (seeds) of ``values``, row by row (epochs)."""
    from scipy import stats as sp_stats

    mean = values.mean(axis=1).to_numpy()
    count = values.count(axis=1).to_numpy()
    sem = values.sem(axis=1, ddof=1).to_numpy()
    with np.errstate(invalid="ignore"):
        t = np.where(count >= 2, sp_stats.t.ppf(0.975, np.maximum(count - 1, 1)), np.nan)
    half = np.nan_to_num(t * sem, nan=0.0)
    return mean, mean - half, mean + half


def _parent_last_epoch(store: Store, run: Path) -> int | None:
    """The last epoch of the run this one continued from (None for a run from scratch)."""
    init = run_init(run)
    if init is None:
        return None
    parts = Path(init).parts
    if "runs" not in parts:
        return None
    tail = parts[parts.index("runs") + 1 :]
    # Names of the store's own folders only: an init naming ".." must not lead out of it.
    if len(tail) < 3 or not (
        store_env(tail[0]) is not None
        and tail[1] in POSTS
        and re.fullmatch(r"seed\d{1,9}", tail[2])
    ):
        return None
    metrics = read_metrics(store.root / "runs" / tail[0] / tail[1] / tail[2])
    if metrics is None or metrics.empty:
        return None
    return int(metrics["epoch"].max())


def learning_curves(store: Store, path: Path) -> Path | None:
    folders = run_folders(store)
    curves: dict[tuple[str, str], dict[int, pd.DataFrame]] = {}
    handovers: dict[str, set[int]] = {}  # env -> epochs after which continued runs start
    for (env, post, seed), run in folders.items():
        metrics = read_metrics(run)
        if metrics is None or metrics.empty or "return_mean" not in metrics:
            continue
        parent_last = _parent_last_epoch(store, run)
        if parent_last is not None:  # the first continued epoch follows the parent's last
            offset = parent_last - int(metrics["epoch"].min()) + 1
            metrics = metrics.assign(epoch=metrics["epoch"] + offset)
            handovers.setdefault(env, set()).add(parent_last)
        curves.setdefault((env, post), {})[seed] = metrics.set_index("epoch")
    if not curves:
        store.notes.append("learning curves: no run folder with a readable metrics.csv")
        return None
    envs = list(dict.fromkeys(env for env, _ in curves))
    plt = _pyplot()
    fig, axes = plt.subplots(
        2, len(envs), figsize=(5 * len(envs), 7), squeeze=False, layout="constrained"
    )
    for col, env in enumerate(envs):
        for row, (field, label) in enumerate(
            (("return_mean", "return"), ("post_return_mean", "post-processed return"))
        ):
            ax = axes[row][col]
            for post in POSTS:
                by_seed = curves.get((env, post))
                if not by_seed:
                    continue
                if any(field not in m for m in by_seed.values()):
                    continue
                values = pd.DataFrame({s: m[field] for s, m in by_seed.items()}).sort_index()
                mean, low, high = _t_band(values)
                x = values.index.to_numpy()
                color = _color(post)
                n = values.shape[1]
                ax.plot(x, mean, color=color, label=f"{post} ({n} seed{'s' * (n != 1)})")
                ax.fill_between(x, low, high, color=color, alpha=0.2, linewidth=0)
            for epoch in sorted(handovers.get(env, ())):
                ax.axvline(epoch + 0.5, color="0.4", ls=":", lw=0.8)
            ax.set_title(f"{env}: {label}")
            ax.set_xlabel("epoch")
            ax.set_ylabel(f"epoch mean {label}")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    _suptitle(
        fig,
        "Learning curves: mean over seeds, band = 95% t-interval over seeds\n"
        "(continued runs start at the epoch where their parent run stopped, dotted line)",
    )
    return _save(fig, path)


def _curve_for(store: Store, env: str, post: str, seed: int):
    from lowdim.dims import fit_mesh_curve

    curves = read_mesh_curves(store, env, post, seed)
    if curves is None:
        return None
    # The first episode with a measured curve (an episode too short to measure has zeros).
    usable = np.flatnonzero((curves.mesh_sizes >= 1).all(axis=1))
    if not usable.size:
        return None
    episode = int(usable[0])
    sizes = curves.mesh_sizes[episode]
    keep = np.isfinite(sizes) & np.isfinite(curves.box_sizes)
    box, sizes = curves.box_sizes[keep], sizes[keep]
    order = np.argsort(box)
    box, sizes = box[order], sizes[order]
    # The box sizes are the union of every episode's search (reproduce), so this episode's
    # curve may run past its own one-box mesh: Algorithm 2's curve ends at the first one.
    ones = np.flatnonzero(sizes <= 1)
    if ones.size:
        box, sizes = box[: ones[0] + 1], sizes[: ones[0] + 1]
    if box.size < 2:
        return None
    # The trajectory length sets the fit region (mesh size < 0.8 n); without it, a curve that
    # reaches "every state its own box" has n as its largest mesh size.
    if curves.n_states is not None:
        n_states = int(curves.n_states[episode])
    else:
        n_states = int(np.nanmax(curves.mesh_sizes[episode]))
    try:
        return fit_mesh_curve(box, sizes.astype(np.int64), n_states)
    except ValueError as exc:
        store.notes.append(f"mesh curve {env}/{post}/seed{seed} left out: {exc}")
        return None


def mesh_sizes(store: Store, path: Path) -> Path | None:
    panels = []
    for env in store.envs:
        posts = store.posts(env)
        if not posts:
            continue
        base = baseline_post(env, posts)
        seeds = sorted(set(store.results.loc[store.results["env"] == env, "seed"]))
        for seed in seeds:
            fits = {p: _curve_for(store, env, p, seed) for p in (base, "lower-mesh")}
            if all(f is not None for f in fits.values()):
                panels.append((env, seed, fits))
                break
    if not panels:
        store.notes.append(
            "mesh sizes: no seed with mesh_curves.npz for both the baseline and lower-mesh"
        )
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(
        1, len(panels), figsize=(5.5 * len(panels), 4.5), squeeze=False, layout="constrained"
    )
    for ax, (env, seed, fits) in zip(axes[0], panels, strict=True):
        for post, fit in fits.items():
            color = _color(post)
            ax.loglog(fit.box_sizes, fit.mesh_sizes, "o", color=color, ms=3.5, label=post)
            d = fit.box_sizes[fit.fit_start :]
            ax.loglog(
                d,
                np.exp(fit.lower_intercept) * d ** (-fit.lower),
                "-",
                color=color,
                lw=1.2,
                label=f"{post} lower fit: {fit.lower:.2f}",
            )
            if fit.upper_segment is not None:
                k = fit.upper_segment
                ax.loglog(
                    fit.box_sizes[k : k + 2],
                    fit.mesh_sizes[k : k + 2],
                    "-",
                    color=color,
                    lw=4,
                    alpha=0.5,
                    label=f"{post} upper (steepest segment): {fit.upper:.2f}",
                )
            ax.axvline(fit.box_sizes[fit.fit_start], color=color, ls=":", lw=0.8)
        ax.set_title(f"{env}, seed {seed}, first rollout")
        ax.set_xlabel("box size d")
        ax.set_ylabel("mesh size m (boxes)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    _suptitle(
        fig,
        "Mesh size over box size; dotted: start of the fit region (m < 0.8 n);\n"
        "the last segment (into the one-box mesh) is left out of the upper fit",
    )
    return _save(fig, path)


def failure_rates(store: Store, table4: Table, path: Path) -> Path | None:
    frame = table4.frame
    if frame.empty:
        store.notes.append("failure rates: no robustness rows in results.csv")
        return None
    # one level per (env, disturbance): calibrated if present, else the first listed
    kinds = {"calibrated": 0, "paper": 1, "measured": 2}
    frame = frame.assign(rank=frame["level_kind"].map(kinds).fillna(3))
    first = frame.groupby(["env", "disturbance"])["rank"].transform("min")
    frame = frame[frame["rank"] == first]
    first_level = frame.groupby(["env", "disturbance"])["level"].transform("first")
    frame = frame[np.isclose(frame["level"], first_level)]
    envs = list(dict.fromkeys(frame["env"]))
    plt = _pyplot()
    fig, axes = plt.subplots(
        1, len(envs), figsize=(5.5 * len(envs), 4.2), squeeze=False, layout="constrained"
    )
    used_wilson = False
    for ax, env in zip(axes[0], envs, strict=True):
        sub = frame[frame["env"] == env]
        dists = list(dict.fromkeys(sub["disturbance"]))
        posts = [p for p in POSTS if p in set(sub["post"])]
        width = 0.8 / max(len(posts), 1)
        for j, post in enumerate(posts):
            xs, ys, lows, highs = [], [], [], []
            for i, dist in enumerate(dists):
                r = sub[(sub["disturbance"] == dist) & (sub["post"] == post)]
                if r.empty:
                    continue
                r = r.iloc[0]
                low, high = r["ci_low"], r["ci_high"]
                if low is None or high is None or pd.isna(low) or pd.isna(high):
                    used_wilson = True
                    n = int(r["n_values"])
                    low, high = wilson_interval(round(float(r["mean"]) * n), n)
                xs.append(i + (j - (len(posts) - 1) / 2) * width)
                ys.append(float(r["mean"]))
                lows.append(max(0.0, float(r["mean"]) - float(low)))
                highs.append(max(0.0, float(high) - float(r["mean"])))
            ax.bar(xs, ys, width, color=_color(post), label=post, yerr=[lows, highs], capsize=3)
        labels = []
        for dist in dists:
            r = sub[sub["disturbance"] == dist].iloc[0]
            labels.append(f"{dist}\n{r['level']:g} ({r['level_kind']})")
        ax.set_xticks(range(len(dists)), labels)
        ax.set_ylim(0, 1)
        ax.set_ylabel("failure rate")
        ax.set_title(env)
        ax.axhline(0.2, color="grey", ls=":", lw=0.8)
        ax.legend(fontsize=8)
    interval = "95% bootstrap CI over seeds"
    if used_wilson:
        interval += " (Wilson interval over rollouts where seeds are too few)"
    _suptitle(fig, f"Failure rates at the calibrated level; dotted: 20% target\nbars: {interval}")
    return _save(fig, path)


def return_vs_lower(store: Store, path: Path) -> Path | None:
    rows = store.results
    rows = rows[(rows["disturbance"] == "none") & rows["metric"].isin(["return", "lower"])]
    if rows.empty:
        store.notes.append("return vs lower: no undisturbed return and lower rows")
        return None
    per_seed = rows.pivot_table(
        index=["env", "post", "seed"], columns="metric", values="value", aggfunc="mean"
    ).dropna()
    if per_seed.empty or not {"return", "lower"} <= set(per_seed.columns):
        store.notes.append("return vs lower: no seed with both a return and a lower dimension")
        return None
    envs = list(dict.fromkeys(per_seed.index.get_level_values("env")))
    plt = _pyplot()
    fig, axes = plt.subplots(
        1, len(envs), figsize=(5 * len(envs), 4), squeeze=False, layout="constrained"
    )
    for ax, env in zip(axes[0], envs, strict=True):
        sub = per_seed.xs(env, level="env")
        for post in POSTS:
            if post not in sub.index.get_level_values("post"):
                continue
            pts = sub.xs(post, level="post")
            ax.scatter(pts["lower"], pts["return"], color=_color(post), label=post, s=25)
        ax.set_xlabel("lower mesh dimension (seed mean)")
        ax.set_ylabel("return (seed mean)")
        ax.set_title(env)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    _suptitle(fig, "Return against lower mesh dimension: one point per seed and post-processor")
    return _save(fig, path)


def per_policy(policies: Policies, path: Path) -> Path:
    """``policies_<env>.png``: rows disturbances, columns metrics; one point per policy
    (metric on x, failure rate on y) coloured by arm, degenerate policies hollow."""
    dists, metrics = list(policies.levels), policies.metrics
    frame, hollow = policies.frame, policies.degenerate
    plt = _pyplot()
    fig, axes = plt.subplots(
        len(dists),
        len(metrics),
        figsize=(2.6 * len(metrics), 2.4 * len(dists) + 0.8),
        squeeze=False,
        layout="constrained",
    )
    for row, dist in enumerate(dists):
        for col, metric in enumerate(metrics):
            ax = axes[row][col]
            for post in dict.fromkeys(frame.index.get_level_values("post")):
                mine = frame.index.get_level_values("post") == post
                for empty in (False, True):
                    pts = frame[mine & (hollow.to_numpy() == empty)]
                    color = _color(post)
                    ax.scatter(
                        pts[metric],
                        pts[f"fail_{dist}"],
                        s=18,
                        facecolors="none" if empty else color,
                        edgecolors=color,
                        label=post if not empty and row == col == 0 else None,
                    )
            ax.set_ylim(-0.05, 1.05)
            _spread_x(ax, frame[metric])
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
            if row == len(dists) - 1:
                ax.set_xlabel(metric_label(policies, metric), fontsize=8)
            if col == 0:
                ax.set_ylabel(f"failure rate, {dist}", fontsize=8)
    axes[0][0].legend(fontsize=7)
    _suptitle(
        fig,
        f"{policies.env}: failure rate against each undisturbed metric, one point per policy\n"
        "(hollow: degenerate, it fell or stood still undisturbed)",
    )
    return _save(fig, path)


def _spread_x(ax, values: pd.Series) -> None:
    """A log x axis when a few policies sit far above the rest (a madogram of 16 beside ones
    near 1 would squash every other point against the axis); rho is about ranks either way."""
    finite = values[np.isfinite(values)]
    if len(finite) and bool((finite > 0).all()) and finite.max() > 5 * finite.median():
        ax.set_xscale("log")


def _analysed(store: Store) -> list[MeshAnalysisRow]:
    """The store's mesh analyses with numbers (read again here: its notes are kept once)."""
    before = list(store.notes)
    rows = read_mesh_analyses(store) or []
    store.notes[:] = list(dict.fromkeys([*before, *store.notes]))
    return [r for r in rows if r.error is None and r.box_size and r.cells is not None]


def _convergence_panel(ax, rows: list[MeshAnalysisRow], post: str, key: str) -> None:
    """One arm's ``key`` (cells or mesh MFPT) against box size: each seed faint, the median
    over seeds bold, boxes of a median under MIN_INFORMATIVE_CELLS cells hollow."""
    from lowdim.analysis.metastability import MIN_INFORMATIVE_CELLS

    mine = [r for r in rows if r.post == post and math.isfinite(float(getattr(r, key)))]
    for seed in sorted({r.seed for r in mine}):
        line = sorted((r for r in mine if r.seed == seed), key=lambda r: r.box_size)
        x, y = [r.box_size for r in line], [getattr(r, key) for r in line]
        ax.plot(x, y, color=_color(post), alpha=0.2, lw=0.8)
    boxes = sorted({r.box_size for r in mine})
    at = [[r for r in mine if r.box_size == b] for b in boxes]
    medians = [float(np.median([getattr(r, key) for r in group])) for group in at]
    ax.plot(boxes, medians, color=_color(post), marker="o", label=post)
    for box, median, group in zip(boxes, medians, at, strict=True):
        if np.median([r.cells for r in group]) < MIN_INFORMATIVE_CELLS:
            ax.scatter([box], [median], s=70, facecolors="white", edgecolors=_color(post), zorder=3)


def mesh_convergence(store: Store, path: Path) -> Path | None:
    """Cells and mesh MFPT against box size, one line per arm, one column per task: a mesh
    MFPT that stays put while the cells grow is converged; one read from a mesh of under
    ``MIN_INFORMATIVE_CELLS`` cells (hollow points) only restates Monte Carlo. None (with a
    note) when no task has analyses at two box sizes."""
    from lowdim.analysis.metastability import MIN_INFORMATIVE_CELLS

    rows = _analysed(store)
    sizes = {env: {r.box_size for r in rows if r.env == env} for env in {r.env for r in rows}}
    envs = [env for env in dict.fromkeys(r.env for r in rows) if len(sizes[env]) > 1]
    if not envs:
        store.notes.append(
            "mesh convergence: no task has mesh analyses at two box sizes "
            "([mesh_analysis] box_sizes = [4.0, 2.0, 1.0] draws the curve)"
        )
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(
        2, len(envs), figsize=(5 * len(envs), 6.5), squeeze=False, layout="constrained"
    )
    for column, env in enumerate(envs):
        mine = [r for r in rows if r.env == env]
        for row, (key, label) in enumerate((("cells", "cells"), ("mfpt_mesh", "mesh MFPT"))):
            ax = axes[row][column]
            for post in [p for p in POSTS if any(r.post == p for r in mine)]:
                _convergence_panel(ax, mine, post, key)
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xlabel("box size (normalised units)")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        axes[0][column].set_title(env)
        axes[0][column].legend(fontsize=8)
    _suptitle(
        fig,
        "Mesh convergence: cells and mesh MFPT against box size (median over seeds; hollow: "
        f"under {MIN_INFORMATIVE_CELLS} cells, uninformative)",
    )
    return _save(fig, path)

"""``write_report``: the whole report of one results store, written into ``DIR/report/``.

Order of work: read and check the store (:mod:`~lowdim.report.reader`; a bad store stops here
with a :class:`~lowdim.report.reader.StoreError` before anything is written), build Tables 1-4
(:mod:`~lowdim.report.tables`), the per-policy analysis (:mod:`~lowdim.report.policies`, when
the store has robustness rows), draw the figures (:mod:`~lowdim.report.figures`), render the
rollout overlay if asked and possible (:mod:`~lowdim.report.render`), then write ``index.md``
last, so an ``index.md`` on disk always belongs to a finished report. Every file is written
atomically (:mod:`lowdim._io`) and only under ``DIR/report``, a real folder of the store's (a
link in its place, or in it, is refused before anything is written).

Layout of ``DIR/report/``::

    index.md                 the report: run facts, what the numbers show, Tables 1-4, the
                             per-policy analysis, figures
    table1.csv ... table4.csv one row per cell (tables.CSV_COLUMNS)
    per_policy.csv           one row per (env, disturbance, metric, subset): Spearman rho of
                             failure rate with the metric over policies, its bootstrap
                             interval and p, the partial rho given the return
                             (policies.CSV_COLUMNS; only with robustness rows)
    learning_curves.png  mesh_sizes.png  failure_rates.png  return_vs_lower.png
    mesh_convergence.png     cells and mesh MFPT over box size (mesh analysis at 2+ sizes)
    policies_<env>.png       per-policy scatter grid (failure rate against each metric)
    rollout_<env>.png        rendered overlay (when rendering works)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from lowdim._io import atomic_write_text, safe_dir
from lowdim._text import markdown_safe
from lowdim.experiment.store import REPORT_DIR, env_folder
from lowdim.report import figures, policies
from lowdim.report.reader import Store, load_store, run_folders
from lowdim.report.summary import findings, manifest_facts, method_paragraph
from lowdim.report.tables import Table, all_tables, baseline_post

INDEX_NAME = "index.md"
PER_POLICY_NAME = "per_policy.csv"


@dataclass
class ReportResult:
    """What :func:`build_report` wrote (paths are absolute or relative as ``out`` was given)."""

    index: Path
    tables: list[Path] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)
    rendered: bool = False
    render_note: str = ""
    notes: list[str] = field(default_factory=list)


def write_report(out: Path, *, render: bool | None = None) -> Path:
    """Write the report of the store at ``out`` into ``out/report``; returns ``index.md``.

    ``render``: True or None (default) render the rollout overlay if a headless OpenGL back end
    works (the report says in one line when none does); False skips it.
    Raises :class:`~lowdim.report.reader.StoreError` when ``out`` is not a valid store.
    """
    return build_report(out, render=render).index


def _render_overlays(store: Store, report_dir: Path) -> tuple[list[Path], str]:
    from lowdim.envs.gym_env import is_gym_name
    from lowdim.report.render import render_overlay

    folders = run_folders(store)
    images: list[Path] = []
    notes: list[str] = []
    for env in store.envs:
        posts = store.posts(env)
        if "lower-mesh" not in posts or is_gym_name(env):  # a gym: id has no task model to draw
            continue
        base = baseline_post(env, posts)
        seeds = sorted(
            s
            for (e, p, s), run in folders.items()
            if e == env
            and p == base
            and (run / "policy.npz").is_file()
            and (e, "lower-mesh", s) in folders
            and (folders[(e, "lower-mesh", s)] / "policy.npz").is_file()
        )
        if not seeds:
            continue
        seed = seeds[0]
        policies = {
            base: folders[(env, base, seed)] / "policy.npz",
            "lower-mesh": folders[(env, "lower-mesh", seed)] / "policy.npz",
        }
        result = render_overlay(env, policies, report_dir, report_dir / f"rollout_{env}.png", seed)
        if result.path is None:
            return images, f"rendering is not available here ({result.note})"
        images.append(result.path)
        notes.append(result.note)
    if not images:
        return images, "nothing to render: no seed has both a baseline and a lower-mesh policy.npz"
    return images, f"{notes[0]}"


def build_report(out: Path, *, render: bool | None = None) -> ReportResult:
    """:func:`write_report`, returning everything it wrote (for ``lowdim report --json``)."""
    out = Path(out)
    store = load_store(out)  # checks that report/ holds no link, FIFO or device
    report_dir = out / REPORT_DIR
    tables = all_tables(store)
    result = ReportResult(index=report_dir / INDEX_NAME)
    safe_dir(out, report_dir)  # a real folder inside the store, not a link to elsewhere
    for table in tables:
        path = report_dir / f"{table.key}.csv"
        atomic_write_text(path, table.frame.to_csv(index=False), root=out)
        result.tables.append(path)

    table4 = next(t for t in tables if t.key == "table4")
    drawn = [
        ("Learning curves", figures.learning_curves(store, report_dir / "learning_curves.png")),
        ("Mesh size over box size", figures.mesh_sizes(store, report_dir / "mesh_sizes.png")),
        ("Failure rates", figures.failure_rates(store, table4, report_dir / "failure_rates.png")),
        (
            "Return against lower mesh dimension",
            figures.return_vs_lower(store, report_dir / "return_vs_lower.png"),
        ),
        (
            "Mesh convergence",
            figures.mesh_convergence(store, report_dir / "mesh_convergence.png"),
        ),
    ]
    result.figures = [p for _, p in drawn if p is not None]
    per_policy = _per_policy(store, out, report_dir, result)

    rendered: list[Path] = []
    if render is False:
        result.render_note = "Rendered rollouts: skipped (--no-render)."
    else:
        rendered, note = _render_overlays(store, report_dir)
        result.rendered = bool(rendered)
        result.render_note = f"Rendered rollouts: {note}."
        result.figures += rendered
    result.notes = list(store.notes)
    text = _index(store, tables, drawn, rendered, result, per_policy)
    atomic_write_text(result.index, text, root=out)
    return result


def _per_policy(store: Store, out: Path, report_dir: Path, result: ReportResult) -> str:
    """Write ``per_policy.csv`` and the scatter grids; returns the index section ("" when the
    store has no robustness rows: then there is nothing to correlate failures with)."""
    analysis = policies.analyse(store)
    if analysis is None:
        return ""
    path = report_dir / PER_POLICY_NAME
    atomic_write_text(path, analysis.table.to_csv(index=False), root=out)
    result.tables.append(path)
    images: dict[str, str] = {}
    for task in analysis.policies:
        image = figures.per_policy(task, report_dir / f"policies_{env_folder(task.env)}.png")
        result.figures.append(image)
        images[task.env] = image.name
    return policies.markdown(analysis, images)


def _index(
    store: Store,
    tables: list[Table],
    drawn: list[tuple[str, Path | None]],
    rendered: list[Path],
    result: ReportResult,
    per_policy: str = "",
) -> str:
    lines = ["# lowdim reproduce: report", ""]
    lines.append(
        "Generated by `lowdim report` from this folder's `results.csv` and `manifest.json` only "
        "(nothing re-run). Each cell: mean ± std over seeds x rollouts, as the paper prints "
        "them, with the paper's number beside it (the paper ran Gym's -v2 models). Below each "
        "table: the per-seed means, their interquartile mean (IQM), a 95% bootstrap CI over "
        "seeds, and each post-processor's difference from the baseline (identity; Hopper: "
        "madogram, as the paper) with the t interval and the t-test of one procedure (Method, "
        "below)."
    )
    lines += ["", "## The run", ""]
    lines += [f"- {fact}" for fact in manifest_facts(store.manifest)]
    seeds = store.results.groupby(["env", "post"])["seed"].nunique()
    counts = ", ".join(f"{env} {post}: {n}" for (env, post), n in seeds.items())
    lines.append(f"- seeds per (env, post): {counts}")
    lines += ["", "## What the numbers show", ""]
    said = findings(tables)
    if said:
        lines += [f"- {sentence}" for sentence in said]
    else:
        lines.append(
            "No comparison between a post-processor and its baseline can be made from "
            "this store (a post-processor or its baseline is missing)."
        )
    lines += ["", method_paragraph(), "", "## Tables", ""]
    for table in tables:
        lines.append(table.markdown)
        lines.append(f"CSV: [{table.key}.csv]({table.key}.csv)")
        lines.append("")
    if per_policy:
        lines += [per_policy, ""]
    lines += ["## Figures", ""]
    for title, path in drawn:
        if path is not None:
            lines += [f"### {title}", "", f"![{title}]({path.name})", ""]
    for path in rendered:
        env = path.stem.removeprefix("rollout_")
        lines += [f"### Rendered rollout: {env}", "", f"![{env} rollout]({path.name})", ""]
    # The render note and the notes quote file names and messages from the store: literal text.
    lines += [markdown_safe(result.render_note), ""]
    if store.notes:
        lines += ["## Left out", ""] + [f"- {markdown_safe(n)}" for n in store.notes] + [""]
    return "\n".join(lines)

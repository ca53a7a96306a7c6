"""lowdim report on a synthetic results store: files, numbers, statistics, bad stores.

The store is written here by hand (known values for 3 seeds x 2 posts x 2 rollouts, a manifest,
two tiny run folders, mesh curves), so every number in the report can be recomputed with plain
numpy and compared; nothing is trained.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats as sp_stats
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.experiment.store import RESULT_COLUMNS
from lowdim.report import StoreError, build_report, write_report
from lowdim.report import paper_numbers as paper

SEEDS = (0, 1, 2)
EPISODES = (0, 1)
POSTS = ("identity", "lower-mesh")
ENV = "HalfCheetah"
TABLE_FILES = ("table1.csv", "table2.csv", "table3.csv", "table4.csv")
FIGURE_FILES = (
    "learning_curves.png",
    "mesh_sizes.png",
    "failure_rates.png",
    "return_vs_lower.png",
)


def _value(post: str, seed: int, episode: int, metric: str, disturbance: str) -> float:
    """Known, distinct values: lower-mesh has a clearly lower 'lower' than identity."""
    base = {"return": 5000.0, "lower": 2.0, "upper": 6.0, "madogram": 1.4, "variogram": 1.7}
    shift = {"identity": 0.0, "lower-mesh": -1.0}[post]
    if metric == "failed":
        return float((seed + episode + (post == "identity")) % 2)
    scale = 1000.0 if metric == "return" else 0.1
    noise = 0.5 if disturbance == "table2" else 0.0
    return base[metric] + scale * (shift + 0.3 * seed + 0.1 * episode + noise)


def _rows() -> list[dict[str, object]]:
    rows = []
    for post in POSTS:
        for seed in SEEDS:
            for episode in EPISODES:
                for disturbance, level in (("none", 0.0), ("table2", 0.01)):
                    for metric in ("return", "lower", "upper", "madogram", "variogram"):
                        rows.append(
                            dict(
                                env=ENV,
                                post=post,
                                seed=seed,
                                episode=episode,
                                disturbance=disturbance,
                                level=level,
                                metric=metric,
                                value=_value(post, seed, episode, metric, disturbance),
                            )
                        )
                rows.append(
                    dict(
                        env=ENV,
                        post=post,
                        seed=seed,
                        episode=episode,
                        disturbance="action",
                        level=0.05,
                        metric="failed",
                        value=_value(post, seed, episode, "failed", "action"),
                    )
                )
    return rows


def _write_csv(path: Path, rows: list[dict[str, object]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(RESULT_COLUMNS))
        writer.writeheader()
        writer.writerows(rows)


def make_store(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    _write_csv(root / "results.csv", _rows())
    manifest = {
        "lowdim_version": "0.0-test",
        "config": {},
        "profile": {"name": "paper"},
        "libraries": {"numpy": np.__version__},
        "cpu": {"model": "Test CPU", "cores": 2, "machine": "x86_64"},
        "wall_s": {"train": 10.0, "evaluate": 5.0, "robustness": 2.0, "total": 17.0},
        "env_steps": {"train": 100000, "evaluate": 50000, "robustness": 20000},
        "robustness": {
            ENV: {
                "action": {
                    "level": 0.05,
                    "baseline_failure_rate": 0.5,
                    "probes": [[0.05, 0.5]],
                    "target": 0.2,
                    "tolerance": 0.05,
                    "converged": True,
                    "baseline_post": "identity",
                    "paper_level": 0.05,
                }
            }
        },
        "complete": True,
    }
    (root / "manifest.json").write_text(json.dumps(manifest))
    for post in POSTS:
        for seed in SEEDS[:1]:
            run = root / "runs" / ENV / post / f"seed{seed}"
            run.mkdir(parents=True)
            epochs = np.arange(4)
            pd.DataFrame(
                {
                    "epoch": epochs,
                    "timesteps": (epochs + 1) * 1000,
                    "return_mean": 100.0 * epochs,
                    "post_return_mean": 50.0 * epochs,
                }
            ).to_csv(run / "metrics.csv", index=False)
            init = None if post == "identity" else str(root / "runs" / ENV / "identity" / "seed0")
            (run / "config.json").write_text(json.dumps({"init": init}))
            ev = root / "evals" / ENV / post / f"seed{seed}"
            ev.mkdir(parents=True)
            box = 1e-2 * 1.5 ** np.arange(-6, 12)
            dim = 2.0 if post == "identity" else 1.0
            sizes = np.clip(np.round(1000 * (box / box[0]) ** (-dim)), 1, 1000)
            np.savez(
                ev / "mesh_curves.npz",
                box_sizes=box,
                mesh_sizes=np.stack([sizes, sizes]).astype(np.int64),
                n_states=np.array([1000, 1000]),
            )
    return root


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = make_store(tmp_path_factory.mktemp("store") / "out")
    write_report(root, render=False)
    return root


def test_every_table_and_figure_is_written(store: Path) -> None:
    report = store / "report"
    assert (report / "index.md").is_file()
    for name in TABLE_FILES + FIGURE_FILES:
        assert (report / name).is_file(), name
        assert (report / name).stat().st_size > 0
    for name in FIGURE_FILES:
        assert (report / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {p.name for p in store.iterdir()} == {
        "report",
        "results.csv",
        "manifest.json",
        "runs",
        "evals",
    }


def _expected(disturbance: str, post: str, metric: str) -> tuple[float, float, np.ndarray]:
    """Mean, std over seeds x rollouts and per-seed means, recomputed with plain numpy."""
    values = np.array([[_value(post, s, e, metric, disturbance) for e in EPISODES] for s in SEEDS])
    return values.mean(), values.std(), values.mean(axis=1)


@pytest.mark.parametrize("key,disturbance", [("table1", "none"), ("table2", "table2")])
def test_table_numbers_equal_a_recomputation(store: Path, key: str, disturbance: str) -> None:
    frame = pd.read_csv(store / "report" / f"{key}.csv")
    assert set(frame["post"]) == set(POSTS)
    for metric in ("lower", "upper", "return"):
        base_seed = _expected(disturbance, "identity", metric)[2]
        for post in POSTS:
            row = frame[(frame["post"] == post) & (frame["metric"] == metric)].iloc[0]
            mean, std, per_seed = _expected(disturbance, post, metric)
            assert row["mean"] == pytest.approx(mean, rel=1e-12)
            assert row["std"] == pytest.approx(std, rel=1e-12)
            got = np.array([float(v) for v in row["per_seed"].split()])
            np.testing.assert_allclose(got, per_seed, rtol=1e-12)
            assert row["ci_low"] <= per_seed.mean() <= row["ci_high"]
            if post == "identity":
                assert row["test_note"] == "baseline"
            else:
                # the same seeds in both: the paired t-test (and its interval), undefined
                # where every seed moves by the same amount (this store's shifts)
                assert row["test_method"] == "paired t on per-seed differences"
                d = per_seed - base_seed
                if np.ptp(d) <= 1e-12 * np.abs(np.r_[per_seed, base_seed]).max():
                    assert np.isnan(row["p_value"]) and np.isnan(row["diff_ci_low"])
                    assert row["test_note"] == "n/a (the per-seed differences do not vary)"
                else:
                    result = sp_stats.ttest_rel(per_seed, base_seed)
                    assert row["p_value"] == pytest.approx(result.pvalue, rel=1e-9)
                    ci = result.confidence_interval()
                    assert row["diff_ci_low"] == pytest.approx(ci.low, rel=1e-9)
                    assert row["diff_ci_high"] == pytest.approx(ci.high, rel=1e-9)
                    assert row["p_holm"] >= row["p_value"]
            cell = paper.paper_cell(
                paper.TABLE1 if key == "table1" else paper.TABLE2, ENV, post, metric
            )
            assert row["paper_mean"] == pytest.approx(cell[0])
            assert row["paper_std"] == pytest.approx(cell[1])


def test_table3_and_table4(store: Path) -> None:
    t3 = pd.read_csv(store / "report" / "table3.csv")
    row = t3[(t3["post"] == "identity") & (t3["metric"] == "madogram")].iloc[0]
    assert row["mean"] == pytest.approx(_expected("none", "identity", "madogram")[0])
    assert row["paper_mean"] == pytest.approx(1.42)
    t4 = pd.read_csv(store / "report" / "table4.csv")
    assert set(t4["level_kind"]) == {"calibrated"}  # calibrated == paper level: one row each
    for post in POSTS:
        row = t4[t4["post"] == post].iloc[0]
        mean, _, per_seed = _expected("action", post, "failed")
        assert row["mean"] == pytest.approx(mean)
        np.testing.assert_allclose([float(v) for v in row["per_seed"].split()], per_seed)
    assert t4.loc[t4["post"] == "identity", "paper_mean"].iloc[0] == pytest.approx(0.24)
    assert t4.loc[t4["post"] == "lower-mesh", "paper_mean"].iloc[0] == pytest.approx(0.05)


def test_index_shows_ours_beside_the_papers(store: Path) -> None:
    text = (store / "report" / "index.md").read_text()
    mean, std, _ = _expected("none", "identity", "lower")
    assert f"{mean:.2f} ± {std:.2f} (paper 2.31 ± 0.71)" in text
    assert "(paper 0.66 ± 0.51)" in text  # lower-mesh's lower mesh dim. in the paper
    assert "lower-mesh lowers HalfCheetah's lower mesh dimension from" in text
    assert "profile: paper" in text and "Test CPU" in text
    assert "env-steps/s" in text
    assert text.count("Rendered rollouts: skipped (--no-render).") == 1


def test_few_seeds_say_na(tmp_path: Path) -> None:
    root = make_store(tmp_path / "out")
    table = pd.read_csv(root / "results.csv")
    table[table["seed"] < 2].to_csv(root / "results.csv", index=False)  # 2 seeds
    build_report(root, render=False)
    frame = pd.read_csv(root / "report" / "table1.csv")
    assert frame["ci_low"].isna().all()
    assert frame["ci_note"].str.startswith("n/a").all()
    assert "n/a (2 seeds)" in (root / "report" / "index.md").read_text()


def test_cli_json_and_no_render(store: Path) -> None:
    result = CliRunner().invoke(app, ["report", str(store), "--no-render", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["index"].endswith("report/index.md")
    # and the per-policy analysis's CSV (the store has robustness rows)
    assert [Path(p).name for p in data["tables"]] == [*TABLE_FILES, "per_policy.csv"]
    assert {Path(p).name for p in data["figures"]} == {*FIGURE_FILES, f"policies_{ENV}.png"}
    assert data["rendered"] is False


def test_unavailable_rendering_is_one_line(tmp_path: Path, monkeypatch) -> None:
    root = make_store(tmp_path / "out")
    for post in POSTS:  # policies exist, but no OpenGL back end works
        (root / "runs" / ENV / post / "seed0" / "policy.npz").write_bytes(b"")
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    result = build_report(root)
    assert result.rendered is False
    lines = [
        ln
        for ln in (root / "report" / "index.md").read_text().splitlines()
        if ln.startswith("Rendered rollouts:")
    ]
    assert len(lines) == 1 and "not available" in lines[0]
    assert all((root / "report" / n).is_file() for n in TABLE_FILES + FIGURE_FILES)
    assert not list((root / "report").glob(".render.*"))


def _cli_error(root: Path) -> str:
    result = CliRunner().invoke(app, ["report", str(root)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), result.stderr
    assert not (root / "report").exists()
    return lines[0]


def test_not_a_store(tmp_path: Path) -> None:
    assert "not a reproduce store" in _cli_error(tmp_path)
    assert "not a folder" in _cli_error(tmp_path / "missing")


def _damaged(tmp_path: Path, edit) -> str:
    root = make_store(tmp_path / "out")
    path = root / "results.csv"
    table = pd.read_csv(path, dtype=str)
    edit(table, path)
    return _cli_error(root)


def test_damaged_results(tmp_path: Path) -> None:
    def wrong_columns(t, p):
        t.rename(columns={"value": "val"}).to_csv(p, index=False)

    def text_value(t, p):
        t.loc[3, "value"] = "abc"
        t.to_csv(p, index=False)

    def unknown_metric(t, p):
        t.loc[5, "metric"] = "<script>"
        t.to_csv(p, index=False)

    def infinite(t, p):
        t.loc[2, "value"] = "inf"
        t.to_csv(p, index=False)

    def bad_seed(t, p):
        t.loc[0, "seed"] = "1.5"
        t.to_csv(p, index=False)

    assert "columns" in _damaged(tmp_path / "a", wrong_columns)
    assert "row 5" in _damaged(tmp_path / "b", text_value)
    assert "metric" in _damaged(tmp_path / "c", unknown_metric)
    assert "finite" in _damaged(tmp_path / "d", infinite)

    def huge_seed(t, p):
        t.loc[0, "seed"] = "9" * 30
        t.to_csv(p, index=False)

    def extra_field(t, p):
        t.to_csv(p, index=False)
        with p.open("a") as f:
            f.write("HalfCheetah,identity,0,0,none,0,return,1,9\n")

    assert "seed" in _damaged(tmp_path / "e", bad_seed)
    assert "seed" in _damaged(tmp_path / "f", huge_seed)
    assert "fields" in _damaged(tmp_path / "g", extra_field)


def test_huge_and_non_json(tmp_path: Path, monkeypatch) -> None:
    from lowdim.report import reader

    root = make_store(tmp_path / "out")
    monkeypatch.setattr(reader, "MAX_RESULTS_BYTES", 100)
    assert "MiB" in _cli_error(root)
    monkeypatch.undo()
    (root / "manifest.json").write_text("{not json")
    assert "JSON" in _cli_error(root)
    with pytest.raises(StoreError):
        write_report(root)


def _rendering_works() -> bool:
    code = (
        "import os; os.environ.setdefault('MUJOCO_GL', 'egl'); import mujoco; "
        "m = mujoco.MjModel.from_xml_string('<mujoco/>'); r = mujoco.Renderer(m, 8, 8); "
        "r.update_scene(mujoco.MjData(m)); r.render(); r.close()"
    )
    try:
        return (
            subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60).returncode
            == 0
        )
    except (OSError, subprocess.TimeoutExpired):
        return False


@pytest.mark.jitter
@pytest.mark.slow
@pytest.mark.skipif(not _rendering_works(), reason="no headless OpenGL (MUJOCO_GL=egl) here")
def test_rendered_overlay_of_a_relative_store(tmp_path: Path, monkeypatch) -> None:
    """The overlay is rendered, also for a store named relative to the caller's folder (the
    demo's ``--out demo-output``), though the render child runs in the report folder."""
    from lowdim.policy import LinearPolicy

    root = make_store(tmp_path / "out")
    for post in POSTS:
        policy = LinearPolicy.zeros(17, 6, env=ENV)
        policy.b[:] = 0.5 if post == "identity" else -0.5
        policy.save(root / "runs" / ENV / post / "seed0" / "policy.npz")
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, ["report", "out", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.stdout)
    assert data["rendered"] is True, data
    assert (root / "report" / f"rollout_{ENV}.png").read_bytes()[:4] == b"\x89PNG"
    index = (root / "report" / "index.md").read_text()
    assert "Rendered rollouts: rendered with MUJOCO_GL=" in index


def test_mesh_figure_fits_equal_mesh_dimension(tmp_path: Path) -> None:
    """Curves saved as reproduce saves them (box sizes: the union of every episode's search)
    give back each episode's own Algorithm 2 result."""
    from lowdim.dims import mesh_dimension, mesh_sizes
    from lowdim.report.figures import _curve_for
    from lowdim.report.reader import load_store

    root = make_store(tmp_path / "out")
    rng = np.random.default_rng(3)
    t = np.arange(600) * 0.05
    trajectories = [
        np.c_[np.sin(t), np.cos(2 * t)] + 0.01 * rng.standard_normal((600, 2)),
        rng.standard_normal((400, 3)),  # a wider search: extends the shared grid both ways
    ]
    fits = [mesh_dimension(x) for x in trajectories]
    box = np.unique(np.concatenate([f.box_sizes for f in fits]))
    counts = np.stack([mesh_sizes(x, box) for x in trajectories])
    np.savez(
        root / "evals" / ENV / "identity" / "seed0" / "mesh_curves.npz",
        box_sizes=box,
        mesh_sizes=counts,
        n_states=np.array([len(x) for x in trajectories]),
    )
    fit = _curve_for(load_store(root), ENV, "identity", 0)
    assert fit is not None
    assert fit.lower == pytest.approx(fits[0].lower, rel=1e-12)
    assert fit.upper == pytest.approx(fits[0].upper, rel=1e-12)
    np.testing.assert_array_equal(fit.mesh_sizes, fits[0].mesh_sizes)


def test_continued_runs_follow_their_parent(tmp_path: Path) -> None:
    from lowdim.report.figures import _parent_last_epoch
    from lowdim.report.reader import load_store

    root = make_store(tmp_path / "out")
    store = load_store(root)
    assert _parent_last_epoch(store, root / "runs" / ENV / "identity" / "seed0") is None
    assert _parent_last_epoch(store, root / "runs" / ENV / "lower-mesh" / "seed0") == 3


def test_every_figure_title_fits_inside_its_figure(tmp_path: Path, monkeypatch) -> None:
    """A one-task store gives the narrowest figures: no title may run past an edge."""
    from lowdim.report import figures

    root = make_store(tmp_path / "out")
    checked = []
    save = figures._save

    def checking_save(fig, path):
        renderer = fig.canvas.get_renderer()
        fig.canvas.draw()
        box = fig._suptitle.get_window_extent(renderer)
        assert box.x0 >= 0 and box.x1 <= fig.bbox.width, (path.name, box, fig.bbox)
        assert box.y1 <= fig.bbox.height, (path.name, box)
        checked.append(path.name)
        return save(fig, path)

    monkeypatch.setattr(figures, "_save", checking_save)
    write_report(root, render=False)
    assert set(checked) == {*FIGURE_FILES, f"policies_{ENV}.png"}


def test_captions_say_how_to_read_each_estimator_and_table6_needs_its_metrics(tmp_path):
    """Tables 1-3 carry the validation suite's findings in their captions; Table 6 (the
    correlation and MLE dimensions) appears only in a store that measured them, with no
    paper column (the paper has no such numbers)."""
    from lowdim.report.reader import load_store
    from lowdim.report.tables import all_tables

    root = make_store(tmp_path / "old")
    tables = {t.key: t for t in all_tables(load_store(root))}
    assert "table6" not in tables
    assert "+1.85 on a 2-torus" in tables["table1"].markdown
    assert "roughness of the time series" in tables["table3"].markdown
    rows = _rows()
    for row in [r for r in rows if r["metric"] == "lower" and r["disturbance"] == "none"]:
        for metric, offset in (("correlation", 0.1), ("mle", 0.2)):
            rows.append({**row, "metric": metric, "value": float(row["value"]) + offset})
    new = make_store(tmp_path / "new")
    _write_csv(new / "results.csv", rows)
    table6 = {t.key: t for t in all_tables(load_store(new))}["table6"]
    assert set(table6.frame["metric"]) == {"correlation", "mle", "lower", "return"}
    assert set(table6.frame["post"]) == {"identity", "lower-mesh"}
    assert "(paper" not in table6.markdown and "Grassberger-Procaccia" in table6.markdown

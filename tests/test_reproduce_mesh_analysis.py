"""The optional mesh-analysis stage of ``lowdim reproduce`` and the report's Table 5 (issue 11
item 2): what the store holds is what ``lowdim.analysis.mesh_mfpt`` gives for the run's policy,
the report tabulates exactly that, and a resumed reproduce skips finished analyses."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from lowdim.analysis import mesh_mfpt
from lowdim.experiment import store
from lowdim.policy import load_policy
from lowdim.report.tables import _fmt_steps
from lowdim.report.writer import build_report

pytestmark = pytest.mark.slow

# Shipped identity policies (seeds 0, 1) keep a gait; a 1-epoch lower-mesh continuation may or
# may not, and a refused policy is stored as an error: both paths are covered.
TINY = """
envs = ["HalfCheetah"]
posts = ["identity", "lower-mesh"]
seeds = [0, 1]
[profile]
name = "paper"
failure = "final-x"
[ars]
directions = 2
top = 1
rollout_steps = 80
transient = 20
[train]
scratch_epochs = 2
mesh_epochs = 1
shipped_identity = true
checkpoint_every = 1
[evaluation]
episodes = 1
steps = 150
return_steps = 150
transient = 20
table2 = false
[robustness]
disturbances = []
[mesh_analysis]
enabled = true
box_sizes = [1.4]
pushes = 2
max_cells = 50
samples_per_cell = 1
refine_rounds = 2
mc_episodes = 5
mc_max_steps = 50
"""
POSTS = ("identity", "lower-mesh")
SEEDS = (0, 1)


def _reproduce(config: Path, out: Path) -> dict:
    command = [sys.executable, "-m", "lowdim.cli", "reproduce", "--config", str(config)]
    command += ["--out", str(out), "--json", "--no-progress", "--no-report"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("mesh-analysis")
    config = root / "tiny.toml"
    config.write_text(TINY)
    out = root / "store"
    summary = _reproduce(config, out)
    return config, out, summary


def _file(out: Path, post: str, seed: int) -> dict:
    content = store.read_mesh_analysis(store.mesh_analysis_path(out, "HalfCheetah", post, seed))
    assert content is not None
    return content


@pytest.mark.jitter
def test_stored_numbers_are_mesh_mfpt_of_the_runs_policy(tiny):
    _, out, summary = tiny
    assert summary["mesh_analysis_tasks"] == 4
    analysed = 0
    for post in POSTS:
        for seed in SEEDS:
            content = _file(out, post, seed)
            assert content["task"] == ["mesh_analysis", "HalfCheetah", post, seed]
            policy = load_policy(store.run_dir(out, "HalfCheetah", post, seed) / "policy.npz")
            if content["error"] is not None:
                with pytest.raises(ValueError) as refused:
                    mesh_mfpt(
                        policy, "HalfCheetah", 1.4, pushes=2, max_cells=50, samples_per_cell=1,
                        refine_rounds=2,
                    )  # fmt: skip
                assert " ".join(str(refused.value).split()) == content["error"]
                assert content["meshes"] == [] and content["monte_carlo"] is None
                continue
            analysed += 1
            cells, mfpt = mesh_mfpt(
                policy, "HalfCheetah", 1.4, pushes=2, max_cells=50, samples_per_cell=1,
                refine_rounds=2,
            )  # fmt: skip
            (mesh,) = content["meshes"]
            assert mesh["box_size"] == 1.4 and mesh["cells"] == cells
            assert mesh["mfpt_mesh"] == (mfpt if math.isfinite(mfpt) else None)
            assert mesh["capped"] is (cells >= 50)
            mc = content["monte_carlo"]
            assert mc["episodes"] == 5 and mc["max_steps"] == 50 and len(mc["ci"]) == 2
            assert mc["se"] is None or 0 <= mc["se"] < mc["mean"]
            assert content["samples_per_cell"] == 1 and content["refine_rounds"] == 2
            assert content["magnitude"] == 150.0  # HalfCheetah's default push
            # the undisturbed run (4 x 1000 steps) and at least one section step per seed state
            assert content["env_steps"] > 4000
    assert analysed >= 2  # the shipped identity policies at least
    manifest = json.loads((out / store.MANIFEST_NAME).read_text())
    assert manifest["env_steps"]["mesh_analysis"] == sum(
        _file(out, p, s)["env_steps"] for p in POSTS for s in SEEDS
    )


@pytest.mark.jitter
def test_report_has_table5_with_the_stored_numbers(tiny):
    _, out, _ = tiny
    result = build_report(out, render=False)
    assert out / "report" / "table5.csv" in result.tables
    frame = pd.read_csv(out / "report" / "table5.csv", keep_default_na=False)
    index = (out / "report" / "index.md").read_text()
    assert "Table 5 (beyond the paper): mesh-based metastability" in index
    row = frame[frame["post"] == "identity"].iloc[0]
    assert row["baseline"] == "identity" and row["box_size"] == 1.4
    contents = [_file(out, "identity", s) for s in SEEDS]
    cells = [c["meshes"][0]["cells"] for c in contents]
    assert row["cells_per_seed"] == " ".join(str(c) for c in cells)
    assert float(row["cells_mean"]) == pytest.approx(sum(cells) / len(cells))
    assert f"s0: {'≥' if contents[0]['meshes'][0]['capped'] else ''}{cells[0]}" in index
    if (frame["post"] == "lower-mesh").any():  # 2 seeds: the comparison is n/a
        mesh_row = frame[frame["post"] == "lower-mesh"].iloc[0]
        assert mesh_row["cells_test_note"].startswith("n/a")
        assert "fewer cells: n/a" in index


@pytest.mark.jitter
def test_report_without_the_stage_leaves_table5_out_with_a_note(tiny, tmp_path):
    _, out, _ = tiny
    copy = tmp_path / "store"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report"))
    shutil.rmtree(copy / store.MESH_ANALYSIS_DIR)
    result = build_report(copy, render=False)
    assert not (copy / "report" / "table5.csv").exists()
    assert any(n.startswith("Table 5") for n in result.notes)
    assert "## Left out" in (copy / "report" / "index.md").read_text()


@pytest.mark.jitter
def test_resume_skips_finished_analyses(tiny):
    config, out, _ = tiny
    paths = {
        (p, s): store.mesh_analysis_path(out, "HalfCheetah", p, s) for p in POSTS for s in SEEDS
    }
    before = {k: (p.stat().st_mtime_ns, p.read_text()) for k, p in paths.items()}
    gone = ("identity", 1)
    paths[gone].unlink()
    _reproduce(config, out)
    for key, path in paths.items():
        if key == gone:  # redone: the same numbers (the analysis is deterministic)
            assert _numbers(json.loads(path.read_text())) == _numbers(json.loads(before[key][1]))
        else:
            assert path.stat().st_mtime_ns == before[key][0], key  # not redone


@pytest.mark.jitter
@pytest.mark.parametrize("key", ["refine_rounds", "min_failures"])
def test_a_file_from_before_the_refined_mesh_is_redone(tiny, key):
    """A mesh-analysis file without refine_rounds was made by the first-arrival method, one
    without min_failures without the rounds it adds; a continued store redoes it rather than
    mix methods in one Table 5."""
    config, out, _ = tiny
    path = store.mesh_analysis_path(out, "HalfCheetah", POSTS[0], SEEDS[0])
    content = json.loads(path.read_text())
    old = {k: v for k, v in content.items() if k != key}
    path.write_text(json.dumps(old))
    _reproduce(config, out)
    redone = json.loads(path.read_text())
    assert key in redone and _numbers(redone) == _numbers(content)


def _numbers(value):
    """``value`` without its wall times."""
    if isinstance(value, dict):
        return {k: _numbers(v) for k, v in value.items() if k != "wall_s"}
    if isinstance(value, list):
        return [_numbers(v) for v in value]
    return value


@pytest.mark.jitter
def test_table5_names_samples_per_cell_and_refuses_a_bad_one(tiny, tmp_path):
    _, out, _ = tiny
    copy = tmp_path / "store"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report"))
    for post in POSTS:
        for seed in SEEDS:
            path = store.mesh_analysis_path(copy, "HalfCheetah", post, seed)
            content = json.loads(path.read_text())
            content["samples_per_cell"] = "many" if (post, seed) == ("lower-mesh", 1) else 4
            if (post, seed) == ("identity", 1):  # a store resumed after a default changed
                content["magnitude"] = 70.0
            path.write_text(json.dumps(content))
    result = build_report(copy, render=False)
    index = (copy / "report" / "index.md").read_text()
    assert (
        "averaged over its states (4 a cell on average), drawn by how often the chain itself visits"
        in index
    )
    assert any("seed1.json left out: samples_per_cell" in n for n in result.notes), result.notes
    assert "HalfCheetah: the files mix push magnitudes (N) (70, 150)" in index


@pytest.mark.jitter
def test_stored_meshes_say_what_their_mfpt_rests_on(tiny):
    _, out, _ = tiny
    for post in POSTS:
        for seed in SEEDS:
            content = _file(out, post, seed)
            assert content["min_failures"] == 50 and content["max_transitions"] == 400_000
            for mesh in content["meshes"]:
                assert mesh["rounds"] >= content["refine_rounds"]
                assert mesh["resolved"] is (mesh["coverage"] >= 50)
                # covered: at most every transition made over the MFPT; none if it is infinite
                mfpt = mesh["mfpt_mesh"]
                most = 0.0 if mfpt is None else mesh["transitions"] / mfpt
                assert 0 <= mesh["coverage"] <= most * (1 + 1e-12)
                assert mesh["transitions"] >= mesh["samples"] * 2  # every sample, both pushes


@pytest.mark.jitter
def test_table5_marks_an_unresolved_mesh_and_refuses_a_bad_flag(tiny, tmp_path):
    _, out, _ = tiny
    copy = tmp_path / "store"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report"))
    analysed = [
        (p, s) for p in POSTS for s in SEEDS if _file(out, p, s)["meshes"]
    ]  # the shipped identity policies at least
    flags = {analysed[0]: False, analysed[1]: "no"}
    for (post, seed), flag in flags.items():
        path = store.mesh_analysis_path(copy, "HalfCheetah", post, seed)
        content = json.loads(path.read_text())
        content["meshes"][0]["resolved"] = flag
        path.write_text(json.dumps(content))
    result = build_report(copy, render=False)
    (post, seed), (bad_post, bad_seed) = analysed[:2]
    # seeds as text: a column holding one seed alone would otherwise read as a number
    frame = pd.read_csv(
        copy / "report" / "table5.csv", keep_default_na=False, dtype={"unresolved_seeds": str}
    )
    row = frame[frame["post"] == post].iloc[0]
    assert row["unresolved_seeds"] == str(seed)
    index = (copy / "report" / "index.md").read_text()
    (mesh,) = json.loads(store.mesh_analysis_path(copy, "HalfCheetah", post, seed).read_text())[
        "meshes"
    ]
    value = math.inf if mesh["mfpt_mesh"] is None else mesh["mfpt_mesh"]
    shown = f"{'≥' if mesh['capped'] else ''}{_fmt_steps(value)}?"
    assert f"s{seed}: {shown}" in index and "?: unresolved" in index
    where = f"{bad_post}/seed{bad_seed}.json left out: resolved is not true or false"
    assert any(where in n for n in result.notes), result.notes


@pytest.mark.jitter
def test_a_refused_policy_keeps_its_samples_per_cell():
    from lowdim.report.reader import _mesh_analysis_rows

    content = {
        "env": "Walker2d", "post": "identity", "seed": 0, "pushes": 8, "magnitude": 700.0,
        "samples_per_cell": 8, "error": "falls", "meshes": [], "monte_carlo": None,
    }  # fmt: skip
    (row,) = _mesh_analysis_rows(content, "Walker2d", "identity", 0)
    assert row.error == "falls" and row.samples_per_cell == 8


@pytest.mark.jitter
def test_the_stage_meshes_on_a_time_section_when_asked(tiny, tmp_path):
    # the measured file equals mesh_mfpt with section="time" on the run's policy
    from lowdim.experiment.config import parse_config
    from lowdim.experiment.stages import MeshAnalysisTask
    from lowdim.experiment.store import Store

    config_path, out, _ = tiny
    timed = '[mesh_analysis]\nsection = "time"\nsection_steps = 10\n'
    text = config_path.read_text().replace("[mesh_analysis]\n", timed)
    config = parse_config(text)
    run = store.run_dir(out, "HalfCheetah", "identity", 0)
    at = Store(tmp_path / "store", config)  # the shared store keeps its own file
    shutil.copytree(run, store.run_dir(at.root, "HalfCheetah", "identity", 0))
    task = MeshAnalysisTask("HalfCheetah", "identity", 0)
    task.run(at)
    measured = json.loads(task.path(at).read_text())
    assert measured["section"] == "time 10" and measured["error"] is None
    policy = load_policy(store.run_dir(out, "HalfCheetah", "identity", 0) / "policy.npz")
    cells, mfpt = mesh_mfpt(
        policy, "HalfCheetah", 1.4, pushes=2, max_cells=50, samples_per_cell=1,
        refine_rounds=2, section="time", section_steps=10,
    )  # fmt: skip
    assert measured["meshes"][0]["cells"] == cells
    assert measured["meshes"][0]["mfpt_mesh"] == (mfpt if math.isfinite(mfpt) else None)


@pytest.mark.jitter
def test_table5_says_the_unit_of_a_time_section_and_notes_mixed_sections(tiny, tmp_path):
    _, out, _ = tiny
    copy = tmp_path / "store"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("report"))
    sections = {("identity", 0): "time 10", ("identity", 1): "time 10",
                ("lower-mesh", 0): "gait", ("lower-mesh", 1): "apex"}  # fmt: skip
    for (post, seed), section in sections.items():
        path = store.mesh_analysis_path(copy, "HalfCheetah", post, seed)
        content = json.loads(path.read_text())
        content["section"] = section
        path.write_text(json.dumps(content))
    result = build_report(copy, render=False)
    index = (copy / "report" / "index.md").read_text()
    assert "expected section steps of 10 control steps (a time section) to failure" in index
    assert "HalfCheetah: the files mix sections (gait, time 10)" in index
    assert any("seed1.json left out: section is 'apex'" in n for n in result.notes), result.notes


@pytest.mark.jitter
def test_the_stage_defaults_are_mesh_analysis_defaults():
    # Table 5 meshes at lowdim mesh-analysis's own defaults unless the config says otherwise
    from lowdim.analysis import ENV_DEFAULTS
    from lowdim.experiment import config as cfg

    ma = cfg.MeshAnalysisSettings()
    assert ma.samples_per_cell is None and ma.refine_rounds is None and ma.magnitude is None
    assert {d.box_size for d in ENV_DEFAULTS.values()} == set(ma.box_sizes)
    assert "refine_rounds" not in ma.to_dict() and "samples_per_cell" not in ma.to_dict()
    parsed = cfg.parse_config(TINY).mesh_analysis
    assert parsed.refine_rounds == 2 and parsed.to_dict()["refine_rounds"] == 2
    with pytest.raises(cfg.ConfigError, match="refine_rounds"):
        cfg.parse_config(TINY.replace("refine_rounds = 2", "refine_rounds = -1"))


@pytest.mark.jitter
def test_the_report_draws_mesh_convergence_and_flags_uninformative_meshes(tiny, tmp_path):
    """Meshes at two box sizes give the convergence figure; a mesh of under 10 cells is marked
    uninformative in Table 5 (its MFPT restates Monte Carlo by construction)."""
    import shutil

    from lowdim.analysis.metastability import MIN_INFORMATIVE_CELLS

    _, out, _ = tiny
    copy = tmp_path / "store"
    shutil.copytree(out, copy)
    for path in (copy / store.MESH_ANALYSIS_DIR).rglob("seed*.json"):
        content = json.loads(path.read_text())
        coarse = dict(content["meshes"][0], box_size=2.8, cells=1, capped=False)
        content["meshes"].append(coarse)
        path.write_text(json.dumps(content))
    result = build_report(copy, render=False)
    assert copy / "report" / "mesh_convergence.png" in result.figures
    assert (copy / "report" / "mesh_convergence.png").read_bytes()[:4] == b"\x89PNG"
    frame = pd.read_csv(copy / "report" / "table5.csv", keep_default_na=False)
    coarse_rows = frame[frame["box_size"] == 2.8]
    assert not coarse_rows.empty
    assert all(r == "0 1" for r in coarse_rows["uninformative_seeds"])
    fine = frame[frame["box_size"] == 1.4]
    cells = {str(s) for s in fine["cells_per_seed"]}
    flagged = any(int(c) < MIN_INFORMATIVE_CELLS for text in cells for c in text.split())
    assert (fine["uninformative_seeds"] != "").any() == flagged
    assert "uninformative mesh" in (copy / "report" / "index.md").read_text()
    # one box size: no convergence figure, a note instead
    assert (
        build_report(out, render=False).figures.count(out / "report" / "mesh_convergence.png") == 0
    )

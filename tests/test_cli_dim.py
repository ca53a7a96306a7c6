"""``lowdim dim`` and ``lowdim bench meshdim`` from the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.dims import correlation_dimension, madogram, mesh_dimension, mle_dimension, variogram

runner = CliRunner()


def run(*args):
    return runner.invoke(app, [str(a) for a in args])


@pytest.fixture
def circle_states():
    angle = np.linspace(0, 40 * np.pi, 3000)
    return np.c_[np.cos(angle), np.sin(angle), 0.01 * np.sin(7.1 * angle)] * [1.0, 2.0, 1.0]


def test_dim_json_matches_the_library(tmp_path, circle_states):
    path = tmp_path / "traj.npy"
    np.save(path, circle_states)
    result = run("dim", path, "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    expected = mesh_dimension(circle_states)
    assert out["lower"] == expected.lower and out["upper"] == expected.upper
    assert out["madogram"] == madogram(circle_states)
    assert out["variogram"] == variogram(circle_states)
    assert out["correlation"] == correlation_dimension(circle_states)
    assert out["mle"] == mle_dimension(circle_states)
    assert 0.9 < out["correlation"] < 1.2  # a closed curve (with a 1% ripple)
    assert out["n_states"] == 3000 and out["n_dims"] == 3
    assert out["mesh_sizes"] == expected.mesh_sizes.tolist()
    assert out["box_sizes"] == expected.box_sizes.tolist()


def test_csv_with_header_equals_npy_and_options_apply(tmp_path, circle_states):
    csv = tmp_path / "traj.csv"
    np.savetxt(csv, circle_states, delimiter=",", header="x,y,z", comments="", fmt="%.17g")
    out = json.loads(run("dim", csv, "--json", "--skip", 100, "--normalize").stdout)
    states = circle_states[100:]
    states = (states - states.mean(axis=0)) / states.std(axis=0)
    assert out["n_states"] == 2900
    assert out["lower"] == pytest.approx(mesh_dimension(states).lower, abs=1e-12)
    assert out["madogram"] == pytest.approx(madogram(states), abs=1e-12)
    authors = json.loads(run("dim", csv, "--json", "--variation-norm", "authors").stdout)
    assert authors["variogram"] == pytest.approx(variogram(circle_states, norm="authors"))


def test_human_table_and_plot(tmp_path, circle_states):
    path = tmp_path / "traj.npy"
    np.save(path, circle_states)
    plot = tmp_path / "figs" / "mesh.png"
    result = run("dim", path, "--plot", plot)
    assert result.exit_code == 0, result.output
    assert "lower" in result.stdout and "variogram" in result.stdout
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(plot.parent.glob(".*tmp"))  # written atomically, nothing left behind


def test_standing_still_file_is_fine(tmp_path):
    path = tmp_path / "still.npy"
    np.save(path, np.full((50, 4), 2.0))
    out = json.loads(run("dim", path, "--json").stdout)
    assert out["lower"] == 0.0 and out["upper"] == 0.0 and out["madogram"] == 1.0


def _bad_files(tmp_path):
    nan = np.ones((20, 2))
    nan[3, 0] = np.nan
    files = {
        "nan.npy": nan,
        "inf.npy": np.full((20, 2), np.inf),
        "empty.npy": np.empty((0, 2)),
        "one.npy": np.ones((1, 2)),
        "cube.npy": np.ones((4, 4, 4)),
        "strings.npy": np.array([["a", "b"]] * 5),
    }
    for name, array in files.items():
        np.save(tmp_path / name, array)
    (tmp_path / "garbage.npy").write_bytes(b"this is not a numpy file")
    (tmp_path / "words.csv").write_text("a,b\nc,d\ne,f\n")
    (tmp_path / "ragged.csv").write_text("1,2\n3\n4,5\n")
    (tmp_path / "blank.csv").write_text("")
    (tmp_path / "traj.txt").write_text("1,2\n")
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00\x81" * 10)
    return [*files, "garbage.npy", "words.csv", "ragged.csv", "blank.csv", "traj.txt",
            "binary.csv", "missing.npy"]  # fmt: skip


def test_bad_files_exit_2_with_one_line(tmp_path):
    for name in _bad_files(tmp_path):
        result = run("dim", tmp_path / name)
        assert result.exit_code == 2, (name, result.output)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), (name, lines)
        assert result.stdout == "", name


def test_too_few_states_say_how_many_are_needed(tmp_path):
    for rows, message in ((0, "is empty"), (1, "has 1 state;"), (2, "has 2 states;")):
        np.save(tmp_path / f"{rows}.npy", np.ones((rows, 2)))
        result = run("dim", tmp_path / f"{rows}.npy")
        assert result.exit_code == 2
        assert message in result.stderr and "need at least 3 states" in result.stderr, rows
    np.save(tmp_path / "5.npy", np.ones((5, 2)))
    result = run("dim", tmp_path / "5.npy", "--skip", 3)
    assert result.exit_code == 2 and "2 states after --skip 3; need at least 3" in result.stderr


def test_bad_options_exit_2(tmp_path, circle_states):
    path = tmp_path / "traj.npy"
    np.save(path, circle_states)
    for args in (["--skip", "-1"], ["--skip", "2999"], ["--variation-norm", "l1"]):
        result = run("dim", path, *args)
        assert result.exit_code == 2, args
        assert len(result.stderr.strip().splitlines()) == 1


def test_bench_meshdim_json_keys():
    result = run("bench", "meshdim", "--json", "--repeats", "1")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert {"meshdim_ms", "dict_ms", "ratio"} <= out.keys()
    assert out["mesh_sizes_match"] is True
    assert out["ratio"] == pytest.approx(out["dict_ms"] / out["meshdim_ms"])
    assert out["n_states"] == 10_000 and out["n_dims"] == 17


def test_dim_profile_authors_uses_their_d0_and_variation_norm(tmp_path, circle_states):
    path = tmp_path / "traj.npy"
    np.save(path, circle_states)
    out = json.loads(run("dim", path, "--profile", "authors", "--json").stdout)
    expected = mesh_dimension(circle_states, d0=1e-6)
    assert out["d0"] == 1e-6 and out["profile"] == "authors"
    assert out["lower"] == expected.lower and out["upper"] == expected.upper
    assert out["variogram"] == variogram(circle_states, norm="authors")
    assert out["lower"] != mesh_dimension(circle_states).lower  # d0 really changed the curve
    # A switch given on its own overrides the profile's value.
    own = json.loads(run("dim", path, "--profile", "authors", "--d0", 0.01, "--json").stdout)
    assert own["lower"] == mesh_dimension(circle_states).lower
    paper = json.loads(run("dim", path, "--variation-norm", "authors", "--json").stdout)
    assert paper["d0"] == 0.01 and paper["variogram"] == out["variogram"]


@pytest.mark.parametrize("args", [("--d0", 0), ("--d0", "nan"), ("--profile", "mine")])
def test_dim_bad_profile_or_d0_is_one_line(tmp_path, circle_states, args):
    path = tmp_path / "traj.npy"
    np.save(path, circle_states)
    result = run("dim", path, *args)
    assert result.exit_code == 2 and "lowdim: error:" in result.output


def test_bench_estimators_speed_gives_the_ratio_of_the_set_estimators_to_the_mesh(monkeypatch):
    """``--speed`` times both sides on the same states in one process; the ratio is their
    quotient (no wall-clock bound: machines are noisy)."""
    import lowdim.dims.suite as suite

    monkeypatch.setattr(suite, "SPEED_SIZES", (300, 600))
    monkeypatch.setattr(suite.speed_ratios, "__defaults__", ((300, 600), 2, 0))
    result = runner.invoke(app, ["bench", "estimators", "--speed", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)["speed"]
    assert [r["n"] for r in rows] == [300, 600]
    for r in rows:
        assert r["mesh_ms"] > 0 and r["correlation_and_mle_ms"] > 0
        assert r["ratio"] == pytest.approx(r["correlation_and_mle_ms"] / r["mesh_ms"])
    text = runner.invoke(app, ["bench", "estimators", "--speed"]).stdout
    assert "n =    300" in text and "x the mesh" in text


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--realisations", "1000000000"], "realisations must be integers from 1 to 10,000"),
        (["--sizes", "1000000000"], "every size must be an integer from 10 to 1,000,000"),
        (["--jobs", "1000000000"], "--jobs must be from 1 to 256 processes"),
        (["--sizes", "800", "--realisations-at", "800=1000000000"], "from 1 to 10,000"),
    ],
)
def test_bench_estimators_refuses_counts_past_its_limits_before_any_work(args, message):
    result = runner.invoke(app, ["bench", "estimators", *args, "--no-progress"])
    assert result.exit_code == 2 and message in result.stderr, result.output
    assert "Traceback" not in result.output

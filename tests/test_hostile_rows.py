"""The small items of issue 17 (item 8): rows files and ``results.csv`` from elsewhere, configs
that would be slow or fail late, and a Ray address where nothing listens.

A task's rows file (``evals/...json``, ``robustness/...json``) is lowdim's own output: one whose
rows are not exactly what lowdim writes (names it knows, whole seeds, finite numbers, no row
twice, the env/post/seed its place in the store names) is not whole, so the task is done again
and ``results.csv`` is assembled from good rows only. A ``results.csv`` edited by hand is refused
by the report with one line naming the row. Every refusal: exit 2, one line, no traceback.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lowdim.cli import app
from lowdim.experiment import store
from lowdim.experiment.config import ConfigError, parse_config
from test_report import make_store

runner = CliRunner()

GOOD_ROW = ["HalfCheetah", "identity", 0, 1, "none", 0.0, "return", 1234.5]


def _rows_path(root: Path) -> Path:
    return root / "evals" / "HalfCheetah" / "identity" / "seed0" / "none.json"


def _write_rows(path: Path, rows: list) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    content = {"columns": list(store.RESULT_COLUMNS), "rows": rows, "env_steps": 10}
    path.write_text(json.dumps(content))


def _one_error_line(result) -> str:
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), result.stderr
    return lines[0]


# --- rows files: anything but lowdim's own rows means the task is done again -------------------


def test_lowdims_own_rows_are_read(tmp_path):
    path = _rows_path(tmp_path)
    failed = ["HalfCheetah", "identity", 0, 1, "action", 0.05, "failed", 1.0]
    _write_rows(path, [GOOD_ROW, failed, [*GOOD_ROW[:3], 2, *GOOD_ROW[4:]]])
    content = store.read_rows_file(path)
    assert content is not None and len(content["rows"]) == 3


@pytest.mark.parametrize(
    ("column", "value"),
    [
        ("seed", "zero"),  # text seed: failed every rerun naming no file
        ("seed", True),
        ("seed", 2**31),
        ("episode", -1),
        ("episode", 1.5),
        ("env", "Half\x1b[2JCheetah"),  # was copied into results.csv
        ("env", "Hopper"),  # not the env its folder names
        ("post", "lower-mesh"),  # not the post its folder names
        ("post", "no-such-post"),
        ("disturbance", "earthquake"),
        ("metric", "happiness"),
        ("level", float("nan")),
        ("value", 1.7e308),  # finite, but its mean and std overflow
        ("value", "12"),
    ],
)
def test_a_rows_file_with_a_foreign_row_is_not_whole(tmp_path, column, value):
    path = _rows_path(tmp_path)
    row = list(GOOD_ROW)
    row[store.RESULT_COLUMNS.index(column)] = value
    _write_rows(path, [[*GOOD_ROW[:3], 0, *GOOD_ROW[4:]], row])
    assert store.read_rows_file(path) is None


def test_a_repeated_row_or_a_failure_other_than_0_or_1_is_not_whole(tmp_path):
    path = _rows_path(tmp_path)
    _write_rows(path, [GOOD_ROW, [*GOOD_ROW[:-1], 99.0]])  # same rollout twice
    assert store.read_rows_file(path) is None
    _write_rows(path, [[*GOOD_ROW[:6], "failed", 0.5]])
    assert store.read_rows_file(path) is None


def test_a_robustness_file_must_hold_its_env_and_disturbance(tmp_path):
    path = tmp_path / "robustness" / "HalfCheetah" / "action.json"
    row = ["HalfCheetah", "identity", 0, 0, "action", 0.05, "failed", 0.0]
    _write_rows(path, [row])
    assert store.read_rows_file(path) is not None
    _write_rows(path, [[*row[:4], "obs", *row[5:]]])
    assert store.read_rows_file(path) is None


@pytest.mark.jitter
def test_a_damaged_rows_file_is_done_again_on_the_next_pass(tiny_reproduce, tmp_path):
    """The evaluation whose file holds a text seed is measured again, results.csv comes out as
    the uninterrupted pass's, and the finished store stays complete with a nonzero throughput
    (a pass that trains nothing used to record zeros)."""
    from test_reproduce import _run

    config, reference, _ = tiny_reproduce
    out = tmp_path / "store"
    shutil.copytree(reference, out, ignore=shutil.ignore_patterns("report"))
    path = out / "evals" / "HalfCheetah" / "identity" / "seed1" / "none.json"
    good = json.loads(path.read_text())
    damaged = json.loads(path.read_text())
    damaged["rows"][0][2] = "one"
    damaged["rows"][1][0] = "Hopper"
    path.write_text(json.dumps(damaged))
    summary = _run(config, out)
    assert summary["runs_trained"] == 0 and summary["env_steps"] > 0
    assert json.loads(path.read_text())["rows"] == good["rows"]
    assert (out / "results.csv").read_bytes() == (reference / "results.csv").read_bytes()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] is True
    assert manifest["throughput"]["train"] > 0


# --- results.csv edited by hand: refused by the report, one line ------------------------------


def _edit_results(root: Path, edit) -> None:
    path = root / "results.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


def test_report_refuses_values_whose_sums_overflow(tmp_path):
    root = make_store(tmp_path / "store")

    def huge(lines):
        fields = lines[1].split(",")
        fields[-1] = "1.7e308"
        return [lines[0], ",".join(fields), *lines[2:]]

    _edit_results(root, huge)
    result = runner.invoke(app, ["report", str(root), "--no-render"])
    line = _one_error_line(result)
    assert "row 2" in line and "magnitude at most 1e+150" in line
    assert not (root / "report").exists()


def test_report_refuses_a_row_counted_twice(tmp_path):
    root = make_store(tmp_path / "store")
    _edit_results(root, lambda lines: [*lines, lines[3]])
    result = runner.invoke(app, ["report", str(root), "--no-render"])
    line = _one_error_line(result)
    assert "repeats an earlier row" in line and "counted twice" in line
    assert not (root / "report").exists()


# --- configs: refused at once, naming the key -------------------------------------------------


def test_a_dotted_key_of_50000_parts_is_refused_before_parsing():
    # Python's TOML reader takes tens of seconds over this 100 kB line (quadratic in the parts)
    text = ".".join(["a"] * 50_000) + " = 1\n"
    with pytest.raises(ConfigError, match="dotted key of more than 32 parts"):
        parse_config(text)
    quoted = ".".join(['"a"'] * 40) + " = 1\n"
    with pytest.raises(ConfigError, match="dotted key of more than 32 parts"):
        parse_config(quoted)


def test_escaped_quotes_do_not_hide_a_long_key_and_long_words_do_not_stall_the_check():
    escaped = '"\\"".' * 40 + "x = 1\n"  # valid TOML: 41 nested tables named by a quote
    with pytest.raises(ConfigError, match="dotted key of more than 32 parts"):
        parse_config(escaped)
    # a 1 MiB word once made the check backtrack for hours; now TOML's own error comes back
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse_config("a" * 2**20)


def test_long_float_lists_and_short_dotted_keys_are_not_mistaken_for_long_keys():
    floats = ", ".join(f"{0.1 * k:.3f}" for k in range(1, 200))
    config = parse_config(f"seeds = [0]\nmesh_analysis.box_sizes = [{floats}]\nars.noise = 0.03\n")
    assert config.ars.noise == 0.03 and len(config.mesh_analysis.box_sizes) == 199


def test_an_ars_noise_that_overflows_the_weights_is_refused_naming_the_key(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text('envs = ["HalfCheetah"]\n[ars]\nnoise = 1e308\n')
    out = tmp_path / "store"
    result = runner.invoke(app, ["reproduce", "--config", str(config), "--out", str(out)])
    line = _one_error_line(result)
    assert "ars.noise" in line and "at most 1e+06" in line
    assert not out.exists()


def test_train_refuses_a_noise_that_overflows_the_weights(tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(app, ["train", "--env", "HalfCheetah", "--noise", "1e308", "--out", out])
    line = _one_error_line(result)
    assert "--noise" in line and "at most 1e+06" in line
    assert not out.exists()


# --- Ray: an address where nothing listens is one line, at once --------------------------------


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed when the block ends: nothing listens there


def test_an_address_where_nothing_listens_is_refused_at_once():
    from lowdim.experiment.ray_cluster import _check_reachable

    port = _closed_port()
    with pytest.raises(ValueError, match=rf"nothing answers at 127.0.0.1:{port}"):
        _check_reachable(f"127.0.0.1:{port}")
    with pytest.raises(ValueError, match="is not HOST:PORT"):
        _check_reachable("127.0.0.1")
    _check_reachable("auto")  # Ray's own lookup: not probed
    _check_reachable(None)


def test_reproduce_on_ray_at_a_dead_address_exits_with_one_line(tmp_path):
    pytest.importorskip("ray", reason="pip install 'lowdim[ray]' to test --backend ray")
    out = tmp_path / "store"
    command = [sys.executable, "-m", "lowdim.cli", "reproduce", "--preset", "smoke"]
    command += ["--backend", "ray", "--address", f"127.0.0.1:{_closed_port()}"]
    command += ["--out", str(out), "--no-progress"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "nothing answers at 127.0.0.1:" in lines[0], done.stderr
    assert not out.exists()


# --- .npz files: a FIFO never blocks; a link the user made is followed --------------------------


def test_read_npz_neither_blocks_on_a_fifo_nor_refuses_a_users_link(tmp_path):
    import os

    import numpy as np

    from lowdim._npz import read_npz
    from test_hostile_store import deadline

    fifo = tmp_path / "policy.npz"
    os.mkfifo(fifo)
    with deadline(20), pytest.raises(ValueError, match="FIFO"):
        read_npz(fifo)
    real = tmp_path / "real.npz"
    np.savez(real, w=np.arange(3.0))
    link = tmp_path / "latest.npz"
    link.symlink_to(real)
    assert read_npz(link)["w"].tolist() == [0.0, 1.0, 2.0]


def test_report_says_how_many_calibrations_it_left_out(tmp_path):
    root = make_store(tmp_path / "store")
    manifest = json.loads((root / "manifest.json").read_text())
    good = manifest["robustness"]["HalfCheetah"]["action"]
    manifest["robustness"]["HalfCheetah"]["earthquake"] = dict(good)
    manifest["robustness"]["HalfCheetah"]["obs"] = {**good, "level": "high"}
    manifest["robustness"]["<script>"] = {"action": dict(good)}
    (root / "manifest.json").write_text(json.dumps(manifest))
    result = runner.invoke(app, ["report", str(root), "--no-render"])
    assert result.exit_code == 0, result.output
    index = (root / "report" / "index.md").read_text()
    assert "3 robustness calibration entries left out" in index
    assert "<script>" not in index and "earthquake" not in index


def test_an_unmeasurable_dimension_leaves_out_its_row_not_the_whole_file(tmp_path, monkeypatch):
    """An episode too short to measure (a blow-up stopped it) has NaN dimensions: those rows
    are left out, the rest stay valid, so the evaluation is not redone on every pass."""
    import numpy as np

    import lowdim.evaluate as evaluate
    import lowdim.policy as policy_module
    from lowdim.evaluate import Evaluation
    from lowdim.experiment.config import parse_config
    from lowdim.experiment.stages import EvalTask
    from lowdim.experiment.store import Store

    def fake_evaluate(policy, env, *, episodes, **kw):
        values = np.array([1.5, np.nan])[:episodes]
        return Evaluation(
            env=env, steps=10, returns=np.array([10.0, 20.0]), lengths=np.array([10, 2]),
            terminated=np.zeros(2, bool), final_x=np.array([1.0, 1.0]), lower=values,
            upper=values, madogram=values, variogram=values, disturbed=True,
            failed_authors=np.array([False, True]), reference_final_x=1.0,
            correlation=values, mle=values, revisit_scale=values, still=values,
        )  # fmt: skip

    monkeypatch.setattr(evaluate, "evaluate_policy", fake_evaluate)
    monkeypatch.setattr(policy_module, "load_policy", lambda *a, **k: None)
    config = parse_config(
        'envs = ["HalfCheetah"]\nposts = ["identity"]\n[evaluation]\nepisodes = 2\n'
    )
    task = EvalTask("HalfCheetah", "identity", 0, "table2")
    at = Store(tmp_path, config)
    task.run(at)
    rows = json.loads(task.path(at).read_text())["rows"]
    assert task.done(at)  # the rows left are a whole rows file
    assert {r[6] for r in rows if r[3] == 1} == {"return", "failed"}
    assert len([r for r in rows if r[3] == 0]) == len(store.METRICS)
    assert store.rows_are_valid(rows, {"env": "HalfCheetah", "post": "identity", "seed": 0})

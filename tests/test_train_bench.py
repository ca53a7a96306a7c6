"""``lowdim bench learn`` runs end to end at a tiny size and reports its keys."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from lowdim.cli import app


@pytest.mark.jitter
def test_bench_learn_tiny(tmp_path):
    args = ["bench", "learn", "--epochs", "1", "--seeds", "2", "--directions", "2", "--top", "1",
            "--rollout-steps", "250", "--timing-epochs", "1", "--threads", "1",
            "--save", str(tmp_path), "--json"]  # fmt: skip
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert len(out["final_returns"]) == 2 and out["seeds"] == 2
    assert out["epoch_time_ratio"] == out["epoch_s_lower_mesh"] / out["epoch_s_identity"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seed0.npz", "seed1.npz"]


def test_bench_learn_bad_sizes_exit_2(tmp_path):
    r = CliRunner().invoke(app, ["bench", "learn", "--directions", "3", "--top", "4"])
    assert r.exit_code == 2 and "b=4" in r.output
    (tmp_path / "file").write_text("")  # was a FileExistsError after all the training
    r = CliRunner().invoke(app, ["bench", "learn", "--save", str(tmp_path / "file")])
    assert r.exit_code == 2 and "is a file" in r.output

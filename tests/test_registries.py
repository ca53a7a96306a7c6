"""One registry per kind of thing (issue 21): a post-processor is one class and one register()
call, and then config validation, training, reproduce (its child processes too) and the report
know it, through ``lowdim --import MODULE`` and nothing else."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from lowdim import postprocess
from lowdim.experiment.config import ConfigError, parse_config
from lowdim.plugins import PluginError, import_modules

PLUGIN = "lowdim_toy_plugin"
PLUGIN_SOURCE = '''
"""A user's post-processor: D = 1 + the path length of the states after the transient / 100."""
import numpy as np

from lowdim.postprocess import AfterTransient, register


class PathLength(AfterTransient):
    name = "toy-path"
    continues_baseline = True          # trained from the seed's baseline, like the mesh posts
    report_tables = ("set",)           # compared with the baseline in Table 6

    def measure(self, states):
        return 1.0 + float(np.abs(np.diff(states, axis=0)).sum()) / 100.0


register(PathLength)
'''

TOY_CONFIG = """
envs = ["HalfCheetah"]
posts = ["identity", "toy-path"]
seeds = [0]
[profile]
name = "paper"
failure = "final-x"
[ars]
directions = 2
top = 1
rollout_steps = 60
transient = 10
[train]
scratch_epochs = 2
mesh_epochs = 2
checkpoint_every = 1
[evaluation]
episodes = 2
steps = 80
return_steps = 80
transient = 10
[robustness]
disturbances = ["action"]
episodes = 2
steps = 80
tolerance = 0.1
max_probes = 2
"""


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("plugin")
    (folder / f"{PLUGIN}.py").write_text(textwrap.dedent(PLUGIN_SOURCE))
    return folder


def _lowdim(args: list[str], plugin_dir: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(plugin_dir), "PATH": "/usr/bin:/bin"}
    return subprocess.run(
        [sys.executable, "-m", "lowdim.cli", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
        env=env,
    )


def test_builtin_registry_facts():
    names = postprocess.postprocessor_names()
    assert names[0] == "identity" and set(postprocess.continued_posts()) == {
        "lower-mesh",
        "upper-mesh",
        "correlation",
        "mle",
        "lower-mesh-noisy",
    }
    assert postprocess.posts_in_table("mesh") == ("lower-mesh", "upper-mesh", "lower-mesh-noisy")
    assert set(postprocess.posts_in_table("variation")) == {"madogram", "variogram"}
    with pytest.raises(ValueError, match="unknown report table"):
        postprocess.posts_in_table("nope")


def test_register_refuses_bad_entries():
    class Bad(postprocess.PostProcessor):
        name = "Has Space"

    with pytest.raises(ValueError, match="lower-case name"):
        postprocess.register(Bad)

    class BadTable(postprocess.PostProcessor):
        name = "bad-table"
        report_tables = ("table9",)

    with pytest.raises(ValueError, match="unknown report tables"):
        postprocess.register(BadTable)
    assert "bad-table" not in postprocess.POSTPROCESSORS


def test_config_validation_reads_the_registry(plugin_dir, monkeypatch):
    with pytest.raises(ConfigError, match="toy-path"):
        parse_config(TOY_CONFIG)
    monkeypatch.syspath_prepend(str(plugin_dir))
    try:
        import_modules([PLUGIN])
        config = parse_config(TOY_CONFIG)
        assert config.posts == ("identity", "toy-path")
        from lowdim.experiment.grid import build_grid

        toy = [t for t in build_grid(config).train if t.post == "toy-path"]
        assert toy and all(t.init_post == "identity" and t.epochs == 2 for t in toy)
    finally:
        postprocess.POSTPROCESSORS.pop("toy-path", None)
        sys.modules.pop(PLUGIN, None)


def test_bad_imports_are_one_line_errors(tmp_path, plugin_dir):
    with pytest.raises(PluginError, match="module name"):
        import_modules(["../evil.py"])
    with pytest.raises(PluginError, match="no_such_module_xyz"):
        import_modules(["no_such_module_xyz"])
    done = _lowdim(["--import", "no_such_module_xyz", "train", "--out", "r"], plugin_dir, tmp_path)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "no_such_module_xyz" in done.stderr
    assert not (tmp_path / "r").exists()


def reproduce_through_import(
    tmp_path: Path, plugin_dir: Path, plugin: str, config_text: str, name: str
) -> tuple[Path, pd.DataFrame]:
    """A config that names what ``plugin`` registers (``name``): refused without ``--import``
    (one line, exit 2, nothing written), reproduced with it; the report of that store is then
    refused without it, saying which option it needs. Returns the store and its results."""
    config = tmp_path / "toy.toml"
    config.write_text(config_text)
    out = tmp_path / "out"
    common = ["reproduce", "--config", str(config), "--out", str(out), "--json", "--no-progress"]
    refused = _lowdim([*common, "--no-report"], plugin_dir, tmp_path)
    assert refused.returncode == 2 and name in refused.stderr, refused.stderr
    assert refused.stderr.count("\n") == 1 and not out.exists()
    done = _lowdim(["--import", plugin, *common, "--no-report"], plugin_dir, tmp_path)
    assert done.returncode == 0, done.stderr
    unknown = _lowdim(["report", str(out), "--no-render"], plugin_dir, tmp_path)
    assert unknown.returncode == 2 and "lowdim --import MODULE" in unknown.stderr
    assert unknown.stderr.count("\n") == 1
    return out, pd.read_csv(out / "results.csv")


@pytest.mark.slow
def test_a_registered_post_trains_reproduces_and_reports(tmp_path, plugin_dir):
    out, results = reproduce_through_import(tmp_path, plugin_dir, PLUGIN, TOY_CONFIG, "toy-path")
    metrics = pd.read_csv(out / "runs" / "HalfCheetah" / "toy-path" / "seed0" / "metrics.csv")
    assert len(metrics) == 2 and (metrics["dim_mean"] > 1).all()  # trained by its D
    assert {"none", "action"} <= set(results.loc[results["post"] == "toy-path", "disturbance"])

    report = _lowdim(
        ["--import", PLUGIN, "report", str(out), "--no-render", "--json"], plugin_dir, tmp_path
    )
    assert report.returncode == 0, report.stderr
    index = Path(json.loads(report.stdout)["index"]).read_text()
    sections = {part.split("\n", 1)[0]: part for part in index.split("\n### ")}
    table6 = next(text for head, text in sections.items() if head.startswith("Table 6"))
    table4 = next(text for head, text in sections.items() if head.startswith("Table 4"))
    assert "| toy-path |" in table6  # compared with the baseline, as its entry asks
    assert "| toy-path |" in table4  # every post's failure rates
    table1 = next(text for head, text in sections.items() if head.startswith("Table 1"))
    assert "toy-path" not in table1  # not a mesh post

"""One rule per parameter, declared where the parameter lives (issue 20, item 3).

A bad value gives the same rule's message through the Python API (naming the argument), the
TOML loader of ``lowdim reproduce`` (naming the key) and the command line (naming the option);
the config's schema is its dataclasses, every key of which has a rule and is documented in the
module docstring and the paper preset. No test here simulates anything.
"""

from __future__ import annotations

import pickle
import re
import tomllib
from dataclasses import fields, is_dataclass

import pytest
from typer.testing import CliRunner

import lowdim.evaluate
import lowdim.robustness
from lowdim.ars import ARSConfig
from lowdim.cli import app
from lowdim.commands.demo import embedded_policy_path
from lowdim.envs.disturbances import PUSH_RATE, Push
from lowdim.experiment import config as config_module
from lowdim.experiment.config import (
    ConfigError,
    EvaluationSettings,
    ExperimentConfig,
    MeshAnalysisSettings,
    RobustnessSettings,
    TrainSettings,
    parse_config,
    preset_text,
)
from lowdim.params import ParamError, Rule, check, check_items, rule_of

CHEETAH = embedded_policy_path()
SECTIONS = {
    "ars": ARSConfig,
    "train": TrainSettings,
    "evaluation": EvaluationSettings,
    "robustness": RobustnessSettings,
    "mesh_analysis": MeshAnalysisSettings,
}
"""Every table of a config whose keys are a dataclass's fields (``[profile]`` is
:class:`lowdim.profile.Profile`'s switches, checked by it; ``[env_posts]`` maps envs to posts)."""
TABLES = {"profile", "env_posts", *SECTIONS}


def cli_error(*args: object) -> str:
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("lowdim: error: "), result.stderr
    return lines[0].removeprefix("lowdim: error: ")


def after(message: str, name: str) -> str:
    """What ``message`` says about ``name``: the text after its first mention."""
    assert name in message, (name, message)
    return message[message.index(name) + len(name) :]


# ------------------------------------------------------------------------------ the rule type


def test_a_rule_names_where_the_value_came_from():
    rule = Rule("push_rate", float, low=0.0, high=1.0, low_open=True)
    assert check(rule, 1) == 1.0 and type(check(rule, 1)) is float
    with pytest.raises(ParamError, match=r"^push_rate must be in \(0, 1\], got 1\.5$"):
        check(rule, 1.5)
    with pytest.raises(ParamError, match=r"^robustness\.push_rate must be in \(0, 1\], got 1\.5"):
        check(rule, 1.5, "robustness.push_rate")
    with pytest.raises(ParamError, match=r"must be a number in \(0, 1\], got 'x'"):
        check(rule, "x")
    for bad in (True, float("nan"), float("inf"), 0.0, -0.1):
        with pytest.raises(ParamError):
            check(rule, bad)


def test_an_integer_rule_refuses_floats_and_bools_and_caps_with_its_limit():
    import numpy as np

    rule = Rule("max_cells", int, low=1, limit=10)
    assert check(rule, np.int64(3)) == 3 and type(check(rule, np.int64(3))) is int
    for bad, text in ((0, "an integer >= 1, got 0"), (2.0, "got 2.0"), (True, "got True")):
        with pytest.raises(ParamError, match=re.escape(text)):
            check(rule, bad)
    with pytest.raises(ParamError, match=r"must be at most 10, got 1\.00e400"):
        check(rule, 10**400)  # a count typed with hundreds of digits is shown short


def test_a_param_error_is_renamed_by_the_layer_above_and_survives_pickling():
    error = None
    try:
        check_items(Rule("box_size", float, low=1e-6), [1.0, 0.0], "box_sizes")
    except ParamError as exc:
        error = exc
    assert str(error) == "box_sizes[1] must be a finite number >= 1e-06, got 0.0"
    keyed = error.named(lambda name: f"mesh_analysis.{name}")
    assert str(keyed).startswith("mesh_analysis.box_sizes[1] must be")
    assert str(error.named({"box_sizes": "--box-size"})).startswith("--box-size[1]")
    back = pickle.loads(pickle.dumps(keyed))  # process pools and Ray send errors
    assert str(back) == str(keyed) and back.rule == keyed.rule
    assert str(back.named({"box_sizes": "x"})).startswith("x[1]")


def test_the_rules_module_imports_nothing_heavy():
    import subprocess
    import sys

    code = (
        "import sys, lowdim.params, lowdim.limits; "
        "print(sorted(m for m in sys.modules if m.startswith(('numpy', 'mujoco', 'lowdim.'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "['lowdim.limits', 'lowdim.params']"


# ------------------------------------------------------------------- push_rate, every layer


def test_push_rate_has_one_rule_everywhere():
    field_rule = {f.name: rule_of(f) for f in fields(RobustnessSettings)}["push_rate"]
    assert field_rule is PUSH_RATE
    assert (PUSH_RATE.low, PUSH_RATE.low_open, PUSH_RATE.high, PUSH_RATE.high_open) == (
        0.0,
        True,
        1.0,
        False,
    )
    calls = [
        lambda: lowdim.evaluate.check_evaluation_options(
            episodes=1, steps=10, return_steps=10, push_magnitude=1.0, push_rate=0.0
        ),
        lambda: lowdim.robustness.check_calibration_options(
            target=0.2, tolerance=0.05, push_rate=0.0
        ),
        lambda: lowdim.robustness.disturbance_kwargs("push", 1.0, push_rate=0.0),
        lambda: Push(magnitude=1.0, rate=0.0),
    ]
    for call in calls:
        with pytest.raises(ParamError) as caught:
            call()
        assert caught.value.rule is PUSH_RATE
    with pytest.raises(ConfigError) as caught:
        parse_config("[robustness]\npush_rate = 0.0")
    assert caught.value.rule is PUSH_RATE


def test_calibrate_refuses_a_zero_push_rate_before_simulating(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("simulated")

    monkeypatch.setattr(lowdim.robustness, "failures", boom)
    with pytest.raises(ParamError, match=r"^push_rate must be in \(0, 1\], got 0\.0") as caught:
        lowdim.robustness.calibrate([CHEETAH], "HalfCheetah", "push", push_rate=0.0)
    assert caught.value.rule is PUSH_RATE


@pytest.mark.parametrize("rate", ["0", "1.5", "-0.1", "nan"])
def test_the_same_bad_push_rate_reads_the_same_from_the_api_the_toml_and_the_cli(
    no_simulation, rate
):
    value = float(rate)
    with pytest.raises(ParamError) as caught:
        lowdim.evaluate.check_evaluation_options(
            episodes=1, steps=10, return_steps=10, push_magnitude=10.0, push_rate=value
        )
    api = str(caught.value)
    assert api.startswith("push_rate must be in (0, 1]")
    with pytest.raises(ConfigError) as caught:
        parse_config(f"[robustness]\npush_rate = {value!r}")
    toml = str(caught.value)
    assert "robustness.push_rate must be in (0, 1]" in toml and "--" not in toml
    evaluate = cli_error("evaluate", CHEETAH, "--push-magnitude", 10, "--push-rate", rate)
    robustness = cli_error(
        "robustness", "--env", "HalfCheetah", "--profile", "authors", "--baseline", CHEETAH,
        "--push-rate", rate,
    )  # fmt: skip
    for cli in (evaluate, robustness):
        assert cli.startswith("--push-rate must be in (0, 1]"), cli
    # one rule, one message: only the name differs
    rest = after(api, "push_rate")
    assert after(toml, "robustness.push_rate") == rest
    assert after(evaluate, "--push-rate") == rest == after(robustness, "--push-rate")


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["evaluate", CHEETAH, "--episodes", "0"], "--episodes"),
        (["evaluate", CHEETAH, "--d0", "0"], "--d0"),
        (["evaluate", CHEETAH, "--action-std", "-1"], "--action-std"),
        (["mesh-analysis", CHEETAH, "--samples-per-cell", "0"], "--samples-per-cell"),
        (["mesh-analysis", CHEETAH, "--magnitude", "-5"], "--magnitude"),
        (["mesh-analysis", CHEETAH, "--box-size", "0"], "--box-size"),
        (["train", "--env", "Hopper", "--out", "r", "--step-size", "0"], "--step-size"),
        (["train", "--env", "Hopper", "--out", "r", "--directions", "4", "--top", "5"], "--top"),
    ],
)
def test_the_cli_names_its_options_for_the_library_rules(no_simulation, tmp_path, args, option):
    args = [str(tmp_path / a) if a == "r" else a for a in args]
    message = cli_error(*args)
    assert message.startswith(option), message
    # the library's own names are not left behind
    api_name = option.removeprefix("--").replace("-", "_")
    assert not re.search(rf"(?<![-\w]){api_name}\b", message.replace(option, "")), message


def test_library_messages_name_arguments_not_options():
    from lowdim.analysis import MeshOptions
    from lowdim.analysis.metastability import check_analysis_options

    cases = [
        lambda: lowdim.evaluate.check_evaluation_options(episodes=0, steps=10, return_steps=10),
        lambda: lowdim.robustness.check_calibration_options(target=1.5, tolerance=0.05),
        lambda: ARSConfig(step_size=-1.0).validate(),
        lambda: check_analysis_options(MeshOptions(env="HalfCheetah", pushes=0), memory=False),
        lambda: check_analysis_options(MeshOptions(env="HalfCheetah"), 0.0, memory=False),
        lambda: MeshOptions(
            env="Walker2d", section="time", section_steps=5, push_steps=6
        ).validated(),
    ]
    for case in cases:
        with pytest.raises(ParamError) as caught:
            case()
        assert "--" not in str(caught.value), str(caught.value)


# --------------------------------------------------------------------------- the schema


def config_dataclasses() -> list[type]:
    return [ExperimentConfig, *SECTIONS.values()]


def test_every_key_of_every_config_dataclass_has_a_rule():
    for cls in config_dataclasses():
        for f in fields(cls):
            if cls is ExperimentConfig and f.name in TABLES:
                continue  # a table: its own dataclass's keys (or Profile's switches)
            rule = rule_of(f)
            assert isinstance(rule, Rule), f"{cls.__name__}.{f.name} has no rule"
            assert rule.meaning, f"{cls.__name__}.{f.name}: its rule says nothing of what it means"
    for f in fields(ExperimentConfig):  # and every table is a dataclass of its own
        if f.name in TABLES - {"env_posts"}:
            assert is_dataclass(f.default_factory()), f.name


def test_the_config_keys_use_the_library_rules_where_the_parameters_live():
    from lowdim.analysis import mesh, metastability
    from lowdim.limits import SEED

    rules = {
        (cls.__name__, f.name): rule_of(f) for cls in config_dataclasses() for f in fields(cls)
    }
    assert rules["RobustnessSettings", "episodes"] is lowdim.evaluate.EPISODES
    assert rules["EvaluationSettings", "episodes"] is lowdim.evaluate.EPISODES
    assert rules["RobustnessSettings", "target"] is lowdim.robustness.TARGET
    assert rules["RobustnessSettings", "max_probes"] is lowdim.robustness.PROBES
    assert rules["MeshAnalysisSettings", "box_sizes"] is mesh.BOX_SIZE
    assert rules["MeshAnalysisSettings", "pushes"] is metastability.PUSHES
    assert rules["MeshAnalysisSettings", "mc_episodes"] is metastability.MC_EPISODES
    assert all(rules[cls, "seed"] is SEED for cls, name in rules if name == "seed")


def docstring_schema() -> dict[str, str]:
    """The module docstring's schema listing, as {table: its text} ("" for top-level keys)."""
    doc = config_module.__doc__
    start = doc.index("::\n") + 3
    block = []
    for line in doc[start:].splitlines():
        if line and not line.startswith("    "):
            break
        block.append(line)
    tables: dict[str, str] = {"": ""}
    current = ""
    for line in block:
        header = re.match(r"\s+\[(\w+)\]", line)
        if header:
            current = header[1]
            tables[current] = ""
        tables[current] += line + "\n"
    return tables


def keys_in(text: str) -> set[str]:
    return set(re.findall(r"^\s*#?\s*(\w+) = ", text, flags=re.MULTILINE))


def test_the_docstring_lists_every_key_of_every_table_and_no_other():
    tables = docstring_schema()
    assert set(tables) == {"", *TABLES}
    top = {f.name for f in fields(ExperimentConfig)} - TABLES
    assert keys_in(tables[""]) == top
    for name, cls in SECTIONS.items():
        names = {f.name for f in fields(cls)}
        text = tables[name]
        assert keys_in(text) <= names, (name, keys_in(text) - names)
        missing = {n for n in names if not re.search(rf"\b{n}\b", text)}
        assert not missing, f"the docstring's [{name}] does not mention {sorted(missing)}"


def test_the_paper_preset_spells_out_every_key():
    text = preset_text("paper")
    raw = tomllib.loads(text)
    assert set(raw) - {"profile"} == {f.name for f in fields(ExperimentConfig)} - {
        "profile",
        "env_posts",
        "mesh_analysis",
    }
    for name, cls in SECTIONS.items():
        names = {f.name for f in fields(cls)}
        if name == "mesh_analysis":  # commented out: the stage is off in the paper's protocol
            block = text[text.index("# [mesh_analysis]") :]
            assert keys_in(block) == names
        else:
            assert set(raw[name]) == names, name


def bad_values(rule: Rule) -> list[object]:
    """Values ``rule`` refuses: the wrong type, and one past each end of its range."""
    wrong = {bool: [1, "yes"], int: ["ten", 2.5, True], float: ["x", True], str: [3]}[rule.kind]
    out = list(wrong)
    if rule.choices:
        out.append("no-such-choice")
    if rule.low is not None:
        out.append(rule.low - 1 if rule.kind is int else rule.low - 1.0)
    if rule.limit is not None:
        out.append(int(rule.limit) + 1 if rule.kind is int else float(rule.limit) * 10)
    if rule.high is not None:
        out.append(rule.high + 1)
    return out


def toml_cases() -> list[tuple[str, str, object]]:
    cases = []
    for table, cls in SECTIONS.items():
        for f in fields(cls):
            many = f.metadata.get("many")
            for value in bad_values(rule_of(f)):
                cases.append((table, f.name, [value] if many else value))
    return cases


def _toml(value: object) -> str:
    return config_module._toml_value(value)


@pytest.mark.parametrize(("table", "key", "value"), toml_cases())
def test_every_key_refuses_a_bad_value_naming_the_key_never_an_option(table, key, value):
    text = f"[{table}]\n{key} = {_toml(value)}\n"
    if table == "mesh_analysis" and key == "section_steps":
        text += 'section = "time"\n'
    with pytest.raises(ConfigError) as caught:
        parse_config(text)
    message = str(caught.value)
    assert f"{table}.{key}" in message and "--" not in message, message


def test_no_message_from_the_toml_path_names_an_option():
    texts = [
        "[ars]\ndirections = 4\ntop = 8",
        "[robustness]\npush_rate = 0",
        "[mesh_analysis]\nbox_sizes = []",
        "[mesh_analysis]\nmc_episodes = 0",
        'seeds = [0, 0]\nposts = ["identity", "spline"]',
        'envs = ["Reacher"]',
    ]
    for text in texts:
        with pytest.raises(ConfigError) as caught:
            parse_config(text)
        assert "--" not in str(caught.value), str(caught.value)

"""Fault injection: settings and options. Every bad value is refused with exit 2 and one line naming
the setting, before any input is read (the inputs here do not even exist: reading one would be
exit 3), and nothing is left on disk. Also: usage errors raised inside commands, unknown ``ABHM_*``
variables, and training that diverges."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from abhm_cli.config import RULES, Rule
from tests.conftest import FAULT_FAST
from tests.faults import error_line, invoke, listing

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
INT_SETTINGS = {"samples.min_free_per_beam", "model.surface_min_scans", "train.iterations", "train.batch_size",
                "train.checkpoint_every", "train.seed", "train.threads"}
# Numbers without a range rule: only finiteness applies.
FREE_NUMBERS = ("model.priors.weight_mean", "ros.cloud_z_min", "ros.cloud_z_max")


def bad_values(dotted: str, rule: Rule) -> st.SearchStrategy:
    """Values outside ``rule`` (never a valid one)."""
    if rule.choices:
        return st.text(max_size=12).filter(lambda v: v not in rule.choices)
    options: list[st.SearchStrategy] = [st.sampled_from(["abc", "1e", "[]"])]
    if dotted in INT_SETTINGS:
        if rule.low is not None:
            options.append(st.integers(max_value=int(rule.low) - (0 if rule.open_low else 1)))
        if rule.high is not None:
            options.append(st.integers(min_value=int(rule.high) + 1))
        options.append(st.sampled_from([1.5, -0.5]))
        return st.one_of(options)
    options.append(st.sampled_from([math.nan, math.inf, -math.inf]))
    if rule.low is not None:
        below = st.floats(max_value=rule.low, allow_nan=False, allow_infinity=False)
        options.append(below if rule.open_low else below.filter(lambda v: v < rule.low))
    if rule.high is not None:
        options.append(st.floats(min_value=rule.high, allow_nan=False, allow_infinity=False, exclude_min=True))
    return st.one_of(options)


def nested(dotted: str, value: object) -> dict:
    out: dict = {}
    node = out
    *heads, last = dotted.split(".")
    for head in heads:
        node = node.setdefault(head, {})
    node[last] = [value] if dotted == "model.aggregation_lengthscales" else value
    return out


@st.composite
def bad_setting(draw: st.DrawFn) -> tuple[str, object]:
    dotted = draw(st.sampled_from(sorted(RULES) + list(FREE_NUMBERS)))
    if dotted in FREE_NUMBERS:
        return dotted, draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    return dotted, draw(bad_values(dotted, RULES[dotted]))


@SETTINGS
@given(bad_setting())
def test_every_bad_setting_is_exit_2_before_reading_inputs(tmp_path: Path, case: tuple[str, object]) -> None:
    dotted, value = case
    config = tmp_path / "bad.yaml"
    config.write_text(yaml.safe_dump(nested(dotted, value)))
    out = tmp_path / "out"
    result = invoke("build", tmp_path / "missing.log", "-o", out, "--config", config)
    assert result.exit_code == 2, (dotted, value, result.output)
    line = error_line(result)
    assert line.startswith("Error: ") and dotted.split(".")[-1] in line, (dotted, value, line)
    assert not out.exists()


@pytest.mark.parametrize("flags,named", [
    (["--max-range", "nan"], "--max-range"),
    (["--hinge-spacing", "nan"], "--hinge-spacing"),
    (["--hinge-spacing", "inf"], "--hinge-spacing"),
    (["--hinge-spacing", "0"], "--hinge-spacing"),
    (["--threads", "-1"], "--threads"),
    (["--seed", "-1", "--holdout", "blocks:0.1:5"], "--seed"),
    (["--seed", str(2**64)], "--seed"),
    (["--iterations", "-3"], "--iterations"),
    (["--batch-size", "0"], "--batch-size"),
    (["--aggregate", "nan"], "--aggregate"),
    (["--aggregate", "5,abc"], "--aggregate"),       # click.BadParameter territory: still exit 2
    (["--holdout", "blocks:nan:40"], "holdout"),
    (["--resume", "--force"], "--resume"),
    (["--start", "soon"], "--start"),
    (["--start", "nan"], "--start"),
    (["--end", "+inf"], "--end"),
    (["--end", "-5"], "--end"),
    (["--start", "20", "--end", "10"], "--start"),
    (["--start", "+5", "--end", "+5"], "--start"),
    (["--poses-frame", "base_link"], "--poses-frame"),
    (["--poses", "t.tum", "--pose-source", "odom"], "--poses"),
    (["--poses", "t.tum", "--pose-topic", "/odom"], "--poses"),
])
def test_bad_build_flags_are_exit_2_naming_the_flag(tmp_path: Path, flags: list[str], named: str) -> None:
    out = tmp_path / "out"
    result = invoke("build", tmp_path / "missing.log", "-o", out, *flags)
    assert result.exit_code == 2, result.output
    assert named in error_line(result)
    assert not out.exists()


@pytest.mark.parametrize("section,value", [
    ({"input": {"start": "+x"}}, "input.start"),
    ({"input": {"start": 30.0, "end": 20.0}}, "input.start"),
    ({"input": {"end": [1, 2]}}, "input.end"),
    ({"input": {"poses_frame": "base_link"}}, "input.poses_frame"),
    ({"input": {"poses": "t.tum"}, "ros": {"pose_source": "tf"}}, "input.poses"),
    ({"ros": {"scan_topic": {"a": 1}}}, "ros.scan_topic"),
])
def test_bad_reading_settings_in_yaml_are_exit_2(tmp_path: Path, section: dict, value: str) -> None:
    config = tmp_path / "bad.yaml"
    config.write_text(yaml.safe_dump(section))
    result = invoke("samples", tmp_path / "missing.log", "-o", tmp_path / "s.csv", "--config", config)
    assert result.exit_code == 2, result.output
    assert value in error_line(result) and listing(tmp_path) == ["bad.yaml"]


@pytest.mark.parametrize("flags,named", [
    (["--resolution", "nan"], "--resolution"),
    (["--resolution", "inf"], "--resolution"),
    (["--resolution", "-0.1"], "--resolution"),
    (["--bounds", "nan,0,1,1"], "--bounds"),
    (["--bounds", "10,10,0,0"], "--bounds"),
    (["--bounds", "0,0,1"], "--bounds"),
    (["--bounds", "a,b,c,d"], "--bounds"),
    (["--free-thresh", "0.95"], "--free-thresh"),
    (["--free-thresh", "nan"], "--free-thresh"),
    (["--occupied-thresh", "1.0"], "--occupied-thresh"),
    (["--occupied-thresh", "0.1", "--free-thresh", "0.1"], "--free-thresh"),
])
def test_bad_predict_options_are_exit_2_before_the_model_is_read(tmp_path: Path, flags: list[str], named: str) -> None:
    result = invoke("predict", tmp_path / "missing.npz", "-o", tmp_path / "map", *flags)
    assert result.exit_code == 2, result.output
    assert error_line(result).startswith(f"Error: {named}")
    assert listing(tmp_path) == []


@pytest.mark.parametrize("flags,named", [
    (["--ogm-resolution", "nan", "--baselines", "ogm"], "--ogm-resolution"),
    (["--ogm-resolution", "0", "--baselines", "ogm"], "--ogm-resolution"),
    (["--seed", "-1"], "--seed"),
    (["--baselines", "ogm,xyz"], "--baselines"),
    (["--baselines", "hm", "--baseline-lengthscale", "inf"], "lengthscale"),
    (["--free-thresh", "0"], "--free-thresh"),
    (["--occupied-thresh", "-1"], "--occupied-thresh"),
])
def test_bad_evaluate_options_are_exit_2_before_the_model_is_read(tmp_path: Path, flags: list[str], named: str) -> None:
    result = invoke("evaluate", tmp_path / "missing.npz", tmp_path / "missing.log", "-o", tmp_path / "r", *flags)
    assert result.exit_code == 2, result.output
    assert named in error_line(result)
    assert listing(tmp_path) == []


def test_huge_ogm_grid_is_refused_by_its_memory_estimate(fault_model: Path, fault_world: Path, tmp_path: Path) -> None:
    result = invoke("evaluate", fault_model, fault_world, "-o", tmp_path / "r", "--baselines", "ogm",
                    "--ogm-resolution", "1e-5", env={"ABHM_MEMORY_LIMIT": "2G"})
    assert result.exit_code == 2, result.output
    line = error_line(result)
    assert line.startswith("Error: --ogm-resolution: ") and "would need" in line and "coarser --ogm-resolution" in line
    assert not (tmp_path / "r").exists()


def test_a_holdout_block_longer_than_the_log_is_exit_2(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = invoke("build", fault_world, "-o", out, *FAULT_FAST, "--holdout", "blocks:0.1:1000")
    assert result.exit_code == 2, result.output
    assert "holdout" in error_line(result) and "shorter LEN" in error_line(result)
    assert not out.exists()


def test_unknown_yaml_key_names_the_nearest(tmp_path: Path) -> None:
    config = tmp_path / "c.yaml"
    config.write_text("train:\n  iteration: 5\n")
    result = invoke("build", tmp_path / "missing.log", "-o", tmp_path / "out", "--config", config)
    assert result.exit_code == 2
    assert error_line(result) == (f"Error: {config}: unknown setting 'train.iteration' "
                                  "(did you mean 'train.iterations'?)")


def test_unknown_environment_variables_are_warned_naming_the_nearest(tmp_path: Path) -> None:
    env = {"ABHM_TRAIN_ITERATION": "5", "ABHM_DEBUG": "", "ABHM_MEMORY_LIMIT": "8G", "ABHM_XYZZY": "1"}
    result = invoke("predict", tmp_path / "missing.npz", "-o", tmp_path / "m", env=env)
    assert result.exit_code == 3
    warnings = [line for line in result.output.splitlines() if line.startswith("Warning:")]
    assert warnings == [
        "Warning: environment variable ABHM_TRAIN_ITERATION is not an abhm setting and is ignored "
        "(did you mean ABHM_TRAIN_ITERATIONS?)",
        "Warning: environment variable ABHM_XYZZY is not an abhm setting and is ignored",
    ]


@pytest.mark.parametrize("config,named", [
    ("train:\n  learning_rate: 1.0e+30\n", "train.learning_rate"),
    ("train:\n  learning_rate: 50\n", "train.learning_rate"),
])
def test_divergence_stops_training_names_the_setting_and_writes_no_model(
        fault_world: Path, tmp_path: Path, config: str, named: str) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(config)
    out = tmp_path / "out"
    result = invoke("build", fault_world, "-o", out, *FAULT_FAST, "--iterations", "200", "--config", path)
    assert result.exit_code == 1, result.output
    line = error_line(result)
    assert line.startswith("Error: training diverged at step ") and named in line and "No model was written" in line
    assert not out.exists()  # the failed build leaves nothing: the same command works once fixed


def test_hm_and_bhm_over_a_budget_are_refused_before_allocating(fault_model: Path, fault_world: Path,
                                                                tmp_path: Path) -> None:
    result = invoke("evaluate", fault_model, fault_world, "-o", tmp_path / "r", "--baselines", "hm,bhm",
                    env={"ABHM_MEMORY_LIMIT": "100K"})
    assert result.exit_code == 2, result.output
    line = error_line(result)
    assert line.startswith("Error: --baselines: the hm / bhm baselines (") and "would need" in line
    assert not (tmp_path / "r").exists()


def test_click_usage_errors_raised_inside_a_command_are_exit_2() -> None:
    import click
    from click.testing import CliRunner

    from abhm_cli.cli import handle_errors

    @click.command()
    @handle_errors
    def command() -> None:
        raise click.BadParameter("expected XMIN,YMIN,XMAX,YMAX", param_hint="'--bounds'")

    result = CliRunner().invoke(command, [])
    assert result.exit_code == 2
    assert result.output.strip() == "Error: Invalid value for '--bounds': expected XMIN,YMIN,XMAX,YMAX"

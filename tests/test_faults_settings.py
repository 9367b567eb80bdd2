"""Fault injection: settings and options. Every bad value is refused with exit 2 and one line naming
the setting, before any input is read (the inputs here do not even exist: reading one would be
exit 3), and nothing is left on disk. Every extreme finite value (1e308, 1e-300, huge integers and
lists, the ends of each range) of every setting either builds or is refused with exit 2 naming the
setting, never exit 1. Also: usage errors raised inside commands, unknown ``ABHM_*`` variables, and
training that diverges."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from abhm_cli.config import RULES, Rule, Settings, default_of, setting_names
from tests.conftest import FAULT_FAST
from tests.faults import error_line, invoke, listing

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
INT_SETTINGS = {"samples.min_free_per_beam", "model.surface_min_scans", "train.iterations", "train.batch_size",
                "train.checkpoint_every", "train.seed", "train.threads", "tiles.workers"}
# Numbers without a range rule: only finiteness applies (none: every number has a range).
FREE_NUMBERS: tuple[str, ...] = ()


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
    if rule.max_items is not None:  # a list too long, of valid values
        options.append(st.just([rule.high if rule.high is not None else 1.0] * (rule.max_items + 1)))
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
    node[last] = [value] if dotted == "model.aggregation_lengthscales" and not isinstance(value, list) else value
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


def test_every_number_has_a_range() -> None:
    import typing

    def numeric(dotted: str) -> bool:
        *sections, name = dotted.split(".")
        obj: object = Settings()
        for section in sections:
            obj = getattr(obj, section)
        hint = typing.get_type_hints(type(obj))[name]
        args = set(typing.get_args(hint)) | {hint}
        return bool(args & {int, float, list[float]})

    assert [d for d in setting_names() if numeric(d) and d not in RULES] == []


# Extreme finite values: the largest and smallest doubles, integers past int64, long lists.
EXTREMES: list[object] = [1e308, -1e308, 1e-300, -1e-300, 1e15, 1e-15, 10**30, 2**63, -(2**63) - 1]
# Settings whose range ends are work the user asks for (10^8 steps; a tiled build on a Dask cluster):
# their out-of-range extremes are generated, not the ends.
SLOW_ENDS = {"train.iterations", "tiles.size"}


def range_ends(dotted: str) -> list[object]:
    """The ends of a setting's range, each just inside it."""
    rule = RULES.get(dotted)
    if rule is None or rule.choices or dotted in SLOW_ENDS:
        return []
    ends: list[object] = []
    for bound, open_end, toward in ((rule.low, rule.open_low, math.inf), (rule.high, rule.open_high, -math.inf)):
        if bound is None:
            continue
        value = math.nextafter(bound, toward) if open_end else bound
        ends.append(int(value) if dotted in INT_SETTINGS else value)
    if rule.max_items is not None and rule.high is not None:
        ends.append([rule.high] * rule.max_items)
    return ends


def _outside(rule: Rule, dotted: str, value: object) -> bool:
    """Whether a numeric value lies outside the rule's range (a value of the wrong type is not)."""
    from abhm_cli.errors import UsageError

    items = value if isinstance(value, list) else [value]
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
        return False
    if dotted in INT_SETTINGS and not all(float(v).is_integer() for v in items):
        return False
    try:
        rule.check(dotted, value, None)
    except UsageError:
        return True
    return False


def fast_flags_without(dotted: str) -> list[str]:
    """FAULT_FAST without the flag of ``dotted`` (a flag wins over the YAML file)."""
    pairs = zip(FAULT_FAST[::2], FAULT_FAST[1::2])
    return [part for flag, value in pairs if flag[2:].replace("-", "_") not in dotted for part in (flag, value)]


@st.composite
def extreme_setting(draw: st.DrawFn) -> tuple[str, object]:
    dotted = draw(st.sampled_from(setting_names()))
    values = EXTREMES + range_ends(dotted)
    if isinstance(default_of(dotted), list):
        values = [[v] for v in EXTREMES] + [[0.5] * 1000, [1e-300] * 30] + range_ends(dotted)
    return dotted, draw(st.sampled_from(values))


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(extreme_setting())
def test_extreme_values_of_every_setting_build_or_are_refused_naming_it(fault_world: Path, tmp_path: Path,
                                                                        case: tuple[str, object]) -> None:
    dotted, value = case
    config = tmp_path / "extreme.yaml"
    config.write_text(yaml.safe_dump(nested(dotted, value)))
    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    flags = fast_flags_without(dotted)
    result = invoke("build", fault_world, "-o", out, "--config", config, *flags, env={"ABHM_MEMORY_LIMIT": "512M"})
    line = error_line(result) if result.exit_code else ""
    if dotted in ("input.start", "input.end") and result.exit_code == 3:  # a window that holds no scan of the log
        assert "no usable scans" in line and "window" in line, line
        return
    if dotted == "input.poses" and result.exit_code == 3:  # names a trajectory file: there is none
        assert line == f"Error: {value}: no such file", line
        return
    assert result.exit_code in (0, 2), (dotted, value, result.output)
    if result.exit_code == 2:
        rule = RULES.get(dotted)
        name = dotted.split(".")[-1]
        assert line.startswith("Error: ") and (dotted in line or name in line or dotted.split(".")[0] in line), \
            (dotted, value, line)
        if rule is not None and not rule.choices and _outside(rule, dotted, value):
            assert rule.describe() in line, (dotted, value, line)   # the range it must be in
        assert not out.exists()
    else:
        assert (out / "model.npz").exists()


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


def diverging_at(monkeypatch: pytest.MonkeyPatch, step: int) -> None:
    """Make training run away at ``step``: a weight becomes NaN, as an overflowing update makes it
    (no learning rate in train.learning_rate's range diverges on the test world)."""
    from abhm_cli.train import Trainer

    original = Trainer.run_step

    def run_step(self: Trainer) -> dict[str, float]:
        record = original(self)
        if self.step == step:
            self.model.theta.data[0, 0] = math.nan
        return record

    monkeypatch.setattr(Trainer, "run_step", run_step)


@pytest.mark.parametrize("rate,advice", [
    ("0.05", "lower train.learning_rate (now 0.05), or check model.priors (weight_var, lengthscale, gamma_shape, "
             "position_var)"),
    ("0.9", "train.learning_rate 0.9 is far above the default 0.05: lower it"),
])
def test_divergence_stops_training_names_the_setting_and_writes_no_model(
        fault_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, rate: str, advice: str) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(f"train:\n  learning_rate: {rate}\n")
    out = tmp_path / "out"
    diverging_at(monkeypatch, 7)
    result = invoke("build", fault_world, "-o", out, *FAULT_FAST, "--iterations", "200", "--config", path)
    assert result.exit_code == 1, result.output
    assert error_line(result) == (f"Error: training diverged at step 8: weight_mean holds non-finite values; {advice}. "
                                  "No model was written.")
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

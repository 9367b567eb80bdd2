from __future__ import annotations

import pytest

from abhm_cli.config import Settings, dump_yaml, environment_overrides, parse_holdout, resolve_settings
from abhm_cli.errors import InputError, UsageError


def test_defaults_round_trip_through_yaml(tmp_path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(dump_yaml(Settings()))
    assert resolve_settings(path) == Settings()


def test_environment_names() -> None:
    env = {"ABHM_TRAIN_SEED": "4", "ABHM_PRIORS_WEIGHT_VAR": "9", "ABHM_MODEL_LEARN_POSITIONS": "false",
           "ABHM_MODEL_AGGREGATION_LENGTHSCALES": "5,1,0.1", "UNRELATED": "x"}
    assert environment_overrides(env) == {
        "train": {"seed": "4"},
        "model": {"priors": {"weight_var": "9"}, "learn_positions": "false", "aggregation_lengthscales": "5,1,0.1"},
    }
    s = resolve_settings(environ=env)
    assert s.train.seed == 4 and s.model.priors.weight_var == 9.0 and s.model.learn_positions is False
    assert s.model.aggregation_lengthscales == [5.0, 1.0, 0.1]


def test_flags_beat_environment_beat_yaml(tmp_path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("train:\n  seed: 1\n  iterations: 10\n  batch_size: 64\n")
    s = resolve_settings(path, {"train.seed": 3}, environ={"ABHM_TRAIN_SEED": "2", "ABHM_TRAIN_ITERATIONS": "20"})
    assert (s.train.seed, s.train.iterations, s.train.batch_size) == (3, 20, 64)


@pytest.mark.parametrize("text", ["train:\n  bogus: 1\n", "model:\n  placement: hexagonal\n",
                                  "train:\n  iterations: lots\n", "model:\n  hinge_spacing: -1\n", "- a list\n"])
def test_bad_yaml_settings_are_refused(tmp_path, text: str) -> None:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises((UsageError, InputError)) as info:
        resolve_settings(path)
    assert str(path) in info.value.line()


def test_missing_and_malformed_yaml_are_bad_input(tmp_path) -> None:
    with pytest.raises(InputError, match="no such file"):
        resolve_settings(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: [unclosed\n")
    with pytest.raises(InputError, match="not valid YAML"):
        resolve_settings(bad)


@pytest.mark.parametrize("spec,expected", [("none", None), ("blocks:0.1:40", (0.1, 40)), ("blocks:10:40", (0.1, 40))])
def test_holdout_specs(spec: str, expected) -> None:
    assert parse_holdout(spec) == expected


@pytest.mark.parametrize("spec", ["blocks:0.1", "rand:0.1:40", "blocks:0:40", "blocks:0.1:0", "blocks:x:40"])
def test_bad_holdout_specs(spec: str) -> None:
    with pytest.raises(UsageError):
        parse_holdout(spec)


def test_retired_settings_are_ignored_when_stored_and_refused_when_given(tmp_path) -> None:
    from abhm_cli.config import Settings, resolve_settings
    from abhm_cli.errors import UsageError

    stored = Settings().to_dict()
    stored["train"]["neighbour_refresh"] = 50  # what 0.1 wrote into model files and config.yaml
    assert Settings.from_dict(stored).train.iterations == Settings().train.iterations
    assert resolve_settings(base=stored, environ={}).train.seed == 0
    config = tmp_path / "old.yaml"
    config.write_text("train:\n  neighbour_refresh: 50\n")
    with pytest.raises(UsageError, match="'train.neighbour_refresh' was removed in 0.2"):
        resolve_settings(config, environ={})


@pytest.mark.parametrize("ros,message", [
    ({"pose_source": "gps"}, "ros.pose_source must be auto, tf, odom or pose, not 'gps'"),
    ({"cloud_z_min": 1.0, "cloud_z_max": 0.5}, "ros.cloud_z_min must not exceed ros.cloud_z_max"),
    ({"typestore": "ros3_future"}, "unknown typestore 'ros3_future'; one of .*ros2_humble"),
])
def test_ros_settings_are_validated_where_settings_are(ros, message) -> None:
    with pytest.raises(UsageError, match=message):
        resolve_settings(flags={f"ros.{k}": v for k, v in ros.items()}, environ={})
    with pytest.raises(UsageError, match=message):
        resolve_settings(environ={f"ABHM_ROS_{k.upper()}": str(v) for k, v in ros.items()})


def test_the_example_config_lists_every_setting_with_its_default() -> None:
    from pathlib import Path

    from abhm_cli.config import Settings, flatten, load_yaml

    example = load_yaml(Path(__file__).resolve().parent.parent / "examples" / "config.yaml")
    assert flatten(example) == flatten(Settings().to_dict())


def test_reading_settings_window_topics_and_poses() -> None:
    settings = resolve_settings(flags={"input.start": "+2.5", "input.end": "100", "ros.scan_topic": ["/a", "/b"]},
                                environ={})
    assert (settings.input.start, settings.input.end, settings.ros.scan_topic) == ("+2.5", "100", ["/a", "/b"])
    settings = resolve_settings(environ={"ABHM_ROS_SCAN_TOPIC": "/front/scan,/rear/scan", "ABHM_INPUT_START": "+1"})
    assert settings.ros.scan_topic == ["/front/scan", "/rear/scan"] and settings.input.start == "+1"
    # a setting that was optional before (scan_topic: null in an older build's config.yaml) still loads
    assert Settings.from_dict({"ros": {"scan_topic": None}}).ros.scan_topic == []
    assert Settings.from_dict({"ros": {"scan_topic": "/scan"}}).ros.scan_topic == ["/scan"]
    assert Settings.from_dict({"input": {"start": 12.5}}).input.start == "12.5"  # a YAML number: absolute
    assert "'+2.5'" in dump_yaml(resolve_settings(flags={"input.start": "+2.5"}, environ={}))  # quoted back

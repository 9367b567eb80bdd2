"""The publishing rule: unknown is never free, occupied stays occupied, thresholds are validated."""

from __future__ import annotations

import math

import numpy as np
import pytest

from abhm_cli.config import resolve_settings
from abhm_cli.errors import UsageError
from abhm_cli.observation import BoundsCoverage, ObservationRecord
from abhm_cli.publish import MapRule

NAN = math.nan


def test_unobserved_cells_are_unknown_whatever_p_says() -> None:
    rule = MapRule(occupied_thresh=0.65, free_thresh=0.25, min_observed_fraction=0.5, max_variance=None)
    p = np.array([0.05, 0.05, 0.4, 0.9, 0.9, 0.1])
    observed = np.array([1.0, 0.4, 1.0, 1.0, 0.0, 0.5])
    published = rule.publish(p, None, observed)
    np.testing.assert_allclose(published, [0.05, NAN, 0.4, 0.9, NAN, 0.1])  # no beam saw cell 4: a guess
    free, occupied = rule.classes(published)
    assert free.tolist() == [True, False, False, False, False, True]
    assert occupied.tolist() == [False, False, False, True, False, False]
    assert rule.counts(published) == {"free": 2, "occupied": 1, "unknown": 3}


def test_the_variance_test_and_switching_tests_off() -> None:
    p = np.array([0.05, 0.05, 0.05])
    variance = np.array([0.001, 0.2, 0.001])
    observed = np.array([1.0, 1.0, 0.0])
    rule = MapRule(max_variance=0.05)
    np.testing.assert_allclose(rule.publish(p, variance, observed), [0.05, NAN, NAN])
    np.testing.assert_allclose(MapRule(max_variance=None, min_observed_fraction=0.0).publish(p, variance, observed),
                               [0.05, 0.05, 0.05])
    assert MapRule(max_variance=None, min_observed_fraction=0.0).known(observed, variance) is None
    np.testing.assert_allclose(rule.publish(p, variance, None), [0.05, NAN, 0.05])  # no record: variance only


def test_descriptions_name_the_tests() -> None:
    record = ObservationRecord.from_cells(0.05, [(0, 0)])
    text = MapRule().describe(record)
    assert "observed by a training beam" in text["known"] and "variance at most 0.05" in text["known"]
    assert "hinges' bounds" in MapRule().describe(BoundsCoverage((0, 0, 1, 1)))["known"]
    assert text["rule"].startswith("occupied p >= 0.95; free p <= 0.25")


@pytest.mark.parametrize("flags,message", [
    ({"map.free_thresh": 0.96}, "map.free_thresh (0.96) must be below map.occupied_thresh (0.95)"),
    ({"map.occupied_thresh": 1.0}, "map.occupied_thresh must be > 0 and < 1"),
    ({"map.free_thresh": 0.0}, "map.free_thresh must be > 0 and < 1"),
    ({"map.min_observed_fraction": 1.5}, "map.min_observed_fraction must be >= 0 and <= 1"),
    ({"map.max_variance": 0.3}, "map.max_variance must be > 0 and <= 0.25"),
    ({"observation.resolution": 0.0}, "observation.resolution must be >= 0.001 and <= 10"),
    ({"input.frame_id": "my frame"}, "input.frame_id must be a frame name without spaces"),
])
def test_map_settings_are_validated(flags: dict, message: str) -> None:
    with pytest.raises(UsageError, match=message.replace("(", r"\(").replace(")", r"\)")):
        resolve_settings(None, flags, environ={})


def test_map_settings_come_from_the_environment_too() -> None:
    settings = resolve_settings(None, {}, environ={"ABHM_MAP_FREE_THRESH": "0.2", "ABHM_MAP_MAX_VARIANCE": "null"})
    assert settings.map.free_thresh == 0.2 and settings.map.max_variance is None
    assert MapRule.from_settings(settings.map) == MapRule(free_thresh=0.2, max_variance=None)

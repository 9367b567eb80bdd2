"""--start / --end: parsing, the checks before reading, and the window fixed by the first scan."""

from __future__ import annotations

import math

import pytest

from abhm_cli.errors import UsageError
from abhm_cli.time_window import TimeBound, TimeWindow, check_window, parse_time


def test_parse_absolute_and_relative() -> None:
    assert parse_time("12.5", "--start") == TimeBound(12.5, False)
    assert parse_time(" +3 ", "--start") == TimeBound(3.0, True)
    assert parse_time("1741395031.5", "--end") == TimeBound(1741395031.5, False)
    assert parse_time(None, "--end") is None
    assert str(TimeBound(3.0, True)) == "+3" and str(TimeBound(12.5, False)) == "12.5"


@pytest.mark.parametrize("text", ["soon", "", "+", "-5", "+-5", "++5", "nan", "inf", "+inf", "1e400"])
def test_parse_refuses(text: str) -> None:
    with pytest.raises(UsageError, match="--start must be a"):
        parse_time(text, "--start")


def test_start_must_precede_end_when_comparable() -> None:
    with pytest.raises(UsageError, match=r"--start \(20\) must be before --end \(10\)"):
        check_window(TimeBound(20, False), TimeBound(10, False), ("--start", "--end"))
    with pytest.raises(UsageError, match=r"\(\+5\) must be before --end \(\+5\)"):
        TimeWindow(TimeBound(5, True), TimeBound(5, True))
    TimeWindow(TimeBound(1e9, False), TimeBound(5, True))  # not comparable before the first scan is known


def test_relative_bounds_count_from_the_first_scan() -> None:
    window = TimeWindow(TimeBound(2, True), TimeBound(5, True))
    assert window.active and window.describe() == "- .. - s"
    got = [t for t in (100.0, 101.0, 102.0, 103.5, 105.0, 105.5, 99.0) if window.inside(t)]
    assert got == [102.0, 103.5, 105.0]  # closed at both ends; 99 is before the window
    assert (window.origin, window.low, window.high) == (100.0, 102.0, 105.0)
    assert window.past_end(105.5) and not window.past_end(105.0)
    assert window.to_dict() == {"start": "+2", "end": "+5", "from": 102.0, "to": 105.0}
    assert window.warnings == []


def test_mixed_bounds_checked_at_the_first_scan() -> None:
    window = TimeWindow(TimeBound(200, False), TimeBound(50, True))
    with pytest.raises(UsageError, match=r"--start \(200\) is not before --end \(\+50\) for the log's first scan "
                                         r"at 100 s: the window is empty"):
        window.inside(100.0)


def test_absolute_start_before_the_log_is_warned() -> None:
    window = TimeWindow(TimeBound(12.5, False), None)  # e.g. start: +12.5 unquoted in YAML
    assert window.inside(1741395031.0) and window.high == math.inf
    assert window.warnings == ["--start 12.5 is before the first scan (1.74139503e+09 s) and skips nothing; "
                               "--start +12.5 would count from it"]


def test_inactive_window() -> None:
    window = TimeWindow()
    assert not window.active and window.inside(-5.0) and not window.past_end(1e300)

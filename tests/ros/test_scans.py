"""read_ros_scans: round trips through every container, stamp order, REP 117, the real Intel files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import CONTAINERS, RosSettings, RosStats, read_ros_scans, write_ros_log
from abhm_cli.time_window import TimeWindow, parse_time
from tests.ros.helpers import INTEL, LS, MAX, NAMES, Msgs, assert_poses, make_scans, moving_tf, read, static_tf, write_custom


@pytest.mark.parametrize("container", CONTAINERS)
def test_laserscan_round_trip(tmp_path: Path, container: str) -> None:
    scans = make_scans()
    path = tmp_path / NAMES[container]
    write_ros_log(path, scans, container=container)
    got, stats = read(path)
    assert_poses(got, scans)
    for a, b in zip(got, scans):
        np.testing.assert_array_equal(a.ranges, b.ranges.astype(np.float32))
        np.testing.assert_allclose(a.angles, b.angles, atol=1e-6)
        assert a.max_range == MAX and a.source == path.name
    assert [s.index for s in got] == list(range(len(scans)))
    assert (stats.messages, stats.scans, stats.skipped) == (len(scans), len(scans), {})
    assert (stats.scan_topic, stats.pose_source, stats.fixed_frame) == ("/scan", "tf", "odom")
    assert stats.warnings == []


@pytest.mark.parametrize("container", CONTAINERS)
def test_pointcloud2_round_trip(tmp_path: Path, container: str) -> None:
    scans = make_scans(12)
    path = tmp_path / NAMES[container]
    write_ros_log(path, scans, container=container, message="pointcloud2", laser_offset=(-0.1, 0.3, 0.5))
    got, stats = read(path)
    assert_poses(got, scans)
    for a, b in zip(got, scans):
        hit = b.ranges < MAX
        np.testing.assert_allclose(a.ranges, b.ranges[hit], rtol=1e-6)
        np.testing.assert_allclose(a.angles, b.angles[hit], atol=1e-6)
        assert np.all(np.diff(a.angles) >= 0) and a.max_range == math.inf
    assert stats.scan_type == "sensor_msgs/msg/PointCloud2"


def test_every_container_reads_back_identical(tmp_path: Path) -> None:
    scans = make_scans(30, seed=4)
    results = []
    for container in CONTAINERS:
        path = tmp_path / NAMES[container]
        write_ros_log(path, scans, container=container, laser_offset=(0.3, -0.1, 0.2))
        results.append(read(path)[0])
    first = results[0]
    for other in results[1:]:
        assert len(other) == len(first)
        for a, b in zip(first, other):
            assert (a.t, a.x, a.y, a.theta, a.max_range) == (b.t, b.x, b.y, b.theta, b.max_range)
            np.testing.assert_array_equal(a.ranges, b.ranges)
            np.testing.assert_array_equal(a.angles, b.angles)


def test_several_logs_merge_in_time(tmp_path: Path) -> None:
    scans = make_scans(20)
    write_ros_log(tmp_path / "a.bag", scans[::2], container="ros1")
    write_ros_log(tmp_path / "b.mcap", scans[1::2], container="mcap")
    got, stats = read([tmp_path / "b.mcap", tmp_path / "a.bag"])
    assert_poses(got, scans)
    assert [s.index for s in got] == list(range(20))
    assert [s.source for s in got[:4]] == ["a.bag", "b.mcap", "a.bag", "b.mcap"]


def test_no_extrapolation_skips_and_counts(tmp_path: Path) -> None:
    m = Msgs(False)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.1, np.ones(3))) for s in np.arange(10.0)]
    items += moving_tf(m, np.array([2.0, 6.5]), np.array([2.0, 6.5]))
    items.append(static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0])))
    got, stats = read(write_custom(tmp_path / "part", items))
    assert [s.t for s in got] == [2.0, 3.0, 4.0, 5.0, 6.0]
    np.testing.assert_allclose([s.x for s in got], [2.0, 3.0, 4.0, 5.0, 6.0])
    assert stats.skipped == {"extrapolation": 5} and stats.messages == 10 and stats.scans == 5
    late = [("/scan", LS, 9.0, m.laserscan(9.0, "laser", 0, 0.1, np.ones(3)))] + items[10:]
    with pytest.raises(InputError, match=r"no scan on /scan has a pose in odom \(1 extrapolation\)"):
        read(write_custom(tmp_path / "none", late))


def test_ranges_follow_rep117(tmp_path: Path) -> None:
    m = Msgs(False)
    ranges = np.array([np.inf, 0.05, 2.0, np.nan, -np.inf, 0.0, 12.0], np.float32)
    items = [("/scan", LS, 1.0, m.laserscan(1.0, "laser", 0, 0.1, ranges, range_min=0.1, range_max=8.0)),
             *moving_tf(m, np.array([0.0, 2.0]), np.zeros(2)),
             static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    (scan,), _ = read(write_custom(tmp_path / "rep117", items))
    np.testing.assert_array_equal(scan.ranges, [8.0, np.nan, 2.0, np.nan, np.nan, np.nan, 12.0])
    assert scan.max_range == 8.0


def test_rep117_is_applied_per_scan_within_a_batch(tmp_path: Path) -> None:
    # clean and dirty scans of different lengths and limits in one batch: each is fixed by its own limits
    m = Msgs(False)
    scans = [(np.array([1.0, 2.0, 3.0], np.float32), 0.0, 8.0),
             (np.array([np.inf, 4.0], np.float32), 0.0, 5.0),
             (np.array([0.05, 6.0, 7.0, 1.0], np.float32), 0.1, 8.0),
             (np.array([np.inf, 2.0, 9.0], np.float32), 0.0, np.inf)]
    items = [("/scan", LS, 1.0 + 0.1 * i, m.laserscan(1.0 + 0.1 * i, "laser", 0, 0.1, r, range_min=lo, range_max=hi))
             for i, (r, lo, hi) in enumerate(scans)]
    items += [*moving_tf(m, np.array([0.0, 2.0]), np.zeros(2)),
              static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    got, _ = read(write_custom(tmp_path / "rep117_batch", items))
    expected = [[1.0, 2.0, 3.0], [5.0, 4.0], [np.nan, 6.0, 7.0, 1.0], [np.inf, 2.0, 9.0]]
    assert len(got) == 4
    for scan, want in zip(got, expected):
        np.testing.assert_array_equal(scan.ranges, want)


def carmen_scans(path: Path) -> list[tuple[float, float, float, float, np.ndarray]]:
    out = []
    with open(path) as f:
        for line in f:
            fields = line.split()
            if fields and fields[0] == "FLASER":
                n = int(fields[1])
                x, y, theta = map(float, fields[2 + n:5 + n])
                out.append((float(fields[8 + n]), x, y, theta, np.array(fields[2:2 + n], dtype=float)))
    return sorted(out, key=lambda s: s[0])  # 4 lines of the log are out of time order; the bags are not


def test_intel_ros_files_match_carmen(shared_data: Path) -> None:
    intel = shared_data / "intel"
    carmen = carmen_scans(intel / "intel.gfs.log")
    angles = -math.pi / 2 + np.arange(180) * math.pi / 180
    first = None
    for name in INTEL:
        got, stats = read(intel / name)
        assert len(got) == len(carmen) == 910 and stats.skipped == {} and stats.fixed_frame == "odom"
        for scan, (t, x, y, theta, ranges) in zip(got, carmen):
            assert abs(scan.t - t) < 1e-6
            assert abs(scan.x - x) < 1e-6 and abs(scan.y - y) < 1e-6
            assert abs(math.remainder(scan.theta - theta, math.tau)) < 1e-6
            np.testing.assert_array_equal(scan.ranges, ranges.astype(np.float32))
            np.testing.assert_allclose(scan.angles, angles, atol=1e-6)
        if first is None:
            first = got
            continue
        for a, b in zip(first, got):
            assert (a.t, a.x, a.y, a.theta) == (b.t, b.x, b.y, b.theta)
            np.testing.assert_array_equal(a.ranges, b.ranges)


# -- the time window (--start / --end) ----------------------------------------------------------


def read_window(paths: list[Path] | Path, start: str | None, end: str | None, **options: object):
    window = TimeWindow(parse_time(start, "--start"), parse_time(end, "--end"))
    stats = RosStats()
    paths = paths if isinstance(paths, list) else [paths]
    return list(read_ros_scans(paths, RosSettings(**options), stats, window=window)), stats, window


def test_window_relative_and_absolute(tmp_path: Path) -> None:
    scans = make_scans(20)  # t = 100.0, 100.1, ... 101.9
    path = tmp_path / "log.bag"
    write_ros_log(path, scans, container="ros1")
    got, stats, window = read_window(path, "+0.5", "+1.2")
    assert [s.t for s in got] == pytest.approx([100.5 + 0.1 * i for i in range(8)])
    assert [s.index for s in got] == list(range(8))
    assert (stats.messages, stats.scans, stats.skipped) == (20, 8, {"window": 12})
    assert (window.low, window.high) == pytest.approx((100.5, 101.2))
    assert_poses(got, scans[5:13])
    got, stats, _ = read_window(path, "101.0", None)
    assert [s.t for s in got] == pytest.approx([101.0 + 0.1 * i for i in range(10)]) and stats.skipped == {"window": 10}
    got, stats, window = read_window(path, "50", "+0.15")
    assert len(got) == 2 and window.warnings and "--start 50 is before the first scan" in stats.warnings[0]


def test_window_stops_reading_after_its_end(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from abhm_cli.ros.log import RosLog

    path = tmp_path / "log.mcap"
    write_ros_log(path, make_scans(3000, beams=11), container="mcap")
    seen = [0]
    original = RosLog.messages

    def counting(self, topics):  # type: ignore[no-untyped-def]
        for item in original(self, topics):
            if item.topic == "/scan":
                seen[0] += 1
            yield item

    monkeypatch.setattr(RosLog, "messages", counting)
    got, stats, _ = read_window(path, None, "+1")
    assert len(got) == 11 and stats.skipped == {"window": 2989} and stats.messages == 3000
    assert seen[0] < 1000  # the reorder window holds back 512: the rest of the log is never read


def test_window_before_poses_and_across_logs(tmp_path: Path) -> None:
    m = Msgs(False)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.1, np.ones(3))) for s in np.arange(10.0)]
    items += moving_tf(m, np.array([2.0, 6.5]), np.array([2.0, 6.5]))
    items.append(static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0])))
    got, stats, _ = read_window(write_custom(tmp_path / "part", items), "+1", "+4")
    # 0 and 5..9 are outside the window; 1 is inside it but before the poses
    assert [s.t for s in got] == [2.0, 3.0, 4.0] and stats.skipped == {"window": 6, "extrapolation": 1}
    scans = make_scans(20)
    write_ros_log(tmp_path / "a.bag", scans[10:], container="ros1")
    write_ros_log(tmp_path / "b.mcap", scans[:10], container="mcap")
    got, stats, _ = read_window([tmp_path / "a.bag", tmp_path / "b.mcap"], "+0.75", "+1.05")  # from b's first scan
    assert [s.t for s in got] == pytest.approx([100.8, 100.9, 101.0])
    with pytest.raises(InputError, match=r"a.bag: no scan on /scan in the window 1000 .. 2000 s has a pose in odom "
                                         r"\(10 window\)"):
        read_window(tmp_path / "a.bag", "1000", "2000")

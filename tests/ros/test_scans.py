"""read_ros_scans: round trips through every container, stamp order, REP 117, the real Intel files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import CONTAINERS, write_ros_log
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

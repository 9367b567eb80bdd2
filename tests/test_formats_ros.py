from __future__ import annotations

import math
import sqlite3
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.ros import RosOptions, RosStats, is_ros_log, open_ros_log, read_ros_scans
from abhm_cli.formats.ros_write import CONTAINERS, ros1_typestore, ros2_typestore, write_ros_log
from abhm_cli.poses import quat_from_yaw
from abhm_cli.scan import Scan

NAMES = {"ros1": "log.bag", "ros2-sqlite3": "log_db3", "ros2-mcap": "log_mcap", "mcap": "log.mcap",
         "mcap-ros1": "log_ros1.mcap"}
MAX = 10.0


def make_scans(n: int = 24, beams: int = 61, t0: float = 100.0, seed: int = 0) -> list[Scan]:
    rng = np.random.default_rng(seed)
    angles = np.linspace(-2.0, 2.0, beams)
    scans = []
    for i in range(n):
        ranges = rng.uniform(0.3, 9.5, beams)
        ranges[::7] = MAX  # no return
        scans.append(Scan(i, t0 + 0.1 * i, 0.25 * i, 0.5 * math.sin(0.3 * i), -0.2 + 0.13 * i, angles, ranges, MAX))
    return scans


def read(paths: list[Path] | Path, **options: Any) -> tuple[list[Scan], RosStats]:
    stats = RosStats()
    paths = paths if isinstance(paths, list) else [paths]
    return list(read_ros_scans(paths, RosOptions(**options), stats)), stats


def assert_poses(got: list[Scan], want: list[Scan], tol: float = 1e-9) -> None:
    assert len(got) == len(want)
    for a, b in zip(got, want):
        assert a.t == pytest.approx(b.t, abs=1e-9)
        assert abs(a.x - b.x) < tol and abs(a.y - b.y) < tol
        assert abs(math.remainder(a.theta - b.theta, math.tau)) < tol


# -- custom logs: any message, ROS 2 sqlite3 or ROS 1 bag ---------------------------------------


class Msgs:
    """Builds messages for one typestore (ROS 1 headers carry a seq)."""

    def __init__(self, ros1: bool) -> None:
        self.ros1 = ros1
        self.store = ros1_typestore() if ros1 else ros2_typestore()
        self.t = self.store.types

    def header(self, stamp: float, frame: str) -> Any:
        ns = int(round(stamp * 1e9))
        time = self.t["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        extra = {"seq": 0} if self.ros1 else {}
        return self.t["std_msgs/msg/Header"](stamp=time, frame_id=frame, **extra)

    def laserscan(self, stamp: float, frame: str, angle_min: float, inc: float, ranges: np.ndarray,
                  time_inc: float = 0.0, range_min: float = 0.0, range_max: float = MAX) -> Any:
        return self.t["sensor_msgs/msg/LaserScan"](
            header=self.header(stamp, frame), angle_min=angle_min, angle_max=angle_min + inc * (len(ranges) - 1),
            angle_increment=inc, time_increment=time_inc, scan_time=0.0, range_min=range_min, range_max=range_max,
            ranges=np.asarray(ranges, np.float32), intensities=np.zeros(0, np.float32))

    def pose(self, xyz: tuple[float, float, float], q: np.ndarray) -> tuple[Any, Any]:
        t = self.t
        return (t["geometry_msgs/msg/Vector3"](x=xyz[0], y=xyz[1], z=xyz[2]),
                t["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))

    def tf(self, stamp: float, parent: str, child: str, xyz: tuple[float, float, float], q: np.ndarray) -> Any:
        t = self.t
        vec, rot = self.pose(xyz, q)
        ts = t["geometry_msgs/msg/TransformStamped"](
            header=self.header(stamp, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](translation=vec, rotation=rot))
        return t["tf2_msgs/msg/TFMessage"](transforms=[ts])

    def pose_stamped(self, stamp: float, frame: str, xyz: tuple[float, float, float], q: np.ndarray) -> Any:
        t = self.t
        point = t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2])
        _, rot = self.pose(xyz, q)
        return t["geometry_msgs/msg/PoseStamped"](
            header=self.header(stamp, frame), pose=t["geometry_msgs/msg/Pose"](position=point, orientation=rot))

    def odometry(self, stamp: float, frame: str, child: str, xyz: tuple[float, float, float], q: np.ndarray) -> Any:
        t = self.t
        point = t["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2])
        _, rot = self.pose(xyz, q)
        zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        return t["nav_msgs/msg/Odometry"](
            header=self.header(stamp, frame), child_frame_id=child,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](position=point, orientation=rot), covariance=np.arange(36.0)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)))

    def cloud(self, stamp: float, frame: str, xyz: np.ndarray) -> Any:
        t = self.t
        pts = np.ascontiguousarray(xyz, dtype="<f4")
        fields = [t["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("xyz")]
        return t["sensor_msgs/msg/PointCloud2"](
            header=self.header(stamp, frame), height=1, width=pts.shape[0], fields=fields, is_bigendian=False,
            point_step=12, row_step=12 * pts.shape[0], data=np.frombuffer(pts.tobytes(), np.uint8), is_dense=True)


def write_custom(path: Path, items: list[tuple[str, str, float, Any]], ros1: bool = False,
                 compression: str | None = None) -> Path:
    """(topic, msgtype, stamp s, message) -> a ROS 2 sqlite3 bag, or a ROS 1 bag (optionally compressed)."""
    m = Msgs(ros1)
    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
        if compression:
            writer.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
        serialize = m.store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer as Writer2

        writer = Writer2(path, version=9)
        serialize = m.store.serialize_cdr
    with writer:
        conns: dict[str, Any] = {}
        for topic, msgtype, stamp, msg in sorted(items, key=lambda x: x[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=m.store)
            writer.write(conns[topic], int(round(stamp * 1e9)), bytes(serialize(msg, msgtype)))
    return path


LS, TF, PS, PC, OD = ("sensor_msgs/msg/LaserScan", "tf2_msgs/msg/TFMessage", "geometry_msgs/msg/PoseStamped",
                      "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry")


def moving_tf(m: Msgs, stamps: np.ndarray, xs: np.ndarray, parent: str = "odom", child: str = "base_link",
              topic: str = "/tf") -> list[tuple[str, str, float, Any]]:
    return [(topic, TF, float(s), m.tf(float(s), parent, child, (float(x), 0.0, 0.0), np.array([0, 0, 0, 1.0])))
            for s, x in zip(stamps, xs)]


def static_tf(m: Msgs, parent: str, child: str, xyz: tuple[float, float, float], q: np.ndarray,
              stamp: float = 0.0) -> tuple[str, str, float, Any]:
    return ("/tf_static", TF, stamp, m.tf(stamp, parent, child, xyz, q))


# -- containers: round trips and parity ---------------------------------------------------------


def test_is_ros_log(tmp_path: Path) -> None:
    write_ros_log(tmp_path / "b", make_scans(3), container="ros2-sqlite3")
    assert is_ros_log(tmp_path / "b")
    for name in ("a.bag", "a.db3", "a.MCAP"):
        (tmp_path / name).write_bytes(b"x")
        assert is_ros_log(tmp_path / name)
    (tmp_path / "c.log").write_text("FLASER 0")
    (tmp_path / "d").mkdir()
    assert not is_ros_log(tmp_path / "c.log") and not is_ros_log(tmp_path / "d")
    (tmp_path / "d" / "run_0.mcap").write_bytes(b"x")  # a recording that was never closed
    assert is_ros_log(tmp_path / "d")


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


def test_odometry_gives_the_same_poses_as_tf(tmp_path: Path) -> None:
    scans = make_scans()
    path = tmp_path / "log.bag"
    write_ros_log(path, scans, container="ros1", laser_offset=(0.4, 0.1, -0.3))
    via_tf, _ = read(path, pose_source="tf")
    via_odom, stats = read(path, pose_source="odom")
    assert (stats.pose_source, stats.pose_topic) == ("odom", "/odom")
    assert_poses(via_odom, via_tf, tol=1e-12)
    assert_poses(via_odom, scans)
    via_topic, stats = read(path, pose_topic="/odom")
    assert stats.pose_source == "odom"


def test_several_logs_merge_in_time(tmp_path: Path) -> None:
    scans = make_scans(20)
    write_ros_log(tmp_path / "a.bag", scans[::2], container="ros1")
    write_ros_log(tmp_path / "b.mcap", scans[1::2], container="mcap")
    got, stats = read([tmp_path / "b.mcap", tmp_path / "a.bag"])
    assert_poses(got, scans)
    assert [s.index for s in got] == list(range(20))
    assert [s.source for s in got[:4]] == ["a.bag", "b.mcap", "a.bag", "b.mcap"]


def test_decoded_from_bytes_equals_typestore(tmp_path: Path) -> None:
    """The fast decoders give what rosbags' deserialiser gives (ROS 1 and CDR)."""
    from rosbags.highlevel import AnyReader

    scans = make_scans(5)
    for container, name in (("ros1", "a.bag"), ("ros2-sqlite3", "b")):
        path = tmp_path / name
        write_ros_log(path, scans, container=container)
        got, _ = read(path)
        with AnyReader([path]) as reader:
            conns = [c for c in reader.connections if c.topic == "/scan"]
            msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages(connections=conns)]
        for scan, msg in zip(got, msgs):
            assert scan.t == msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            np.testing.assert_array_equal(scan.ranges, msg.ranges)
            beams = np.arange(len(msg.ranges))
            np.testing.assert_array_equal(scan.angles, np.float64(msg.angle_min) + np.float64(msg.angle_increment) * beams)


# -- scan topic and pose choices ----------------------------------------------------------------


def test_scan_topic_choice_and_errors(tmp_path: Path) -> None:
    m = Msgs(False)
    r = np.full(5, 2.0)
    items = [("/front", LS, 1.0, m.laserscan(1.0, "laser", 0, 0.1, r)),
             ("/rear", LS, 1.0, m.laserscan(1.0, "laser", 0, 0.1, r)),
             *moving_tf(m, np.array([0.0, 2.0]), np.array([0.0, 1.0])),
             static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    path = write_custom(tmp_path / "two", items)
    with pytest.raises(InputError, match=r"several scan topics: /front, /rear; choose one with --scan-topic"):
        read(path)
    with pytest.raises(InputError, match=r"topic /tf is tf2_msgs/msg/TFMessage, not a scan type.*/front, /rear"):
        read(path, scan_topic="/tf")
    with pytest.raises(InputError, match=r"scan topic /side not found; scan topics: /front, /rear"):
        read(path, scan_topic="/side")
    got, stats = read(path, scan_topic="/rear")
    assert len(got) == 1 and stats.scan_topic == "/rear" and got[0].x == pytest.approx(0.5)


def test_no_scans_and_no_poses_errors(tmp_path: Path) -> None:
    m = Msgs(False)
    only_tf = write_custom(tmp_path / "tf_only", moving_tf(m, np.array([0.0, 1.0]), np.zeros(2)))
    with pytest.raises(InputError, match=r"no scans: .*topics: /tf \(tf2_msgs/msg/TFMessage\)"):
        read(only_tf)
    scans_only = write_custom(tmp_path / "scans_only", [("/scan", LS, 1.0, m.laserscan(1.0, "laser", 0, 0.1, np.ones(3)))])
    with pytest.raises(InputError, match=r"no poses for the scans on /scan \(frame 'laser'\)"):
        read(scans_only)
    with pytest.raises(InputError, match=r"--pose-source odom but the log has no nav_msgs/Odometry"):
        read(scans_only, pose_source="odom")
    with pytest.raises(UsageError):
        read(scans_only, pose_source="gps")


def test_pose_topic_source_and_static_body_frame(tmp_path: Path) -> None:
    m = Msgs(False)
    stamps = np.arange(5) * 1.0
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.1, np.ones(3))) for s in stamps]
    items += [("/amcl", PS, float(s), m.pose_stamped(float(s), "map", (float(s), 1.0, 0.0), quat_from_yaw(np.array(0.5 * s))))
              for s in stamps]
    items.append(static_tf(m, "base_link", "laser", (0.5, 0.0, 0.0), np.array([0, 0, 0, 1.0])))
    path = write_custom(tmp_path / "amcl", items)
    got, stats = read(path)
    assert (stats.pose_source, stats.pose_topic, stats.fixed_frame) == ("pose", "/amcl", "map")
    for s, scan in zip(stamps, got):
        yaw = 0.5 * s
        assert scan.x == pytest.approx(s + 0.5 * math.cos(yaw)) and scan.y == pytest.approx(1.0 + 0.5 * math.sin(yaw))
        assert scan.theta == pytest.approx(math.remainder(yaw, math.tau))


@pytest.mark.parametrize("ros1", [False, True])
def test_odometry_topics_choice_and_unlinked_child(tmp_path: Path, ros1: bool) -> None:
    m = Msgs(ros1)
    stamps = np.arange(4.0)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.1, np.ones(3))) for s in stamps]
    for topic, dx in (("/wheel_odom", 0.0), ("/visual_odom", 100.0)):
        items += [(topic, OD, float(s), m.odometry(float(s), "odom", "base_link", (s + dx, 0.0, 0.0), quat_from_yaw(np.array(0.1 * s))))
                  for s in stamps]
    path = write_custom(tmp_path / ("o.bag" if ros1 else "o"), items, ros1=ros1)
    with pytest.raises(InputError, match=r"several odom topics: /visual_odom, /wheel_odom; choose one with --pose-topic"):
        read(path)
    with pytest.raises(InputError, match=r"pose topic /scan is not a nav_msgs/Odometry"):
        read(path, pose_topic="/scan")
    got, stats = read(path, pose_topic="/visual_odom")
    # no tf_static links base_link to the laser: the odometry is taken as the laser's own pose
    assert [s.x for s in got] == [100.0, 101.0, 102.0, 103.0] and stats.fixed_frame == "odom"
    np.testing.assert_allclose([s.theta for s in got], 0.1 * stamps)
    assert any("odometry child frame 'base_link' is not above the scan frame 'laser'" in w for w in stats.warnings)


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


def test_old_tf_messages_of_ros1(tmp_path: Path) -> None:
    m = Msgs(True)
    stamps = np.arange(3.0)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.1, np.ones(3))) for s in stamps]
    for s in stamps:
        msg = m.t["tf/msg/tfMessage"](transforms=m.tf(float(s), "odom", "laser", (s, 0, 0), np.array([0, 0, 0, 1.0])).transforms)
        items.append(("/tf", "tf/msg/tfMessage", float(s), msg))
    path = write_custom(tmp_path / "old.bag", items, ros1=True)
    from rosbags.rosbag1 import Reader

    with Reader(path) as reader:
        assert {c.topic: c.msgtype for c in reader.connections}["/tf"] == "tf/msg/tfMessage"
    got, stats = read(path)
    assert [s.x for s in got] == [0.0, 1.0, 2.0] and stats.pose_source == "tf"


def test_fixed_frame_defaults_to_the_tree_root(tmp_path: Path) -> None:
    m = Msgs(True)  # ROS 1 this time, and frames with a leading slash
    stamps = np.arange(4.0)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "/laser", 0, 0.1, np.ones(3))) for s in stamps]
    items += moving_tf(m, stamps, stamps, parent="/odom", child="/base_link")
    items += [("/tf", TF, float(s), m.tf(float(s), "map", "odom", (0.0, 10.0, 0.0), np.array([0, 0, 0, 1.0]))) for s in stamps]
    items.append(static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0])))
    path = write_custom(tmp_path / "map.bag", items, ros1=True)
    got, stats = read(path)
    assert stats.fixed_frame == "map" and [s.y for s in got] == [10.0] * 4
    got, stats = read(path, fixed_frame="odom")
    assert stats.fixed_frame == "odom" and [s.y for s in got] == [0.0] * 4
    with pytest.raises(InputError, match=r"scan frame 'laser' is not connected to the fixed frame 'world'"):
        read(path, fixed_frame="world")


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


def test_upside_down_laser_is_mirrored(tmp_path: Path) -> None:
    m = Msgs(False)
    flip = np.array([1.0, 0.0, 0.0, 0.0])  # roll = pi
    angles = np.array([-0.5, 0.0, 0.5])
    items = [("/scan", LS, 1.0, m.laserscan(1.0, "laser", -0.5, 0.5, np.array([2.0, 3.0, MAX]))),
             *moving_tf(m, np.array([0.0, 2.0]), np.zeros(2)),
             static_tf(m, "base_link", "laser", (0.1, 0, 0.3), flip)]
    (scan,), _ = read(write_custom(tmp_path / "flip", items))
    assert scan.theta == pytest.approx(0.0) and scan.x == pytest.approx(0.1)
    np.testing.assert_allclose(scan.angles, -angles, atol=1e-7)
    np.testing.assert_allclose(scan.ranges, [2.0, 3.0, MAX], rtol=1e-6)


def test_deskew_puts_endpoints_where_they_were_measured(tmp_path: Path) -> None:
    """A robot driving at 2 m/s towards a wall at x = 10; beams 10 ms apart."""
    m = Msgs(False)
    v, dt, n = 2.0, 0.01, 21
    angles = np.linspace(-0.5, 0.5, n)
    beam_x = v * (1.0 + dt * np.arange(n))  # laser x when beam i is measured (scan stamped at t = 1)
    ranges = (10.0 - beam_x) / np.cos(angles)
    items = [("/scan", LS, 1.0, m.laserscan(1.0, "laser", -0.5, 0.05, ranges, time_inc=dt, range_max=50.0)),
             *moving_tf(m, np.array([0.0, 3.0]), np.array([0.0, 3.0 * v])),
             static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    path = write_custom(tmp_path / "skew", items)
    (plain,), _ = read(path)
    (fixed,), _ = read(path, deskew=True)
    for scan, ok in ((plain, False), (fixed, True)):
        end_x = scan.x + scan.ranges * np.cos(scan.theta + scan.angles)
        assert np.allclose(end_x, 10.0, atol=1e-5) == ok
    assert fixed.x == pytest.approx(2.0) and plain.x == pytest.approx(2.0)
    assert np.abs(plain.x + plain.ranges * np.cos(plain.angles) - 10.0).max() > 0.3


def test_deskew_needs_a_pose_for_every_beam(tmp_path: Path) -> None:
    m = Msgs(False)
    items = [("/scan", LS, 1.0, m.laserscan(1.0, "laser", 0, 0.1, np.ones(11), time_inc=0.1)),
             ("/scan", LS, 1.5, m.laserscan(1.5, "laser", 0, 0.1, np.ones(11), time_inc=0.1)),
             *moving_tf(m, np.array([0.0, 2.2]), np.zeros(2)),
             static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    got, stats = read(write_custom(tmp_path / "skew", items), deskew=True)
    assert [s.t for s in got] == [1.0] and stats.skipped == {"extrapolation": 1}


def test_pointcloud_height_band_in_a_chosen_frame(tmp_path: Path) -> None:
    m = Msgs(False)
    pts = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.05], [3.0, 0.0, 0.5], [0.0, -1.0, -0.45], [np.nan, 0, 0]])
    items = [("/points", PC, 1.0, m.cloud(1.0, "lidar", pts)),
             *moving_tf(m, np.array([0.0, 2.0]), np.zeros(2)),
             static_tf(m, "base_link", "lidar", (0, 0, 0.5), np.array([0, 0, 0, 1.0]))]
    path = write_custom(tmp_path / "cloud", items)
    (scan,), _ = read(path)  # band -0.1..0.1 in the lidar frame
    np.testing.assert_allclose(scan.angles, [0.0, math.pi / 2], atol=1e-7)
    np.testing.assert_allclose(scan.ranges, [1.0, 2.0], rtol=1e-6)
    (scan,), _ = read(path, cloud_frame="base_link", cloud_z_min=-0.1, cloud_z_max=0.1)  # lidar z -0.5 is base z 0
    np.testing.assert_allclose(scan.angles, [-math.pi / 2], atol=1e-7)
    np.testing.assert_allclose(scan.ranges, [1.0], rtol=1e-6)
    with pytest.raises(InputError, match=r"1 empty"):
        read(path, cloud_z_min=5.0, cloud_z_max=6.0)


# -- damage and bad input -----------------------------------------------------------------------


@pytest.mark.parametrize("name,content,message", [
    ("e.bag", b"", "empty file"),
    ("e.mcap", b"", "empty file"),
    ("e.db3", b"", "empty file"),
    ("old.bag", b"#ROSBAG V1.2\n" + bytes(64), "format 1.2 is older than 2.0"),
    ("j.bag", b"not a bag at all", "not a ROS bag"),
    ("j.mcap", b"not an mcap file", "not an MCAP file"),
    ("j.db3", b"not sqlite either", "not an SQLite database"),
])
def test_bad_files_raise_input_error(tmp_path: Path, name: str, content: bytes, message: str) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError, match=message) as info:
        read(path)
    assert info.value.path == str(path)


def test_missing_and_non_bag_directory(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read(tmp_path / "nope.bag")
    (tmp_path / "dir").mkdir()
    with pytest.raises(InputError, match="without metadata.yaml is not a rosbag2 bag"):
        read(tmp_path / "dir")
    with pytest.raises(InputError, match="no ROS log given"):
        read([])


@pytest.mark.parametrize("container", ["ros2-mcap", "ros2-sqlite3"])
def test_rosbag2_directory_without_metadata(tmp_path: Path, container: str) -> None:
    scans = make_scans(8)
    path = tmp_path / "unclosed"
    write_ros_log(path, scans, container=container)
    (path / "metadata.yaml").unlink()
    assert is_ros_log(path)
    got, stats = read(path)
    assert_poses(got, scans)
    assert any("no metadata.yaml" in w for w in stats.warnings)


def big_scans() -> list[Scan]:
    return make_scans(150, beams=361, seed=9)


def test_bag_without_index_reads_record_by_record(tmp_path: Path) -> None:
    scans = make_scans(10)
    write_ros_log(tmp_path / "a.bag", scans, container="ros1")
    raw = (tmp_path / "a.bag").read_bytes()
    at = raw.index(b"index_pos=") + len(b"index_pos=")
    (tmp_path / "b.bag").write_bytes(raw[:at] + bytes(8) + raw[at + 8:])  # as left by a killed recorder
    got, stats = read(tmp_path / "b.bag")
    assert_poses(got, scans)
    assert any("no index" in w and "record by record" in w for w in stats.warnings)


def minute_bag(path: Path, compression: str | None, extra: list[tuple[str, str, float, Any]] | None = None) -> Path:
    """A ROS 1 bag of 600 scans of 720 beams over 60 s, with tf (and ``extra`` messages)."""
    m = Msgs(True)
    stamps = np.arange(0.0, 60.0, 0.1)
    rng = np.random.default_rng(2)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.01, rng.uniform(1, 9, 720))) for s in stamps]
    items += moving_tf(m, stamps, stamps)
    items.append(static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0])))
    return write_custom(path, items + (extra or []), ros1=True, compression=compression)


def ros1_messages(path: Path, topics: set[str] | None, use_index: bool) -> tuple[list[tuple[str, int, bytes]], Any]:
    from abhm_cli.formats.ros import _Ros1Records

    with open(path, "rb") as stream:
        records = _Ros1Records(stream, use_index=use_index)
        if use_index:
            records.read_index()
        got = [(records.conns[cid][0], stamp, bytes(raw)) for cid, stamp, raw in records.messages(topics)]
    return got, records


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_bag_index_finds_the_same_messages_as_a_walk(tmp_path: Path, compression: str | None) -> None:
    m = Msgs(True)
    poses = [("/pose", PS, s + 0.05, m.pose_stamped(s + 0.05, "map", (s, 0.0, 0.0), np.array([0, 0, 0, 1.0])))
             for s in np.arange(0.0, 60.0, 0.3).tolist()]
    path = minute_bag(tmp_path / "many.bag", compression, extra=poses)
    for topics in ({"/scan"}, {"/tf", "/tf_static", "/pose"}, None):
        walked, _ = ros1_messages(path, topics, use_index=False)
        indexed, records = ros1_messages(path, topics, use_index=True)
        assert records.known_connections
        assert indexed == walked and len(walked) > 0


@pytest.mark.parametrize("compression", [None, "lz4"])
def test_bag_index_section_agrees_with_rosbags(tmp_path: Path, compression: str | None) -> None:
    from rosbags.highlevel import AnyReader

    m = Msgs(True)
    stamps = np.arange(0.0, 30.0, 0.1)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.01, np.full(90, 3.0))) for s in stamps]
    items += moving_tf(m, stamps, stamps)
    items += [("/odom", OD, float(s), m.odometry(float(s), "odom", "base_link", (float(s), 0.0, 0.0),
                                                 np.array([0, 0, 0, 1.0]))) for s in stamps[::2]]
    path = write_custom(tmp_path / "topics.bag", items, ros1=True, compression=compression)
    log = open_ros_log(path)
    with AnyReader([path]) as reader:
        want = {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}
        assert (log.start_ns, log.end_ns) == (reader.start_time, reader.end_time - 1)
        assert log.digests == {c.msgtype: c.digest for c in reader.connections}
    log.close()
    assert {t.name: (t.msgtype, t.count) for t in log.topics.values()} == want
    assert log.container == "ros1 bag" and log.warnings == []


def test_bag_chunk_with_a_wrong_index_is_walked(tmp_path: Path) -> None:
    scans = make_scans(40)
    write_ros_log(tmp_path / "a.bag", scans, container="ros1")
    raw = bytearray((tmp_path / "a.bag").read_bytes())
    pos = raw.index(b"\n") + 1  # top-level records: [header length][header][data length][data]
    while True:
        hlen = int.from_bytes(raw[pos:pos + 4], "little")
        header = bytes(raw[pos + 4:pos + 4 + hlen])
        data_at = pos + 8 + hlen
        if b"op=\x04" in header:  # IndexData: (sec, nsec, offset) triples
            offset = int.from_bytes(raw[data_at + 8:data_at + 12], "little")
            raw[data_at + 8:data_at + 12] = (offset + 1).to_bytes(4, "little")
            break
        pos = data_at + int.from_bytes(raw[data_at - 4:data_at], "little")
    (tmp_path / "b.bag").write_bytes(bytes(raw))
    indexed, _ = ros1_messages(tmp_path / "b.bag", None, use_index=True)
    assert indexed == ros1_messages(tmp_path / "a.bag", None, use_index=False)[0]
    got, stats = read(tmp_path / "b.bag")
    assert_poses(got, scans)


def test_bag_with_a_damaged_chunk_reads_up_to_it(tmp_path: Path) -> None:
    # the index is sound but the last bz2 chunk is not: the scans before it, and a warning
    full = minute_bag(tmp_path / "full.bag", "bz2")
    raw = bytearray(full.read_bytes())
    starts = [i for i in range(len(raw)) if raw.startswith(b"BZh9", i)]
    assert len(starts) >= 2
    at = starts[-1] + 100
    raw[at:at + 64] = bytes(64)
    (tmp_path / "damaged.bag").write_bytes(bytes(raw))
    got, stats = read(tmp_path / "damaged.bag")
    assert 0 < len(got) < 600
    assert_poses(got, read(full)[0][: len(got)])
    assert any("stopped reading" in w for w in stats.warnings)


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_truncated_bag_reads_up_to_the_cut(tmp_path: Path, compression: str | None) -> None:
    full = minute_bag(tmp_path / "full.bag", compression)
    assert len(read(full)[0]) == 600
    raw = full.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(raw[: int(len(raw) * 0.7)])
    got, stats = read(cut)
    # complete records of the cut chunk count too (bz2 cannot be decoded part-way: whole chunks only)
    assert (300 if compression == "bz2" else 400) < len(got) < 600
    assert_poses(got, read(full)[0][: len(got)])
    assert any("damaged index" in w and "the file ends inside a chunk" in w for w in stats.warnings)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_mcap_chunks_read_ahead_give_every_message_in_order(tmp_path: Path, compression: str) -> None:
    # many small chunks (decompressed ahead in a thread), checked against the mcap library's reader
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from abhm_cli.formats.ros import _McapFile, _Truncated

    rng = np.random.default_rng(7)
    path = tmp_path / "many_chunks.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=4096, compression=getattr(CompressionType, compression.upper()))
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("pkg/msg/Blob", "ros2msg", b"uint8[] data")
        channels = [writer.register_channel(topic, "cdr", schema) for topic in ("/a", "/b")]
        for i in range(600):
            payload = rng.integers(0, 255, int(rng.integers(10, 900)), dtype=np.uint8).tobytes()
            writer.add_message(channels[i % 3 == 0], log_time=1000 + i, data=payload, publish_time=1000 + i)
        writer.finish()
    with open(path, "rb") as stream:
        want = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in make_reader(stream).iter_messages(log_time_order=False)]
    mcap = _McapFile(path)
    got = [(mcap.channels[cid][0], stamp, bytes(data)) for cid, stamp, data in mcap.records(None)]
    only_b = [(mcap.channels[cid][0], stamp, bytes(data)) for cid, stamp, data in mcap.records({"/b"})]
    mcap.close()
    assert got == want and len(got) == 600
    assert only_b == [w for w in want if w[0] == "/b"]
    raw = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(raw[: len(raw) // 2])
    cut, prefix = _McapFile(tmp_path / "cut.mcap"), []
    with pytest.raises(_Truncated):
        for cid, stamp, data in cut.records(None):
            prefix.append((cut.channels[cid][0], stamp, bytes(data)))
    cut.close()
    assert 100 < len(prefix) < 600 and prefix == want[: len(prefix)]


@pytest.mark.parametrize("container", ["mcap", "mcap-ros1", "ros2-mcap"])
def test_truncated_mcap_reads_up_to_the_cut(tmp_path: Path, container: str) -> None:
    scans = big_scans()
    path = tmp_path / NAMES[container]
    write_ros_log(path, scans, container=container)
    file = path / f"{path.name}.mcap" if path.is_dir() else path
    raw = file.read_bytes()
    file.write_bytes(raw[: int(len(raw) * 0.6)])
    got, stats = read(path)
    assert 40 < len(got) < 150
    assert_poses(got, scans[: len(got)])
    assert any("truncated" in w and "before the cut" in w for w in stats.warnings)
    file.write_bytes(raw[:60])
    with pytest.raises(InputError, match="no complete message"):
        read(path)


def test_unindexed_mcap_is_scanned(tmp_path: Path) -> None:
    scans = make_scans(10)
    path = tmp_path / "a.mcap"
    write_ros_log(path, scans, container="mcap")
    raw = bytearray(path.read_bytes())
    footer = len(raw) - 37
    raw[footer + 9:footer + 17] = bytes(8)  # summary_start = 0: no summary section
    path.write_bytes(bytes(raw))
    got, stats = read(path)
    assert_poses(got, scans)
    assert any("unindexed" in w for w in stats.warnings)


def test_sqlite_bag_without_definitions_uses_the_typestore(tmp_path: Path) -> None:
    scans = make_scans(6)
    path = tmp_path / "humble"
    write_ros_log(path, scans, container="ros2-sqlite3")
    with sqlite3.connect(path / "humble.db3") as db:  # as a Humble recorder leaves it: no definitions,
        db.execute("DELETE FROM message_definitions")
    meta = path / "metadata.yaml"  # and no type hashes
    info = yaml.safe_load(meta.read_text())
    for topic in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
        del topic["topic_metadata"]["type_description_hash"]
    meta.write_text(yaml.safe_dump(info))
    log = open_ros_log(path)
    try:
        assert log.topics["/scan"].msgtype == "sensor_msgs/msg/LaserScan"
    finally:
        log.close()
    got, _ = read(path, typestore="ros2_humble")
    assert_poses(got, scans)
    with pytest.raises(InputError):  # the definitions really are gone: an empty store cannot decode
        read(path, typestore="empty")
    with pytest.raises(UsageError, match="unknown typestore"):
        read(path, typestore="ros3_future")


def test_atomic_writers_leave_nothing_behind(tmp_path: Path) -> None:
    bad = [Scan(0, 1.0, 0, 0, 0, np.array([0.0, 0.1, 0.5]), np.ones(3), MAX)]  # uneven angles
    for container in CONTAINERS:
        with pytest.raises(ValueError, match="evenly spaced"):
            write_ros_log(tmp_path / NAMES[container], bad, container=container)
    assert list(tmp_path.iterdir()) == []
    write_ros_log(tmp_path / "d", make_scans(3), container="ros2-mcap")
    write_ros_log(tmp_path / "d", make_scans(5), container="ros2-mcap")  # replaces the directory
    assert len(read(tmp_path / "d")[0]) == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


# -- real data (../shared/data) -----------------------------------------------------------------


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


INTEL = ["intel_gfs.bag", "intel_gfs_db3", "intel_gfs_mcap", "intel_gfs_mcap/intel_gfs_mcap.mcap"]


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


def test_intel_odometry_equals_tf(shared_data: Path) -> None:
    path = shared_data / "intel" / "intel_gfs_db3"
    assert_poses(read(path, pose_source="odom")[0], read(path)[0], tol=1e-9)


def test_mumble_has_no_poses(shared_data: Path) -> None:
    with pytest.raises(InputError, match=r"straight: no poses for the scans on /scan \(frame 'laser_frame'\)"):
        read(shared_data / "mumble" / "straight")


def test_nav2_has_no_scans(shared_data: Path) -> None:
    with pytest.raises(InputError, match=r"no scans: .*/amcl_pose"):
        read(shared_data / "evo" / "nav2_turtlebot.mcap")


@pytest.mark.parametrize("ros1", [False, True])
def test_fast_decoders_follow_layout_changes(tmp_path: Path, ros1: bool) -> None:
    """Frames that change from message to message, tf messages with one or two transforms."""
    m = Msgs(ros1)
    items: list[tuple[str, str, float, Any]] = []
    for i, frame in enumerate(["laser", "laser", "a_longer_frame", "laser", "l", "l"]):
        items.append(("/scan", LS, 1.0 + i, m.laserscan(1.0 + i, frame, 0.1 * i, 0.01, np.arange(3 + i % 2, dtype=float))))
        tf = m.tf(1.0 + i, "odom", frame, (i, 2.0 * i, 0.5), np.array([0, 0, math.sin(i / 2), math.cos(i / 2)]))
        if i % 3 == 2:
            tf.transforms.append(m.tf(1.5 + i, "map", "odom", (1.0, 0, 0), np.array([0, 0, 0, 1.0])).transforms[0])
        items.append(("/tf", TF, 1.0 + i, tf))
        items.append(("/pose", PS, 1.0 + i, m.pose_stamped(1.0 + i, frame, (i, 0, 0), np.array([0, 0, 0, 1.0]))))
    path = write_custom(tmp_path / ("c.bag" if ros1 else "c"), items, ros1=ros1)
    log = open_ros_log(path)
    try:
        for topic in ("/scan", "/tf", "/pose"):
            fast = log.decoder(topic)
            msgtype = log.topics[topic].msgtype
            for _, _, raw in log.messages([topic]):
                msg = log._deserialize(raw, msgtype)
                got = fast(raw)
                if topic == "/scan":
                    assert got[1] == msg.header.frame_id and got[2] == np.float32(msg.angle_min)
                    np.testing.assert_array_equal(got[7], msg.ranges)
                elif topic == "/tf":
                    assert [(g[1], g[2], g[3:]) for g in got] == [
                        (t.header.frame_id, t.child_frame_id,
                         (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z,
                          t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w))
                        for t in msg.transforms]
                else:
                    assert got[0][1] == msg.header.frame_id and got[0][3] == msg.pose.position.x
    finally:
        log.close()


def test_standard_digests_match_rosbags() -> None:
    """The fast decoders are used only for these definitions: they must be the standard ones."""
    from abhm_cli.formats.ros import STANDARD_DIGESTS

    for ros1, digests in STANDARD_DIGESTS.items():
        store = ros1_typestore() if ros1 else ros2_typestore()
        if ros1:
            from rosbags.typesys import get_types_from_msg

            store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms\n", "tf/msg/tfMessage"))
        for msgtype, digest in digests.items():
            computed = store.generate_msgdef(msgtype)[1] if ros1 else store.hash_rihs01(msgtype)
            assert computed == digest, msgtype

"""Helpers shared by the ROS tests: scans, readers, and logs of any message written with rosbags."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from abhm_cli.ros import RosSettings, RosStats, read_ros_scans, typestore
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
    return list(read_ros_scans(paths, RosSettings(**options), stats)), stats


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
        self.store = typestore("ros1_noetic" if ros1 else "ros2_humble")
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

    def imu(self, stamp: float, frame: str) -> Any:
        t = self.t
        zero = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.81)
        return t["sensor_msgs/msg/Imu"](
            header=self.header(stamp, frame), orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9), angular_velocity=zero, angular_velocity_covariance=np.zeros(9),
            linear_acceleration=zero, linear_acceleration_covariance=np.zeros(9))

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


def big_scans() -> list[Scan]:
    return make_scans(150, beams=361, seed=9)


def minute_bag(path: Path, compression: str | None, extra: list[tuple[str, str, float, Any]] | None = None) -> Path:
    """A ROS 1 bag of 600 scans of 720 beams over 60 s, with tf (and ``extra`` messages)."""
    m = Msgs(True)
    stamps = np.arange(0.0, 60.0, 0.1)
    rng = np.random.default_rng(2)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.01, rng.uniform(1, 9, 720))) for s in stamps]
    items += moving_tf(m, stamps, stamps)
    items.append(static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0])))
    return write_custom(path, items + (extra or []), ros1=True, compression=compression)


INTEL = ["intel_gfs.bag", "intel_gfs_db3", "intel_gfs_mcap", "intel_gfs_mcap/intel_gfs_mcap.mcap"]


# -- two lidars on one robot ------------------------------------------------------------------
FRONT = (0.3, 0.1, 0.0)    # x, y, yaw of front_laser in base_link
REAR = (-0.3, 0.0, math.pi)


def robot_x(t: float) -> float:
    """The robot (base_link) of ``two_lidar_bag`` drives along x at 0.5 m/s, heading 0.2 rad."""
    return 0.5 * t


def two_lidar_bag(path: Path, ros1: bool = False, tf: bool = True, n: int = 10) -> Path:
    """/front (front_laser) at t = 0, 0.2, ...; /rear (rear_laser) at t = 0.1, 0.3, ...; both mounted
    on base_link by tf_static; /tf odom -> base_link (moving, heading 0.2) unless ``tf`` is False."""
    m = Msgs(ros1)
    items = []
    for i in range(n):
        for topic, frame, t in (("/front", "front_laser", 0.2 * i), ("/rear", "rear_laser", 0.2 * i + 0.1)):
            items.append((topic, LS, t, m.laserscan(t, frame, -1.0, 0.5, np.full(5, 3.0))))
    if tf:
        stamps = np.arange(0.0, 0.2 * n + 0.01, 0.05)
        items += [("/tf", TF, float(s), m.tf(float(s), "odom", "base_link", (robot_x(float(s)), 0.0, 0.0),
                                             np.array([0, 0, math.sin(0.1), math.cos(0.1)]))) for s in stamps]
    for child, (x, y, yaw) in (("front_laser", FRONT), ("rear_laser", REAR)):
        items.append(static_tf(m, "base_link", child, (x, y, 0.0), np.array([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])))
    return write_custom(path, items, ros1=ros1)


def mounted(base: tuple[float, float, float], mount: tuple[float, float, float]) -> tuple[float, float, float]:
    """The pose of a laser at ``mount`` (in base_link) when base_link is at ``base`` (2D)."""
    bx, by, byaw = base
    mx, my, myaw = mount
    c, s = math.cos(byaw), math.sin(byaw)
    return bx + c * mx - s * my, by + s * mx + c * my, math.remainder(byaw + myaw, math.tau)


def tum_text(rows: list[tuple[float, float, float, float]]) -> str:
    """TUM lines of planar poses (t, x, y, yaw)."""
    return "# timestamp tx ty tz qx qy qz qw\n" + "".join(
        f"{t!r} {x!r} {y!r} 0 0 0 {math.sin(yaw / 2)!r} {math.cos(yaw / 2)!r}\n" for t, x, y, yaw in rows)

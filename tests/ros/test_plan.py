"""The scan topic, the pose source and the fixed frame a read chooses, and its errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.formats.tum import Trajectory, read_tum
from abhm_cli.ros import RosSettings, RosStats, quat_from_yaw, read_ros_scans, write_ros_log
from tests.ros.helpers import (FRONT, LS, OD, PS, REAR, TF, Msgs, assert_poses, make_scans, mounted, moving_tf, read,
                               robot_x, static_tf, tum_text, two_lidar_bag, write_custom)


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


def test_intel_odometry_equals_tf(shared_data: Path) -> None:
    path = shared_data / "intel" / "intel_gfs_db3"
    assert_poses(read(path, pose_source="odom")[0], read(path)[0], tol=1e-9)


def test_mumble_has_no_poses(shared_data: Path) -> None:
    with pytest.raises(InputError, match=r"straight: no poses for the scans on /scan \(frame 'laser_frame'\)"):
        read(shared_data / "mumble" / "straight")


def test_nav2_has_no_scans(shared_data: Path) -> None:
    with pytest.raises(InputError, match=r"no scans: .*/amcl_pose"):
        read(shared_data / "evo" / "nav2_turtlebot.mcap")


# -- several scan topics ------------------------------------------------------------------------


@pytest.mark.parametrize("ros1", [False, True])
def test_two_lidars_merge_in_stamp_order_each_with_its_pose(tmp_path: Path, ros1: bool) -> None:
    path = two_lidar_bag(tmp_path / ("two.bag" if ros1 else "two"), ros1=ros1)
    with pytest.raises(InputError, match=r"several scan topics: /front, /rear; choose one with --scan-topic "
                                         r"\(repeat it, or give a comma list, to merge several\)"):
        read(path)
    got, stats = read(path, scan_topic=["/front", "/rear"])
    assert [s.t for s in got] == pytest.approx([0.1 * i for i in range(20)])
    assert [s.frame for s in got[:3]] == ["front_laser", "rear_laser", "front_laser"]
    for scan in got:
        want = mounted((robot_x(scan.t), 0.0, 0.2), FRONT if scan.frame == "front_laser" else REAR)
        assert (scan.x, scan.y) == pytest.approx(want[:2], abs=1e-9)
        assert math.remainder(scan.theta - want[2], math.tau) == pytest.approx(0.0, abs=1e-9)
    assert stats.scan_topic == "/front, /rear" and stats.scan_frames == ["front_laser", "rear_laser"]
    assert stats.topics == {"/front": 10, "/rear": 10} and stats.scans == 20 and stats.skipped == {}
    assert "20 used (/front 10, /rear 10)" in stats.summary()
    assert [s.t for s in read(path, scan_topic="/rear,/front")[0]] == [s.t for s in got]  # same stream
    rear, _ = read(path, scan_topic="/rear")
    assert all(s.frame == "rear_laser" for s in rear) and len(rear) == 10


def test_a_second_lidar_not_connected_is_an_error(tmp_path: Path) -> None:
    m = Msgs(False)
    items = [("/front", LS, 1.0, m.laserscan(1.0, "laser", 0, 0.1, np.ones(3))),
             ("/side", LS, 1.0, m.laserscan(1.0, "side_laser", 0, 0.1, np.ones(3))),
             *moving_tf(m, np.array([0.0, 2.0]), np.zeros(2)),
             static_tf(m, "base_link", "laser", (0, 0, 0), np.array([0, 0, 0, 1.0]))]
    path = write_custom(tmp_path / "side", items)
    with pytest.raises(InputError, match=r"the scan frame 'side_laser' of /side is not connected to the fixed "
                                         r"frame 'odom'"):
        read(path, scan_topic=["/front", "/side"])


# -- an external trajectory (--poses) ------------------------------------------------------------


def trajectory(path: Path, rows: list[tuple[float, float, float, float]]) -> Trajectory:
    path.write_text(tum_text(rows))
    return read_tum(path)


def read_with(paths: Path, poses: Trajectory, poses_frame: str | None = None, **options: object) -> tuple[list, RosStats]:
    stats = RosStats()
    got = list(read_ros_scans([paths], RosSettings(**options), stats, poses=poses, poses_frame=poses_frame))
    return got, stats


def test_trajectory_of_the_laser_replaces_tf_and_skips_outside(tmp_path: Path) -> None:
    scans = make_scans(20)
    path = tmp_path / "log.bag"
    write_ros_log(path, scans, container="ros1", laser_offset=(0.4, 0.1, -0.3))
    rows = [(s.t, s.x + 10.0, s.y - 5.0, s.theta + 0.5) for s in scans[2:15]]
    got, stats = read_with(path, trajectory(tmp_path / "t.tum", rows))
    assert (stats.pose_source, stats.pose_topic, stats.fixed_frame) == ("trajectory", str(tmp_path / "t.tum"), "map")
    assert stats.skipped == {"extrapolation": 7} and stats.scans == 13  # tf2: no extrapolation
    for scan, (t, x, y, yaw) in zip(got, rows):
        assert (scan.t, scan.x, scan.y) == pytest.approx((t, x, y), abs=1e-9)
        assert math.remainder(scan.theta - yaw, math.tau) == pytest.approx(0.0, abs=1e-9)
    # between two samples: linear in translation, slerp in rotation (linear in yaw about z)
    got, _ = read_with(path, trajectory(tmp_path / "mid.tum", [rows[0], rows[-1]]), fixed_frame="world")
    t0, t1 = rows[0][0], rows[-1][0]
    for scan in got:
        a = (scan.t - t0) / (t1 - t0)
        assert scan.x == pytest.approx(rows[0][1] + a * (rows[-1][1] - rows[0][1]), abs=1e-9)
        assert scan.theta == pytest.approx(rows[0][3] + a * (rows[-1][3] - rows[0][3]), abs=1e-9)
    assert len(got) == 13


def test_trajectory_of_base_link_places_each_lidar_by_the_static_tf(tmp_path: Path) -> None:
    path = two_lidar_bag(tmp_path / "no_tf", tf=False)
    with pytest.raises(InputError, match="no poses for the scans on /front"):
        read(path, scan_topic=["/front", "/rear"])
    base = [(0.05 * k, 1.0 + 0.3 * 0.05 * k, -2.0, 0.1 * 0.05 * k) for k in range(41)]  # 0 .. 2 s
    poses = trajectory(tmp_path / "base.tum", base)
    with pytest.raises(InputError, match=r"the scans are in frames front_laser, rear_laser: a trajectory gives the "
                                         r"poses of one frame; name it with --poses-frame"):
        read_with(path, poses, scan_topic=["/front", "/rear"])
    got, stats = read_with(path, poses, "base_link", scan_topic=["/front", "/rear"])
    assert len(got) == 20 and stats.skipped == {} and stats.fixed_frame == "map"
    for scan in got:
        b = (1.0 + 0.3 * scan.t, -2.0, 0.1 * scan.t)
        want = mounted(b, FRONT if scan.frame == "front_laser" else REAR)
        assert (scan.x, scan.y) == pytest.approx(want[:2], abs=1e-9)
        assert math.remainder(scan.theta - want[2], math.tau) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(InputError, match=r"the trajectory gives the poses of 'wheel', but the scan frame 'front_laser' "
                                         r"does not hang from it through the log's static tf \(static transforms: "
                                         r"base_link -> front_laser, base_link -> rear_laser\)"):
        read_with(path, poses, "wheel", scan_topic=["/front", "/rear"])
    with pytest.raises(InputError, match=r"both 'base_link'; name the trajectory's frame with --fixed-frame"):
        read_with(path, poses, "base_link", scan_topic="/front", fixed_frame="base_link")
    with pytest.raises(InputError, match=r"--fixed-frame 'front_laser': is a frame below 'base_link'"):
        read_with(path, poses, "base_link", scan_topic="/rear", fixed_frame="front_laser")


def test_trajectory_replaces_a_static_parent_of_its_frame(tmp_path: Path) -> None:
    # base_footprint -> base_link static: a trajectory of base_link makes base_footprint irrelevant
    m = Msgs(False)
    items = [("/scan", LS, float(t), m.laserscan(float(t), "laser", 0, 0.1, np.ones(3))) for t in range(3)]
    items += [static_tf(m, "base_footprint", "base_link", (5.0, 5.0, 0), np.array([0, 0, 0, 1.0])),
              static_tf(m, "base_link", "laser", (0.5, 0, 0), np.array([0, 0, 0, 1.0]))]
    path = write_custom(tmp_path / "chain", items)
    got, _ = read_with(path, trajectory(tmp_path / "t.tum", [(0.0, 0, 0, 0), (2.0, 2.0, 0, 0)]), "base_link")
    assert [s.x for s in got] == pytest.approx([0.5, 1.5, 2.5])


def test_mumble_builds_with_a_trajectory(shared_data: Path, tmp_path: Path) -> None:
    """The real bag with only /scan and IMU: no poses of its own, so a made-up straight trajectory
    (0.2 m/s along x over its 19.6 s) gives them; every scan gets one."""
    bag = shared_data / "mumble" / "straight"
    t0 = 1741395031.9
    poses = trajectory(tmp_path / "straight.tum", [(t0 + 0.5 * k, 0.1 * k, 0.0, 0.0) for k in range(42)])
    got, stats = read_with(bag, poses)
    assert len(got) == 147 and stats.skipped == {} and stats.pose_source == "trajectory"
    assert got[-1].x == pytest.approx(0.2 * (got[-1].t - t0), abs=1e-6)

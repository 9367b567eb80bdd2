"""The scan topic, the pose source and the fixed frame a read chooses, and its errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import quat_from_yaw, write_ros_log
from tests.ros.helpers import LS, OD, PS, TF, Msgs, assert_poses, make_scans, moving_tf, read, static_tf, write_custom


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

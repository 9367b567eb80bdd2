from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import RosSettings, format_inspect, inspect_logs, typestore, write_ros_log
from abhm_cli.scan import Scan


def scans(n: int = 20, beams: int = 31) -> list[Scan]:
    angles = np.linspace(-1.5, 1.5, beams)
    return [Scan(i, 50.0 + 0.5 * i, 0.1 * i, 0.0, 0.0, angles, np.full(beams, 4.0), 12.0) for i in range(n)]


def cut_tf_in_half(src: Path, dst: Path) -> None:
    """Copy a ROS 1 bag keeping /tf only for the first half of the log."""
    from rosbags.rosbag1 import Reader, Writer

    with Reader(src) as reader, Writer(dst) as writer:
        conns = {c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
                 for c in reader.connections}
        middle = (reader.start_time + reader.end_time) // 2
        for conn, stamp, raw in reader.messages():
            if conn.topic == "/tf" and stamp > middle:
                continue
            writer.write(conns[conn.id], stamp, raw)


def test_report_of_a_good_log(tmp_path: Path) -> None:
    path = tmp_path / "run.bag"
    write_ros_log(path, scans(), container="ros1", laser_offset=(0.2, 0.0, 0.1))
    report = inspect_logs([path], RosSettings())
    json.dumps(report)  # JSON-able
    (log,) = report["logs"]
    assert log["container"] == "ros1 bag" and log["serialization"] == "ros1"
    assert log["start"] == pytest.approx(50.0) and log["duration"] == pytest.approx(9.5)
    assert {t["name"]: t["count"] for t in log["topics"]} == {"/scan": 20, "/odom": 20, "/tf": 20, "/tf_static": 1}
    (scan,) = report["scan_topics"]
    assert (scan["topic"], scan["frame"], scan["beams"], scan["range_max"]) == ("/scan", "laser", 31, 12.0)
    assert scan["angle_min"] == pytest.approx(-1.5) and scan["angle_max"] == pytest.approx(1.5)
    assert report["tf"]["tree"] == {"base_link": "odom", "laser": "base_link"}
    assert report["tf"]["roots"] == ["odom"]
    static = {e["child"]: e["static"] for e in report["tf"]["transforms"]}
    assert static == {"base_link": False, "laser": True}
    poses = report["poses"]
    assert (poses["source"], poses["fixed_frame"], poses["scan_frame"]) == ("tf", "odom", "laser")
    assert poses["odometry_topics"] == ["/odom"] and poses["tf_topics"] == ["/tf", "/tf_static"]
    assert report["coverage"]["scans"] == report["coverage"]["with_pose"] == 20
    assert report["build"]["ok"] and report["warnings"] == []
    text = format_inspect(report)
    for expected in ("ros1 bag", "/scan (LaserScan, 20 messages): frame laser, 31 beams", "odom\n    base_link",
                     "fixed frame  odom", "20 of 20 scans have a pose"):
        assert expected in text
    assert "Warnings" not in text


def test_partial_pose_coverage_is_warned(tmp_path: Path) -> None:
    write_ros_log(tmp_path / "full.bag", scans(), container="ros1")
    cut_tf_in_half(tmp_path / "full.bag", tmp_path / "half.bag")
    report = inspect_logs([tmp_path / "half.bag"], RosSettings())
    cov = report["coverage"]
    assert (cov["scans"], cov["with_pose"]) == (20, 10)
    assert cov["pose_end"] == pytest.approx(54.5) and cov["scan_end"] == pytest.approx(59.5)
    assert report["build"]["ok"]
    assert any("poses cover only 10 of the 20 scans" in w for w in report["warnings"])
    # with odometry (complete) the same log is fully covered
    report = inspect_logs([tmp_path / "half.bag"], RosSettings(pose_source="odom"))
    assert report["coverage"]["with_pose"] == 20 and report["poses"]["topic"] == "/odom"


def test_several_scan_topics_and_no_poses(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer

    store = typestore("ros2_humble")
    t = store.types
    path = tmp_path / "two"
    with Writer(path, version=9) as writer:
        for topic in ("/a", "/b"):
            conn = writer.add_connection(topic, "sensor_msgs/msg/LaserScan", typestore=store)
            msg = t["sensor_msgs/msg/LaserScan"](
                header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="laser"),
                angle_min=0.0, angle_max=0.2, angle_increment=0.1, time_increment=0.0, scan_time=0.0, range_min=0.0,
                range_max=5.0, ranges=np.ones(3, np.float32), intensities=np.zeros(0, np.float32))
            writer.write(conn, 10**9, bytes(store.serialize_cdr(msg, "sensor_msgs/msg/LaserScan")))
    report = inspect_logs([path], RosSettings())
    assert report["scan_topic"] is None and [s["topic"] for s in report["scan_topics"]] == ["/a", "/b"]
    assert not report["build"]["ok"]
    assert any("several scan topics: /a, /b" in w for w in report["warnings"])
    report = inspect_logs([path], RosSettings(scan_topic="/b"))
    assert report["scan_topic"] == "/b" and report["coverage"] is None
    assert any("no poses for the scans on /b" in w for w in report["warnings"])
    assert "Build would use: nothing" in format_inspect(report)


def test_unreadable_log_raises(tmp_path: Path) -> None:
    (tmp_path / "x.mcap").write_bytes(b"garbage")
    with pytest.raises(InputError, match="not an MCAP file"):
        inspect_logs([tmp_path / "x.mcap"], RosSettings())


def test_intel_report(shared_data: Path) -> None:
    report = inspect_logs([shared_data / "intel" / "intel_gfs_mcap"], RosSettings())
    (scan,) = report["scan_topics"]
    assert scan["beams"] == 180 and scan["angle_increment"] == pytest.approx(math.pi / 180)
    assert report["coverage"]["with_pose"] == 910 and report["build"]["ok"]
    assert report["logs"][0]["container"] == "rosbag2 (mcap)"


def test_mumble_and_nav2_predict_no_map(shared_data: Path) -> None:
    report = inspect_logs([shared_data / "mumble" / "straight"], RosSettings())
    (scan,) = report["scan_topics"]
    assert (scan["beams"], scan["frame"], scan["range_max"]) == (360, "laser_frame", 12.0)
    assert not report["build"]["ok"] and report["tf"]["tree"] == {}
    assert any("no poses" in w for w in report["warnings"])
    report = inspect_logs([shared_data / "evo" / "nav2_turtlebot.mcap"], RosSettings())
    assert report["scan_topics"] == [] and not report["build"]["ok"]
    assert report["tf"]["tree"]["odom"] == "map" and report["poses"]["pose_topics"] == ["/amcl_pose"]
    assert any("no scans" in w for w in report["warnings"])
    assert "Scan topics: none" in format_inspect(report)


def test_two_lidars_window_and_trajectory(tmp_path: Path) -> None:
    from abhm_cli.formats.tum import read_tum
    from abhm_cli.time_window import TimeWindow, parse_time
    from tests.ros.helpers import tum_text, two_lidar_bag

    path = two_lidar_bag(tmp_path / "two")
    window = TimeWindow(parse_time("+0.5", "--start"), parse_time("+1.45", "--end"))
    report = inspect_logs([path], RosSettings(scan_topic=["/front", "/rear"]), window=window)
    assert report["scan_topics_used"] == ["/front", "/rear"] and report["scan_topic"] == "/front"
    assert report["poses"]["scan_frames"] == ["front_laser", "rear_laser"]
    cov = report["coverage"]
    assert (cov["scans"], cov["in_window"], cov["with_pose"]) == (20, 10, 10)
    assert cov["window"] == {"start": "+0.5", "end": "+1.45", "from": 0.5, "to": pytest.approx(1.45)}
    assert cov["topics"] == [{"topic": "/front", "frame": "front_laser", "scans": 10, "with_pose": 5},
                             {"topic": "/rear", "frame": "rear_laser", "scans": 10, "with_pose": 5}]
    assert report["build"]["ok"] and report["warnings"] == []
    text = format_inspect(report)
    assert "scans        /front (frame front_laser), /rear (frame rear_laser)" in text
    assert "window       0.500 .. 1.450 s: 10 of 20 scans" in text and "    /front      5 of 10" in text
    # a trajectory of base_link covering the first second only
    (tmp_path / "t.tum").write_text(tum_text([(0.0, 0.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0)]))
    report = inspect_logs([path], RosSettings(scan_topic=["/front", "/rear"]), poses=read_tum(tmp_path / "t.tum"),
                          poses_frame="base_link")
    assert (report["poses"]["source"], report["poses"]["fixed_frame"]) == ("trajectory", "map")
    assert report["coverage"]["with_pose"] == 11 and report["coverage"]["pose_end"] == 1.0  # 0, 0.1, .. 1.0
    assert any("poses cover only 11 of the 20 scans on /front, /rear" in w for w in report["warnings"])
    window = TimeWindow(parse_time("100", "--start"), None)
    report = inspect_logs([path], RosSettings(scan_topic="/rear"), window=window)
    assert not report["build"]["ok"] and any("none of the 10 scans on /rear lies in the window" in w
                                             for w in report["warnings"])


def test_mumble_with_a_trajectory_would_build(shared_data: Path, tmp_path: Path) -> None:
    from abhm_cli.formats.tum import read_tum
    from tests.ros.helpers import tum_text

    (tmp_path / "t.tum").write_text(tum_text([(1741395031.9, 0.0, 0.0, 0.0), (1741395052.0, 4.0, 0.0, 0.0)]))
    report = inspect_logs([shared_data / "mumble" / "straight"], RosSettings(), poses=read_tum(tmp_path / "t.tum"))
    assert report["build"]["ok"] and report["coverage"]["with_pose"] == 147 and report["warnings"] == []

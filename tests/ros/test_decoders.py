"""The byte-level decoders give what rosbags' deserialiser gives."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from abhm_cli.ros import open_ros_log, write_ros_log
from tests.ros.helpers import LS, PS, TF, Msgs, make_scans, read, write_custom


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
                msg = log.deserialize(raw, msgtype)
                got = fast(raw)
                if topic == "/scan":
                    assert got.frame == msg.header.frame_id and got.angle_min == np.float32(msg.angle_min)
                    np.testing.assert_array_equal(got.ranges, msg.ranges)
                elif topic == "/tf":
                    assert [(g.parent, g.child, (g.x, g.y, g.z, g.qx, g.qy, g.qz, g.qw)) for g in got] == [
                        (t.header.frame_id, t.child_frame_id,
                         (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z,
                          t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w))
                        for t in msg.transforms]
                else:
                    assert got[0].parent == msg.header.frame_id and got[0].x == msg.pose.position.x
    finally:
        log.close()

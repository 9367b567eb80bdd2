from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.ros import read_transforms
from abhm_cli.ros.tf import (
    TransformBuffer,
    compose,
    invert,
    pose_topic_buffer,
    quat_from_yaw,
    quat_multiply,
    quat_rotate,
    slerp,
    yaw_of,
)


def rpy_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def homogeneous(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = matrix(q)
    m[:3, 3] = t
    return m


def one(t: float, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return np.array([t]), np.array([[x, y, 0.0]]), quat_from_yaw(np.array([yaw]))


def test_yaw_of_round_trips_and_ignores_roll_pitch() -> None:
    yaws = np.linspace(-3.1, 3.1, 13)
    np.testing.assert_allclose(yaw_of(quat_from_yaw(yaws)), yaws, atol=1e-12)
    q = rpy_quat(0.3, -0.2, 1.1)
    m = matrix(q)
    assert yaw_of(q) == pytest.approx(math.atan2(m[1, 0], m[0, 0]))


def test_quaternion_helpers_match_matrices() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        qa, qb = rpy_quat(*rng.uniform(-3, 3, 3)), rpy_quat(*rng.uniform(-3, 3, 3))
        ta, tb, v = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(quat_rotate(qa, v), matrix(qa) @ v, atol=1e-12)
        np.testing.assert_allclose(matrix(quat_multiply(qa, qb)), matrix(qa) @ matrix(qb), atol=1e-12)
        t, q = compose(ta, qa, tb, qb)
        np.testing.assert_allclose(homogeneous(t, q), homogeneous(ta, qa) @ homogeneous(tb, qb), atol=1e-12)
        ti, qi = invert(ta, qa)
        np.testing.assert_allclose(homogeneous(ti, qi), np.linalg.inv(homogeneous(ta, qa)), atol=1e-12)


def test_slerp_halfway_and_shorter_arc() -> None:
    q0, q1 = quat_from_yaw(np.array([0.0])), quat_from_yaw(np.array([1.0]))
    assert yaw_of(slerp(q0, q1, np.array([0.5])))[0] == pytest.approx(0.5)
    assert yaw_of(slerp(q0, q1, np.array([0.25])))[0] == pytest.approx(0.25)
    # -q is the same rotation: slerp must take the short way, not swing through 2*pi - 1
    assert yaw_of(slerp(q0, -q1, np.array([0.5])))[0] == pytest.approx(0.5)
    # across +-pi: 3.0 -> -3.0 passes through pi, not through 0
    a, b = quat_from_yaw(np.array([3.0])), quat_from_yaw(np.array([-3.0]))
    assert abs(yaw_of(slerp(a, b, np.array([0.5])))[0]) == pytest.approx(math.pi)


def test_dynamic_interpolation_and_no_extrapolation() -> None:
    buf = TransformBuffer()
    buf.add("odom", "base", np.array([1.0, 2.0, 4.0]), np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0.0]]),
            quat_from_yaw(np.array([0.0, 0.5, 1.5])), static=False)
    t, q, ok = buf.lookup("odom", "base", np.array([0.5, 1.0, 1.5, 3.0, 4.0, 4.0001]))
    assert ok.tolist() == [False, True, True, True, True, False]
    np.testing.assert_allclose(t[1:5], [[0, 0, 0], [0.5, 0, 0], [1, 1, 0], [1, 2, 0]], atol=1e-12)
    np.testing.assert_allclose(yaw_of(q[1:5]), [0.0, 0.25, 1.0, 1.5], atol=1e-12)
    # invalid entries are the identity, never a guess
    np.testing.assert_array_equal(t[~ok], 0.0)
    np.testing.assert_array_equal(q[~ok], [[0, 0, 0, 1]] * 2)


def test_single_sample_valid_only_at_its_stamp() -> None:
    buf = TransformBuffer()
    buf.add("odom", "base", *one(5.0, 1, 2, 0.3), static=False)
    _, _, ok = buf.lookup("odom", "base", np.array([5.0, 5.0 + 1e-6, 4.9]))
    assert ok.tolist() == [True, False, False]


def test_static_is_valid_at_all_times_and_latest_wins() -> None:
    buf = TransformBuffer()
    buf.add("base", "laser", *one(10.0, 0.2, 0, 0.0), static=True)
    buf.add("base", "laser", *one(20.0, 0.3, 0, 0.0), static=True)
    buf.add("base", "laser", *one(15.0, 9.9, 0, 0.0), static=True)
    t, _, ok = buf.lookup("base", "laser", np.array([-1e9, 0.0, 1e9]))
    assert ok.all()
    np.testing.assert_allclose(t[:, 0], 0.3)
    assert not buf.is_dynamic_chain("base", "laser")


def test_chains_compose_through_many_frames_and_branches() -> None:
    rng = np.random.default_rng(3)
    frames = ["map", "odom", "base", "mount", "laser"]
    poses = {}
    buf = TransformBuffer()
    stamps = np.array([0.0, 1.0, 2.0])
    for parent, child in zip(frames, frames[1:]):
        q = rpy_quat(*rng.uniform(-1, 1, 3))
        t = rng.normal(size=3)
        poses[child] = homogeneous(t, q)
        dynamic = child in ("odom", "base")
        n = 3 if dynamic else 1
        buf.add(parent, child, stamps[:n], np.tile(t, (n, 1)), np.tile(q, (n, 1)), static=not dynamic)
    q_cam, t_cam = rpy_quat(0.1, 0.2, 0.3), np.array([0.0, 0.5, 1.0])
    buf.add("base", "camera", np.array([0.0]), t_cam, q_cam, static=True)
    expected = poses["odom"] @ poses["base"] @ poses["mount"] @ poses["laser"]
    t, q, ok = buf.lookup("map", "laser", np.array([0.5, 1.5]))
    assert ok.all()
    for i in range(2):
        np.testing.assert_allclose(homogeneous(t[i], q[i]), expected, atol=1e-12)
    # laser in camera: up to base, down to camera
    t, q, ok = buf.lookup("camera", "laser", np.array([1.0]))
    cam_to_laser = np.linalg.inv(homogeneous(t_cam, q_cam)) @ poses["mount"] @ poses["laser"]
    np.testing.assert_allclose(homogeneous(t[0], q[0]), cam_to_laser, atol=1e-12)
    assert buf.root_of("laser") == "map" and buf.root_of("camera") == "map"
    assert buf.static_root_of("laser") == "base"
    assert buf.tree() == {"odom": "map", "base": "odom", "mount": "base", "laser": "mount", "camera": "base"}
    assert buf.coverage("map", "laser") == (0.0, 2.0)
    assert buf.is_dynamic_chain("map", "laser")


def test_chain_validity_is_the_intersection_of_its_links() -> None:
    buf = TransformBuffer()
    buf.add("odom", "base", np.array([0.0, 10.0]), np.zeros((2, 3)), quat_from_yaw(np.zeros(2)), static=False)
    buf.add("map", "odom", np.array([4.0, 6.0]), np.zeros((2, 3)), quat_from_yaw(np.zeros(2)), static=False)
    _, _, ok = buf.lookup("map", "base", np.array([1.0, 4.0, 5.0, 6.0, 8.0]))
    assert ok.tolist() == [False, True, True, True, False]
    assert buf.coverage("map", "base") == (4.0, 6.0)


def test_quaternions_are_normalised() -> None:
    # within tf2's tolerance (|q|^2 within 0.01 of 1): normalised and used
    buf = TransformBuffer()
    s = math.sqrt(0.5) * 1.002
    buf.add("odom", "base", np.array([0.0, 1.0]), np.zeros((2, 3)), np.array([[0, 0, s, s], [0, 0, 0, 0.997]]), static=False)
    _, q, ok = buf.lookup("odom", "base", np.array([0.0, 0.5]))
    assert ok.all() and buf.warnings == []
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0)
    assert yaw_of(q).tolist() == pytest.approx([math.pi / 2, math.pi / 4])


def test_unconnected_and_unknown_frames() -> None:
    buf = TransformBuffer()
    buf.add("odom", "base", *one(0.0, 0, 0, 0), static=True)
    buf.add("world", "marker", *one(0.0, 0, 0, 0), static=True)
    _, _, ok = buf.lookup("odom", "marker", np.array([0.0, 1.0]))
    assert not ok.any()
    assert not buf.can_transform("odom", "marker") and buf.coverage("odom", "marker") is None
    assert buf.root_of("nowhere") is None
    t, q, ok = buf.lookup("nowhere", "nowhere", np.array([3.0]))  # a frame in itself: identity
    assert ok.all() and np.allclose(q, [0, 0, 0, 1])


def test_leading_slash_conflicts_and_loops() -> None:
    buf = TransformBuffer()
    buf.add("/odom", "/base", *one(0.0, 1, 0, 0), static=False)
    buf.add("map", "base", *one(1.0, 5, 0, 0), static=False)  # a second parent: dropped, warned
    buf.add("base", "odom", *one(0.0, 0, 0, 0), static=True)  # would close a loop
    assert buf.tree() == {"base": "odom"}
    assert len(buf.warnings) == 2
    t, _, ok = buf.lookup("odom", "base", np.array([0.0]))
    assert ok[0] and t[0, 0] == 1.0


def test_samples_added_out_of_order_and_in_parts() -> None:
    buf = TransformBuffer()
    buf.add("odom", "base", np.array([2.0, 0.0]), np.array([[2, 0, 0], [0, 0, 0.0]]), quat_from_yaw(np.zeros(2)), static=False)
    buf.add("odom", "base", np.array([1.0]), np.array([[1, 0, 0.0]]), quat_from_yaw(np.zeros(1)), static=False)
    t, _, ok = buf.lookup("odom", "base", np.array([0.5, 1.5]))
    assert ok.all()
    np.testing.assert_allclose(t[:, 0], [0.5, 1.5])
    assert buf.edges()[0].count == 3


def test_pose_topic_buffer_body_frames() -> None:
    tf = TransformBuffer()
    tf.add("base_footprint", "base_link", *one(0.0, 0.0, 0, 0), static=True)
    tf.add("base_link", "laser", *one(0.0, 0.5, 0, 0), static=True)
    tf.add("odom", "base_footprint", *one(1.0, 9, 9, 0), static=False)  # dynamic tf is not used
    rows = np.array([[1.0, 1, 0, 0, 0, 0, 0, 1], [2.0, 2, 0, 0, 0, 0, 0, 1]])
    # a pose topic: the pose of the top of the laser's static chain
    buf, warnings = pose_topic_buffer(tf, "laser", {("map", ""): rows}, odometry=False)
    assert buf.tree() == {"base_link": "base_footprint", "laser": "base_link", "base_footprint": "map"}
    t, _, ok = buf.lookup("map", "laser", np.array([1.5]))
    assert ok[0] and t[0, 0] == pytest.approx(2.0) and warnings == []
    # odometry of a frame on the chain: that frame's static parent is replaced by the odometry
    buf, warnings = pose_topic_buffer(tf, "laser", {("odom", "base_link"): rows}, odometry=True)
    assert buf.tree() == {"base_link": "odom", "laser": "base_link"} and warnings == [] and not buf.warnings
    t, _, ok = buf.lookup("odom", "laser", np.array([2.0]))
    assert ok[0] and t[0, 0] == pytest.approx(2.5)
    # odometry whose child is elsewhere: used as the body's pose, with a warning
    buf, warnings = pose_topic_buffer(tf, "laser", {("odom", "chassis"): rows}, odometry=True, topic="/odom")
    assert buf.root_of("laser") == "odom" and buf.tree()["base_footprint"] == "odom"
    assert "'chassis' is not above the scan frame 'laser'" in warnings[0]


def test_evo_tf_same_from_ros1_and_ros2(shared_data: Path) -> None:
    ros1 = read_transforms([shared_data / "evo" / "tf_example.bag"])
    ros2 = read_transforms([shared_data / "evo" / "tf_example"])
    assert ros1.tree() == ros2.tree() == {"base_footprint": "odom", "base_link": "base_footprint"}
    (e1, e2) = [next(e for e in b.edges() if not e.static) for b in (ros1, ros2)]
    assert (e1.count, e1.start, e1.end) == (e2.count, e2.start, e2.end) == (517, e1.start, e1.end)
    stamps = np.linspace(e1.start, e1.end, 2000)
    t1, q1, ok1 = ros1.lookup("odom", "base_link", stamps)
    t2, q2, ok2 = ros2.lookup("odom", "base_link", stamps)
    assert ok1.all() and ok2.all()
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(q1, q2)
    assert np.ptp(t1[:, 0]) > 0.1  # the robot moves: the comparison is not trivially equal


def test_nav2_tf_chain_map_odom_base(shared_data: Path) -> None:
    buf = read_transforms([shared_data / "evo" / "nav2_turtlebot.mcap"])
    assert buf.root_of("rplidar_link") == "map"
    start, end = buf.coverage("map", "rplidar_link")
    assert start == pytest.approx(929.8) and end == pytest.approx(1025.496)  # odom -> base_link ends first
    _, _, ok = buf.lookup("map", "rplidar_link", np.array([start - 0.5, (start + end) / 2, end + 0.5]))
    assert ok.tolist() == [False, True, False]

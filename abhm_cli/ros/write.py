"""Write scans as ROS logs: ROS1 bags, rosbag2 directories (sqlite3, MCAP) and bare MCAP files.

Every log holds ``/scan`` (frame ``laser``), ``/odom`` (nav_msgs/Odometry, ``odom`` -> ``base_link``),
``/tf`` (``odom`` -> ``base_link``) and ``/tf_static`` (``base_link`` -> ``laser``). The scans given
carry the laser pose; the robot pose written is that pose composed with the inverse mount offset,
so that reading the log back through tf gives the laser poses again. See formats/ros.md.
"""

from __future__ import annotations

import itertools  # hook: tiles (issue 11)
import math
from collections.abc import Callable, Iterable, Iterator  # hook: tiles (issue 11): Iterable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.atomic import atomic_directory, atomic_path
from abhm_cli.errors import InputError
from abhm_cli.input_files import load_yaml_text, read_small
from abhm_cli.ros.messages import LASERSCAN, ODOMETRY, POINTCLOUD2, TFMESSAGE, RawMessage, typestore
from abhm_cli.scan import Scan

CONTAINERS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap", "mcap-ros1")
MESSAGES = ("laserscan", "pointcloud2")

SCAN_TOPIC, ODOM_TOPIC, TF_TOPIC, TF_STATIC_TOPIC = "/scan", "/odom", "/tf", "/tf_static"
ODOM_FRAME, BASE_FRAME, LASER_FRAME = "odom", "base_link", "laser"
ROS1_TYPESTORE, ROS2_TYPESTORE = "ros1_noetic", "ros2_humble"  # the definitions written


def write_ros_log(
    path: Path,
    scans: Iterable[Scan],  # hook: tiles (issue 11): streamed
    *,
    container: str,
    message: str = "laserscan",
    laser_offset: tuple[float, float, float] = (0.2, 0.0, 0.0),
    mcap_chunk_size: int = 1 << 20,
) -> None:
    """Write ``scans`` (laser poses in ``odom``) to ``path`` as one ROS log, atomically.

    ``container``: ros1 (.bag), ros2-sqlite3 / ros2-mcap (rosbag2 directory), mcap (bare ROS2
    MCAP file), mcap-ros1 (bare ROS1-profile MCAP). ``message``: laserscan or pointcloud2.
    ``laser_offset`` = (x, y, yaw) of the laser in ``base_link``. ``mcap_chunk_size``: the bytes
    of messages a bare MCAP file's zstd chunks hold (tests write many small chunks).
    """
    if container not in CONTAINERS:
        raise ValueError(f"container must be one of {', '.join(CONTAINERS)}, not {container!r}")
    if message not in MESSAGES:
        raise ValueError(f"message must be one of {', '.join(MESSAGES)}, not {message!r}")
    ros1 = container in ("ros1", "mcap-ros1")
    store = typestore(ROS1_TYPESTORE if ros1 else ROS2_TYPESTORE)
    build = _Builder(store, ros1, message, laser_offset)
    topics = [
        (SCAN_TOPIC, POINTCLOUD2 if message == "pointcloud2" else LASERSCAN),
        (ODOM_TOPIC, ODOMETRY),
        (TF_TOPIC, TFMESSAGE),
        (TF_STATIC_TOPIC, TFMESSAGE),
    ]
    records = build.records(scans)
    path = Path(path)
    if container == "ros1":
        with _atomic_file(path) as tmp:
            _write_rosbag1(tmp, store, topics, records)
    elif container in ("ros2-sqlite3", "ros2-mcap"):
        with _atomic_dir(path) as tmp:
            _write_rosbag2(tmp, store, topics, records, mcap=container == "ros2-mcap")
    else:
        with _atomic_file(path) as tmp:
            _write_bare_mcap(tmp, store, topics, records, ros1=ros1, chunk_size=mcap_chunk_size)


class _Builder:
    """Turns scans into serialised messages for one typestore and serialisation."""

    def __init__(self, store: Any, ros1: bool, message: str, offset: tuple[float, float, float]) -> None:
        self.store = store
        self.ros1 = ros1
        self.message = message
        self.offset = offset
        self.types = store.types
        self.serialize: Callable[[object, str], Any] = store.serialize_ros1 if ros1 else store.serialize_cdr

    def records(self, scans: Iterable[Scan]) -> Iterator[RawMessage]:
        stream = iter(scans)  # hook: tiles (issue 11): any iterable of scans, streamed
        head = next(stream, None)
        if head is None:
            return
        first = _nanoseconds(head.t)
        ox, oy, oyaw = self.offset
        yield RawMessage(TF_STATIC_TOPIC, first, self._tf(first, BASE_FRAME, LASER_FRAME, ox, oy, oyaw))
        for scan in itertools.chain([head], stream):
            stamp = _nanoseconds(scan.t)
            bx, by, byaw = _base_from_laser(scan.x, scan.y, scan.theta, self.offset)
            yield RawMessage(TF_TOPIC, stamp, self._tf(stamp, ODOM_FRAME, BASE_FRAME, bx, by, byaw))
            yield RawMessage(ODOM_TOPIC, stamp, self._odometry(stamp, bx, by, byaw))
            scan_msg = self._pointcloud(stamp, scan) if self.message == "pointcloud2" else self._laserscan(stamp, scan)
            yield RawMessage(SCAN_TOPIC, stamp, scan_msg)

    def _header(self, stamp: int, frame: str) -> Any:
        time = self.types["builtin_interfaces/msg/Time"](sec=stamp // 10**9, nanosec=stamp % 10**9)
        if self.ros1:
            return self.types["std_msgs/msg/Header"](seq=0, stamp=time, frame_id=frame)
        return self.types["std_msgs/msg/Header"](stamp=time, frame_id=frame)

    def _quaternion(self, yaw: float) -> Any:
        return self.types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def _tf(self, stamp: int, parent: str, child: str, x: float, y: float, yaw: float) -> bytes:
        t = self.types
        transform = t["geometry_msgs/msg/Transform"](
            translation=t["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0), rotation=self._quaternion(yaw)
        )
        stamped = t["geometry_msgs/msg/TransformStamped"](
            header=self._header(stamp, parent), child_frame_id=child, transform=transform
        )
        return bytes(self.serialize(t[TFMESSAGE](transforms=[stamped]), TFMESSAGE))

    def _odometry(self, stamp: int, x: float, y: float, yaw: float) -> bytes:
        t = self.types
        point = t["geometry_msgs/msg/Point"](x=x, y=y, z=0.0)
        pose = t["geometry_msgs/msg/Pose"](position=point, orientation=self._quaternion(yaw))
        zero3 = t["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = t[ODOMETRY](
            header=self._header(stamp, ODOM_FRAME),
            child_frame_id=BASE_FRAME,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](linear=zero3, angular=zero3), covariance=np.zeros(36)
            ),
        )
        return bytes(self.serialize(msg, ODOMETRY))

    def _laserscan(self, stamp: int, scan: Scan) -> bytes:
        angles = scan.angles
        n = angles.shape[0]
        increment = float((angles[-1] - angles[0]) / (n - 1)) if n > 1 else 0.0
        if n > 2 and not np.allclose(angles, angles[0] + increment * np.arange(n), atol=1e-9):
            raise ValueError(f"scan {scan.index}: LaserScan needs evenly spaced angles")
        finite = scan.ranges[np.isfinite(scan.ranges)]
        range_max = scan.max_range if math.isfinite(scan.max_range) else float(finite.max(initial=0.0)) + 1.0
        msg = self.types[LASERSCAN](
            header=self._header(stamp, LASER_FRAME),
            angle_min=float(angles[0]) if n else 0.0,
            angle_max=float(angles[-1]) if n else 0.0,
            angle_increment=increment,
            time_increment=0.0,
            scan_time=0.0,
            range_min=0.0,
            range_max=range_max,
            ranges=scan.ranges.astype(np.float32),
            intensities=np.zeros(0, dtype=np.float32),
        )
        return bytes(self.serialize(msg, LASERSCAN))

    def _pointcloud(self, stamp: int, scan: Scan) -> bytes:
        """Hits only (a cloud has no no-return beams), as x, y, z float32 in the laser frame."""
        r = scan.ranges
        hit = np.isfinite(r) & (r > 0) & (r < scan.max_range)
        points = np.zeros((int(hit.sum()), 3), dtype="<f4")
        points[:, 0] = r[hit] * np.cos(scan.angles[hit])
        points[:, 1] = r[hit] * np.sin(scan.angles[hit])
        field = self.types["sensor_msgs/msg/PointField"]
        fields = [field(name=name, offset=4 * i, datatype=7, count=1) for i, name in enumerate("xyz")]
        msg = self.types[POINTCLOUD2](
            header=self._header(stamp, LASER_FRAME),
            height=1,
            width=points.shape[0],
            fields=fields,
            is_bigendian=False,
            point_step=12,
            row_step=12 * points.shape[0],
            data=np.frombuffer(points.tobytes(), dtype=np.uint8),
            is_dense=True,
        )
        return bytes(self.serialize(msg, POINTCLOUD2))


def _nanoseconds(t: float) -> int:
    return int(round(t * 1e9))


def _base_from_laser(x: float, y: float, theta: float,
                     offset: tuple[float, float, float]) -> tuple[float, float, float]:
    """base = laser * inverse(offset), in 2D."""
    ox, oy, oyaw = offset
    yaw = theta - oyaw
    c, s = math.cos(yaw), math.sin(yaw)
    return x - (c * ox - s * oy), y - (s * ox + c * oy), yaw


def _write_rosbag1(path: Path, store: Any, topics: list[tuple[str, str]], records: Iterator[RawMessage]) -> None:
    from rosbags.rosbag1 import Writer

    with Writer(path) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in topics}
        for topic, stamp, data in records:
            writer.write(conns[topic], stamp, data)


def _write_rosbag2(path: Path, store: Any, topics: list[tuple[str, str]], records: Iterator[RawMessage], *,
                   mcap: bool) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in topics}
        for topic, stamp, data in records:
            writer.write(conns[topic], stamp, data)


def _write_bare_mcap(path: Path, store: Any, topics: list[tuple[str, str]], records: Iterator[RawMessage], *,
                     ros1: bool, chunk_size: int) -> None:
    from mcap.writer import Writer

    version = 1 if ros1 else 2
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=chunk_size)
        writer.start(profile="ros1" if ros1 else "ros2", library="abhm")
        channels: dict[str, int] = {}
        schemas: dict[str, int] = {}
        for topic, msgtype in topics:
            if msgtype not in schemas:
                text = store.generate_msgdef(msgtype, ros_version=version)[0]
                name = msgtype.replace("/msg/", "/") if ros1 else msgtype
                schemas[msgtype] = writer.register_schema(name, f"ros{version}msg", text.encode())
            channels[topic] = writer.register_channel(topic, "ros1" if ros1 else "cdr", schemas[msgtype])
        for topic, stamp, data in records:
            writer.add_message(channels[topic], log_time=stamp, data=data, publish_time=stamp)
        writer.finish()


@contextmanager
def _atomic_file(path: Path) -> Iterator[Path]:
    """atomic_path with a path that does not exist yet: the rosbags writers refuse an existing file."""
    with atomic_path(path, create=False) as tmp:
        yield tmp


def rosbag2_files(directory: Path) -> list[str]:
    """What a rosbag2 directory's ``metadata.yaml`` says belongs to the bag (plain file names)."""
    meta_file = directory / "metadata.yaml"
    try:
        meta = load_yaml_text(read_small(meta_file, "a rosbag2 metadata.yaml"), meta_file)
        names = meta["rosbag2_bagfile_information"]["relative_file_paths"]
    except (InputError, KeyError, TypeError):
        return []
    if not isinstance(names, list):
        return []
    return ["metadata.yaml", *(n for n in names if isinstance(n, str) and n and "/" not in n and n not in (".", ".."))]


@contextmanager
def _atomic_dir(path: Path) -> Iterator[Path]:
    """Build a rosbag2 directory under a hidden temporary folder beside ``path``, then move it in.

    The bag is created with its final name inside the temporary folder so that its storage file
    (named after the directory by rosbags) carries the right name. Over an existing directory only
    the bag's own files are replaced (``metadata.yaml`` and the storage files it lists); anything
    else in the directory stays.
    """
    with atomic_directory(path, owned=rosbag2_files) as bag:
        yield bag

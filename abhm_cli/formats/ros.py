"""ROS inputs: ROS1 bags, rosbag2 directories (sqlite3 or MCAP), bare .db3 and bare MCAP files.

The contract is formats/ros.md. In short: one scan topic (LaserScan or PointCloud2) is streamed in
stamp order across all the logs given; each scan gets the laser's pose in the fixed frame at its
stamp from tf, an odometry topic or a pose topic (read first, in a separate pass: pose data is
small); scans whose pose cannot be looked up are skipped and counted, never guessed.

Containers: .db3 / sqlite3 rosbag2 directories go through ``rosbags.highlevel.AnyReader``; ROS1
bags too for their index, topics and definitions, while their messages are read by a record reader
here, in file order (several times faster than walking the index). MCAP (bare files of either
profile, and MCAP rosbag2 directories) goes through a small record reader here, which is faster on
compressed chunks and reads unindexed or truncated files. ROS1 bags with a missing or damaged index
are read record by record. The standard messages are decoded straight from their bytes (no
per-field Python objects); anything else falls back to the rosbags typestore.
"""

from __future__ import annotations

import bz2
import collections
import contextlib
import dataclasses
import heapq
import math
import sqlite3
import struct
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import yaml

from abhm_cli.errors import InputError, UsageError
from abhm_cli.poses import TransformBuffer, normalize_frame, pose_topic_buffer, quat_rotate, yaw_of
from abhm_cli.scan import Scan

LASERSCAN = "sensor_msgs/msg/LaserScan"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
ODOM_TYPES = ("nav_msgs/msg/Odometry",)
POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
SCAN_TYPES = (LASERSCAN, POINTCLOUD2)
POSE_SOURCES = ("auto", "tf", "odom", "pose")

BATCH = 2048         # scans per vectorised pose lookup and range check
REORDER_WINDOW = 512  # scans held back per log to emit them in stamp order
CHUNK_LOOKAHEAD = 2   # MCAP chunks decompressed ahead of the parser


@dataclass
class RosOptions:
    scan_topic: str | None = None          # required when several scan topics exist (error lists them)
    pose_source: str = "auto"              # auto | tf | odom | pose
    pose_topic: str | None = None          # for odom/pose when several exist
    fixed_frame: str | None = None         # default: root of the tf tree the scan frame hangs from
    typestore: str = "ros2_humble"         # for bags without stored definitions (Humble-era sqlite3)
    deskew: bool = False                   # per-beam pose using time_increment
    cloud_z_min: float = -0.1              # PointCloud2 2D slice: height band in the cloud_frame
    cloud_z_max: float = 0.1
    cloud_frame: str | None = None         # frame in which the band is applied (default: the cloud's frame)

    def validate(self) -> None:
        if self.pose_source not in POSE_SOURCES:
            raise UsageError("--pose-source", f"must be one of {', '.join(POSE_SOURCES)}, not {self.pose_source!r}")
        if not self.cloud_z_min <= self.cloud_z_max:
            raise UsageError("--cloud-z-min", "the height band needs cloud_z_min <= cloud_z_max")
        from rosbags.typesys import Stores

        if self.typestore not in {s.value for s in Stores}:
            names = ", ".join(s.value for s in Stores if s.value != "empty")
            raise UsageError("--typestore", f"unknown typestore {self.typestore!r}; one of {names}")


@dataclass
class RosStats:
    """What a ROS read did: scan messages read, scans used, skipped (by reason), warnings."""

    messages: int = 0
    scans: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    scan_topic: str = ""
    scan_type: str = ""
    pose_source: str = ""
    pose_topic: str = ""
    fixed_frame: str = ""

    # Skip reasons (keys of ``skipped``):
    #   extrapolation  the stamp lies outside the pose data (tf2 does not extrapolate)
    #   unconnected    the message's frame is not connected to the fixed frame
    #   empty          no beams (an empty LaserScan, or no cloud points in the height band)
    #   malformed      the message could not be decoded

    def skip(self, reason: str, count: int = 1) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + count

    def warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def summary(self) -> str:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "none"
        return (f"{self.scan_topic}: {self.messages} scan messages, {self.scans} used, skipped {reasons}; "
                f"poses from {self.pose_source}{' ' + self.pose_topic if self.pose_topic else ''} "
                f"in {self.fixed_frame}")


def is_ros_log(path: Path) -> bool:
    """A .bag, .db3 or .mcap file, or a rosbag2 directory (holding metadata.yaml, or storage files)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file() or any(path.glob("*.mcap")) or any(path.glob("*.db3"))
    return path.suffix.lower() in (".bag", ".db3", ".mcap")


# =============================================================================================
# Typestores
# =============================================================================================

_TFMESSAGE_DEF = "geometry_msgs/TransformStamped[] transforms\n"


def _typestore(name: str) -> Any:
    """A rosbags typestore by name; Noetic's gets the tf message types it lacks."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    try:
        store = get_typestore(Stores(name))
    except ValueError:
        names = ", ".join(s.value for s in Stores if s.value != "empty")
        raise UsageError("--typestore", f"unknown typestore {name!r}; one of {names}") from None
    if name == "ros1_noetic":
        for msgtype in TF_TYPES:
            if msgtype not in store.types:
                store.register(get_types_from_msg(_TFMESSAGE_DEF, msgtype))
    return store


# The definitions the fast decoders assume: ROS 1 MD5 sums (Noetic) and ROS 2 RIHS01 hashes (Humble;
# unchanged up to Kilted). tests/test_formats_ros.py checks them against the rosbags typestores.
STANDARD_DIGESTS: dict[bool, dict[str, str]] = {
    True: {
        LASERSCAN: "90c7ef2dc6895d81024acba2ac42f369",
        "tf2_msgs/msg/TFMessage": "94810edda583a504dfda3829e70d7eec",
        "tf/msg/tfMessage": "94810edda583a504dfda3829e70d7eec",
        "nav_msgs/msg/Odometry": "cd5e73d190d741a2f92e81eda573aca7",
        "geometry_msgs/msg/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
        "geometry_msgs/msg/PoseWithCovarianceStamped": "953b798c0f514ff060a53a3498ce6246",
    },
    False: {
        LASERSCAN: "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
        "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
        "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
        "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
        "geometry_msgs/msg/PoseWithCovarianceStamped":
            "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    },
}


def _digest(store: Any, msgtype: str, ros1: bool) -> str | None:
    """ROS 1 MD5 sum or ROS 2 RIHS01 hash of ``msgtype`` as ``store`` defines it."""
    try:
        return store.generate_msgdef(msgtype)[1] if ros1 else store.hash_rihs01(msgtype)
    except Exception:  # noqa: BLE001 - any failure means "not the standard definition"
        return None


def _store_from(definitions: list[tuple[str, str, str]], default: str, log: "RosLog") -> Any:
    """A typestore of the definitions a file carries (like AnyReader), or ``default`` if it has none."""
    if not definitions:
        return _typestore(default)
    store = _typestore("empty")
    failed = _register_definitions(store, definitions)
    if failed:
        log.warn(f"could not parse the message definition(s) of {', '.join(failed)}")
    return store


def _normalize_msgtype(name: str) -> str:
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _register_definitions(store: Any, definitions: Iterable[tuple[str, str, str]]) -> list[str]:
    """Register (name, encoding, text) schemas; returns the names that could not be parsed."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    failed = []
    for name, encoding, text in definitions:
        try:
            if encoding in ("ros1msg", "ros2msg", "msg"):
                store.register(get_types_from_msg(text, _normalize_msgtype(name)))
            elif encoding == "ros2idl":
                sep = "=" * 80 + "\n"
                parts = text.split(sep)[1:] if text.startswith(f"{sep}IDL: ") else [text]
                for part in parts:
                    store.register(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
        except Exception:  # noqa: BLE001 - an unparsable schema only matters if its topic is read
            failed.append(name)
    return failed


# =============================================================================================
# Fast decoders for the standard messages (ROS1 serialisation and CDR)
# =============================================================================================

_unpack = struct.unpack_from


class _Malformed(Exception):
    pass


def _stamp(sec: int, nsec: int) -> float:
    return sec + nsec * 1e-9


def _text(raw: Any, start: int, end: int) -> str:
    return str(raw[start:end], "utf-8", "replace")


def _cdr_endian(raw: Any) -> str:
    kind = raw[1]
    if kind == 1:
        return "<"
    if kind == 0:
        return ">"
    raise _Malformed(f"unsupported CDR encapsulation {kind}")


def _align8(pos: int) -> int:
    return pos + ((4 - pos) % 8)  # CDR alignment is relative to the 4-byte encapsulation header


def _cdr_header(raw: Any, pos: int, e: str) -> tuple[float, str, int]:
    pos = (pos + 3) & ~3
    sec, nsec, n = _unpack(e + "iII", raw, pos)
    start = pos + 12
    return _stamp(sec, nsec), _text(raw, start, start + n - 1) if n else "", start + n


def _cdr_string(raw: Any, pos: int, e: str) -> tuple[str, int]:
    pos = (pos + 3) & ~3
    (n,) = _unpack(e + "I", raw, pos)
    return (_text(raw, pos + 4, pos + 3 + n) if n else ""), pos + 4 + n


def _ros1_header(raw: Any, pos: int) -> tuple[float, str, int]:
    _, sec, nsec, n = _unpack("<IIII", raw, pos)
    start = pos + 16
    return _stamp(sec, nsec), _text(raw, start, start + n), start + n


def _ros1_string(raw: Any, pos: int) -> tuple[str, int]:
    (n,) = _unpack("<I", raw, pos)
    return _text(raw, pos + 4, pos + 4 + n), pos + 4 + n


# A decoded LaserScan: stamp, frame, angle_min, angle_increment, time_increment, range_min,
# range_max, ranges (float32 view of the message bytes).
LaserTuple = tuple[float, str, float, float, float, float, float, np.ndarray]
# A decoded pose sample: stamp, parent frame, child frame ("" when the message has none), x y z, qx qy qz qw.
PoseTuple = tuple[float, str, str, float, float, float, float, float, float, float]


def _laser_ros1(raw: Any) -> LaserTuple:
    stamp, frame, pos = _ros1_header(raw, 0)
    amin, _, inc, tinc, _, rmin, rmax, n = _unpack("<7fI", raw, pos)
    return stamp, frame, amin, inc, tinc, rmin, rmax, np.frombuffer(raw, "<f4", n, pos + 32)


def _laser_cdr(raw: Any) -> LaserTuple:
    e = _cdr_endian(raw)
    stamp, frame, pos = _cdr_header(raw, 4, e)
    pos = (pos + 3) & ~3
    amin, _, inc, tinc, _, rmin, rmax, n = _unpack(e + "7fI", raw, pos)
    return stamp, frame, amin, inc, tinc, rmin, rmax, np.frombuffer(raw, e + "f4", n, pos + 32)


def _tf_ros1(raw: Any) -> list[PoseTuple]:
    (count,) = _unpack("<I", raw, 0)
    pos, out = 4, []
    for _ in range(count):
        stamp, parent, pos = _ros1_header(raw, pos)
        child, pos = _ros1_string(raw, pos)
        out.append((stamp, parent, child, *_unpack("<7d", raw, pos)))
        pos += 56
    return out


def _tf_cdr(raw: Any) -> list[PoseTuple]:
    e = _cdr_endian(raw)
    (count,) = _unpack(e + "I", raw, 4)
    pos, out = 8, []
    for _ in range(count):
        stamp, parent, pos = _cdr_header(raw, pos, e)
        child, pos = _cdr_string(raw, pos, e)
        pos = _align8(pos)
        out.append((stamp, parent, child, *_unpack(e + "7d", raw, pos)))
        pos += 56
    return out


def _odom_ros1(raw: Any) -> list[PoseTuple]:
    stamp, parent, pos = _ros1_header(raw, 0)
    child, pos = _ros1_string(raw, pos)
    return [(stamp, parent, child, *_unpack("<7d", raw, pos))]


def _odom_cdr(raw: Any) -> list[PoseTuple]:
    e = _cdr_endian(raw)
    stamp, parent, pos = _cdr_header(raw, 4, e)
    child, pos = _cdr_string(raw, pos, e)
    return [(stamp, parent, child, *_unpack(e + "7d", raw, _align8(pos)))]


def _pose_ros1(raw: Any) -> list[PoseTuple]:
    stamp, parent, pos = _ros1_header(raw, 0)
    return [(stamp, parent, "", *_unpack("<7d", raw, pos))]


def _pose_cdr(raw: Any) -> list[PoseTuple]:
    e = _cdr_endian(raw)
    stamp, parent, pos = _cdr_header(raw, 4, e)
    return [(stamp, parent, "", *_unpack(e + "7d", raw, _align8(pos)))]


def header_of(raw: Any, ros1: bool) -> tuple[float, str]:
    """(stamp, frame) of any message that starts with a std_msgs/Header (LaserScan, PointCloud2, ...)."""
    if ros1:
        stamp, frame, _ = _ros1_header(raw, 0)
    else:
        stamp, frame, _ = _cdr_header(raw, 4, _cdr_endian(raw))
    return stamp, normalize_frame(frame)


def _obj_stamp(header: Any) -> float:
    return _stamp(int(header.stamp.sec), int(header.stamp.nanosec))


def _obj_pose(stamp: float, parent: str, child: str, position: Any, rotation: Any) -> PoseTuple:
    return (stamp, parent, child, float(position.x), float(position.y), float(position.z),
            float(rotation.x), float(rotation.y), float(rotation.z), float(rotation.w))


def _laser_obj(msg: Any) -> LaserTuple:
    return (_obj_stamp(msg.header), msg.header.frame_id, float(msg.angle_min), float(msg.angle_increment),
            float(msg.time_increment), float(msg.range_min), float(msg.range_max),
            np.asarray(msg.ranges, dtype=np.float32))


def _tf_obj(msg: Any) -> list[PoseTuple]:
    return [_obj_pose(_obj_stamp(t.header), t.header.frame_id, t.child_frame_id, t.transform.translation,
                      t.transform.rotation) for t in msg.transforms]


def _odom_obj(msg: Any) -> list[PoseTuple]:
    pose = msg.pose.pose
    return [_obj_pose(_obj_stamp(msg.header), msg.header.frame_id, msg.child_frame_id, pose.position, pose.orientation)]


def _pose_obj(msg: Any) -> list[PoseTuple]:
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    return [_obj_pose(_obj_stamp(msg.header), msg.header.frame_id, "", pose.position, pose.orientation)]


_FAST = {  # msgtype -> (ROS1 decoder, CDR decoder, decoder of a deserialised message)
    LASERSCAN: (_laser_ros1, _laser_cdr, _laser_obj),
    **{t: (_tf_ros1, _tf_cdr, _tf_obj) for t in TF_TYPES},
    "nav_msgs/msg/Odometry": (_odom_ros1, _odom_cdr, _odom_obj),
    "geometry_msgs/msg/PoseStamped": (_pose_ros1, _pose_cdr, _pose_obj),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (_pose_ros1, _pose_cdr, _pose_obj),
}

class _RepeatingLayout:
    """A decoder for messages whose strings (frame ids) repeat from message to message.

    The first message is decoded in full and its byte layout learnt; a later message of the same
    size whose non-numeric bytes are identical is then read by fixed-offset unpacks. Anything else
    goes through the full decoder (and becomes the layout to expect).
    """

    def __init__(self, full: Callable[[Any], Any], ros1: bool) -> None:
        self.full = full
        self.ros1 = ros1
        self.size = -1
        self.head = self.key = b""
        self.head_len = self.key_from = self.key_to = 0

    def _matches(self, raw: Any) -> bool:
        return (len(raw) == self.size and raw[self.key_from:self.key_to] == self.key
                and raw[:self.head_len] == self.head)

    def _remember(self, raw: Any, head_len: int, key_from: int, key_to: int) -> None:
        self.size, self.head_len, self.key_from, self.key_to = len(raw), head_len, key_from, key_to
        self.head, self.key = bytes(raw[:head_len]), bytes(raw[key_from:key_to])


class _LaserDecoder(_RepeatingLayout):
    def __call__(self, raw: Any) -> LaserTuple:
        if self._matches(raw):
            sec, nsec = self.stamp.unpack_from(raw, 4)
            amin, _, inc, tinc, _, rmin, rmax, n = self.numbers.unpack_from(raw, self.key_to)
            return (sec + nsec * 1e-9, self.frame, amin, inc, tinc, rmin, rmax,
                    np.frombuffer(raw, self.f4, n, self.key_to + 32))
        out = self.full(raw)
        e = "<" if self.ros1 else _cdr_endian(raw)
        (n,) = _unpack(e + "I", raw, 12)
        at = 16 + n if self.ros1 else (16 + n + 3) & ~3
        self.stamp = struct.Struct(e + ("II" if self.ros1 else "iI"))
        self.numbers, self.f4, self.frame = struct.Struct(e + "7fI"), e + "f4", out[1]
        self._remember(raw, 0 if self.ros1 else 4, 12, at)
        return out


class _PoseDecoder(_RepeatingLayout):
    """TFMessage with one transform, Odometry, PoseStamped, PoseWithCovarianceStamped."""

    # bytes after the 7 pose doubles: none for tf and PoseStamped, the covariance (36 doubles) for
    # PoseWithCovarianceStamped, covariance + twist + covariance for Odometry
    TAIL = {"tf": 0, "odom": 8 * (36 + 6 + 36), "pose": 0, "posecov": 8 * 36}

    def __init__(self, full: Callable[[Any], Any], ros1: bool, kind: str) -> None:
        super().__init__(full, ros1)
        self.kind = kind
        # stamp position; bytes that must repeat before it (encapsulation, transform count)
        self.stamp_at = 8 if kind == "tf" else 4
        self.head_len = (8 if kind == "tf" else 4) - (4 if ros1 else 0)

    def __call__(self, raw: Any) -> list[PoseTuple]:
        if self._matches(raw):
            sec, nsec = self.stamp.unpack_from(raw, self.stamp_at)
            return [(sec + nsec * 1e-9, self.parent, self.child, *self.values.unpack_from(raw, self.key_to))]
        out = self.full(raw)
        if len(out) == 1:
            e = "<" if self.ros1 else _cdr_endian(raw)
            at = len(raw) - 56 - self.TAIL[self.kind]
            self.values = struct.Struct(e + "7d")
            self.stamp = struct.Struct(e + ("II" if self.ros1 else "iI"))
            if at > self.stamp_at and self.values.unpack_from(raw, at) == out[0][3:]:
                self.parent, self.child = out[0][1], out[0][2]
                self._remember(raw, self.head_len, self.stamp_at + 8, at)
        return out


def _fast_decoder(msgtype: str, ros1: bool) -> Callable[[Any], Any]:
    full = _FAST[msgtype][0 if ros1 else 1]
    if msgtype == LASERSCAN:
        return _LaserDecoder(full, ros1)
    kind = ("tf" if msgtype in TF_TYPES else "odom" if msgtype in ODOM_TYPES
            else "posecov" if msgtype.endswith("WithCovarianceStamped") else "pose")
    return _PoseDecoder(full, ros1, kind)


_POINT_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def cloud_points(msg: Any) -> tuple[float, str, np.ndarray]:
    """(stamp, frame, finite (N, 3) float64 x y z) of a deserialised PointCloud2."""
    fields = {f.name: f for f in msg.fields}
    missing = [name for name in "xyz" if name not in fields]
    if missing:
        raise _Malformed(f"PointCloud2 without field(s) {', '.join(missing)}")
    order = ">" if msg.is_bigendian else "<"
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    dtype = np.dtype({
        "names": list("xyz"),
        "formats": [order + _POINT_DTYPES[int(fields[n].datatype)] for n in "xyz"],
        "offsets": [int(fields[n].offset) for n in "xyz"],
        "itemsize": step,
    })
    data = np.asarray(msg.data, dtype=np.uint8)
    row = int(msg.row_step) or step * width
    if width * height == 0 or step == 0:
        return _obj_stamp(msg.header), msg.header.frame_id, np.zeros((0, 3))
    if data.shape[0] < row * (height - 1) + step * width:
        raise _Malformed("PointCloud2 data shorter than its rows")
    rows = [np.frombuffer(data, dtype, width, r * row) for r in range(height)]
    pts = np.concatenate(rows) if height > 1 else rows[0]
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    return _obj_stamp(msg.header), msg.header.frame_id, xyz[np.isfinite(xyz).all(axis=1)]


# =============================================================================================
# Containers
# =============================================================================================


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int


_DAMAGE: tuple[type[BaseException], ...] = (
    OSError, EOFError, ValueError, KeyError, IndexError, struct.error, sqlite3.DatabaseError,
    RuntimeError, _Malformed,
)


def _damage_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as R1
    from rosbags.rosbag2 import ReaderError as R2
    from rosbags.serde import SerdeError

    return (*_DAMAGE, AnyReaderError, R1, R2, SerdeError)


class RosLog:
    """One opened log: its topics, time span and raw message stream. Use ``open_ros_log``."""

    container = ""
    ros1 = False

    def __init__(self, path: Path) -> None:
        self.path = path
        self.topics: dict[str, TopicInfo] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.warnings: list[str] = []
        self.store: Any = None
        self.digests: dict[str, str] = {}  # msgtype -> MD5 / RIHS01 hash, where the log records one

    # -- to implement
    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        raise NotImplementedError

    def _deserialize(self, raw: Any, msgtype: str) -> Any:
        return self.store.deserialize_ros1(raw, msgtype) if self.ros1 else self.store.deserialize_cdr(raw, msgtype)

    def close(self) -> None:
        pass

    # -- shared
    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time ns, raw bytes) in the container's order; damage ends the stream with a warning."""
        wanted = {t for t in topics if t in self.topics}
        if not wanted:
            return
        count = 0
        try:
            for item in self._raw(wanted):
                count += 1
                yield item
        except _damage_errors() as exc:
            self.warn(f"stopped reading after {count} message(s) of {', '.join(sorted(wanted))}: "
                      f"{_describe(exc)}")

    def digest(self, msgtype: str) -> str | None:
        """The log's MD5 sum (ROS 1) or RIHS01 hash (ROS 2) of ``msgtype``."""
        return self.digests.get(msgtype) or _digest(self.store, msgtype, self.ros1)

    def decoder(self, topic: str) -> Callable[[Any], Any]:
        """raw bytes -> decoded tuple(s) for the standard types (see _FAST), else the rosbags message."""
        msgtype = self.topics[topic].msgtype
        fast = _FAST.get(msgtype)
        if fast is None:
            return lambda raw: self._deserialize(raw, msgtype)
        if self.digest(msgtype) == STANDARD_DIGESTS[self.ros1].get(msgtype):
            return _fast_decoder(msgtype, self.ros1)
        convert = fast[2]
        return lambda raw: convert(self._deserialize(raw, msgtype))


def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


class _RosbagsLog(RosLog):
    """sqlite3 rosbag2 directory or bare .db3, through rosbags' AnyReader (ROS1 bags: _Ros1Log)."""

    def __init__(self, path: Path, container: str, typestore: str) -> None:
        super().__init__(path)
        from rosbags.highlevel import AnyReader, AnyReaderError

        self.container = container
        self.reader = AnyReader([path])
        try:
            self.reader.open()
        except AnyReaderError as exc:
            if "no type definitions" not in str(exc):
                raise
            # e.g. a Humble-era sqlite3 bag: decode with the default typestore
            self.reader = AnyReader([path], default_typestore=_typestore(typestore))
            self.reader.open()
        self.ros1 = not self.reader.is2
        self.digests = {c.msgtype: c.digest for c in self.reader.connections if c.digest}
        self.store = self.reader.typestore
        for name, info in self.reader.topics.items():
            self.topics[name] = TopicInfo(name, info.msgtype or "", int(info.msgcount))
        if self.reader.message_count:
            self.start_ns, self.end_ns = self.reader.start_time, self.reader.end_time - 1

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        conns = [c for c in self.reader.connections if c.topic in topics]
        for conn, stamp, raw in self.reader.messages(connections=conns):
            yield conn.topic, stamp, raw

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.reader.close()


# -- MCAP --------------------------------------------------------------------------------------

_MCAP_MAGIC = b"\x89MCAP0\r\n"


class _Truncated(Exception):
    pass


class _McapFile:
    """Sequential MCAP record reader: schemas, channels and messages, chunked or not."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.stream: BinaryIO = open(path, "rb")
        self.size = path.stat().st_size
        self.schemas: dict[int, tuple[str, str, str]] = {}   # id -> name, encoding, text
        self.channels: dict[int, tuple[str, int, str]] = {}  # id -> topic, schema id, message encoding
        self.counts: dict[int, int] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.indexed = False
        self.partial = False  # truncated: read up to the cut
        magic = self.stream.read(8)
        if not magic:
            raise InputError(path, "empty file")
        if magic != _MCAP_MAGIC:
            raise InputError(path, "not an MCAP file (bad magic bytes)")
        op, body = self._record_at(8)
        if op != 0x01:
            raise InputError(path, "not an MCAP file (no header record)")
        (n,) = _unpack("<I", body, 0)
        self.profile = _text(body, 4, 4 + n)
        self.data_start = 8 + 9 + len(body)

    def _record_at(self, offset: int) -> tuple[int, bytes]:
        self.stream.seek(offset)
        head = self.stream.read(9)
        if len(head) < 9:
            raise InputError(self.path, "truncated MCAP file")
        (length,) = _unpack("<Q", head, 1)
        if offset + 9 + length > self.size:
            raise InputError(self.path, "truncated MCAP file")
        return head[0], self.stream.read(length)

    def read_summary(self) -> bool:
        """Schemas, channels and message counts from the summary section; False if there is none."""
        if self.size < self.data_start + 37 + 8:
            return False
        self.stream.seek(self.size - 37)  # footer record (29 bytes) + magic
        tail = self.stream.read(37)
        if tail[-8:] != _MCAP_MAGIC or tail[0] != 0x02:
            return False
        summary_start, _ = _unpack("<QQ", tail, 9)
        footer_at = self.size - 37
        if not summary_start or not self.data_start <= summary_start <= footer_at:
            return False
        self.stream.seek(summary_start)
        buf = self.stream.read(footer_at - summary_start)
        stats = None
        for op, body in _iter_records(buf):
            if op == 0x03:
                self._schema(body)
            elif op == 0x04:
                self._channel(body)
            elif op == 0x0B:
                stats = body
        if stats is None:
            return False
        count, _, _, _, _, _, start, end = _unpack("<QHIIIIQQ", stats, 0)
        (n,) = _unpack("<I", stats, 42)
        for i in range(n // 10):
            cid, c = _unpack("<HQ", stats, 46 + 10 * i)
            self.counts[cid] = c
        if count:
            self.start_ns, self.end_ns = start, end
        self.indexed = True
        return True

    def meta_scan(self) -> str | None:
        """Count messages by reading the whole file (no summary); returns why it stopped early, if it did."""
        counts: dict[int, int] = {}
        start, end = None, None
        damage = None
        try:
            for cid, stamp, _ in self.records(None):
                counts[cid] = counts.get(cid, 0) + 1
                start = stamp if start is None or stamp < start else start
                end = stamp if end is None or stamp > end else end
        except (_Truncated, *_DAMAGE) as exc:
            damage = _describe(exc)
            self.partial = True
        self.counts, self.start_ns, self.end_ns = counts, start, end
        return damage

    def _schema(self, body: Any) -> None:
        (sid,) = _unpack("<H", body, 0)
        name, pos = _mcap_string(body, 2)
        encoding, pos = _mcap_string(body, pos)
        (n,) = _unpack("<I", body, pos)
        self.schemas[sid] = (name, encoding, _text(body, pos + 4, pos + 4 + n))

    def _channel(self, body: Any) -> None:
        cid, sid = _unpack("<HH", body, 0)
        topic, pos = _mcap_string(body, 4)
        encoding, _ = _mcap_string(body, pos)
        self.channels[cid] = (topic, sid, encoding)

    def records(self, wanted: set[str] | None) -> Iterator[tuple[int, int, Any]]:
        """(channel id, log time, data) of messages whose topic is ``wanted`` (all if None), in file order.

        Compressed chunks are decompressed CHUNK_LOOKAHEAD chunks ahead in a worker thread (zstd and
        lz4 release the GIL), so decompression overlaps the parsing of the chunk before; uncompressed
        ones are unpacked in place.
        Raises _Truncated where the file ends before its data-end record.
        """
        ids: set[int] = set()
        ahead: collections.deque[tuple[int, Any, bool]] = collections.deque()
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="abhm-mcap-chunks")
        try:
            for op, body, partial in self._top_level():
                if op == 0x06 and not partial and _chunk_compressed(body):
                    body = pool.submit(_chunk_data, body, False)
                ahead.append((op, body, partial))
                if len(ahead) > CHUNK_LOOKAHEAD:
                    yield from self._records_of(*ahead.popleft(), wanted, ids)
            while ahead:
                yield from self._records_of(*ahead.popleft(), wanted, ids)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _top_level(self) -> Iterator[tuple[int, Any, bool]]:
        """(op, body, cut short) of the records after the header, up to the data end; a truncated
        file ends with its cut chunk (if any) and then (-1, _Truncated, True)."""
        f = self.stream
        pos = self.data_start
        f.seek(pos)
        while True:
            head = f.read(9)
            if len(head) < 9:
                yield -1, _Truncated(f"truncated: the file ends at byte {pos} without an MCAP footer"), True
                return
            op = head[0]
            (length,) = _unpack("<Q", head, 1)
            if op in (0x0F, 0x02):  # data end, footer
                return
            if pos + 9 + length > self.size:
                if op == 0x06:  # the messages of a cut chunk that can still be decoded
                    yield op, f.read(), True
                yield -1, _Truncated(f"truncated: the record at byte {pos} runs past the end of the file"), True
                return
            if op in (0x03, 0x04, 0x05, 0x06):
                yield op, f.read(length), False
            else:
                f.seek(length, 1)
            pos += 9 + length

    def _records_of(self, op: int, body: Any, partial: bool, wanted: set[str] | None,
                    ids: set[int]) -> Iterator[tuple[int, int, Any]]:
        if op == -1:
            raise body
        if op == 0x06:
            data = body.result() if isinstance(body, Future) else _chunk_data(body, partial)
            if data is not None:
                yield from self._chunk(data, wanted, ids, partial)
        else:
            yield from self._plain(op, body, wanted, ids)

    def _plain(self, op: int, body: Any, wanted: set[str] | None, ids: set[int]) -> Iterator[tuple[int, int, Any]]:
        if op == 0x05:
            cid, _, stamp = _unpack("<HIQ", body, 0)
            if wanted is None or cid in ids:
                yield cid, stamp, memoryview(body)[22:]
        elif op == 0x04:
            self._channel(body)
            self._want(wanted, ids)
        elif op == 0x03:
            self._schema(body)

    def _want(self, wanted: set[str] | None, ids: set[int]) -> None:
        if wanted is not None:
            ids.update(cid for cid, ch in self.channels.items() if ch[0] in wanted)

    def _chunk(self, data: bytes, wanted: set[str] | None, ids: set[int],
               partial: bool = False) -> Iterator[tuple[int, int, Any]]:
        """Messages of a decompressed chunk; ``partial``: the chunk is cut short, yield its complete records only."""
        self._want(wanted, ids)
        mv = memoryview(data)
        pos, end = 0, len(data)
        while pos < end:
            if partial and pos + 9 > end:
                return
            op = data[pos]
            (length,) = _unpack("<Q", data, pos + 1)
            body_at = pos + 9
            pos = body_at + length
            if pos > end:
                if partial:
                    return
                raise _Malformed("MCAP chunk record runs past its chunk")
            if op == 0x05:
                cid, _, stamp = _unpack("<HIQ", data, body_at)
                if wanted is None or cid in ids:
                    yield cid, stamp, mv[body_at + 22:pos]
            elif op == 0x04:
                self._channel(mv[body_at:pos])
                self._want(wanted, ids)
            elif op == 0x03:
                self._schema(mv[body_at:pos])

    def close(self) -> None:
        self.stream.close()


def _chunk_compressed(body: bytes) -> bool:
    """Whether an MCAP chunk record names a compression (uncompressed chunks skip the worker thread)."""
    try:
        (n,) = _unpack("<I", body, 28)
    except struct.error:
        return False
    return n > 0


def _chunk_data(body: bytes, partial: bool) -> bytes | None:
    """The records of an MCAP chunk record, decompressed (None: a cut chunk whose header is cut too)."""
    try:
        _, _, usize, _ = _unpack("<QQQI", body, 0)
        compression, pos = _mcap_string(body, 28)
        (n,) = _unpack("<Q", body, pos)
    except struct.error:
        if partial:
            return None
        raise
    packed = memoryview(body)[pos + 8:pos + 8 + n]
    return _decompress_partial(packed, compression) if partial else _decompress(packed, compression, usize)


def _mcap_string(buf: Any, pos: int) -> tuple[str, int]:
    (n,) = _unpack("<I", buf, pos)
    return _text(buf, pos + 4, pos + 4 + n), pos + 4 + n


def _iter_records(buf: bytes) -> Iterator[tuple[int, Any]]:
    mv, pos, end = memoryview(buf), 0, len(buf)
    while pos + 9 <= end:
        op = buf[pos]
        (length,) = _unpack("<Q", buf, pos + 1)
        yield op, mv[pos + 9:pos + 9 + length]
        pos += 9 + length


def _decompress(data: Any, compression: str, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise _Malformed(f"unsupported MCAP chunk compression {compression!r}")


def _decompress_partial(data: Any, compression: str) -> bytes:
    """As much of a cut-off compressed stream as can be decoded."""
    try:
        if compression in ("", "none"):
            return bytes(data)
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(data))
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(bytes(data))
        if compression == "bz2":
            return bz2.BZ2Decompressor().decompress(bytes(data))
    except Exception:  # noqa: BLE001 - nothing decodable in the cut-off part
        return b""
    return b""


class _McapLog(RosLog):
    """Bare MCAP files (ros1 or ros2 profile) and the MCAP files of a rosbag2 directory."""

    def __init__(self, path: Path, files: list[Path], container: str, typestore: str) -> None:
        super().__init__(path)
        self.container = container
        self.files: list[_McapFile] = []
        try:
            for file in files:
                self.files.append(self._open_file(file))
        except BaseException:
            self.close()
            raise
        encodings = {ch[2] for f in self.files for ch in f.channels.values()} & {"ros1", "cdr"}
        if len(encodings) > 1:
            raise InputError(path, "MCAP file mixes ROS 1 and CDR (ROS 2) messages")
        self.ros1 = encodings == {"ros1"} or (not encodings and any(f.profile == "ros1" for f in self.files))
        if self.ros1:
            self.container = container.replace("ros2", "ros1")
        definitions = sorted({s for f in self.files for s in f.schemas.values() if s[1]})
        self.store = _store_from(definitions, "ros1_noetic" if self.ros1 else typestore, self)
        self._collect_topics()

    def _open_file(self, file: Path) -> _McapFile:
        if not file.exists():
            raise InputError(file, "no such file (listed in metadata.yaml)")
        mcap = _McapFile(file)
        if mcap.read_summary():
            return mcap
        name = "" if file == self.path else f"{file.name}: "
        damage = mcap.meta_scan()
        count = sum(mcap.counts.values())
        if damage is None:
            self.warn(f"{name}MCAP without a summary (unindexed): read by scanning the whole file")
        elif count:
            self.warn(f"{name}{damage}: read the {count} complete messages before the cut")
        else:
            mcap.close()
            raise InputError(file, f"{damage}: no complete message before the cut")
        return mcap

    def _collect_topics(self) -> None:
        for f in self.files:
            for cid, (topic, sid, encoding) in f.channels.items():
                name = f.schemas.get(sid, ("", "", ""))[0]
                msgtype = _normalize_msgtype(name) if name else ""
                if encoding not in ("ros1", "cdr"):  # e.g. protobuf or JSON channels: listed, never read
                    msgtype = f"{name or 'schemaless'} ({encoding or 'no encoding'})"
                info = self.topics.setdefault(topic, TopicInfo(topic, msgtype, 0))
                info.count += f.counts.get(cid, 0)
            if f.start_ns is not None:
                self.start_ns = f.start_ns if self.start_ns is None else min(self.start_ns, f.start_ns)
                self.end_ns = f.end_ns if self.end_ns is None else max(self.end_ns or 0, f.end_ns or 0)

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        for f in self.files:
            channels = f.channels
            try:
                for cid, stamp, data in f.records(topics):
                    yield channels[cid][0], stamp, data
            except _Truncated:
                if not f.partial:
                    raise
                # already reported when the file was opened

    def close(self) -> None:
        for f in self.files:
            f.close()


# -- ROS1 bags read record by record ---------------------------------------------------------


def _ros1_fields(buf: Any, pos: int, end: int) -> tuple[dict[bytes, bytes], dict[bytes, int]]:
    """A ROS1 record header: field values, and where each value starts (relative to ``pos``)."""
    fields, offsets = {}, {}
    start = pos
    while pos < end:
        (n,) = _unpack("<I", buf, pos)
        item = bytes(buf[pos + 4:pos + 4 + n])
        name, _, value = item.partition(b"=")
        fields[name] = value
        offsets[name] = pos + 4 + len(name) + 1 - start
        pos += 4 + n
    return fields, offsets


class _Ros1Records:
    """The records of a ROS1 bag 2.0 in file order: connections and messages, chunked or not.

    Message-data headers almost always repeat byte for byte except for their ``conn`` and ``time``
    values: once one has been parsed, the next ones are read by fixed-offset unpacks.

    ``use_index`` (after ``read_index``): each chunk's messages on the wanted topics are located by
    the IndexData records that follow it instead of walking every record of the chunk (a chunk whose
    index does not check out is walked). Other topics, e.g. tf beside the scans or camera images,
    are then never parsed in the pass that does not want them.
    """

    def __init__(self, stream: BinaryIO, use_index: bool = False) -> None:
        self.stream = stream
        self.conns: dict[int, tuple[str, str]] = {}  # id -> topic, msgtype
        self.definitions: dict[str, str] = {}
        self.digests: dict[str, str] = {}
        self.template: tuple[int, int, int, bytes, bytes, bytes] | None = None
        self.use_index = use_index
        self.known_connections = False  # all connections read from the index section (read_index)

    def messages(self, wanted: set[str] | None) -> Iterator[tuple[int, int, Any]]:
        """(connection id, log time ns, data) of messages on ``wanted`` topics (all if None).

        Raises _Truncated where the file ends inside a record, after the complete records before it.
        """
        f = self.stream
        f.seek(0)
        if not f.readline().startswith(b"#ROSBAG V2.0"):
            raise _Malformed("not a ROS bag 2.0")
        while True:
            head = f.read(4)
            if not head:
                return
            (hlen,) = _unpack("<I", head.ljust(4, b"\0"), 0)
            header = f.read(hlen)
            size_raw = f.read(4)
            if len(head) < 4 or len(header) < hlen or len(size_raw) < 4:
                raise _Truncated("the file ends inside a record")
            (dlen,) = _unpack("<I", size_raw, 0)
            fields, _ = _ros1_fields(header, 0, hlen)
            op = fields.get(b"op", b"\0")[0]
            if op not in (0x02, 0x05, 0x07):
                f.seek(dlen, 1)
                continue
            data = f.read(dlen)
            if op == 0x05:
                cut = len(data) < dlen  # a recording cut short: its last chunk is incomplete
                index = self._chunk_index() if self.use_index and self.known_connections and not cut else None
                yield from self._chunk(fields, data, wanted, partial=cut, index=index)
                if cut:
                    raise _Truncated("the file ends inside a chunk")
            elif len(data) < dlen:
                raise _Truncated("the file ends inside a record")
            elif op == 0x07:
                self._connection(fields, data)
            elif self._wanted(fields, wanted):
                yield _unpack("<I", fields[b"conn"], 0)[0], _ros1_time(fields[b"time"]), data

    def _wanted(self, fields: dict[bytes, bytes], wanted: set[str] | None) -> bool:
        return wanted is None or self.conns.get(_unpack("<I", fields[b"conn"], 0)[0], ("",))[0] in wanted

    def read_index(self) -> tuple[dict[int, int], int | None, int | None]:
        """Connections, messages per connection and the time span (ns) from the index section that
        the bag header's ``index_pos`` points to: its connection and chunk-info records (nothing per
        message is loaded). Raises _NoIndex when the bag has none, _Malformed when it is damaged.
        """
        f = self.stream
        f.seek(0)
        if not f.readline().startswith(b"#ROSBAG V2.0"):
            raise _Malformed("not a ROS bag 2.0")
        op, fields, _ = self._read_record(with_data=False)
        if op != 0x03:
            raise _Malformed("the bag header record is missing")
        try:
            (index_pos,) = _unpack("<Q", fields[b"index_pos"], 0)
            (conn_count,) = _unpack("<I", fields[b"conn_count"], 0)
            (chunk_count,) = _unpack("<I", fields[b"chunk_count"], 0)
        except (KeyError, struct.error):
            raise _Malformed("the bag header lacks index_pos, conn_count or chunk_count") from None
        if index_pos == 0:
            raise _NoIndex("not indexed")
        f.seek(index_pos)
        counts: dict[int, int] = {}
        start = end = None
        connections = chunks = 0
        while True:
            op, fields, data = self._read_record(with_data=True)
            if op is None:
                break
            if op == 0x07:
                self._connection(fields, data)
                connections += 1
            elif op == 0x06:
                try:
                    t0, t1 = _ros1_time(fields[b"start_time"]), _ros1_time(fields[b"end_time"])
                    pairs = np.frombuffer(data, "<u4").reshape(-1, 2)
                except (KeyError, struct.error, ValueError):
                    raise _Malformed("a chunk info record of the index is malformed") from None
                for cid, n in pairs.tolist():
                    counts[cid] = counts.get(cid, 0) + n
                if pairs.shape[0]:
                    start = t0 if start is None else min(start, t0)
                    end = t1 if end is None else max(end, t1)
                chunks += 1
        if connections != conn_count or chunks != chunk_count:
            raise _Malformed(f"the index holds {connections} of {conn_count} connections and "
                             f"{chunks} of {chunk_count} chunk infos")
        self.known_connections = True
        return counts, start, end

    def _read_record(self, with_data: bool) -> tuple[int | None, dict[bytes, bytes], bytes]:
        """(op, header fields, data) of the record at the stream's position; (None, {}, b"") at the
        end of the file. Raises _Malformed when the file ends inside the record."""
        f = self.stream
        head = f.read(4)
        if not head:
            return None, {}, b""
        (hlen,) = _unpack("<I", head.ljust(4, b"\0"), 0)
        header, size_raw = f.read(hlen), f.read(4)
        if len(head) < 4 or len(header) < hlen or len(size_raw) < 4:
            raise _Malformed("the file ends inside a record of the index")
        (dlen,) = _unpack("<I", size_raw, 0)
        fields, _ = _ros1_fields(header, 0, hlen)
        data = b""
        if with_data:
            data = f.read(dlen)
            if len(data) < dlen:
                raise _Malformed("the file ends inside a record of the index")
        else:
            f.seek(dlen, 1)
        return fields.get(b"op", b"\0")[0], fields, data

    def _chunk_index(self) -> dict[int, bytes] | None:
        """The IndexData records right after a chunk: connection id -> (sec, nsec, offset) triples.

        None when they are missing or malformed (the chunk is then walked record by record).
        """
        f = self.stream
        index: dict[int, bytes] = {}
        while True:
            at = f.tell()
            head = f.read(4)
            if len(head) < 4:
                f.seek(at)
                break
            (hlen,) = _unpack("<I", head, 0)
            header, size_raw = f.read(hlen), f.read(4)
            if len(header) < hlen or len(size_raw) < 4:
                f.seek(at)
                break
            rec, _ = _ros1_fields(header, 0, hlen)
            if rec.get(b"op", b"\0")[0] != 0x04:
                f.seek(at)
                break
            (dlen,) = _unpack("<I", size_raw, 0)
            data = f.read(dlen)
            try:
                (cid,) = _unpack("<I", rec[b"conn"], 0)
                (count,) = _unpack("<I", rec[b"count"], 0)
            except (KeyError, struct.error):
                return None
            if len(data) != dlen or dlen != 12 * count or cid in index:
                return None
            index[cid] = data
        return index or None

    def _from_index(self, data: bytes, mv: memoryview, index: dict[int, bytes],
                    ids: set[int]) -> list[tuple[int, int, Any]] | None:
        """The wanted messages of a chunk at the offsets its index gives, in file order; None when
        an offset does not hold a message record of its connection (then the chunk is walked)."""
        if any(cid not in self.conns for cid in index):
            return None
        parts = [(np.frombuffer(index[cid], "<u4").reshape(-1, 3)[:, 2], cid) for cid in index if cid in ids]
        if not parts:
            return []
        offsets = np.concatenate([p for p, _ in parts])
        owners = np.concatenate([np.full(p.shape[0], cid, np.int64) for p, cid in parts])
        order = np.argsort(offsets, kind="stable")
        out: list[tuple[int, int, Any]] = []
        end, previous = len(data), 0
        for pos, want in zip(offsets[order].tolist(), owners[order].tolist()):
            if pos < previous or pos + 4 > end:
                return None
            (hlen,) = _unpack("<I", data, pos)
            hs = pos + 4
            if hs + hlen + 4 > end:
                return None
            (dlen,) = _unpack("<I", data, hs + hlen)
            body = hs + hlen + 4
            previous = body + dlen
            if previous > end:
                return None
            t = self.template
            if (t is not None and hlen == t[0] and data[hs:hs + t[1]] == t[3]
                    and data[hs + t[1] + 4:hs + t[2]] == t[4] and data[hs + t[2] + 8:hs + hlen] == t[5]):
                (cid,) = _unpack("<I", data, hs + t[1])
                stamp = _ros1_time(data[hs + t[2]:hs + t[2] + 8])
            else:
                rec, offsets_in = _ros1_fields(data, hs, hs + hlen)
                if rec.get(b"op", b"\0")[0] != 0x02 or b"conn" not in rec or b"time" not in rec:
                    return None
                self._learn(data[hs:hs + hlen], offsets_in)
                (cid,) = _unpack("<I", rec[b"conn"], 0)
                stamp = _ros1_time(rec[b"time"])
            if cid != want:
                return None
            out.append((cid, stamp, mv[body:previous]))
        return out

    def _chunk(self, fields: dict[bytes, bytes], data: bytes, wanted: set[str] | None,
               partial: bool, index: dict[int, bytes] | None = None) -> Iterator[tuple[int, int, Any]]:
        data = _ros1_inflate(fields.get(b"compression", b"none").decode(), data, partial)
        ids = {cid for cid, (topic, _) in self.conns.items() if wanted is None or topic in wanted}
        mv = memoryview(data)
        if index is not None:
            picked = self._from_index(data, mv, index, ids)
            if picked is not None:
                yield from picked
                return
        pos, end = 0, len(data)
        while pos + 4 <= end:
            (hlen,) = _unpack("<I", data, pos)
            hs = pos + 4
            if hs + hlen + 4 > end:
                break
            (dlen,) = _unpack("<I", data, hs + hlen)
            body = hs + hlen + 4
            pos = body + dlen
            if pos > end:
                break
            t = self.template
            if (t is not None and hlen == t[0] and data[hs:hs + t[1]] == t[3]
                    and data[hs + t[1] + 4:hs + t[2]] == t[4] and data[hs + t[2] + 8:hs + hlen] == t[5]):
                (cid,) = _unpack("<I", data, hs + t[1])
                if cid in ids:
                    yield cid, _ros1_time(data[hs + t[2]:hs + t[2] + 8]), mv[body:pos]
                continue
            rec, offsets = _ros1_fields(data, hs, hs + hlen)
            op = rec.get(b"op", b"\0")[0]
            if op == 0x07:
                self._connection(rec, data[body:pos])
                ids = {cid for cid, (topic, _) in self.conns.items() if wanted is None or topic in wanted}
            elif op == 0x02:
                self._learn(data[hs:hs + hlen], offsets)
                (cid,) = _unpack("<I", rec[b"conn"], 0)
                if cid in ids:
                    yield cid, _ros1_time(rec[b"time"]), mv[body:pos]

    def _learn(self, header: bytes, offsets: dict[bytes, int]) -> None:
        conn, time = offsets.get(b"conn"), offsets.get(b"time")
        if conn is None or time is None or time < conn + 4:
            return  # unusual field order: keep parsing every header
        self.template = (len(header), conn, time, header[:conn], header[conn + 4:time], header[time + 8:])

    def _connection(self, fields: dict[bytes, bytes], data: bytes) -> None:
        (cid,) = _unpack("<I", fields[b"conn"], 0)
        info, _ = _ros1_fields(data, 0, len(data))
        msgtype = _normalize_msgtype(info.get(b"type", b"").decode())
        topic = fields.get(b"topic", b"").decode("utf-8", "replace")
        topic = "/" * topic.startswith("/") + "/".join(x for x in topic.split("/") if x)  # as rosbags does
        self.conns[cid] = (topic, msgtype)
        self.definitions.setdefault(msgtype, info.get(b"message_definition", b"").decode("utf-8", "replace"))
        if info.get(b"md5sum"):
            self.digests.setdefault(msgtype, info[b"md5sum"].decode("ascii", "replace"))


def _ros1_time(raw: Any) -> int:
    sec, nsec = _unpack("<II", raw, 0)
    return sec * 10**9 + nsec


def _ros1_inflate(compression: str, data: bytes, partial: bool) -> bytes:
    if compression not in ("none", "bz2", "lz4"):
        raise _Malformed(f"unsupported chunk compression {compression!r}")
    if partial:
        return _decompress_partial(data, compression)
    if compression == "bz2":
        return bz2.decompress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    return data


class _NoIndex(Exception):
    pass


class _Ros1Bag(RosLog):
    """What the two ROS1 bag readers share: the file, its record reader and the connections it found."""

    container = "ros1 bag"
    ros1 = True
    records: _Ros1Records

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.stream: BinaryIO = open(path, "rb")

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        conns = self.records.conns
        try:
            for cid, stamp, data in self.records.messages(topics):
                yield conns[cid][0], stamp, data
        except _Truncated as exc:
            self._cut_short(exc)

    def _cut_short(self, exc: _Truncated) -> None:
        """The data section ends inside a record while streaming. Behind a sound index that is
        damage: it ends the stream with a warning (see RosLog.messages)."""
        raise _Malformed(str(exc)) from None

    def _adopt_connections(self, counts: dict[int, int]) -> None:
        """Digests, a typestore of the stored definitions and the topics with their message counts."""
        self.digests = dict(self.records.digests)
        defs = [(t, "ros1msg", d) for t, d in self.records.definitions.items() if d]
        self.store = _store_from(defs, "ros1_noetic", self)
        for cid, (topic, msgtype) in self.records.conns.items():
            info = self.topics.setdefault(topic, TopicInfo(topic, msgtype, 0))
            info.count += counts.get(cid, 0)

    def close(self) -> None:
        self.stream.close()


class _Ros1Log(_Ros1Bag):
    """A ROS1 bag 2.0 with an index: connections, counts and time span come from its index section,
    nothing per message is held (memory does not grow with the bag); messages are read in file order
    with the chunks' IndexData locating the wanted ones (see _Ros1Records)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        try:
            self.records = _Ros1Records(self.stream, use_index=True)
            counts, self.start_ns, self.end_ns = self.records.read_index()
        except BaseException:
            self.stream.close()
            raise
        self._adopt_connections(counts)


class _Ros1LinearLog(_Ros1Bag):
    """A ROS1 bag whose index is missing or damaged, read record by record up to the first damage."""

    def __init__(self, path: Path, why: str) -> None:
        super().__init__(path)
        self.records = _Ros1Records(self.stream)
        counts: dict[int, int] = {}
        start = end = None
        damage = None
        try:
            for cid, stamp, _ in self.records.messages(None):
                counts[cid] = counts.get(cid, 0) + 1
                start = stamp if start is None or stamp < start else start
                end = stamp if end is None or stamp > end else end
        except (_Truncated, *_DAMAGE) as exc:
            damage = _describe(exc)
        if not counts:
            self.stream.close()
            raise InputError(path, f"the bag {why}, and no message could be read from it"
                                   f"{': ' + damage if damage else ''}")
        self.start_ns, self.end_ns = start, end
        self.warn(f"the bag {why}: read record by record" + (f", up to where {damage}" if damage else ""))
        self.partial = damage is not None
        self._adopt_connections(counts)

    def _cut_short(self, exc: _Truncated) -> None:
        """A bag already known to be cut ends quietly where it ends (the opening warned)."""
        if not self.partial:
            raise exc


# -- opening -----------------------------------------------------------------------------------


def open_ros_log(path: Path, typestore: str = "ros2_humble") -> RosLog:
    """Open one ROS log; unreadable, empty, truncated-beyond-use or too old files raise InputError."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or directory")
    try:
        return _open(path, typestore)
    except InputError:
        raise
    except PermissionError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    except _damage_errors() as exc:
        raise InputError(path, f"cannot read the log: {_describe(exc)}") from None


def _open(path: Path, typestore: str) -> RosLog:
    if path.is_dir():
        return _open_rosbag2_dir(path, typestore)
    if path.stat().st_size == 0:
        raise InputError(path, "empty file")
    suffix = path.suffix.lower()
    with open(path, "rb") as f:
        head = f.read(16)
    if suffix == ".bag" or head.startswith(b"#ROSBAG"):
        return _open_ros1(path, head, typestore)
    if suffix == ".mcap" or head.startswith(_MCAP_MAGIC):
        return _McapLog(path, [path], "mcap (ros2)", typestore)
    if suffix == ".db3" or head.startswith(b"SQLite format 3"):
        if not head.startswith(b"SQLite format 3"):
            raise InputError(path, "not an SQLite database (bad magic bytes)")
        return _RosbagsLog(path, "sqlite3 (.db3)", typestore)
    raise InputError(path, "not a ROS log: expected a .bag, .db3 or .mcap file or a rosbag2 directory")


def _open_ros1(path: Path, head: bytes, typestore: str) -> RosLog:
    if not head.startswith(b"#ROSBAG V"):
        raise InputError(path, "not a ROS bag (bad magic line)")
    version = head[9:].split(b"\n")[0].decode("ascii", "replace")
    if version != "2.0":
        raise InputError(path, f"ROS bag format {version} is older than 2.0 and not supported; rewrite it with "
                               "ROS1's `rosbag filter in.bag out.bag True`, which writes format 2.0")
    try:
        return _Ros1Log(path)
    except _NoIndex:
        return _Ros1LinearLog(path, "has no index (a recording that was not closed?)")
    except (_Malformed, struct.error, UnicodeDecodeError, ValueError):
        return _Ros1LinearLog(path, "has a damaged index (a truncated file?)")


def _open_rosbag2_dir(path: Path, typestore: str) -> RosLog:
    meta = path / "metadata.yaml"
    if not meta.is_file():
        return _open_unclosed_dir(path, typestore)
    try:
        info = (yaml.safe_load(meta.read_text()) or {})["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "")
        compression = info.get("compression_mode", "") or ""
        files = [path / Path(p).name for p in info.get("relative_file_paths", [])]
    except (yaml.YAMLError, KeyError, TypeError, AttributeError, UnicodeDecodeError) as exc:
        raise InputError(meta, f"not a rosbag2 metadata file: {_describe(exc)}") from None
    if storage == "mcap" and compression.lower() in ("", "none") and files:
        return _McapLog(path, files, "rosbag2 (mcap)", typestore)
    return _RosbagsLog(path, f"rosbag2 ({storage or 'unknown storage'})", typestore)


def _open_unclosed_dir(path: Path, typestore: str) -> RosLog:
    """A rosbag2 directory without metadata.yaml (ROS 2 writes it when a recording stops): its
    storage files are read directly."""
    mcaps, db3s = sorted(path.glob("*.mcap")), sorted(path.glob("*.db3"))
    if mcaps and not db3s:
        log: RosLog = _McapLog(path, mcaps, "rosbag2 (mcap)", typestore)
    elif len(db3s) == 1 and not mcaps:
        log = _RosbagsLog(db3s[0], "rosbag2 (sqlite3)", typestore)
        log.path = path
    else:
        found = ", ".join(p.name for p in mcaps + db3s) or "no .mcap or .db3 file"
        raise InputError(path, f"a directory without metadata.yaml is not a rosbag2 bag ({found}); "
                               "give its storage file(s) instead")
    log.warn("no metadata.yaml (a recording that was not closed?): read the storage file(s) directly")
    return log


@contextlib.contextmanager
def open_ros_logs(paths: Sequence[Path], typestore: str = "ros2_humble") -> Iterator[list[RosLog]]:
    logs: list[RosLog] = []
    try:
        for path in paths:
            logs.append(open_ros_log(Path(path), typestore))
        yield logs
    finally:
        for log in logs:
            log.close()


# =============================================================================================
# Pose data
# =============================================================================================


def topics_of(logs: Sequence[RosLog], types: Sequence[str]) -> dict[str, str]:
    """topic -> msgtype for the topics of ``types`` in any of the logs."""
    found: dict[str, str] = {}
    for log in logs:
        for t in log.topics.values():
            if t.msgtype in types and t.count:
                found.setdefault(t.name, t.msgtype)
    return found


def _is_static_topic(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


class _PoseCollector:
    """Groups pose samples by (parent, child, static) into numpy blocks as they are decoded."""

    FLUSH = 4096

    def __init__(self) -> None:
        self.pending: dict[tuple[str, str, bool], list[PoseTuple]] = {}
        self.blocks: dict[tuple[str, str, bool], list[np.ndarray]] = {}

    def add(self, sample: PoseTuple, static: bool) -> None:
        key = (sample[1], sample[2], static)
        rows = self.pending.get(key)
        if rows is None:
            rows = self.pending[key] = []
        rows.append(sample)
        if len(rows) >= self.FLUSH:
            self._flush(key)

    def _flush(self, key: tuple[str, str, bool]) -> None:
        rows = self.pending.pop(key, [])
        if rows:
            self.blocks.setdefault(key, []).append(np.array([(r[0], *r[3:]) for r in rows], dtype=np.float64))

    def groups(self) -> dict[tuple[str, str, bool], np.ndarray]:
        """(parent, child, static) -> rows of stamp, x y z, qx qy qz qw; frame names normalised."""
        for key in list(self.pending):
            self._flush(key)
        merged: dict[tuple[str, str, bool], list[np.ndarray]] = {}
        for (parent, child, static), blocks in self.blocks.items():
            merged.setdefault((normalize_frame(parent), normalize_frame(child), static), []).extend(blocks)
        return {k: np.concatenate(v) for k, v in merged.items()}


def _read_pose_samples(logs: Sequence[RosLog], topics: dict[str, str], stats: RosStats | None) -> _PoseCollector:
    """Decode the given pose topics (tf, odometry or pose) of all logs. Pose topics have child ""."""
    out = _PoseCollector()
    for log in logs:
        wanted = [t for t in topics if t in log.topics]
        decoders = {t: log.decoder(t) for t in wanted}
        static = {t: topics[t] in TF_TYPES and _is_static_topic(t) for t in wanted}
        bad = 0
        for topic, _, raw in log.messages(wanted):
            try:
                samples = decoders[topic](raw)
            except _damage_errors():
                bad += 1
                continue
            for sample in samples:
                out.add(sample, static[topic])
        if bad and stats is not None:
            stats.warn(f"{log.path}: {bad} pose message(s) could not be decoded and were ignored")
    return out


def _add_groups(buffer: TransformBuffer, groups: dict[tuple[str, str, bool], np.ndarray]) -> None:
    for (parent, child, static), arr in groups.items():
        buffer.add(parent, child, arr[:, 0], arr[:, 1:4], arr[:, 4:8], static)


def read_transforms(paths: Sequence[Path], options: RosOptions | None = None) -> TransformBuffer:
    """All /tf and /tf_static transforms of the logs in one buffer."""
    options = options or RosOptions()
    with open_ros_logs(paths, options.typestore) as logs:
        return read_tf(logs)


# =============================================================================================
# What a read will use: scan topic, pose source, fixed frame
# =============================================================================================


@dataclass
class RosPlan:
    scan_topic: str
    scan_type: str
    scan_frame: str
    pose_source: str
    pose_topic: str
    fixed_frame: str
    buffer: TransformBuffer
    tf: TransformBuffer


def _where(logs: Sequence[RosLog]) -> Path | str:
    return logs[0].path if len(logs) == 1 else ", ".join(str(log.path) for log in logs)


def _list(names: Iterable[str]) -> str:
    return ", ".join(sorted(names)) or "none"


def choose_scan_topic(logs: Sequence[RosLog], options: RosOptions) -> tuple[str, str]:
    scans = topics_of(logs, SCAN_TYPES)
    everything = {t.name: t.msgtype for log in logs for t in log.topics.values()}
    if options.scan_topic:
        topic = options.scan_topic
        if topic not in everything:
            raise InputError(_where(logs), f"scan topic {topic} not found; scan topics: {_list(scans)}")
        if everything[topic] not in SCAN_TYPES:
            raise InputError(_where(logs), f"topic {topic} is {everything[topic]}, not a scan type "
                                           f"(LaserScan or PointCloud2); scan topics: {_list(scans)}")
        if topic not in scans:
            raise InputError(_where(logs), f"scan topic {topic} has no messages")
        return topic, scans[topic]
    if not scans:
        listing = ", ".join(f"{k} ({v})" for k, v in sorted(everything.items())) or "none"
        raise InputError(_where(logs), f"no scans: no sensor_msgs/LaserScan or PointCloud2 messages; topics: {listing}")
    if len(scans) > 1:
        raise InputError(_where(logs), f"several scan topics: {_list(scans)}; choose one with --scan-topic")
    topic = next(iter(scans))
    return topic, scans[topic]


def _first_frame(logs: Sequence[RosLog], topic: str, kind: str) -> str:
    for log in logs:
        if topic not in log.topics:
            continue
        decode = log.decoder(topic)
        for _, _, raw in log.messages([topic]):
            try:
                msg = decode(raw)
            except (_Malformed, *_damage_errors()):
                continue
            frame = msg[1] if kind == LASERSCAN else msg.header.frame_id
            return normalize_frame(frame)
    raise InputError(_where(logs), f"no message on {topic} could be decoded")


def read_tf(logs: Sequence[RosLog], stats: RosStats | None = None) -> TransformBuffer:
    """The /tf and /tf_static transforms (any topic of a tf message type) of open logs."""
    samples = _read_pose_samples(logs, topics_of(logs, TF_TYPES), stats)
    tf = TransformBuffer()
    _add_groups(tf, samples.groups())
    return tf


def plan_ros_read(logs: Sequence[RosLog], options: RosOptions, stats: RosStats | None = None,
                  tf: TransformBuffer | None = None) -> RosPlan:
    """Choose the scan topic, the pose source and the fixed frame; raise InputError if there are no poses.

    ``tf``: the logs' transforms when already read (see read_tf).
    """
    options.validate()
    topic, msgtype = choose_scan_topic(logs, options)
    frame = _first_frame(logs, topic, msgtype)
    if tf is None:
        tf = read_tf(logs, stats)
    source, pose_topic = _choose_pose_source(logs, options, tf, frame, topic)
    if source == "tf":
        buffer = tf
    else:
        buffer = _pose_topic_buffer(logs, tf, frame, source, pose_topic, stats)
    fixed = normalize_frame(options.fixed_frame) if options.fixed_frame else (buffer.root_of(frame) or frame)
    if not buffer.can_transform(fixed, frame):
        raise InputError(_where(logs), f"no poses: the scan frame {frame!r} is not connected to the fixed frame "
                                       f"{fixed!r} ({_describe_tree(buffer)})")
    if stats is not None:
        if not buffer.is_dynamic_chain(fixed, frame):
            stats.warn(f"the scan frame {frame!r} is connected to {fixed!r} by static transforms only: "
                       "every scan gets the same pose")
        stats.scan_topic, stats.scan_type = topic, msgtype
        stats.pose_source, stats.pose_topic, stats.fixed_frame = source, pose_topic, fixed
        for w in buffer.warnings:
            stats.warn(w)
    return RosPlan(topic, msgtype, frame, source, pose_topic, fixed, buffer, tf)


def _describe_tree(buffer: TransformBuffer) -> str:
    tree = buffer.tree()
    if not tree:
        return "the log has no tf transforms"
    return "tf tree: " + ", ".join(f"{p} -> {c}" for c, p in sorted(tree.items()))


def _choose_pose_source(logs: Sequence[RosLog], options: RosOptions, tf: TransformBuffer, frame: str,
                        scan_topic: str) -> tuple[str, str]:
    where = _where(logs)
    odoms, poses = topics_of(logs, ODOM_TYPES), topics_of(logs, POSE_TYPES)
    source = options.pose_source
    if options.pose_topic:
        topic = options.pose_topic
        kind = "odom" if topic in odoms else "pose" if topic in poses else None
        if kind is None:
            raise InputError(where, f"pose topic {topic} is not a nav_msgs/Odometry, PoseStamped or "
                                    "PoseWithCovarianceStamped topic with messages; candidates: "
                                    f"{_list({**odoms, **poses})}")
        if source not in ("auto", kind):
            raise InputError(where, f"pose topic {topic} is a {kind} topic, not {source}")
        return kind, topic
    if source == "tf":
        if not tf.tree():
            raise InputError(where, "no poses: --pose-source tf but the log has no tf transforms")
        return "tf", ""
    if source == "auto":
        root = tf.root_of(frame)
        if root is not None and tf.is_dynamic_chain(root, frame):
            return "tf", ""
        source = "odom" if odoms else "pose" if poses else ""
        if not source:
            raise InputError(where, f"no poses for the scans on {scan_topic} (frame {frame!r}): no tf links it to a "
                                    "moving frame, and there is no nav_msgs/Odometry or PoseStamped/"
                                    "PoseWithCovarianceStamped topic")
    candidates = odoms if source == "odom" else poses
    if not candidates:
        kinds = "nav_msgs/Odometry" if source == "odom" else "PoseStamped or PoseWithCovarianceStamped"
        raise InputError(where, f"no poses: --pose-source {source} but the log has no {kinds} topic")
    if len(candidates) > 1:
        raise InputError(where, f"several {source} topics: {_list(candidates)}; choose one with --pose-topic")
    return source, next(iter(candidates))


def _pose_topic_buffer(logs: Sequence[RosLog], tf: TransformBuffer, frame: str, source: str, topic: str,
                       stats: RosStats | None) -> TransformBuffer:
    msgtype = topics_of(logs, ODOM_TYPES + POSE_TYPES)[topic]
    groups = _read_pose_samples(logs, {topic: msgtype}, stats).groups()
    if not groups:
        raise InputError(_where(logs), f"no poses: {topic} has no decodable messages")
    samples = {(parent, child): rows for (parent, child, _), rows in groups.items()}
    buffer, warnings = pose_topic_buffer(tf, frame, samples, odometry=source == "odom", topic=topic)
    for w in warnings:
        if stats is not None:
            stats.warn(w)
    return buffer


# =============================================================================================
# Scans
# =============================================================================================


@dataclass(slots=True)
class _Raw:
    """A decoded scan message before its pose is known."""

    stamp: float
    frame: str
    source: str
    angles: np.ndarray | None = None     # LaserScan
    ranges: np.ndarray | None = None     # float32 as in the message until _rep117_ranges
    max_range: float = math.inf
    time_increment: float = 0.0
    range_min: float = 0.0
    points: np.ndarray | None = None     # PointCloud2: (N, 3) in the cloud's frame


class _AngleCache:
    """Beam angles shared by all scans of the same geometry (read-only arrays)."""

    def __init__(self) -> None:
        self.cache: dict[tuple[float, float, int], np.ndarray] = {}

    def get(self, start: float, step: float, n: int) -> np.ndarray:
        key = (start, step, n)
        angles = self.cache.get(key)
        if angles is None:
            if len(self.cache) > 64:
                self.cache.clear()
            angles = start + step * np.arange(n, dtype=np.float64)
            angles.setflags(write=False)
            self.cache[key] = angles
        return angles


def _decoded_scans(log: RosLog, topic: str, msgtype: str, stats: RosStats) -> Iterator[_Raw]:
    """The log's messages on ``topic`` as _Raw records, in container order."""
    if topic not in log.topics:
        return
    decode = log.decoder(topic)
    source = log.path.name
    angles = _AngleCache()
    laser = msgtype == LASERSCAN
    frame_in, frame_out = "", ""  # the last frame id and its normal form (frame ids repeat)
    for _, _, raw in log.messages([topic]):
        stats.messages += 1
        try:
            if laser:
                stamp, frame, amin, inc, tinc, rmin, rmax, r32 = decode(raw)
                if frame != frame_in:
                    frame_in, frame_out = frame, normalize_frame(frame)
                yield _Raw(stamp, frame_out, source, angles.get(amin, inc, r32.shape[0]), r32, rmax, tinc, rmin)
            else:
                stamp, frame, points = cloud_points(decode(raw))
                yield _Raw(stamp, normalize_frame(frame), source, points=points)
        except (_Malformed, *_damage_errors()):
            stats.skip("malformed")


def _rep117_ranges(batch: list[_Raw]) -> None:
    """``_ros_ranges`` for a batch of LaserScan records, with the ranges of the batch joined into one
    float32 array: two reductions over the batch find the few scans that need fixing (per-scan
    reductions cost more in call overhead than in arithmetic). Each record's ranges become its
    slice of the joined array, so the message buffers are not kept alive by the scans."""
    lasers = [r for r in batch if r.points is None and r.ranges is not None and r.ranges.shape[0]]
    if not lasers:
        return
    sizes = np.fromiter((r.ranges.shape[0] for r in lasers), np.int64, len(lasers))  # type: ignore[union-attr]
    ends = np.cumsum(sizes)
    starts = ends - sizes
    joined = np.concatenate([r.ranges for r in lasers]).astype(np.float32, copy=False)  # type: ignore[misc]
    low, high = np.minimum.reduceat(joined, starts), np.maximum.reduceat(joined, starts)
    range_min = np.fromiter((r.range_min for r in lasers), np.float64, len(lasers))
    range_max = np.fromiter((r.max_range for r in lasers), np.float64, len(lasers))
    with np.errstate(invalid="ignore"):
        suspect = ((range_min > 0) & ~(low >= range_min)) | (~(high < np.inf) & np.isfinite(range_max) & (range_max > 0))
    for i, (a, b) in enumerate(zip(starts.tolist(), ends.tolist())):
        lasers[i].ranges = joined[a:b]
    for i in np.flatnonzero(suspect).tolist():
        rec = lasers[i]
        rec.ranges = _ros_ranges(rec.ranges, rec.range_min, rec.max_range)  # type: ignore[arg-type]


def _ros_ranges(r32: np.ndarray, range_min: float, range_max: float) -> np.ndarray:
    """REP 117: +Inf is "no return" (-> range_max, abhm's no-return value); readings below
    range_min are not measurements (-> NaN, which samples drop). Other values pass unchanged.

    Float32; the input itself when nothing changes.
    """
    if r32.shape[0] == 0:
        return r32
    low, high = _MIN(r32), _MAX(r32)  # NaN when the scan holds NaN: then look closer
    fix_low = range_min > 0 and not low >= range_min
    fix_inf = not high < np.inf and math.isfinite(range_max) and range_max > 0
    if not (fix_low or fix_inf):
        return r32
    r = r32.copy()
    if fix_low:
        r[r < range_min] = np.nan
    if fix_inf:
        r[r == np.inf] = range_max
    return r


_MIN, _MAX = np.minimum.reduce, np.maximum.reduce


def _in_stamp_order(records: Iterator[_Raw], stats: RosStats, where: str) -> Iterator[_Raw]:
    """Emit records sorted by stamp, holding back at most REORDER_WINDOW of them."""
    heap: list[tuple[float, int, _Raw]] = []
    last = -math.inf
    late = 0
    for seq, rec in enumerate(records):
        heapq.heappush(heap, (rec.stamp, seq, rec))
        if len(heap) > REORDER_WINDOW:
            out = heapq.heappop(heap)[2]
            late += out.stamp < last
            last = max(last, out.stamp)
            yield out
    while heap:
        out = heapq.heappop(heap)[2]
        late += out.stamp < last
        last = max(last, out.stamp)
        yield out
    if late:
        stats.warn(f"{where}: {late} scan(s) more than {REORDER_WINDOW} messages out of stamp order were "
                   "kept where they are")


def read_ros_scans(paths: list[Path], options: RosOptions, stats: RosStats | None = None) -> Iterator[Scan]:
    """Stream the scans of ROS logs, merged in stamp order, each with the laser pose in the fixed frame.

    Raises InputError up front when there is no scan topic or no pose for it, and at the end when
    not one scan could be given a pose. See formats/ros.md.
    """
    stats = stats if stats is not None else RosStats()
    if not paths:
        raise InputError(None, "no ROS log given")
    with open_ros_logs(paths, options.typestore) as logs:
        plan = plan_ros_read(logs, options, stats)
        streams = [
            _in_stamp_order(_decoded_scans(log, plan.scan_topic, plan.scan_type, stats), stats, str(log.path))
            for log in logs
        ]
        _log_warnings(logs, stats)
        merged = streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda r: r.stamp)
        used = 0
        for scan in _with_poses(merged, plan, options, stats):
            used += 1
            yield scan
        _log_warnings(logs, stats)  # damage found while streaming
    if used == 0:
        reasons = ", ".join(f"{v} {k}" for k, v in sorted(stats.skipped.items())) or "no scan messages"
        raise InputError(_where_paths(paths), f"no scan on {plan.scan_topic} has a pose in {plan.fixed_frame} "
                                              f"({reasons}); see `abhm inspect`")


def _log_warnings(logs: Sequence[RosLog], stats: RosStats) -> None:
    for log in logs:
        for w in log.warnings:
            stats.warn(f"{log.path}: {w}")


def _where_paths(paths: Sequence[Path]) -> Path | str:
    return paths[0] if len(paths) == 1 else ", ".join(str(p) for p in paths)


def _batches(records: Iterator[_Raw], size: int) -> Iterator[list[_Raw]]:
    batch: list[_Raw] = []
    for rec in records:
        batch.append(rec)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _with_poses(records: Iterator[_Raw], plan: RosPlan, options: RosOptions, stats: RosStats) -> Iterator[Scan]:
    buffer, fixed = plan.buffer, plan.fixed_frame
    index = 0
    for batch in _batches(records, BATCH):
        _rep117_ranges(batch)
        trans, quats, valid = _batch_poses(batch, buffer, fixed, stats)
        xs, ys = trans[:, 0].tolist(), trans[:, 1].tolist()
        yaws = yaw_of(quats).tolist()
        simple = (2.0 * (quats[:, 0] ** 2 + quats[:, 1] ** 2) < 1e-12).tolist()  # level laser
        for i, rec in enumerate(batch):
            if not valid[i]:
                continue
            if rec.points is None and simple[i] and not (options.deskew and rec.time_increment > 0):
                if rec.ranges is None or rec.ranges.shape[0] == 0:
                    stats.skip("empty")
                    continue
                scan = Scan(index, rec.stamp, xs[i], ys[i], yaws[i], rec.angles, rec.ranges, rec.max_range, rec.source)
            else:
                made = _make_scan(rec, trans[i], quats[i], plan, options, stats)
                if made is None:
                    continue
                scan = made
                scan.index = index
            index += 1
            stats.scans += 1
            yield scan


def _batch_poses(batch: list[_Raw], buffer: TransformBuffer, fixed: str,
                 stats: RosStats) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Laser poses in the fixed frame for a batch of scans (one lookup per frame in the batch)."""
    n = len(batch)
    stamps = np.fromiter((r.stamp for r in batch), dtype=np.float64, count=n)
    frames = [r.frame for r in batch]
    first = frames[0]
    if all(f == first for f in frames):
        groups = {first: slice(None)}
    else:
        groups = {f: np.array([i for i, g in enumerate(frames) if g == f]) for f in set(frames)}
    trans = np.zeros((n, 3))
    quats = np.zeros((n, 4))
    valid = np.zeros(n, dtype=bool)
    for frame, idx in groups.items():
        count = n if isinstance(idx, slice) else idx.shape[0]
        if not buffer.can_transform(fixed, frame):
            stats.skip("unconnected", count)
            continue
        t, q, v = buffer.lookup(fixed, frame, stamps[idx])
        trans[idx], quats[idx], valid[idx] = t, q, v
        if not v.all():
            stats.skip("extrapolation", int((~v).sum()))
    return trans, quats, valid


def _level(q: np.ndarray) -> bool:
    return 2.0 * (q[0] * q[0] + q[1] * q[1]) < 1e-12  # 1 - R[2, 2]: the z axis is vertical


def _make_scan(rec: _Raw, t: np.ndarray, q: np.ndarray, plan: RosPlan, options: RosOptions,
               stats: RosStats) -> Scan | None:
    x, y, theta = float(t[0]), float(t[1]), float(yaw_of(q))
    if rec.points is not None:
        return _cloud_scan(rec, t, q, theta, plan, options, stats)
    assert rec.angles is not None and rec.ranges is not None
    if rec.ranges.shape[0] == 0:
        stats.skip("empty")
        return None
    angles, ranges = rec.angles, rec.ranges
    if options.deskew and rec.time_increment > 0:
        deskewed = _deskew(rec, t, q, theta, plan, stats)
        if deskewed is None:
            return None
        angles, ranges = deskewed
    elif not _level(q):
        angles, ranges = _tilted_beams(angles, ranges, q, theta, rec.max_range)
    return Scan(0, rec.stamp, x, y, theta, angles, ranges, rec.max_range, rec.source)


def _tilted_beams(angles: np.ndarray, ranges: np.ndarray, q: np.ndarray, theta: float,
                  max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Beams of a laser that is not level (e.g. mounted upside down), projected onto the plane."""
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    world = quat_rotate(np.broadcast_to(q, (angles.shape[0], 4)), dirs)
    planar = np.hypot(world[:, 0], world[:, 1])
    new_angles = np.arctan2(world[:, 1], world[:, 0]) - theta
    hit = np.isfinite(ranges) & (ranges < max_range)
    new_ranges = np.where(hit, ranges * planar, ranges)
    return _wrap(new_angles), new_ranges


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def _deskew(rec: _Raw, t0: np.ndarray, q0: np.ndarray, theta0: float, plan: RosPlan,
            stats: RosStats) -> tuple[np.ndarray, np.ndarray] | None:
    """Re-project every beam, taken from the laser pose at its own time, into the pose at the first beam.

    Hits keep their true endpoint; the beam is then drawn from the first beam's origin (an error of
    at most the distance moved during one sweep). No-return beams keep their range and turn with
    the laser.
    """
    assert rec.angles is not None and rec.ranges is not None
    n = rec.ranges.shape[0]
    stamps = rec.stamp + rec.time_increment * np.arange(n)
    t, q, valid = plan.buffer.lookup(plan.fixed_frame, rec.frame, stamps)
    if not valid.all():
        stats.skip("extrapolation")
        return None
    dirs = np.stack([np.cos(rec.angles), np.sin(rec.angles), np.zeros(n)], axis=1)
    world = quat_rotate(q, dirs)
    heading = np.arctan2(world[:, 1], world[:, 0])
    r = rec.ranges
    hit = np.isfinite(r) & (r < rec.max_range)
    planar = np.where(hit, r * np.hypot(world[:, 0], world[:, 1]), 0.0)
    ex = t[:, 0] + planar * np.cos(heading) - t0[0]
    ey = t[:, 1] + planar * np.sin(heading) - t0[1]
    c, s = math.cos(theta0), math.sin(theta0)
    lx, ly = c * ex + s * ey, -s * ex + c * ey
    angles = np.where(hit, np.arctan2(ly, lx), heading - theta0)
    ranges = np.where(hit, np.hypot(lx, ly), r)
    return _wrap(angles), ranges


def _cloud_scan(rec: _Raw, t: np.ndarray, q: np.ndarray, theta: float, plan: RosPlan, options: RosOptions,
                stats: RosStats) -> Scan | None:
    """The 2D slice of a cloud: points in the height band, as angle/planar range about the sensor."""
    points = rec.points
    assert points is not None
    band_frame = normalize_frame(options.cloud_frame) if options.cloud_frame else rec.frame
    if band_frame == rec.frame:
        z = points[:, 2]
    else:
        bt, bq, bv = plan.buffer.lookup(band_frame, rec.frame, np.array([rec.stamp]))
        if not bv[0]:
            stats.skip("unconnected" if not plan.buffer.can_transform(band_frame, rec.frame) else "extrapolation")
            return None
        z = quat_rotate(np.broadcast_to(bq[0], (points.shape[0], 4)), points)[:, 2] + bt[0, 2]
    points = points[(z >= options.cloud_z_min) & (z <= options.cloud_z_max)]
    if points.shape[0] == 0:
        stats.skip("empty")
        return None
    if _level(q):
        local = points[:, :2]
    else:  # express the points in the plane, about the sensor's projected pose
        world = quat_rotate(np.broadcast_to(q, (points.shape[0], 4)), points)
        c, s = math.cos(theta), math.sin(theta)
        local = np.stack([c * world[:, 0] + s * world[:, 1], -s * world[:, 0] + c * world[:, 1]], axis=1)
    angles = np.arctan2(local[:, 1], local[:, 0])
    ranges = np.hypot(local[:, 0], local[:, 1])
    order = np.argsort(angles, kind="stable")
    return Scan(0, rec.stamp, float(t[0]), float(t[1]), theta, angles[order], ranges[order], math.inf, rec.source)

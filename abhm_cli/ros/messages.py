"""Message types, typestores and the records the decoders produce.

Type names are ROS 2 style (``pkg/msg/Name``) for both ROS versions, as rosbags normalises them.
A log's own definitions go into a rosbags typestore (``store_from``); logs that carry none decode
with a named store. The fast decoders (decoders.py) are only used when the log's MD5 sum (ROS 1) or
RIHS01 hash (ROS 2) of a type is the one in ``STANDARD_DIGESTS``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

LASERSCAN = "sensor_msgs/msg/LaserScan"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
OLD_TFMESSAGE = "tf/msg/tfMessage"  # ROS 1 before tf2
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
POSE_WITH_COVARIANCE = "geometry_msgs/msg/PoseWithCovarianceStamped"

TF_TYPES = (TFMESSAGE, OLD_TFMESSAGE)
ODOM_TYPES = (ODOMETRY,)
POSE_TYPES = (POSE_STAMPED, POSE_WITH_COVARIANCE)
SCAN_TYPES = (LASERSCAN, POINTCLOUD2)

TFMESSAGE_DEF = "geometry_msgs/TransformStamped[] transforms\n"

# The definitions the fast decoders assume: ROS 1 MD5 sums (Noetic) and ROS 2 RIHS01 hashes (Humble;
# unchanged up to Kilted). tests/ros/test_messages.py checks them against the rosbags typestores.
STANDARD_DIGESTS: dict[bool, dict[str, str]] = {
    True: {
        LASERSCAN: "90c7ef2dc6895d81024acba2ac42f369",
        TFMESSAGE: "94810edda583a504dfda3829e70d7eec",
        OLD_TFMESSAGE: "94810edda583a504dfda3829e70d7eec",
        ODOMETRY: "cd5e73d190d741a2f92e81eda573aca7",
        POSE_STAMPED: "d3812c3cbc69362b77dc0b19b345f8f5",
        POSE_WITH_COVARIANCE: "953b798c0f514ff060a53a3498ce6246",
    },
    False: {
        LASERSCAN: "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
        TFMESSAGE: "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
        ODOMETRY: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
        POSE_STAMPED: "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
        POSE_WITH_COVARIANCE: "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e",
    },
}


class RawMessage(NamedTuple):
    """One message as a container stores it: still serialised."""

    topic: str
    log_time: int  # ns, the container's record time
    data: Any      # bytes or a memoryview of the container's buffer


class LaserRecord(NamedTuple):
    """A decoded LaserScan; ``ranges`` is a float32 view of the message bytes."""

    stamp: float
    frame: str
    angle_min: float
    angle_increment: float
    time_increment: float
    range_min: float
    range_max: float
    ranges: np.ndarray


class CloudRecord(NamedTuple):
    """A decoded PointCloud2: its finite points, (N, 3) float64 x y z in the cloud's frame."""

    stamp: float
    frame: str
    points: np.ndarray


class PoseSample(NamedTuple):
    """One transform or pose: ``child`` is "" for pose topics (PoseStamped has no child frame)."""

    stamp: float
    parent: str
    child: str
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float


@dataclass(slots=True)
class ScanRecord:
    """A decoded scan message (LaserScan or PointCloud2) before its pose is known."""

    stamp: float
    frame: str
    source: str                          # the log's file or directory name
    angles: np.ndarray | None = None     # LaserScan
    ranges: np.ndarray | None = None     # float32 as in the message until the REP 117 rules are applied
    max_range: float = math.inf
    time_increment: float = 0.0
    range_min: float = 0.0
    points: np.ndarray | None = None     # PointCloud2: (N, 3) in the cloud's frame
    topic: str = ""                      # the scan topic it came from


class Definition(NamedTuple):
    """A message definition as a log stores it (an MCAP schema, a ROS 1 connection header)."""

    name: str
    encoding: str  # ros1msg, ros2msg, msg or ros2idl
    text: str


def typestore(name: str) -> Any:
    """A rosbags typestore by name (``ros2_humble``, ``ros1_noetic``, ... see rosbags' ``Stores``);
    Noetic's gets the tf message types it lacks."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores(name))
    if name == "ros1_noetic":
        for msgtype in TF_TYPES:
            if msgtype not in store.types:
                store.register(get_types_from_msg(TFMESSAGE_DEF, msgtype))
    return store


def typestore_names() -> list[str]:
    """Names ``typestore`` accepts (``empty`` aside)."""
    from rosbags.typesys import Stores

    return [s.value for s in Stores if s.value != "empty"]


def digest(store: Any, msgtype: str, ros1: bool) -> str | None:
    """ROS 1 MD5 sum or ROS 2 RIHS01 hash of ``msgtype`` as ``store`` defines it."""
    try:
        return store.generate_msgdef(msgtype)[1] if ros1 else store.hash_rihs01(msgtype)
    except Exception:  # noqa: BLE001 - any failure means "not the standard definition"
        return None


def store_from(definitions: Iterable[Definition], default: str, warn: Callable[[str], None]) -> Any:
    """A typestore of the definitions a log carries (like AnyReader), or ``default`` if it has none."""
    definitions = list(definitions)
    if not definitions:
        return typestore(default)
    store = typestore("empty")
    failed = register_definitions(store, definitions)
    if failed:
        warn(f"could not parse the message definition(s) of {', '.join(failed)}")
    return store


def normalize_msgtype(name: str) -> str:
    """``pkg/Name`` (ROS 1, MCAP schemas) -> ``pkg/msg/Name``."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def register_definitions(store: Any, definitions: Iterable[Definition]) -> list[str]:
    """Register the definitions in ``store``; returns the names that could not be parsed."""
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    failed = []
    for name, encoding, text in definitions:
        try:
            if encoding in ("ros1msg", "ros2msg", "msg"):
                store.register(get_types_from_msg(text, normalize_msgtype(name)))
            elif encoding == "ros2idl":
                sep = "=" * 80 + "\n"
                parts = text.split(sep)[1:] if text.startswith(f"{sep}IDL: ") else [text]
                for part in parts:
                    store.register(get_types_from_idl(part.split("\n", 1)[1] if part.startswith("IDL: ") else part))
        except Exception:  # noqa: BLE001 - an unparsable schema only matters if its topic is read
            failed.append(name)
    return failed

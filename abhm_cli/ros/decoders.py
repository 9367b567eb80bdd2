"""Decoders of the standard messages straight from their bytes (ROS 1 serialisation and CDR).

LaserScan, TFMessage, Odometry, PoseStamped and PoseWithCovarianceStamped are read with
``struct`` at the offsets of their standard definitions, with no per-field Python objects; they
are only used when the log's digest of the type is the standard one (``decoder_for``), otherwise
the rosbags typestore deserialises and ``*_obj`` converts. PointCloud2 always goes through the
typestore (``cloud_points``).
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from abhm_cli.ros.errors import Malformed
from abhm_cli.ros.messages import (
    LASERSCAN,
    ODOMETRY,
    POSE_STAMPED,
    POSE_WITH_COVARIANCE,
    STANDARD_DIGESTS,
    TF_TYPES,
    CloudRecord,
    LaserRecord,
    PoseSample,
)
from abhm_cli.ros.tf import normalize_frame

_unpack = struct.unpack_from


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
    raise Malformed(f"unsupported CDR encapsulation {kind}")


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


def _laser_ros1(raw: Any) -> LaserRecord:
    stamp, frame, pos = _ros1_header(raw, 0)
    amin, _, inc, tinc, _, rmin, rmax, n = _unpack("<7fI", raw, pos)
    return LaserRecord(stamp, frame, amin, inc, tinc, rmin, rmax, np.frombuffer(raw, "<f4", n, pos + 32))


def _laser_cdr(raw: Any) -> LaserRecord:
    e = _cdr_endian(raw)
    stamp, frame, pos = _cdr_header(raw, 4, e)
    pos = (pos + 3) & ~3
    amin, _, inc, tinc, _, rmin, rmax, n = _unpack(e + "7fI", raw, pos)
    return LaserRecord(stamp, frame, amin, inc, tinc, rmin, rmax, np.frombuffer(raw, e + "f4", n, pos + 32))


def _tf_ros1(raw: Any) -> list[PoseSample]:
    (count,) = _unpack("<I", raw, 0)
    pos, out = 4, []
    for _ in range(count):
        stamp, parent, pos = _ros1_header(raw, pos)
        child, pos = _ros1_string(raw, pos)
        out.append(PoseSample(stamp, parent, child, *_unpack("<7d", raw, pos)))
        pos += 56
    return out


def _tf_cdr(raw: Any) -> list[PoseSample]:
    e = _cdr_endian(raw)
    (count,) = _unpack(e + "I", raw, 4)
    pos, out = 8, []
    for _ in range(count):
        stamp, parent, pos = _cdr_header(raw, pos, e)
        child, pos = _cdr_string(raw, pos, e)
        pos = _align8(pos)
        out.append(PoseSample(stamp, parent, child, *_unpack(e + "7d", raw, pos)))
        pos += 56
    return out


def _odom_ros1(raw: Any) -> list[PoseSample]:
    stamp, parent, pos = _ros1_header(raw, 0)
    child, pos = _ros1_string(raw, pos)
    return [PoseSample(stamp, parent, child, *_unpack("<7d", raw, pos))]


def _odom_cdr(raw: Any) -> list[PoseSample]:
    e = _cdr_endian(raw)
    stamp, parent, pos = _cdr_header(raw, 4, e)
    child, pos = _cdr_string(raw, pos, e)
    return [PoseSample(stamp, parent, child, *_unpack(e + "7d", raw, _align8(pos)))]


def _pose_ros1(raw: Any) -> list[PoseSample]:
    stamp, parent, pos = _ros1_header(raw, 0)
    return [PoseSample(stamp, parent, "", *_unpack("<7d", raw, pos))]


def _pose_cdr(raw: Any) -> list[PoseSample]:
    e = _cdr_endian(raw)
    stamp, parent, pos = _cdr_header(raw, 4, e)
    return [PoseSample(stamp, parent, "", *_unpack(e + "7d", raw, _align8(pos)))]


def header_of(raw: Any, ros1: bool) -> tuple[float, str]:
    """(stamp, frame) of any message that starts with a std_msgs/Header (LaserScan, PointCloud2, ...)."""
    if ros1:
        stamp, frame, _ = _ros1_header(raw, 0)
    else:
        stamp, frame, _ = _cdr_header(raw, 4, _cdr_endian(raw))
    return stamp, normalize_frame(frame)


def _obj_stamp(header: Any) -> float:
    return _stamp(int(header.stamp.sec), int(header.stamp.nanosec))


def _obj_pose(stamp: float, parent: str, child: str, position: Any, rotation: Any) -> PoseSample:
    return PoseSample(stamp, parent, child, float(position.x), float(position.y), float(position.z),
                      float(rotation.x), float(rotation.y), float(rotation.z), float(rotation.w))


def _laser_obj(msg: Any) -> LaserRecord:
    return LaserRecord(_obj_stamp(msg.header), msg.header.frame_id, float(msg.angle_min), float(msg.angle_increment),
                       float(msg.time_increment), float(msg.range_min), float(msg.range_max),
                       np.asarray(msg.ranges, dtype=np.float32))


def _tf_obj(msg: Any) -> list[PoseSample]:
    return [_obj_pose(_obj_stamp(t.header), t.header.frame_id, t.child_frame_id, t.transform.translation,
                      t.transform.rotation) for t in msg.transforms]


def _odom_obj(msg: Any) -> list[PoseSample]:
    pose = msg.pose.pose
    return [_obj_pose(_obj_stamp(msg.header), msg.header.frame_id, msg.child_frame_id, pose.position, pose.orientation)]


def _pose_obj(msg: Any) -> list[PoseSample]:
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    return [_obj_pose(_obj_stamp(msg.header), msg.header.frame_id, "", pose.position, pose.orientation)]


class _Decoders(NamedTuple):
    ros1: Callable[[Any], Any]    # from ROS 1 bytes
    cdr: Callable[[Any], Any]     # from CDR bytes
    object: Callable[[Any], Any]  # from a message the typestore deserialised


_FAST: dict[str, _Decoders] = {
    LASERSCAN: _Decoders(_laser_ros1, _laser_cdr, _laser_obj),
    **{t: _Decoders(_tf_ros1, _tf_cdr, _tf_obj) for t in TF_TYPES},
    ODOMETRY: _Decoders(_odom_ros1, _odom_cdr, _odom_obj),
    POSE_STAMPED: _Decoders(_pose_ros1, _pose_cdr, _pose_obj),
    POSE_WITH_COVARIANCE: _Decoders(_pose_ros1, _pose_cdr, _pose_obj),
}


def decoder_for(msgtype: str, ros1: bool, log_digest: str | None,
                deserialize: Callable[[Any, str], Any]) -> Callable[[Any], Any]:
    """raw bytes -> LaserRecord / [PoseSample] for the standard types, else the deserialised message.

    The byte-level decoder only where ``log_digest`` is the standard definition's; the typestore
    (``deserialize(raw, msgtype)``) otherwise.
    """
    fast = _FAST.get(msgtype)
    if fast is None:
        return lambda raw: deserialize(raw, msgtype)
    if log_digest == STANDARD_DIGESTS[ros1].get(msgtype):
        return _repeating_decoder(msgtype, ros1, fast.ros1 if ros1 else fast.cdr)
    convert = fast.object
    return lambda raw: convert(deserialize(raw, msgtype))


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
    # the layout learnt from the last message decoded in full
    stamp: struct.Struct
    numbers: struct.Struct
    f4: str
    frame: str

    def __call__(self, raw: Any) -> LaserRecord:
        if self._matches(raw):
            sec, nsec = self.stamp.unpack_from(raw, 4)
            amin, _, inc, tinc, _, rmin, rmax, n = self.numbers.unpack_from(raw, self.key_to)
            return LaserRecord(sec + nsec * 1e-9, self.frame, amin, inc, tinc, rmin, rmax,
                               np.frombuffer(raw, self.f4, n, self.key_to + 32))
        out: LaserRecord = self.full(raw)
        e = "<" if self.ros1 else _cdr_endian(raw)
        (n,) = _unpack(e + "I", raw, 12)
        at = 16 + n if self.ros1 else (16 + n + 3) & ~3
        self.stamp = struct.Struct(e + ("II" if self.ros1 else "iI"))
        self.numbers, self.f4, self.frame = struct.Struct(e + "7fI"), e + "f4", out.frame
        self._remember(raw, 0 if self.ros1 else 4, 12, at)
        return out


class _PoseDecoder(_RepeatingLayout):
    """TFMessage with one transform, Odometry, PoseStamped, PoseWithCovarianceStamped.

    ``stamp_at``: where the header stamp starts (after the CDR encapsulation, and a TFMessage's
    transform count); ``tail``: the bytes after the 7 pose doubles (a covariance, a twist).
    """

    # the layout learnt from the last message decoded in full
    stamp: struct.Struct
    values: struct.Struct
    parent: str
    child: str

    def __init__(self, full: Callable[[Any], Any], ros1: bool, stamp_at: int, tail: int) -> None:
        super().__init__(full, ros1)
        self.stamp_at, self.tail = stamp_at, tail
        self.head_len = stamp_at - (4 if ros1 else 0)  # bytes that must repeat before the stamp

    def __call__(self, raw: Any) -> list[PoseSample]:
        if self._matches(raw):
            sec, nsec = self.stamp.unpack_from(raw, self.stamp_at)
            return [PoseSample(sec + nsec * 1e-9, self.parent, self.child, *self.values.unpack_from(raw, self.key_to))]
        out: list[PoseSample] = self.full(raw)
        if len(out) == 1:
            e = "<" if self.ros1 else _cdr_endian(raw)
            at = len(raw) - 56 - self.tail
            self.values = struct.Struct(e + "7d")
            self.stamp = struct.Struct(e + ("II" if self.ros1 else "iI"))
            if at > self.stamp_at and self.values.unpack_from(raw, at) == out[0][3:]:
                self.parent, self.child = out[0].parent, out[0].child
                self._remember(raw, self.head_len, self.stamp_at + 8, at)
        return out


_POSE_LAYOUT = {  # msgtype -> (stamp_at, tail) of _PoseDecoder
    **{t: (8, 0) for t in TF_TYPES},
    ODOMETRY: (4, 8 * (36 + 6 + 36)),      # pose covariance, twist, twist covariance
    POSE_STAMPED: (4, 0),
    POSE_WITH_COVARIANCE: (4, 8 * 36),     # pose covariance
}


def _repeating_decoder(msgtype: str, ros1: bool, full: Callable[[Any], Any]) -> Callable[[Any], Any]:
    if msgtype == LASERSCAN:
        return _LaserDecoder(full, ros1)
    return _PoseDecoder(full, ros1, *_POSE_LAYOUT[msgtype])


_POINT_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}  # PointField.datatype


def cloud_points(msg: Any) -> CloudRecord:
    """The stamp, frame and finite points of a deserialised PointCloud2."""
    fields = {f.name: f for f in msg.fields}
    missing = [name for name in "xyz" if name not in fields]
    if missing:
        raise Malformed(f"PointCloud2 without field(s) {', '.join(missing)}")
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
        return CloudRecord(_obj_stamp(msg.header), msg.header.frame_id, np.zeros((0, 3)))
    if data.shape[0] < row * (height - 1) + step * width:
        raise Malformed("PointCloud2 data shorter than its rows")
    rows = [np.frombuffer(data, dtype, width, r * row) for r in range(height)]
    pts = np.concatenate(rows) if height > 1 else rows[0]
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    return CloudRecord(_obj_stamp(msg.header), msg.header.frame_id, xyz[np.isfinite(xyz).all(axis=1)])

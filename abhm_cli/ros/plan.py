"""What a read will use: the scan topics, the pose source and the fixed frame (formats/ros.md).

The pose data (tf, odometry or pose topics) is read first, in a pass of its own: it is small (a
few floats per sample) and every scan needs it for its pose lookup. ``plan_ros_read`` makes the
choices ``build`` and ``inspect`` share, and fails early (InputError) when the map would be empty.
An external trajectory (``--poses``, a TUM file) replaces the log's own pose data.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from abhm_cli.config import RosSettings
from abhm_cli.errors import InputError
from abhm_cli.formats.tum import Trajectory
from abhm_cli.ros.errors import damage_errors
from abhm_cli.ros.log import RosLog
from abhm_cli.ros.messages import LASERSCAN, ODOM_TYPES, POSE_TYPES, SCAN_TYPES, TF_TYPES, PoseSample
from abhm_cli.ros.open import open_ros_logs
from abhm_cli.ros.stats import RosStats
from abhm_cli.ros.tf import TransformBuffer, normalize_frame, pose_topic_buffer, trajectory_buffer

TRAJECTORY_FRAME = "map"  # what the frame of a TUM trajectory is called unless --fixed-frame names it


class TopicChoice(NamedTuple):
    topic: str
    msgtype: str


class _PoseChoice(NamedTuple):
    source: str  # tf, odom, pose or trajectory
    topic: str   # "" for tf; the file for a trajectory


class _EdgeKey(NamedTuple):
    parent: str
    child: str
    static: bool


@dataclass(frozen=True)
class ScanSource:
    """One scan topic of a read: its type and the frame of its first message."""

    topic: str
    msgtype: str
    frame: str


@dataclass
class RosPlan:
    scans: list[ScanSource]  # the scan topics, in the order given (at least one)
    pose_source: str
    pose_topic: str
    fixed_frame: str
    buffer: TransformBuffer  # the poses scans are looked up in
    tf: TransformBuffer      # all tf of the logs

    @property
    def scan_topic(self) -> str:
        return self.scans[0].topic

    @property
    def scan_type(self) -> str:
        return self.scans[0].msgtype

    @property
    def scan_frame(self) -> str:
        return self.scans[0].frame

    @property
    def topics(self) -> dict[str, str]:
        """topic -> msgtype of every scan topic."""
        return {s.topic: s.msgtype for s in self.scans}


def topics_of(logs: Sequence[RosLog], types: Sequence[str]) -> dict[str, str]:
    """topic -> msgtype for the topics of ``types`` with messages in any of the logs."""
    found: dict[str, str] = {}
    for log in logs:
        for t in log.topics.values():
            if t.msgtype in types and t.count:
                found.setdefault(t.name, t.msgtype)
    return found


def _is_static_topic(topic: str) -> bool:
    return topic.rstrip("/").endswith("tf_static")


_POSE = slice(3, None)  # x y z, qx qy qz qw of a PoseSample


class _PoseCollector:
    """Groups pose samples by edge into numpy blocks as they are decoded."""

    FLUSH = 4096

    def __init__(self) -> None:
        self.pending: dict[tuple[str, str, bool], list[PoseSample]] = {}  # an _EdgeKey's fields
        self.blocks: dict[tuple[str, str, bool], list[np.ndarray]] = {}

    def add(self, sample: PoseSample, static: bool) -> None:
        key = (sample.parent, sample.child, static)
        rows = self.pending.get(key)
        if rows is None:
            rows = self.pending[key] = []
        rows.append(sample)
        if len(rows) >= self.FLUSH:
            self._flush(key)

    def _flush(self, key: tuple[str, str, bool]) -> None:
        rows = self.pending.pop(key, [])
        if rows:
            self.blocks.setdefault(key, []).append(np.array([(r.stamp, *r[_POSE]) for r in rows],  # type: ignore[misc]
                                                                       dtype=np.float64))

    def groups(self) -> dict[_EdgeKey, np.ndarray]:
        """Rows of stamp, x y z, qx qy qz qw per edge; frame names normalised."""
        for key in list(self.pending):
            self._flush(key)
        merged: dict[_EdgeKey, list[np.ndarray]] = {}
        for (parent, child, static), blocks in self.blocks.items():
            edge = _EdgeKey(normalize_frame(parent), normalize_frame(child), static)
            merged.setdefault(edge, []).extend(blocks)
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
            except damage_errors():
                bad += 1
                continue
            for sample in samples:
                out.add(sample, static[topic])
        if bad and stats is not None:
            stats.warn(f"{log.path}: {bad} pose message(s) could not be decoded and were ignored")
    return out


def read_tf(logs: Sequence[RosLog], stats: RosStats | None = None) -> TransformBuffer:
    """The /tf and /tf_static transforms (any topic of a tf message type) of open logs."""
    tf = TransformBuffer()
    for edge, rows in _read_pose_samples(logs, topics_of(logs, TF_TYPES), stats).groups().items():
        tf.add(edge.parent, edge.child, rows[:, 0], rows[:, 1:4], rows[:, 4:8], edge.static)
    return tf


def read_transforms(paths: Sequence[Path], settings: RosSettings | None = None) -> TransformBuffer:
    """All /tf and /tf_static transforms of the logs in one buffer."""
    settings = settings or RosSettings()
    with open_ros_logs(paths, settings.typestore) as logs:
        return read_tf(logs)


def where(logs: Sequence[RosLog]) -> Path | str:
    """The path an error names: the log, or all of them."""
    return logs[0].path if len(logs) == 1 else ", ".join(str(log.path) for log in logs)


def _list(names: Iterable[str]) -> str:
    return ", ".join(sorted(names)) or "none"


def choose_scan_topics(logs: Sequence[RosLog], settings: RosSettings) -> list[TopicChoice]:
    """The scan topics: those given (in that order), or the only one; InputError (listing the
    candidates) otherwise. Several topics in the log without ``scan_topic`` is an error too."""
    scans = topics_of(logs, SCAN_TYPES)
    everything = {t.name: t.msgtype for log in logs for t in log.topics.values()}
    if settings.scan_topic:
        chosen = []
        for topic in dict.fromkeys(settings.scan_topic):  # each once, in the order given
            if topic not in everything:
                raise InputError(where(logs), f"scan topic {topic} not found; scan topics: {_list(scans)}")
            if everything[topic] not in SCAN_TYPES:
                raise InputError(where(logs), f"topic {topic} is {everything[topic]}, not a scan type "
                                              f"(LaserScan or PointCloud2); scan topics: {_list(scans)}")
            if topic not in scans:
                raise InputError(where(logs), f"scan topic {topic} has no messages{damage_note(logs)}")
            chosen.append(TopicChoice(topic, scans[topic]))
        return chosen
    if not scans:
        listing = ", ".join(f"{k} ({v})" for k, v in sorted(everything.items())) or "none"
        raise InputError(where(logs), f"no scans: no sensor_msgs/LaserScan or PointCloud2 messages; topics: {listing}"
                                      f"{damage_note(logs)}")
    if len(scans) > 1:
        raise InputError(where(logs), f"several scan topics: {_list(scans)}; choose one with --scan-topic "
                                      "(repeat it, or give a comma list, to merge several)")
    topic = next(iter(scans))
    return [TopicChoice(topic, scans[topic])]


def _first_frame(logs: Sequence[RosLog], topic: str, msgtype: str) -> str:
    for log in logs:
        if topic not in log.topics:
            continue
        decode = log.decoder(topic)
        for _, _, raw in log.messages([topic]):
            try:
                msg = decode(raw)
            except damage_errors():
                continue
            return normalize_frame(msg.frame if msgtype == LASERSCAN else msg.header.frame_id)
    raise InputError(where(logs), f"no message on {topic} could be decoded{damage_note(logs)}")


def damage_note(logs: Sequence[RosLog]) -> str:
    """Where damage stopped a read of the logs, for a message saying what is missing ("" if none did)."""
    damaged = [log for log in logs if log.damage]
    of = f" of {damaged[0].path}" if len(logs) > 1 and damaged else ""
    return f"; the read{of} stopped at damage: {damaged[0].damage}" if damaged else ""


def plan_ros_read(logs: Sequence[RosLog], settings: RosSettings, stats: RosStats | None = None,
                  tf: TransformBuffer | None = None, *, poses: Trajectory | None = None,
                  poses_frame: str | None = None) -> RosPlan:
    """Choose the scan topics, the pose source and the fixed frame; raise InputError if there are no
    poses, or if a scan topic's frame is not connected to the fixed frame.

    ``tf``: the logs' transforms when already read (see read_tf). ``poses``: an external trajectory
    of ``poses_frame`` (default: the scan frame), used instead of the logs' pose data.
    """
    sources = [ScanSource(topic, msgtype, _first_frame(logs, topic, msgtype))
               for topic, msgtype in choose_scan_topics(logs, settings)]
    frame, topic = sources[0].frame, sources[0].topic
    if tf is None:
        tf = read_tf(logs, stats)
    if poses is not None:
        fixed = normalize_frame(settings.fixed_frame) if settings.fixed_frame else TRAJECTORY_FRAME
        source, pose_topic = "trajectory", str(poses.path)
        buffer = _trajectory_buffer(logs, tf, sources, poses, poses_frame, fixed)
    else:
        source, pose_topic = _choose_pose_source(logs, settings, tf, frame, topic)
        if source == "tf":
            buffer = tf
        else:
            buffer = _pose_topic_buffer(logs, tf, frame, source, pose_topic, stats)
        fixed = normalize_frame(settings.fixed_frame) if settings.fixed_frame else (buffer.root_of(frame) or frame)
    for scan in sources:
        if not buffer.can_transform(fixed, scan.frame):
            on = f" of {scan.topic}" if len(sources) > 1 else ""
            raise InputError(where(logs), f"no poses: the scan frame {scan.frame!r}{on} is not connected to the fixed "
                                          f"frame {fixed!r} ({_describe_tree(buffer)})")
    if stats is not None:
        for scan in sources:
            if not buffer.is_dynamic_chain(fixed, scan.frame):
                stats.warn(f"the scan frame {scan.frame!r} is connected to {fixed!r} by static transforms only: "
                           "every scan gets the same pose")
        stats.scan_topic = ", ".join(s.topic for s in sources)
        stats.scan_type = ", ".join(dict.fromkeys(s.msgtype for s in sources))
        stats.scan_frames = list(dict.fromkeys(s.frame for s in sources))
        stats.pose_source, stats.pose_topic, stats.fixed_frame = source, pose_topic, fixed
        for w in buffer.warnings:
            stats.warn(w)
    return RosPlan(sources, source, pose_topic, fixed, buffer, tf)


def _trajectory_buffer(logs: Sequence[RosLog], tf: TransformBuffer, sources: list[ScanSource], poses: Trajectory,
                       poses_frame: str | None, fixed: str) -> TransformBuffer:
    """The buffer of an external trajectory: the logs' static tf below the trajectory's frame."""
    frames = list(dict.fromkeys(s.frame for s in sources))
    if poses_frame is None:
        if len(frames) > 1:
            raise InputError(where(logs), f"the scans are in frames {', '.join(frames)}: a trajectory gives the "
                                          "poses of one frame; name it with --poses-frame (the frame the lasers "
                                          "are mounted on, e.g. base_link)")
        poses_frame = frames[0]
    body = normalize_frame(poses_frame)
    if body == fixed:
        raise InputError(poses.path, f"the trajectory's frame and the frame it gives the poses of are both "
                                     f"{fixed!r}; name the trajectory's frame with --fixed-frame")
    try:
        buffer = trajectory_buffer(tf, body, fixed, poses.stamps, poses.translations, poses.quaternions)
    except ValueError as exc:
        raise InputError(where(logs), f"--fixed-frame {fixed!r}: {exc}") from None
    for scan in sources:
        if body not in buffer.ancestors(scan.frame):
            statics = ", ".join(f"{e.parent} -> {e.child}" for e in tf.edges() if e.static) or "none"
            raise InputError(where(logs), f"the trajectory gives the poses of {body!r}, but the scan frame "
                                          f"{scan.frame!r} does not hang from it through the log's static tf "
                                          f"(static transforms: {statics}); see --poses-frame")
    return buffer


def _describe_tree(buffer: TransformBuffer) -> str:
    tree = buffer.tree()
    ignored = f"; {buffer.ignored_note()}" if buffer.ignored else ""
    if not tree:
        return f"the log has no tf transforms{ignored}"
    return "tf tree: " + ", ".join(f"{p} -> {c}" for c, p in sorted(tree.items())) + ignored


def _choose_pose_source(logs: Sequence[RosLog], settings: RosSettings, tf: TransformBuffer, frame: str,
                        scan_topic: str) -> _PoseChoice:
    here = where(logs)
    odoms, poses = topics_of(logs, ODOM_TYPES), topics_of(logs, POSE_TYPES)
    source = settings.pose_source
    if settings.pose_topic:
        topic = settings.pose_topic
        kind = "odom" if topic in odoms else "pose" if topic in poses else None
        if kind is None:
            raise InputError(here, f"pose topic {topic} is not a nav_msgs/Odometry, PoseStamped or "
                                   "PoseWithCovarianceStamped topic with messages; candidates: "
                                   f"{_list({**odoms, **poses})}")
        if source not in ("auto", kind):
            raise InputError(here, f"pose topic {topic} is a {kind} topic, not {source}")
        return _PoseChoice(kind, topic)
    ignored = f"; {tf.ignored_note()}" if tf.ignored else ""
    if source == "tf":
        if not tf.tree():
            raise InputError(here, f"no poses: --pose-source tf but the log has no tf transforms{ignored}")
        return _PoseChoice("tf", "")
    if source == "auto":
        root = tf.root_of(frame)
        if root is not None and tf.is_dynamic_chain(root, frame):
            return _PoseChoice("tf", "")
        source = "odom" if odoms else "pose" if poses else ""
        if not source:
            raise InputError(here, f"no poses for the scans on {scan_topic} (frame {frame!r}): no tf links it to a "
                                   "moving frame, and there is no nav_msgs/Odometry or PoseStamped/"
                                   f"PoseWithCovarianceStamped topic{ignored}")
    candidates = odoms if source == "odom" else poses
    if not candidates:
        kinds = "nav_msgs/Odometry" if source == "odom" else "PoseStamped or PoseWithCovarianceStamped"
        raise InputError(here, f"no poses: --pose-source {source} but the log has no {kinds} topic")
    if len(candidates) > 1:
        raise InputError(here, f"several {source} topics: {_list(candidates)}; choose one with --pose-topic")
    return _PoseChoice(source, next(iter(candidates)))


def _pose_topic_buffer(logs: Sequence[RosLog], tf: TransformBuffer, frame: str, source: str, topic: str,
                       stats: RosStats | None) -> TransformBuffer:
    msgtype = topics_of(logs, ODOM_TYPES + POSE_TYPES)[topic]
    groups = _read_pose_samples(logs, {topic: msgtype}, stats).groups()
    if not groups:
        raise InputError(where(logs), f"no poses: {topic} has no decodable messages")
    samples = {(edge.parent, edge.child): rows for edge, rows in groups.items()}
    buffer, warnings = pose_topic_buffer(tf, frame, samples, odometry=source == "odom", topic=topic)
    for w in warnings:
        if stats is not None:
            stats.warn(w)
    return buffer

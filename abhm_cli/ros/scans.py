"""Scan assembly: the scan topics of every log, decoded, in stamp order, with the laser's pose.

``read_ros_scans`` is the stream ``build`` reads (formats/ros.md, "The scans produced"). Per log the
scan messages of all the scan topics are decoded in one pass (``decoded_scans``) and held back in a
small window to come out in stamp order; the logs are merged by stamp; scans outside the time
window are dropped (the read stops after its end); then, in batches, the REP 117 range rules are
applied and poses looked up for the whole batch at once. Memory does not grow with the log's length.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from abhm_cli.batching import batched
from abhm_cli.config import RosSettings
from abhm_cli.errors import InputError
from abhm_cli.formats.tum import Trajectory
from abhm_cli.ros.decoders import cloud_points
from abhm_cli.ros.errors import damage_errors
from abhm_cli.ros.log import RosLog
from abhm_cli.ros.messages import LASERSCAN, ScanRecord
from abhm_cli.ros.open import open_ros_logs
from abhm_cli.ros.plan import RosPlan, plan_ros_read
from abhm_cli.ros.projection import make_scan
from abhm_cli.ros.stats import RosStats, Skip
from abhm_cli.ros.tf import TransformBuffer, normalize_frame, yaw_of
from abhm_cli.scan import Scan
from abhm_cli.time_window import TimeWindow

BATCH = 2048          # scans per vectorised pose lookup and range check
REORDER_WINDOW = 512  # scans held back per log to emit them in stamp order


def read_ros_scans(paths: list[Path], settings: RosSettings, stats: RosStats | None = None, *,
                   window: TimeWindow | None = None, poses: Trajectory | None = None,
                   poses_frame: str | None = None) -> Iterator[Scan]:
    """Stream the scans of ROS logs, merged in stamp order, each with the laser pose in the fixed frame.

    ``settings`` are validated ones (``Settings.validate`` checks them). ``window``: only scans with
    a stamp inside it are used (the others are counted as skipped). ``poses``: an external
    trajectory of ``poses_frame`` instead of the logs' pose data. Raises InputError up front when
    there is no scan topic or no pose for it, and at the end when not one scan could be given a
    pose. See formats/ros.md.
    """
    stats = stats if stats is not None else RosStats()
    if not paths:
        raise InputError(None, "no ROS log given")
    with open_ros_logs(paths, settings.typestore) as logs:
        plan = plan_ros_read(logs, settings, stats, poses=poses, poses_frame=poses_frame)
        streams = [_in_stamp_order(decoded_scans(log, plan.topics, stats), stats, str(log.path)) for log in logs]
        _log_warnings(logs, stats)
        merged = streams[0] if len(streams) == 1 else heapq.merge(*streams, key=lambda r: r.stamp)
        ended = [False]
        if window is not None and window.active:
            merged = _in_window(merged, window, stats, ended)
        used = 0
        for scan in _with_poses(merged, plan, settings, stats):
            used += 1
            yield scan
        _log_warnings(logs, stats)  # damage found while streaming
        if ended[0]:  # the read stopped after the window: what it did not read is outside it too
            total = sum(log.topics[t].count for log in logs for t in plan.topics if t in log.topics)
            unread = total - stats.scans - stats.skipped_total
            if unread > 0:
                stats.skip(Skip.WINDOW, unread)
                stats.messages = max(stats.messages, total)
    if window is not None:
        for w in window.warnings:
            stats.warn(w)
    if used == 0:
        reasons = ", ".join(f"{v} {k}" for k, v in sorted(stats.skipped.items())) or "no scan messages"
        where = paths[0] if len(paths) == 1 else ", ".join(str(p) for p in paths)
        span = f" in the window {window.describe()}" if window is not None and window.active else ""
        raise InputError(where, f"no scan on {stats.scan_topic}{span} has a pose in {plan.fixed_frame} ({reasons}); "
                                "see `abhm inspect`")


def _in_window(records: Iterator[ScanRecord], window: TimeWindow, stats: RosStats,
               ended: list[bool]) -> Iterator[ScanRecord]:
    """The records inside the window; after its end (the stream is in stamp order) the read stops
    and ``ended[0]`` says so."""
    for rec in records:
        if window.inside(rec.stamp):
            yield rec
        elif window.past_end(rec.stamp):
            ended[0] = True
            return
        else:
            stats.skip(Skip.WINDOW)


def _log_warnings(logs: Sequence[RosLog], stats: RosStats) -> None:
    for log in logs:
        for w in log.warnings:
            stats.warn(f"{log.path}: {w}")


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


def decoded_scans(log: RosLog, topics: Mapping[str, str], stats: RosStats) -> Iterator[ScanRecord]:
    """The log's messages on ``topics`` (topic -> msgtype) decoded, in container order, in one pass;
    undecodable ones are counted as skipped (``malformed``)."""
    wanted = [t for t in topics if t in log.topics]
    if not wanted:
        return
    decoders = {t: log.decoder(t) for t in wanted}
    lasers = {t: topics[t] == LASERSCAN for t in wanted}
    source = log.path.name
    angles = _AngleCache()
    frame_in, frame_out = "", ""  # the last frame id and its normal form (frame ids repeat)
    for topic, _, raw in log.messages(wanted):
        stats.messages += 1
        try:
            if lasers[topic]:
                stamp, frame, amin, inc, tinc, rmin, rmax, r32 = decoders[topic](raw)
                if frame != frame_in:
                    frame_in, frame_out = frame, normalize_frame(frame)
                yield ScanRecord(stamp, frame_out, source, angles.get(amin, inc, r32.shape[0]), r32, rmax, tinc, rmin,
                                 topic=topic)
            else:
                cloud = cloud_points(decoders[topic](raw))
                yield ScanRecord(cloud.stamp, normalize_frame(cloud.frame), source, points=cloud.points, topic=topic)
        except damage_errors():
            stats.skip(Skip.MALFORMED)


def _rep117_ranges(batch: list[ScanRecord]) -> None:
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
    joined = np.concatenate([r.ranges for r in lasers]).astype(np.float32, copy=False)
    low, high = np.minimum.reduceat(joined, starts), np.maximum.reduceat(joined, starts)
    range_min = np.fromiter((r.range_min for r in lasers), np.float64, len(lasers))
    range_max = np.fromiter((r.max_range for r in lasers), np.float64, len(lasers))
    with np.errstate(invalid="ignore"):
        suspect = (((range_min > 0) & ~(low >= range_min))
                   | (~(high < np.inf) & np.isfinite(range_max) & (range_max > 0)))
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


def _in_stamp_order(records: Iterator[ScanRecord], stats: RosStats, where: str) -> Iterator[ScanRecord]:
    """Emit records sorted by stamp, holding back at most REORDER_WINDOW of them."""
    heap: list[tuple[float, int, ScanRecord]] = []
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


def _with_poses(records: Iterator[ScanRecord], plan: RosPlan, settings: RosSettings, stats: RosStats) -> Iterator[Scan]:
    buffer, fixed = plan.buffer, plan.fixed_frame
    index = 0
    for batch in batched(records, BATCH):
        _rep117_ranges(batch)
        trans, quats, valid = _batch_poses(batch, buffer, fixed, stats)
        xs, ys = trans[:, 0].tolist(), trans[:, 1].tolist()
        yaws = yaw_of(quats).tolist()
        simple = (2.0 * (quats[:, 0] ** 2 + quats[:, 1] ** 2) < 1e-12).tolist()  # level laser (projection.level)
        for i, rec in enumerate(batch):
            if not valid[i]:
                continue
            if rec.points is None and simple[i] and not (settings.deskew and rec.time_increment > 0):
                if rec.ranges is None or rec.ranges.shape[0] == 0:
                    stats.skip(Skip.EMPTY)
                    continue
                assert rec.angles is not None  # a LaserScan's record (points is None) has its angles
                scan = Scan(index, rec.stamp, xs[i], ys[i], yaws[i], rec.angles, rec.ranges, rec.max_range, rec.source,
                            rec.frame)
            else:
                made = make_scan(rec, trans[i], quats[i], plan, settings, stats)
                if made is None:
                    continue
                scan = made
                scan.index = index
            index += 1
            stats.scans += 1
            stats.topics[rec.topic] = stats.topics.get(rec.topic, 0) + 1
            yield scan


def _batch_poses(batch: list[ScanRecord], buffer: TransformBuffer, fixed: str,
                 stats: RosStats) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Laser poses in the fixed frame for a batch of scans (one lookup per frame in the batch)."""
    n = len(batch)
    stamps = np.fromiter((r.stamp for r in batch), dtype=np.float64, count=n)
    frames = [r.frame for r in batch]
    first = frames[0]
    groups: dict[str, slice | np.ndarray]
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
            stats.skip(Skip.UNCONNECTED, count)
            continue
        t, q, v = buffer.lookup(fixed, frame, stamps[idx])
        trans[idx], quats[idx], valid[idx] = t, q, v
        if not v.all():
            stats.skip(Skip.EXTRAPOLATION, int((~v).sum()))
    return trans, quats, valid

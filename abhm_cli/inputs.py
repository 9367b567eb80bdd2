"""What build, samples, evaluate and inspect read: the input files, the scope of a read, the scans.

- ``describe_inputs``: every input's format (``input_format``, the one place a format is told) and hash.
- ``read_scope``: the time window (``--start`` / ``--end``) and external trajectory (``--poses``,
  formats/tum.md) of a read, from ``settings.input``, checked against the inputs before any is read.
  One ``ReadScope`` serves a whole read, so a relative bound counts from the first scan of the read.
- ``iter_scans``: the scans of every input, re-indexed 0.. across files: CARMEN / CSV logs in the
  order given (each read by its entry in ``SCAN_READERS``), then all ROS logs merged in time (windowed
  and posed inside the ROS reader, abhm_cli/ros/scans.py).
- ``load_samples``: the labelled samples of every input (scans sampled, labelled-point files as they are).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from abhm_cli.config import InputSettings, Settings
from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.carmen import CarmenReader
from abhm_cli.formats.csv_points import read_points
from abhm_cli.formats.csv_scans import CsvScansReader
from abhm_cli.formats.detect import detect_format
from abhm_cli.formats.tum import Trajectory, read_tum
from abhm_cli.input_files import require_file
from abhm_cli.keyframes import keyframes  # hook: keyframes (issue 11)
from abhm_cli.progress import Progress
from abhm_cli.publish import frame_warning
from abhm_cli.ros import RosStats, is_ros_log, read_ros_scans
from abhm_cli.samples import SampleStats, build_samples, count_free
from abhm_cli.scan import LabelledPoints, Samples, Scan
from abhm_cli.time_window import TimeWindow, parse_time
from abhm_cli.trajectory import PoseRecord, with_trajectory


# -- formats -----------------------------------------------------------------------------------
class TextScans(Protocol):
    """A reader of one text log: its scans, and afterwards the damage it recovered from."""

    warnings: list[str]

    def __iter__(self) -> Iterator[Scan]: ...


ROS = "ros"                # every ROS container (abhm_cli/ros): read together, merged in time
POINTS = "csv-points"      # labelled points: samples in the map frame, not scans
# The text formats of scans, each read one file at a time by its reader.
SCAN_READERS: dict[str, Callable[[Path, InputSettings], TextScans]] = {
    "carmen": CarmenReader,
    "csv-scans": lambda path, _settings: CsvScansReader(path),
}
SCAN_FORMATS = tuple(SCAN_READERS)
INPUT_FORMATS = (ROS, *SCAN_FORMATS, POINTS)


def input_format(path: Path) -> str:
    """One of ``INPUT_FORMATS``: ``ros`` for a ROS log (abhm_cli.ros.is_ros_log: its suffix, or a
    rosbag2 directory), else the text format read from the content (abhm_cli.formats.detect)."""
    return ROS if is_ros_log(path) else detect_format(path)


# -- input files -------------------------------------------------------------------------------
@dataclass
class InputFile:
    path: Path
    format: str
    sha256: str

    def to_dict(self) -> dict[str, str]:
        return {"name": self.path.name, "path": str(self.path), "format": self.format, "sha256": self.sha256}


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    if path.is_dir():
        for child in sorted(p for p in path.rglob("*") if p.is_file()):
            digest.update(child.relative_to(path).as_posix().encode())
            with open(child, "rb") as handle:
                for block in iter(lambda: handle.read(1 << 20), b""):
                    digest.update(block)
        return digest.hexdigest()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def describe_inputs(paths: list[Path]) -> list[InputFile]:
    """Format and hash of every input; the first place an input is opened, so an unreadable one is
    refused here (exit 3) before anything else is done, as is a pipe or a device (each input is
    read several times: abhm_cli/input_files.py)."""
    files = []
    for path in paths:
        if not path.exists():
            raise InputError(path, "no such file")
        if not path.is_dir():
            require_file(path)
        try:
            fmt = input_format(path)
            digest = sha256_of(path)
        except OSError as exc:
            raise InputError.from_os_error(exc.filename or path, exc) from None
        files.append(InputFile(path, fmt, digest))
    return files


# -- the scope of a read -----------------------------------------------------------------------
# What belongs to the logs a build read rather than to the sensor: not carried over to other logs
# (evaluate on a test log).
OWN_LOG_SETTINGS = ("input.start", "input.end", "input.poses", "input.poses_frame")
WINDOW = "window"  # the reason a CARMEN / CSV scan outside the window is skipped (Skip.WINDOW for ROS)


@dataclass
class ReadScope:
    window: TimeWindow
    poses: Trajectory | None = None   # an external trajectory of ``poses_frame``
    poses_frame: str | None = None

    def text_scans(self, scans: Iterable[Scan], skipped: dict[str, int]) -> Iterator[Scan]:
        """CARMEN / CSV scans in the window, with the trajectory's poses when there is one; the
        others are counted in ``skipped`` by reason."""
        window = self.window

        def inside() -> Iterator[Scan]:
            for scan in scans:
                if window.active and not window.inside(scan.t):
                    skipped[WINDOW] = skipped.get(WINDOW, 0) + 1
                    continue
                yield scan

        return with_trajectory(inside(), self.poses, skipped) if self.poses is not None else inside()


def read_scope(settings: InputSettings, inputs: Iterable[tuple[str, Path]]) -> ReadScope:
    """The window and trajectory of ``settings``, checked against the inputs, given as (format,
    path), before any log is read: UsageError where they cannot apply, InputError for a bad
    trajectory file."""
    inputs = list(inputs)
    window = TimeWindow(parse_time(settings.start, "--start"), parse_time(settings.end, "--end"))
    points = [path.name for fmt, path in inputs if fmt == POINTS]
    if points and (window.active or settings.poses):
        raise UsageError(points[0], "labelled points (t,x,y,occupied) are samples in the map frame, not scans: "
                                    "--start / --end and --poses apply to scan logs only")
    if settings.poses_frame and any(fmt in SCAN_FORMATS for fmt, _ in inputs):
        raise UsageError("--poses-frame", "CARMEN and CSV scans have no tf: there --poses gives the laser's pose "
                                          "itself; drop --poses-frame")
    if not settings.poses:
        return ReadScope(window)
    return ReadScope(window, read_tum(Path(settings.poses)), settings.poses_frame)


def scope_of(inputs: list[InputFile], settings: Settings) -> ReadScope:
    """The time window and trajectory of a read of ``inputs``."""
    return read_scope(settings.input, [(i.format, i.path) for i in inputs])


# -- scans and samples -------------------------------------------------------------------------
def iter_scans(inputs: list[InputFile], settings: Settings, ros_stats: RosStats | None = None,
               warnings: list[str] | None = None, skipped: dict[str, int] | None = None,
               scope: ReadScope | None = None) -> Iterator[Scan]:
    """Scans of every log, re-indexed 0.. across files: CARMEN / CSV logs in the order given, then
    all ROS logs merged in time; only those in the time window, with the trajectory's poses when
    there is one, and only keyframes when ``settings.keyframes`` asks. Recoverable damage (a text log
    cut mid-line) goes to ``warnings``; CARMEN / CSV scans skipped (outside the window or the
    trajectory) and scans the keyframe filter dropped are counted in ``skipped``."""
    scope = scope if scope is not None else scope_of(inputs, settings)
    skipped = skipped if skipped is not None else {}

    def sources() -> Iterator[Scan]:
        for item in inputs:
            if item.format in SCAN_READERS:
                reader = SCAN_READERS[item.format](item.path, settings.input)
                yield from scope.text_scans(reader, skipped)
                if warnings is not None:
                    warnings.extend(reader.warnings)
        ros = [i.path for i in inputs if i.format == ROS]
        if ros:
            yield from read_ros_scans(ros, settings.ros, ros_stats, window=scope.window, poses=scope.poses,
                                      poses_frame=scope.poses_frame)
        if warnings is not None:
            warnings.extend(w for w in scope.window.warnings if w not in warnings)

    for index, scan in enumerate(keyframes(sources(), settings.keyframes, skipped)):  # hook: keyframes (issue 11)
        scan.index = index
        yield scan


def counted(scans: Iterator[Scan], progress: Progress | None, label: str = "read") -> Iterator[Scan]:
    """``scans`` with a counter of the scans read on the progress line (terminal only)."""
    if progress is None or not progress.enabled:
        yield from scans
        return
    ticker = progress.ticker(label, "scans")
    count = 0
    try:
        for count, scan in enumerate(scans, 1):
            if count % 64 == 0:
                ticker.update(count)
            yield scan
        ticker.update(count, force=True)
    finally:
        ticker.close()


def read_scans(inputs: list[InputFile], settings: Settings, stats: SampleStats, poses: PoseRecord | None = None,
               scope: ReadScope | None = None) -> Iterator[Scan]:
    """The scans of every scan log among ``inputs`` (``iter_scans``), each one's pose recorded in
    ``poses``; once the scans are exhausted, what the read skipped and warned about is in ``stats``
    (``build`` samples them at once, a tiled build batch by batch)."""
    ros_stats = RosStats()
    text_warnings: list[str] = []
    skipped: dict[str, int] = {}
    scans = iter_scans(inputs, settings, ros_stats, text_warnings, skipped, scope)
    yield from (poses.watch(scans) if poses is not None else scans)
    stats.scans_skipped = dict(skipped)
    if ros_stats.scan_topic:
        stats.reader = ros_stats.summary()
        for reason, count in ros_stats.skipped.items():
            stats.scans_skipped[reason] = stats.scans_skipped.get(reason, 0) + count
        stats.warnings = list(ros_stats.warnings)
        if poses is not None:
            poses.fixed_frame = ros_stats.fixed_frame
            poses.frame = ros_stats.scan_frames[0] if ros_stats.scan_frames else None
    stats.warnings = text_warnings + [w for w in stats.warnings if w not in text_warnings]
    stats.frame_id = map_frame(inputs, settings, ros_stats.fixed_frame, stats.warnings)


def load_samples(inputs: list[InputFile], settings: Settings, stats: SampleStats,
                 poses: PoseRecord | None = None, scope: ReadScope | None = None,
                 progress: Progress | None = None) -> Samples:
    """Labelled samples from every input: scans are sampled, labelled-point files taken as they are.
    ``poses`` records the pose of every scan used."""
    scope = scope if scope is not None else scope_of(inputs, settings)
    parts = []
    if any(i.format != POINTS for i in inputs):
        scans = counted(read_scans(inputs, settings, stats, poses, scope), progress)
        built = build_samples(scans, settings.samples, stats)
        count_free(built, stats)
        parts.append(built)
    parts.extend(Samples(points) for points in labelled_point_files(inputs, stats))
    samples = Samples.concatenate(parts)
    if len(samples) == 0:
        names = ", ".join(i.path.name for i in inputs)
        raise InputError(inputs[0].path if len(inputs) == 1 else names, f"no usable scans ({stats.summary()})")
    return samples


def check_holdout(inputs: list[InputFile], spec: str, length: int, scans: int) -> None:
    """Refuse hold-out blocks of ``length`` scans that would hold out all ``scans`` of the read: a
    setting that does not fit the log (UsageError), unless labelled points are among the inputs:
    their scans are their distinct timestamps, so points whose ``t`` repeats are what is short of
    scans (InputError naming the files, exit 3)."""
    if scans > length:
        return
    points = [i.path for i in inputs if i.format == POINTS]
    if points:
        names = points[0] if len(points) == 1 else ", ".join(p.name for p in points)
        raise InputError(names, f"the read has {scans} scan(s): labelled points sharing a timestamp t form one "
                                f"scan, too few for hold-out blocks of {length} scans ({spec!r}); give each scan "
                                f"of the points its own t, or use a shorter LEN")
    raise UsageError("holdout.spec", f"{spec!r}: blocks of {length} scans hold out the whole log ({scans} scans); "
                                     "use a shorter LEN")


MAX_COORDINATE = 1e5  # metres from the origin; float32 training keeps 8 mm there, and nothing past it maps well


def check_coordinates(samples: Samples, inputs: list[InputFile]) -> None:
    """Refuse samples beyond MAX_COORDINATE from the origin: a corrupt pose or point, or a log in a
    global frame (UTM), which would cost precision and, placed on a grid, memory."""
    extent = samples.extent_points()
    if extent.size == 0:
        return
    far = np.abs(extent).max(axis=1)
    worst = int(np.argmax(np.where(np.isfinite(far), far, np.inf)))
    if not np.isfinite(far[worst]) or far[worst] > MAX_COORDINATE:
        x, y = extent[worst]
        names = inputs[0].path if len(inputs) == 1 else ", ".join(i.path.name for i in inputs)
        raise InputError(names, f"samples reach ({x:.4g}, {y:.4g}), more than {MAX_COORDINATE:g} m from the origin: "
                                f"a corrupt pose or point, or a log in a global frame (UTM): give its poses relative "
                                f"to a local origin")


def labelled_point_files(inputs: list[InputFile], stats: SampleStats) -> Iterator[LabelledPoints]:
    """The labelled-point files among ``inputs``, in order, each counted in ``stats``; their scan
    numbers continue after the scans read so far (``stats.scans_read``), so a hold-out by scans never
    mixes them up with a log's."""
    offset = stats.scans_read
    for item in inputs:
        if item.format == POINTS:
            points = read_points(item.path)
            points.scan = points.scan + offset
            offset = int(points.scan.max()) + 1 if len(points) else offset
            stats.occupied_points += int(points.occupied.sum())
            stats.free_points += int(len(points) - points.occupied.sum())
            stats.sources[item.path.name] = len(points)
            yield points


def map_frame(inputs: list[InputFile], settings: Settings, ros_frame: str, warnings: list[str]) -> str:
    """The frame of the map: the fixed frame of the ROS logs, else ``input.frame_id`` (CARMEN and CSV
    logs name none). Warns (into ``warnings``) when the inputs' frames differ or it is not ``map``."""
    text_logs = any(i.format != ROS for i in inputs)
    frame = ros_frame or settings.input.frame_id
    if ros_frame and text_logs and ros_frame != settings.input.frame_id:
        warnings.append(f"the ROS logs are in frame {ros_frame!r}, the CARMEN / CSV logs in "
                        f"{settings.input.frame_id!r} (input.frame_id): the map is recorded in {ros_frame!r}; "
                        f"are their poses in one frame?")
    if frame != "map":
        warnings.append(frame_warning(frame))
    return frame

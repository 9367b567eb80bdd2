"""What limits and poses a read beyond the logs themselves: the time window (``--start`` /
``--end``) and an external trajectory (``--poses``, formats/tum.md), from ``settings.input``.

One ``ReadScope`` serves a whole read, so a relative bound counts from the first scan of the read
(CARMEN / CSV logs come first, in the order given, then the ROS logs merged in time). ROS logs are
windowed and posed inside the ROS reader (abhm_cli/ros/scans.py); CARMEN and CSV scans here
(``text_scans``).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from abhm_cli.config import InputSettings
from abhm_cli.errors import UsageError
from abhm_cli.formats.tum import Trajectory, read_tum
from abhm_cli.scan import Scan
from abhm_cli.time_window import TimeWindow, parse_time
from abhm_cli.trajectory import with_trajectory

SCAN_FORMATS = ("carmen", "csv-scans")  # the text formats of scans (csv-points are samples)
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
    points = [path.name for fmt, path in inputs if fmt == "csv-points"]
    if points and (window.active or settings.poses):
        raise UsageError(points[0], "labelled points (t,x,y,occupied) are samples in the map frame, not scans: "
                                    "--start / --end and --poses apply to scan logs only")
    if settings.poses_frame and any(fmt in SCAN_FORMATS for fmt, _ in inputs):
        raise UsageError("--poses-frame", "CARMEN and CSV scans have no tf: there --poses gives the laser's pose "
                                          "itself; drop --poses-frame")
    if not settings.poses:
        return ReadScope(window)
    return ReadScope(window, read_tum(Path(settings.poses)), settings.poses_frame)

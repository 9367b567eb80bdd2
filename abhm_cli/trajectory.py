"""Trajectories around a read: external poses for CARMEN / CSV scans, and the poses a build used.

``--poses traj.tum`` gives ROS scans their poses inside the ROS reader (abhm_cli/ros/plan.py, with
the log's static tf). CARMEN and CSV scans carry the laser's pose and no tf: there the trajectory is
the laser's pose and replaces the pose in the file (``with_trajectory``), looked up with the same
tf2 semantics (interpolated, never extrapolated: a scan outside the trajectory is skipped and
counted). ``PoseRecord`` keeps the pose of every scan a build used and writes them as
``DIR/poses.tum`` (formats/tum.md).
"""

from __future__ import annotations

from array import array
from collections.abc import Iterable, Iterator
from typing import IO

import numpy as np

from abhm_cli.batching import batched
from abhm_cli.formats.tum import COLUMNS, Trajectory, write_tum
from abhm_cli.ros.tf import TransformBuffer, quat_from_yaw, yaw_of
from abhm_cli.scan import Scan

EXTRAPOLATION = "extrapolation"  # the reason a scan outside the trajectory is skipped (as for ROS logs)
_BATCH = 2048


def with_trajectory(scans: Iterable[Scan], trajectory: Trajectory, skipped: dict[str, int]) -> Iterator[Scan]:
    """``scans`` with their pose replaced by the trajectory's at their time (x, y and the yaw of
    its rotation); scans outside it are dropped and counted in ``skipped``."""
    buffer = TransformBuffer()
    buffer.add("trajectory", "laser", trajectory.stamps, trajectory.translations, trajectory.quaternions,
               static=False)
    for batch in batched(scans, _BATCH):
        stamps = np.fromiter((s.t for s in batch), np.float64, len(batch))
        trans, quats, valid = buffer.lookup("trajectory", "laser", stamps)
        yaws = yaw_of(quats).tolist()
        for i, scan in enumerate(batch):
            if not valid[i]:
                skipped[EXTRAPOLATION] = skipped.get(EXTRAPOLATION, 0) + 1
                continue
            scan.x, scan.y, scan.theta = float(trans[i, 0]), float(trans[i, 1]), yaws[i]
            yield scan


class PoseRecord:
    """The planar pose of every scan that passes ``watch``, for ``DIR/poses.tum``."""

    def __init__(self) -> None:
        self.fixed_frame = ""            # what the poses are in (the read's fixed frame; "" for CARMEN / CSV)
        self.frame: str | None = None    # the scan frame whose poses are written (None: the first seen)
        self._values = array("d")   # t x y theta per scan
        self._frames: list[str] = []  # the distinct scan frames, in the order first seen
        self._frame_of = array("q")   # index into _frames per scan

    def watch(self, scans: Iterable[Scan]) -> Iterator[Scan]:
        index: dict[str, int] = {}
        for scan in scans:
            k = index.get(scan.frame)
            if k is None:
                k = index[scan.frame] = len(self._frames)
                self._frames.append(scan.frame)
            self._values.extend((scan.t, scan.x, scan.y, scan.theta))
            self._frame_of.append(k)
            yield scan

    def __len__(self) -> int:
        return len(self._frame_of)

    def write(self, handle: IO[str]) -> int:
        """Write the poses of the scans in ``self.frame`` (default: the first frame seen) as TUM,
        sorted by time, one per stamp; returns the number of poses written."""
        fixed_frame, frame = self.fixed_frame, self.frame
        rows = np.frombuffer(self._values, dtype=np.float64).reshape(-1, 4) if len(self) else np.zeros((0, 4))
        frames = np.frombuffer(self._frame_of, dtype=np.int64) if len(self) else np.zeros(0, np.int64)
        chosen = frame if frame is not None else (self._frames[0] if self._frames else "")
        if chosen in self._frames:
            rows = rows[frames == self._frames.index(chosen)]
        else:
            rows = rows[:0]
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        if rows.shape[0]:
            rows = rows[np.append(True, rows[1:, 0] != rows[:-1, 0])]  # evo wants strictly increasing stamps
        others = [f or "(no frame)" for f in self._frames if f != chosen]
        comments = [f"abhm build: the pose of each scan it used, {'frame ' + chosen if chosen else 'the laser'} "
                    f"in {fixed_frame or 'the fixed frame'}, planar (z 0, rotation about z only)"]
        if others:
            comments.append(f"scans of other frames not written here: {', '.join(others)}")
        comments.append(COLUMNS)
        xyz = np.zeros((rows.shape[0], 3))
        xyz[:, :2] = rows[:, 1:3]
        write_tum(handle, rows[:, 0], xyz, quat_from_yaw(rows[:, 3]), comments)
        return int(rows.shape[0])

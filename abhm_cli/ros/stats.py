"""What a ROS read did: the choices it made, scans used, scans skipped by reason, warnings."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum
from typing import Any


class Skip(Enum):
    """Why a scan message did not become a scan (the keys of ``RosStats.skipped``)."""

    WINDOW = "window"                # the stamp lies outside the --start / --end window
    EXTRAPOLATION = "extrapolation"  # the stamp lies outside the pose data (tf2 does not extrapolate)
    UNCONNECTED = "unconnected"      # the message's frame is not connected to the fixed frame
    EMPTY = "empty"                  # no beams (an empty LaserScan, or no cloud point in the height band)
    MALFORMED = "malformed"          # the message could not be decoded


@dataclass
class RosStats:
    """Scan messages read, scans used, skipped (by ``Skip`` value), warnings and the choices made."""

    messages: int = 0
    scans: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    scan_topic: str = ""             # the scan topics, comma-separated
    scan_type: str = ""
    scan_frames: list[str] = field(default_factory=list)  # the frames of the scan topics, in their order
    topics: dict[str, int] = field(default_factory=dict)  # scans used per scan topic
    pose_source: str = ""
    pose_topic: str = ""
    fixed_frame: str = ""

    def skip(self, reason: Skip, count: int = 1) -> None:
        self.skipped[reason.value] = self.skipped.get(reason.value, 0) + count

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
        per_topic = ""
        if len(self.topics) > 1:
            per_topic = " (" + ", ".join(f"{t} {n}" for t, n in self.topics.items()) + ")"
        return (f"{self.scan_topic}: {self.messages} scan messages, {self.scans} used{per_topic}, skipped {reasons}; "
                f"poses from {self.pose_source}{' ' + self.pose_topic if self.pose_topic else ''} "
                f"in {self.fixed_frame}")

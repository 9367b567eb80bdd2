"""How ROS logs become scans (formats/ros.md)."""

from __future__ import annotations

from dataclasses import dataclass

from abhm_cli.errors import UsageError

POSE_SOURCES = ("auto", "tf", "odom", "pose")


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

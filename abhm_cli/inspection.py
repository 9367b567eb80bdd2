"""``abhm inspect``: what ``build`` would read from its logs and whether it would succeed: the ROS
report of abhm_cli.ros.inspect for ROS logs, a scan summary for CARMEN / CSV logs and the point
counts of labelled-point files, then the map's frame and the first problem build would hit."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.config import Settings
from abhm_cli.formats.csv_points import read_points
from abhm_cli.inputs import POINTS, ROS, describe_inputs, iter_scans, scope_of
from abhm_cli.publish import frame_warning
from abhm_cli.scan import Scan

def inspect(paths: list[Path], settings: Settings) -> dict[str, Any]:
    """What ``build`` would read: the ROS report of abhm_cli.ros.inspect for ROS logs, a scan summary
    for CARMEN / CSV logs and the point counts of labelled-point files."""
    from abhm_cli.ros import inspect_logs

    settings.validate()  # every setting is checked before any input is read
    inputs = describe_inputs(paths)
    scope = scope_of(inputs, settings)
    report: dict[str, Any] = {"files": []}
    for item in inputs:
        if item.format == ROS:
            continue
        entry: dict[str, Any] = {"path": str(item.path), "format": item.format}
        if item.format == POINTS:
            points = read_points(item.path)
            entry.update(points=len(points), occupied=int(points.occupied.sum()), groups=int(np.unique(points.t).size))
        else:
            skipped: dict[str, int] = {}
            entry.update(_scan_summary(iter_scans([item], settings, skipped=skipped, scope=scope)))
            if skipped:
                entry["skipped"] = skipped  # outside the window, or the trajectory
        report["files"].append(entry)
    ros = [i.path for i in inputs if i.format == ROS]
    if ros:
        report["ros"] = inspect_logs(ros, settings.ros, window=scope.window, poses=scope.poses,
                                     poses_frame=scope.poses_frame)
    problems = []
    for entry in report["files"]:
        if entry.get("scans") == 0:
            problems.append(f"{entry['path']}: no scans")
        if entry.get("points") == 0:
            problems.append(f"{entry['path']}: no labelled points")
    if "ros" in report and not report["ros"]["build"]["ok"]:
        fails = [w for w in report["ros"]["warnings"] if w.startswith("build would fail")]
        problems.append(fails[0].removeprefix("build would fail: ") if fails else
                        next(iter(report["ros"]["warnings"]), "no scan gets a pose"))
    ros_frame = (report.get("ros") or {}).get("poses", {}).get("fixed_frame")
    report["frame_id"] = ros_frame or settings.input.frame_id
    report["warnings"] = [frame_warning(report["frame_id"])] if report["frame_id"] != "map" else []
    report["build_ok"] = not problems
    report["build_problem"] = problems[0] if problems else None
    return report


def _scan_summary(scans: Iterator[Scan]) -> dict[str, Any]:
    count, beams, t, finite = 0, set(), [np.inf, -np.inf], [np.inf, -np.inf]
    angles = [np.inf, -np.inf]
    for scan in scans:
        count += 1
        beams.add(int(scan.ranges.shape[0]))
        t = [min(t[0], scan.t), max(t[1], scan.t)]
        ok = scan.ranges[np.isfinite(scan.ranges) & (scan.ranges > 0)]
        if ok.size:
            finite = [min(finite[0], float(ok.min())), max(finite[1], float(ok.max()))]
        if scan.angles.size:
            angles = [min(angles[0], float(scan.angles.min())), max(angles[1], float(scan.angles.max()))]
    warnings = [] if count else ["no scans: build would have nothing to map"]
    return {
        "scans": count, "beams_per_scan": sorted(beams), "time_span": t if count else None,
        "range_min_max": finite if np.isfinite(finite[0]) else None,
        "angle_min_max_deg": [float(np.degrees(a)) for a in angles] if count and np.isfinite(angles[0]) else None,
        "warnings": warnings,
    }


def format_inspection(report: dict[str, Any]) -> str:
    from abhm_cli.ros import format_inspect

    lines: list[str] = []
    for entry in report["files"]:
        lines.append(f"{entry['path']} ({entry['format']})")
        for key, value in entry.items():
            if key not in ("path", "format", "warnings"):
                lines.append(f"  {key}: {value}")
        for warning in entry.get("warnings", []):
            lines.append(f"  warning: {warning}")
        lines.append("")
    if "ros" in report:
        lines.append(format_inspect(report["ros"]))
    if lines and lines[-1] != "":
        lines.append("")
    lines.append(f"Map frame: {report['frame_id']}")
    lines += [f"  warning: {w}" for w in report["warnings"]]
    if not report["build_ok"]:
        lines.append(f"Build would fail: {report['build_problem']}")
    return "\n".join(lines).rstrip() + "\n"

"""``abhm inspect``: what a ROS log holds for mapping, and whether ``build`` can make a map from it.

Like ``ros2 bag info``, plus: the geometry of every scan topic, the tf tree, the scan topics, pose
source and fixed frame ``build`` would use (the same decisions, made by the same code), how many
scans of each topic lie in the time window and get a pose, and warnings that predict an empty map.
The report is plain JSON-able data.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli.config import RosSettings
from abhm_cli.errors import InputError
from abhm_cli.formats.tum import Trajectory
from abhm_cli.ros.decoders import cloud_points, header_of
from abhm_cli.ros.log import RosLog
from abhm_cli.ros.messages import LASERSCAN, ODOM_TYPES, POSE_TYPES, SCAN_TYPES, TF_TYPES
from abhm_cli.ros.open import open_ros_logs
from abhm_cli.ros.plan import RosPlan, choose_scan_topics, plan_ros_read, read_tf, topics_of
from abhm_cli.ros.stats import RosStats
from abhm_cli.ros.tf import TransformBuffer, normalize_frame
from abhm_cli.time_window import TimeWindow


def inspect_logs(paths: list[Path], settings: RosSettings, *, window: TimeWindow | None = None,
                 poses: Trajectory | None = None, poses_frame: str | None = None) -> dict:
    """The report behind ``abhm inspect`` (see the module docstring). Unreadable logs raise InputError.

    ``window``, ``poses``, ``poses_frame``: as for ``read_ros_scans``.
    """
    stats = RosStats()
    warnings: list[str] = []
    with open_ros_logs([Path(p) for p in paths], settings.typestore) as logs:
        report: dict[str, Any] = {"logs": [_log_entry(log) for log in logs]}
        report["scan_topics"] = [_scan_entry(logs, topic, msgtype)
                                 for topic, msgtype in sorted(topics_of(logs, SCAN_TYPES).items())]
        tf = read_tf(logs, stats)
        report["tf"] = _tf_entry(tf)
        plan = _plan(logs, settings, stats, tf, warnings, poses, poses_frame)
        chosen = [s.topic for s in plan.scans] if plan else _chosen_scan_topics(logs, settings)
        report["scan_topic"] = chosen[0] if chosen else None
        report["scan_topics_used"] = chosen
        report["poses"] = _poses_entry(logs, plan)
        report["coverage"] = _coverage(logs, plan, warnings, window) if plan else None
        for log in logs:
            warnings.extend(f"{log.path}: {w}" for w in log.warnings)
    warnings.extend(w for w in stats.warnings if w not in warnings)
    if window is not None:
        warnings.extend(w for w in window.warnings if w not in warnings)
    report["build"] = {"ok": bool(plan and report["coverage"] and report["coverage"]["with_pose"])}
    report["warnings"] = warnings
    return report


def _plan(logs: Sequence[RosLog], settings: RosSettings, stats: RosStats, tf: TransformBuffer,
          warnings: list[str], poses: Trajectory | None, poses_frame: str | None) -> RosPlan | None:
    try:
        return plan_ros_read(logs, settings, stats, tf=tf, poses=poses, poses_frame=poses_frame)
    except InputError as exc:
        warnings.append(f"build would fail: {exc.message}")
        return None


def _chosen_scan_topics(logs: Sequence[RosLog], settings: RosSettings) -> list[str]:
    try:
        return [c.topic for c in choose_scan_topics(logs, settings)]
    except InputError:
        return []


def _seconds(ns: int | None) -> float | None:
    return None if ns is None else ns * 1e-9


def _log_entry(log: RosLog) -> dict[str, Any]:
    start, end = _seconds(log.start_ns), _seconds(log.end_ns)
    return {
        "path": str(log.path),
        "container": log.container,
        "serialization": "ros1" if log.ros1 else "cdr",
        "start": start,
        "end": end,
        "duration": None if start is None or end is None else end - start,
        "messages": log.message_count,
        "topics": [{"name": t.name, "type": t.msgtype, "count": t.count}
                   for t in sorted(log.topics.values(), key=lambda t: t.name)],
    }


def _first_message(logs: Sequence[RosLog], topic: str) -> tuple[RosLog, Any] | None:
    for log in logs:
        if topic in log.topics:
            decode = log.decoder(topic)
            for _, _, raw in log.messages([topic]):
                try:
                    return log, decode(raw)
                except Exception:  # noqa: BLE001 - a broken first message: try the next one
                    continue
    return None


def _scan_entry(logs: Sequence[RosLog], topic: str, msgtype: str) -> dict[str, Any]:
    count = sum(log.topics[topic].count for log in logs if topic in log.topics)
    entry: dict[str, Any] = {"topic": topic, "type": msgtype, "count": count}
    first = _first_message(logs, topic)
    if first is None:
        entry["error"] = "no message could be decoded"
        return entry
    _, msg = first
    if msgtype == LASERSCAN:
        n = int(msg.ranges.shape[0])
        amin, inc = float(msg.angle_min), float(msg.angle_increment)
        entry.update(frame=normalize_frame(msg.frame), beams=n, angle_min=amin,
                     angle_max=amin + inc * (n - 1) if n else amin, angle_increment=inc,
                     time_increment=float(msg.time_increment), range_min=float(msg.range_min),
                     range_max=float(msg.range_max))
    else:
        points = cloud_points(msg).points
        entry.update(frame=normalize_frame(msg.header.frame_id), height=int(msg.height), width=int(msg.width),
                     fields=[f.name for f in msg.fields], finite_points=int(points.shape[0]),
                     z_min=float(points[:, 2].min()) if points.shape[0] else None,
                     z_max=float(points[:, 2].max()) if points.shape[0] else None)
    return entry


def _tf_entry(tf: TransformBuffer) -> dict[str, Any]:
    return {
        "frames": sorted(tf.frames()),
        "tree": dict(sorted(tf.tree().items())),
        "roots": sorted({tf.root_of(f) for f in tf.frames()} - {None}),
        "transforms": [
            {"parent": e.parent, "child": e.child, "static": e.static, "count": e.count,
             "start": None if e.static else e.start, "end": None if e.static else e.end}
            for e in tf.edges()
        ],
    }


def _poses_entry(logs: Sequence[RosLog], plan: RosPlan | None) -> dict[str, Any]:
    return {
        "source": plan.pose_source if plan else None,
        "topic": (plan.pose_topic or None) if plan else None,
        "fixed_frame": plan.fixed_frame if plan else None,
        "scan_frame": plan.scan_frame if plan else None,
        "scan_frames": list(dict.fromkeys(s.frame for s in plan.scans)) if plan else [],
        "odometry_topics": sorted(topics_of(logs, ODOM_TYPES)),
        "pose_topics": sorted(topics_of(logs, POSE_TYPES)),
        "tf_topics": sorted(topics_of(logs, TF_TYPES)),
    }


def _scan_stamps(logs: Sequence[RosLog], topics: Sequence[str]) -> tuple[np.ndarray, list[str], list[str]]:
    """Stamps, frames and topics of the scan messages on ``topics`` (headers only)."""
    stamps: list[float] = []
    frames: list[str] = []
    names: list[str] = []
    for log in logs:
        for topic, _, raw in log.messages(topics):
            try:
                stamp, frame = header_of(raw, log.ros1)
            except Exception:  # noqa: BLE001 - counted as scans without a pose
                continue
            stamps.append(stamp)
            frames.append(normalize_frame(frame))
            names.append(topic)
    return np.array(stamps, dtype=np.float64), frames, names


def _coverage(logs: Sequence[RosLog], plan: RosPlan, warnings: list[str],
              window: TimeWindow | None) -> dict[str, Any]:
    topics = [s.topic for s in plan.scans]
    stamps, frames, names = _scan_stamps(logs, topics)
    inside = np.ones(stamps.shape[0], dtype=bool)
    if window is not None and window.active and stamps.shape[0]:
        window.resolve(float(stamps.min()))
        inside = (stamps >= window.low) & (stamps <= window.high)
    valid = np.zeros(stamps.shape[0], dtype=bool)
    for frame in set(frames):
        idx = np.array([i for i, f in enumerate(frames) if f == frame], dtype=np.int64)
        valid[idx] = plan.buffer.lookup(plan.fixed_frame, frame, stamps[idx])[2]
        if not plan.buffer.can_transform(plan.fixed_frame, frame):
            warnings.append(f"scans in frame {frame!r} are not connected to the fixed frame {plan.fixed_frame!r}")
    valid &= inside
    spans = [plan.buffer.coverage(plan.fixed_frame, s.frame) for s in plan.scans]
    span = spans[0]
    n, k = int(stamps.shape[0]), int(valid.sum())
    out: dict[str, Any] = {
        "scans": n,
        "with_pose": k,
        "scan_start": float(stamps.min()) if n else None,
        "scan_end": float(stamps.max()) if n else None,
        "pose_start": _finite(span[0]) if span else None,
        "pose_end": _finite(span[1]) if span else None,
    }
    if window is not None and window.active:
        out["window"] = window.to_dict()
        out["in_window"] = int(inside.sum())
    of = np.array(names, dtype=object)
    out["topics"] = [{"topic": s.topic, "frame": s.frame, "scans": int((of == s.topic).sum()),
                      "with_pose": int(valid[of == s.topic].sum())} for s in plan.scans]
    where = ", ".join(topics)
    outside = n - int(inside.sum())
    if n and outside == n and window is not None:
        warnings.append(f"none of the {n} scans on {where} lies in the window {window.describe()}: the map "
                        f"would be empty ({_span_text(out)})")
    elif n and k == 0:
        warnings.append(f"none of the {n} scans on {where} has a pose in {plan.fixed_frame}: the map "
                        f"would be empty ({_span_text(out)})")
    elif k < n - outside:
        warnings.append(f"poses cover only {k} of the {n - outside} scans on {where}"
                        f"{' in the window' if outside else ''}: {n - outside - k} would be skipped "
                        f"({_span_text(out)})")
    return out


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _span_text(cov: dict[str, Any]) -> str:
    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v:.3f}"

    return (f"scans {fmt(cov['scan_start'])}..{fmt(cov['scan_end'])} s, "
            f"poses {fmt(cov['pose_start'])}..{fmt(cov['pose_end'])} s")


# -- text --------------------------------------------------------------------------------------


def format_inspect(report: dict) -> str:
    """The report as text for a terminal."""
    lines: list[str] = []
    for log in report["logs"]:
        lines += _format_log(log)
        lines.append("")
    lines += _format_scans(report)
    lines.append("")
    lines += _format_tf(report["tf"])
    lines.append("")
    lines += _format_build(report)
    if report["warnings"]:
        lines.append("")
        lines.append("Warnings:")
        lines += [f"  - {w}" for w in report["warnings"]]
    return "\n".join(lines) + "\n"


def _num(value: float | None, fmt: str = ".3f") -> str:
    return "-" if value is None else format(value, fmt)


def _format_log(log: dict[str, Any]) -> list[str]:
    lines = [
        f"Log:        {log['path']}",
        f"Container:  {log['container']}, {log['serialization']} serialisation",
        f"Duration:   {_num(log['duration'])} s  ({_num(log['start'])} .. {_num(log['end'])})",
        f"Messages:   {log['messages']}",
        "Topics:",
    ]
    width = max((len(t["name"]) for t in log["topics"]), default=0)
    type_width = max((len(t["type"]) for t in log["topics"]), default=0)
    lines += [f"  {t['name']:<{width}}  {t['type']:<{type_width}}  {t['count']:>8}" for t in log["topics"]]
    return lines


def _format_scans(report: dict[str, Any]) -> list[str]:
    if not report["scan_topics"]:
        return ["Scan topics: none"]
    lines = ["Scan topics:"]
    for s in report["scan_topics"]:
        head = f"  {s['topic']} ({s['type'].split('/')[-1]}, {s['count']} messages)"
        if "error" in s:
            lines.append(f"{head}: {s['error']}")
        elif "beams" in s:
            lines.append(
                f"{head}: frame {s['frame']}, {s['beams']} beams, angles {math.degrees(s['angle_min']):.2f} .. "
                f"{math.degrees(s['angle_max']):.2f} deg (step {math.degrees(s['angle_increment']):.3f}), "
                f"ranges {s['range_min']:.2f} .. {s['range_max']:.2f} m, time increment {s['time_increment']:.2e} s")
        else:
            lines.append(
                f"{head}: frame {s['frame']}, {s['height']} x {s['width']} points ({s['finite_points']} finite), "
                f"fields {', '.join(s['fields'])}, z {_num(s['z_min'], '.2f')} .. {_num(s['z_max'], '.2f')} m")
    return lines


def _format_tf(tf: dict[str, Any]) -> list[str]:
    if not tf["transforms"]:
        return ["TF tree: no transforms"]
    children: dict[str, list[dict[str, Any]]] = {}
    for edge in tf["transforms"]:
        children.setdefault(edge["parent"], []).append(edge)
    lines = ["TF tree:"]

    def walk(frame: str, depth: int) -> None:
        for edge in sorted(children.get(frame, []), key=lambda e: e["child"]):
            kind = "static" if edge["static"] else (
                f"{edge['count']} samples, {_num(edge['start'])} .. {_num(edge['end'])} s")
            lines.append(f"  {'  ' * depth}{edge['child']}  ({kind})")
            walk(edge["child"], depth + 1)

    for root in tf["roots"]:
        lines.append(f"  {root}")
        walk(root, 1)
    return lines


def _format_build(report: dict[str, Any]) -> list[str]:
    poses, cov = report["poses"], report["coverage"]
    if poses["source"] is None:
        return ["Build would use: nothing (see the warnings)"]
    source = poses["source"] + (f" {poses['topic']}" if poses["topic"] else "")
    frames = {t["topic"]: t["frame"] for t in cov["topics"]} if cov else {}
    scans = ", ".join(f"{t} (frame {frames.get(t, poses['scan_frame'])})" for t in report["scan_topics_used"])
    lines = [
        "Build would use:",
        f"  scans        {scans}",
        f"  poses        {source}",
        f"  fixed frame  {poses['fixed_frame']}",
    ]
    if cov:
        if "window" in cov:
            lines.append(f"  window       {_num(cov['window']['from'])} .. {_num(cov['window']['to'])} s: "
                         f"{cov['in_window']} of {cov['scans']} scans")
        lines.append(f"  coverage     {cov['with_pose']} of {cov['scans']} scans have a pose"
                     + (" in the window" if "window" in cov else ""))
        if len(cov["topics"]) > 1:
            lines += [f"    {t['topic']:<10}  {t['with_pose']} of {t['scans']}" for t in cov["topics"]]
    return lines

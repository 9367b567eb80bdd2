"""Decode speed of the ROS readers: LaserScans -> Scan objects per second, per container.

Writes N LaserScans of B beams (with /tf, /tf_static and /odom, as `abhm simulate` does) to every
container in a temporary folder, then times ``read_ros_scans`` over each: the whole read, i.e. the
pose pass (tf) plus streaming and decoding the scans with their poses. With ``--samples`` it also
times decode + ``samples.build_samples`` (the ingest the README states). Each read runs in a fresh
process whose peak resident memory is reported: it does not grow with the log's length.

    .venv/bin/python benchmarks/ingest_ros.py                 # 20,000 scans x 1081 beams
    .venv/bin/python benchmarks/ingest_ros.py --scans 2000 --containers ros1,mcap --json out.json
    .venv/bin/python benchmarks/ingest_ros.py --stages        # where a read spends its time

``--stages`` times the stages of one read separately (best of ``--repeat``, cumulative where a
stage includes the one before): the raw message walk of the scan topic, + decoding into scan
records, the pose pass alone (tf), the whole ``read_ros_scans``, the sampler on scans held in
memory, and the whole ingest (reader and sampler threads together), all through the public names
of ``abhm_cli.ros``.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _common import peak_rss_mb  # noqa: E402
from abhm_cli.ros import CONTAINERS, RosSettings, RosStats, read_ros_scans, write_ros_log  # noqa: E402
from abhm_cli.scan import Scan  # noqa: E402

NAMES = {"ros1": "log.bag", "ros2-sqlite3": "log_db3", "ros2-mcap": "log_mcap", "mcap": "log.mcap",
         "mcap-ros1": "log_ros1.mcap"}


def simulated(n: int, beams: int, seed: int = 0) -> list[Scan]:
    """A robot driving a circle at 40 Hz; smooth ranges with sensor noise, different in every scan
    (so that compressed containers compress like real data, not like repeated rows)."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(-3 * math.pi / 4, 3 * math.pi / 4, beams)
    scans = []
    for i in range(n):
        ranges = 6.0 + 3.0 * np.sin(3 * angles + 0.002 * i) + rng.normal(0.0, 0.01, beams)
        ranges[rng.random(beams) < 0.02] = 30.0  # a few no-returns
        scans.append(Scan(i, 1000.0 + 0.025 * i, 5 * math.cos(0.001 * i), 5 * math.sin(0.001 * i),
                          0.001 * i + math.pi / 2, angles, ranges.astype(np.float32), 30.0))
    return scans


def time_read(path: Path, samples: bool) -> dict[str, float]:
    """One read in this (fresh) process: scans/s and the peak resident memory.

    Library imports (rosbags, the message type store; a one-off ~0.1-0.2 s per process) happen
    before the clock starts: the figure is the throughput over the log, open and pose pass included.
    """
    import rosbags.highlevel  # noqa: F401
    import rosbags.rosbag1  # noqa: F401
    import rosbags.rosbag2  # noqa: F401
    from rosbags.typesys import Stores, get_typestore

    from abhm_cli.config import SampleSettings
    from abhm_cli.samples import SampleStats, build_samples

    get_typestore(Stores.ROS2_HUMBLE), get_typestore(Stores.ROS1_NOETIC)
    stats = RosStats()
    start = time.perf_counter()
    scans = read_ros_scans([path], RosSettings(), stats)
    result = None
    if samples:
        result = build_samples(scans, SampleSettings(), SampleStats())  # the labelled samples, as beams
    else:
        for _ in scans:
            pass
    seconds = time.perf_counter() - start
    points = len(result) if result is not None else 0  # derived hits + free samples, outside the timing
    return {"scans": float(stats.scans), "seconds": seconds, "scans_per_s": stats.scans / seconds,
            "peak_rss_mb": peak_rss_mb(), "points": float(points)}


def time_stages(path: Path, repeat: int) -> dict[str, float]:
    """Seconds of each stage of a read of ``path`` (best of ``repeat``); see the module docstring."""
    import rosbags.highlevel  # noqa: F401

    from abhm_cli import ros
    from abhm_cli.config import SampleSettings
    from abhm_cli.samples import build_samples

    def walk() -> None:
        with ros.open_ros_logs([path]) as logs:
            for _ in logs[0].messages(["/scan"]):
                pass

    def records() -> None:
        with ros.open_ros_logs([path]) as logs:
            for _ in ros.decoded_scans(logs[0], {"/scan": ros.LASERSCAN}, RosStats()):
                pass

    def poses() -> None:
        with ros.open_ros_logs([path]) as logs:
            ros.plan_ros_read(logs, RosSettings(), RosStats())

    def read() -> None:
        for _ in read_ros_scans([path], RosSettings(), RosStats()):
            pass

    held = list(read_ros_scans([path], RosSettings(), RosStats()))
    stages = {"walk scan messages": walk, "+ decode into records": records, "pose pass (tf)": poses,
              "read_ros_scans": read, "sampler alone": lambda: build_samples(iter(held), SampleSettings()),
              "ingest": lambda: build_samples(read_ros_scans([path], RosSettings(), RosStats()), SampleSettings())}
    out = {}
    for name, stage in stages.items():
        best = math.inf
        for _ in range(repeat):
            start = time.perf_counter()
            stage()
            best = min(best, time.perf_counter() - start)
        out[name] = best
    return out


def read_in_subprocess(path: Path, samples: bool) -> dict[str, float]:
    command = [sys.executable, __file__, "--read", str(path)] + (["--samples"] if samples else [])
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(done.stdout)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20_000)
    parser.add_argument("--beams", type=int, default=1081)
    parser.add_argument("--containers", default=",".join(CONTAINERS))
    parser.add_argument("--samples", action="store_true", help="also time decode + build_samples")
    parser.add_argument("--repeat", type=int, default=1, help="reads per container (the best is kept)")
    parser.add_argument("--json", type=Path, help="write the figures here as JSON")
    parser.add_argument("--stages", action="store_true", help="time the stages of a read separately")
    parser.add_argument("--read", type=Path, help=argparse.SUPPRESS)  # internal: one timed read
    args = parser.parse_args()
    if args.read:
        result = time_stages(args.read, args.repeat) if args.stages else time_read(args.read, args.samples)
        print(json.dumps(result))
        return
    containers = [c for c in args.containers.split(",") if c]
    scans = simulated(args.scans, args.beams)
    if args.stages:
        stage_report(scans, containers, args.repeat, args.json)
        return
    results: dict[str, dict[str, float]] = {}
    print(f"{args.scans} LaserScans x {args.beams} beams, each read in a fresh process (best of {args.repeat})")
    with tempfile.TemporaryDirectory(prefix="abhm-bench-") as tmp:
        for container in containers:
            path = Path(tmp) / NAMES[container]
            start = time.perf_counter()
            write_ros_log(path, scans, container=container)
            written = time.perf_counter() - start
            size = sum(p.stat().st_size for p in ([path] if path.is_file() else path.iterdir()))
            runs = [read_in_subprocess(path, samples=False) for _ in range(args.repeat)]
            row = {**min(runs, key=lambda r: r["seconds"]), "write_seconds": written, "size_mb": size / 2**20}
            if args.samples:
                row["ingest_scans_per_s"] = max(read_in_subprocess(path, samples=True)["scans_per_s"]
                                                for _ in range(args.repeat))
            results[container] = row
            line = (f"{container:13s} {row['scans']:7.0f} scans  decode {row['scans_per_s']:8.0f} scans/s "
                    f"({row['seconds']:.2f} s)  peak RSS {row['peak_rss_mb']:.0f} MB  file {row['size_mb']:.0f} MB")
            if args.samples:
                line += f"  decode+samples {row['ingest_scans_per_s']:.0f} scans/s"
            print(line, flush=True)
    if args.json:
        meta = {"scans": args.scans, "beams": args.beams, "python": platform.python_version(),
                "machine": platform.machine(), "processor": platform.processor()}
        args.json.write_text(json.dumps({"settings": meta, "results": results}, indent=2) + "\n")


def stage_report(scans: list[Scan], containers: list[str], repeat: int, json_path: Path | None) -> None:
    results: dict[str, dict[str, float]] = {}
    print(f"{len(scans)} LaserScans x {scans[0].ranges.shape[0]} beams: ms per stage (best of {repeat}, fresh process)")
    with tempfile.TemporaryDirectory(prefix="abhm-bench-") as tmp:
        for container in containers:
            path = Path(tmp) / NAMES[container]
            write_ros_log(path, scans, container=container)
            command = [sys.executable, __file__, "--read", str(path), "--stages", "--repeat", str(repeat)]
            done = subprocess.run(command, capture_output=True, text=True, check=True)
            results[container] = json.loads(done.stdout)
            print(f"{container:13s} " + "  ".join(f"{k} {1e3 * v:.0f}" for k, v in results[container].items()),
                  flush=True)
    if json_path:
        json_path.write_text(json.dumps({"scans": len(scans), "seconds": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()

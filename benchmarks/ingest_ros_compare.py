"""Before/after ingest of two checkouts in the same run: ``ingest_ros.py`` of each, alternately.

The development machine is shared and its speed changes from minute to minute, so a figure of one
checkout measured an hour before another says little. This runs ``benchmarks/ingest_ros.py
--containers C --samples --repeat K`` of the checkout BEFORE and of this one (or AFTER) one after
the other for every container, ROUNDS times with the order swapped each round, and prints every
figure with the load average it ran under:

    git archive ead0196 | tar -x -C /tmp/before
    .venv/bin/python benchmarks/ingest_ros_compare.py /tmp/before --rounds 2 --json out.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
CONTAINERS = ("ros1", "ros2-sqlite3", "ros2-mcap", "mcap", "mcap-ros1")


def load() -> float:
    return float(Path("/proc/loadavg").read_text().split()[0])


def run(tree: Path, container: str, args: argparse.Namespace, out: Path) -> dict[str, float]:
    command = [sys.executable, str(tree / "benchmarks" / "ingest_ros.py"), "--containers", container, "--samples",
               "--repeat", str(args.repeat), "--scans", str(args.scans), "--json", str(out)]
    subprocess.run(command, check=True, capture_output=True, text=True)
    return json.loads(out.read_text())["results"][container]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path, help="the other checkout (its benchmarks/ingest_ros.py is run)")
    parser.add_argument("--after", type=Path, default=HERE, help="default: this checkout")
    parser.add_argument("--containers", default=",".join(CONTAINERS))
    parser.add_argument("--rounds", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=3, help="reads per figure (the best is kept)")
    parser.add_argument("--scans", type=int, default=20_000)
    parser.add_argument("--json", type=Path, help="write every figure here")
    args = parser.parse_args()
    trees = [("before", args.before.resolve()), ("after", args.after.resolve())]
    results: dict[str, dict[str, list[dict[str, float]]]] = {}
    with tempfile.TemporaryDirectory(prefix="abhm-compare-") as tmp:
        for r in range(args.rounds):
            for container in [c for c in args.containers.split(",") if c]:
                for name, tree in trees if r % 2 == 0 else trees[::-1]:
                    at = load()
                    row = {**run(tree, container, args, Path(tmp) / "out.json"), "load": at}
                    results.setdefault(container, {}).setdefault(name, []).append(row)
                    print(f"round {r} {container:13s} {name:6s} decode {row['scans_per_s']:7.0f} scans/s  "
                          f"decode+samples {row['ingest_scans_per_s']:7.0f} scans/s  peak RSS {row['peak_rss_mb']:.0f} MB  "
                          f"load {at:.1f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()

"""The end-to-end demo behind `make demo`: simulate a world, build, predict, evaluate.

Runs the real `abhm` commands (printed as they run) on a world the simulator makes, so it needs no
data from anywhere. Everything lands in --out (default build/demo).
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import time
from pathlib import Path


def run(*args: str) -> None:
    command = [sys.executable, "-m", "abhm_cli", *args]
    print("$ abhm " + " ".join(shlex.quote(a) for a in args), flush=True)
    subprocess.run(command, check=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--out", type=Path, default=Path("build/demo"))
    parser.add_argument("--iterations", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    log = out / "world.log"
    run("simulate", "-o", str(log), "--world", "rooms", "--scans", "300", "--seed", str(args.seed), "--force")
    run("build", str(log), "-o", str(out), "--iterations", str(args.iterations), "--seed", str(args.seed),
        "--holdout", "blocks:0.1:20", "--force")
    run("predict", str(out / "model.npz"), "-o", str(out / "map"), "--resolution", "0.05", "--force")
    run("evaluate", str(out / "model.npz"), "--ground-truth", str(out / "world_truth.npz"), "-o", str(out),
        "--baselines", "ogm", "--force")
    # The same map scored the way the Intel benchmark is: on the scans the build held out.
    run("evaluate", str(out / "model.npz"), str(log), "-o", str(out / "heldout"), "--baselines", "ogm,hm,bhm", "--force")
    print(f"\nDemo finished in {time.monotonic() - started:.0f} s. Everything is in {out}/:")
    for name in ("map.png", "map_colour.png", "map_nav2.yaml", "map_nav2.pgm", "map_variance.png",
                 "map_hinges.png", "model.npz", "report.json", "report.md", "roc.png", "heldout/report.md"):
        print(f"  {out / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

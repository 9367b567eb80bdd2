"""Peak memory of ``abhm predict`` against the raster size: is it bounded?

    .venv/bin/python benchmarks/predict_memory.py [--cells 2000,4000] [--model PATH] [--name NAME] [--quick]

Each predict runs in a fresh child process (``--worker``) that calls the CLI in-process and reports
its own peak resident memory (VmHWM) and wall time; the model is a small build on a simulated
30 x 20 m rooms world (100 steps) unless ``--model`` is given. A raster of C x C cells covers the
model's data bounds (the resolution is chosen so that the longer side has C cells), every output
file is written. Bounded means: the peak does not grow with C (beyond the model and fixed tiles).
Writes benchmarks/results/predict_memory[_NAME].{json,md}.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _common as c


def worker(model: str, prefix: str, resolution: float) -> None:
    from abhm_cli.cli import main

    started = time.monotonic()
    try:
        main(["predict", model, "-o", prefix, "--resolution", repr(resolution), "--force"], standalone_mode=False)
    except SystemExit as exc:
        if exc.code:
            raise
    print(json.dumps({"peak_mb": c.peak_rss_mb(), "seconds": time.monotonic() - started}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", default="2000,4000,6000", help="longer raster side(s) in cells")
    parser.add_argument("--model", type=Path)
    parser.add_argument("--name", default="")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker[0], args.worker[1], float(args.worker[2]))
        return
    sides = [200, 400] if args.quick else [int(v) for v in args.cells.split(",")]
    with tempfile.TemporaryDirectory(prefix="abhm_predict_memory_") as tmp:
        work = Path(tmp)
        model = args.model
        if model is None:
            log = work / "world.log"
            subprocess.run([sys.executable, "-m", "abhm_cli", "simulate", "-o", str(log), "--scans", "100",
                            "--seed", "1"], check=True, capture_output=True)
            subprocess.run([sys.executable, "-m", "abhm_cli", "build", str(log), "-o", str(work / "m"),
                            "--iterations", "100"], check=True, capture_output=True)
            model = work / "m" / "model.npz"
        import numpy as np

        with np.load(model, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
        xmin, ymin, xmax, ymax = meta.get("data_bounds", meta["bounds"])
        rows = []
        for side in sides:
            resolution = max(xmax - xmin, ymax - ymin) / side
            out = subprocess.run([sys.executable, __file__, "--worker", str(model), str(work / "out" / "map"),
                                  repr(resolution)], check=True, capture_output=True, text=True)
            result = json.loads(out.stdout.strip().splitlines()[-1])
            shape = json.loads((work / "out" / "map_raster.json").read_text())["shape"]
            cells = shape[0] * shape[1]
            rows.append({"side": side, "shape": shape, "cells": cells, "resolution": resolution,
                         "peak_mb": round(result["peak_mb"], 1), "seconds": round(result["seconds"], 2),
                         "bytes_per_cell": round(result["peak_mb"] * 2**20 / cells, 1)})
            print(f"  {shape[1]} x {shape[0]} cells: peak {result['peak_mb']:.0f} MB, {result['seconds']:.1f} s",
                  flush=True)
    name = "predict_memory" + (f"_{args.name}" if args.name else "") + ("_quick" if args.quick else "")
    lines = ["# Peak memory of abhm predict", "", f"machine: {c.machine()}", "",
             f"model: {meta['model']['hinges']} hinges, data bounds {[round(v, 2) for v in (xmin, ymin, xmax, ymax)]}", "",
             "| raster (W x H) | cells | peak RSS MB | bytes per cell | seconds |", "|---|---|---|---|---|"]
    lines += [f"| {r['shape'][1]} x {r['shape'][0]} | {r['cells']:,} | {r['peak_mb']:.0f} | {r['bytes_per_cell']:.1f} | "
              f"{r['seconds']:.1f} |" for r in rows]
    c.RESULTS.mkdir(parents=True, exist_ok=True)
    (c.RESULTS / f"{name}.json").write_text(json.dumps({"machine": c.machine(), "runs": rows}, indent=2) + "\n")
    (c.RESULTS / f"{name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Tiled builds at scale: a simulated warehouse built with --tile-size on 1 and 2 workers.

    .venv/bin/python benchmarks/scale_tiles.py [--quick] [--workers-list 1,2] [--tile-size 25]
        [--width 200 --height 200 --scans 25000 --beams 1081 --max-range 30] [--iterations N] [--keep DIR]

The defaults are issue 11's size (a 200 m x 200 m warehouse, >= 1e8 labelled samples); that takes
hours on a 2-core machine. ``--width 100 --height 60 --scans 1200`` is a size that finishes within
about 15 minutes there (benchmarks/results/scale_tiles.md).

1. ``abhm simulate --world warehouse`` (streamed: the log is written a chunk of scans at a time) as a
   ROS1 bag, in a child process (its time and peak memory).
2. For each worker count: ``abhm build --tile-size`` on an embedded LocalCluster, in a child process
   (the client), default settings (``train.iterations`` null: each tile's step count from its own
   samples) unless ``--iterations``: samples per second (labelled samples of the log / wall time of the
   build, and of the ingest alone), peak memory of the client (VmHWM) and of every worker
   (``ru_maxrss`` at the end of each tile's task: the worker process's peak so far), per-tile training
   time spread, and scheduler overhead per task two ways: (wall x workers - sum of tile times) / tiles
   inside the build (includes idle workers at the end), and 400 no-op tasks through the same kind of
   cluster.
3. Speed-up of the tile phase and of the whole build from 1 to 2 workers.
4. An extrapolation to N machines of ``--workers-per-machine`` workers: serial ingest at the measured
   rate + the measured tile times scheduled longest-first on N x W workers + the measured overhead
   per task + shipping every shard once over ``--network-mb-s`` (assumed, default 117 MB/s, 1 GbE)
   + the measured assembly. It rests on: tiles being independent (they are), per-core speed of the
   remote machines equal to this one's, the client's ingest staying serial, and the network figure.

Results: benchmarks/results/scale_tiles{,_quick}.{json,md,png} (``--name`` for another stem).
``--quick`` (a 40 x 30 m warehouse, few steps) checks the script in about a minute; it is not a
measurement. Load averages are recorded around every phase: the machine may be shared.
"""

from __future__ import annotations

import argparse
import heapq
import os
import json
import statistics
import time
from pathlib import Path
from typing import Any

import _common as c

from abhm_cli import charts, render


def simulate_task(spec: dict[str, Any]) -> dict[str, Any]:
    from abhm_cli.pipeline import simulate_log
    from abhm_cli.simulate import SimulationSettings

    started = time.monotonic()
    settings = SimulationSettings(world="warehouse", width=spec["width"], height=spec["height"], scans=spec["scans"],
                                  beams=spec["beams"], max_range=spec["max_range"], seed=spec["seed"])
    simulate_log(Path(spec["out"]), settings, force=True)
    return {"seconds": time.monotonic() - started, "peak_mb": c.peak_rss_mb(),
            "log_bytes": Path(spec["out"]).stat().st_size}


def build_task(spec: dict[str, Any]) -> dict[str, Any]:
    from abhm_cli.config import resolve_settings
    from abhm_cli.tiled_build import build_tiled

    settings = resolve_settings(None, spec["flags"])
    started = time.monotonic()
    result = build_tiled([Path(spec["log"])], Path(spec["out"]), settings, force=True, progress=False,
                         keep_tiles=True)
    seconds = time.monotonic() - started
    manifest = json.loads((Path(spec["out"]) / "tiles" / "manifest.json").read_text())
    shards = sum(p.stat().st_size for p in (Path(spec["out"]) / "tiles" / "shards").glob("*.shard"))
    from abhm_cli.tiled_model import TiledModel

    tiled = TiledModel(result.model_path)
    steps = {t["key"]: t["steps"] for t in tiled.meta["tiles"]["tiles"]}
    tiled.close()
    return {"seconds": seconds, "train_seconds": result.train_seconds, "ingest_seconds": manifest["ingest_seconds"],
            "tile_steps": list(steps.values()),
            "client_peak_mb": c.peak_rss_mb(), "tile_seconds": result.tile_seconds,
            "worker_peak_mb": [r / 2**20 for r in result.peak_rss], "samples": result.samples,
            "train_samples": result.train_samples, "tiles": result.tiles, "hinges": result.hinges,
            "workers": result.workers, "shard_bytes": shards,
            "largest_tile_samples": max(t["samples"] for t in manifest["done"].values())}


def overhead_task(spec: dict[str, Any]) -> dict[str, Any]:
    """Seconds of scheduling per task: no-op tasks (operator.neg, nothing to import) on W workers."""
    import operator

    from abhm_cli.config_tiles import TileSettings
    from abhm_cli.distributed import connect

    n = spec["tasks"]
    with connect(TileSettings(workers=spec["workers"])) as engine:
        engine.client.gather([engine.client.submit(operator.neg, i, key=f"warm-{i}") for i in range(20)])
        started = time.monotonic()
        engine.client.gather([engine.client.submit(operator.neg, i, key=f"noop-{i}") for i in range(n)])
        wall = time.monotonic() - started
    return {"tasks": n, "workers": spec["workers"], "wall": wall, "per_task": wall * spec["workers"] / n}


def makespan(times: list[float], workers: int) -> float:
    """Longest-processing-time-first schedule of ``times`` on ``workers``."""
    loads = [0.0] * max(1, workers)
    heapq.heapify(loads)
    for t in sorted(times, reverse=True):
        heapq.heappush(loads, heapq.heappop(loads) + t)
    return max(loads)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny world and steps: checks the script (not a measurement)")
    parser.add_argument("--workers-list", default="1,2")
    parser.add_argument("--tile-size", type=float, default=None, help="default 25 m (quick: 10 m)")
    parser.add_argument("--width", type=float, default=None)
    parser.add_argument("--height", type=float, default=None)
    parser.add_argument("--scans", type=int, default=None)
    parser.add_argument("--beams", type=int, default=None)
    parser.add_argument("--max-range", type=float, default=None)
    parser.add_argument("--iterations", type=int, default=None,
                        help="steps per tile (default: auto, from each tile's samples; quick: 30)")
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers-per-machine", type=int, default=2)
    parser.add_argument("--network-mb-s", type=float, default=117.0, help="assumed bandwidth for shipping shards")
    parser.add_argument("--keep", type=Path, help="keep the log and builds in this folder")
    parser.add_argument("--name", help="results file stem (default scale_tiles, or scale_tiles_quick)")
    args = parser.parse_args()
    q = args.quick
    size = dict(width=args.width or (40.0 if q else 200.0), height=args.height or (30.0 if q else 200.0),
                scans=args.scans or (200 if q else 25000), beams=args.beams or (181 if q else 1081),
                max_range=args.max_range or (12.0 if q else 30.0), seed=args.seed)
    tile = args.tile_size or (10.0 if q else 25.0)
    flags: dict[str, Any] = {"tiles.size": str(tile), "train.seed": args.seed}
    if args.iterations or q:
        flags["train.iterations"] = args.iterations or 30
    if args.batch_size or q:
        flags["train.batch_size"] = args.batch_size or 512
    workers_list = [int(w) for w in args.workers_list.split(",")]
    name = args.name or ("scale_tiles_quick" if q else "scale_tiles")
    load: dict[str, list[float]] = {"start": list(os.getloadavg())}

    with c.workspace(args.keep) as work:
        log = work / "warehouse.bag"
        print(f"simulating {size} ...", flush=True)
        sim = c.run_in_child("scale_tiles", "simulate_task", {**size, "out": str(log)})
        load["after simulate"] = list(os.getloadavg())
        runs = []
        for w in workers_list:
            print(f"building on {w} worker(s) ...", flush=True)
            runs.append(c.run_in_child("scale_tiles", "build_task", {"log": str(log), "out": str(work / f"build_{w}"),
                                                                      "flags": {**flags, "tiles.workers": w}}))
            load[f"after {w} worker(s)"] = list(os.getloadavg())
            print(f"  {runs[-1]['seconds']:.0f} s", flush=True)
        overhead = c.run_in_child("scale_tiles", "overhead_task", {"workers": max(workers_list), "tasks": 400})

    base = runs[0]
    for run in runs:
        run["samples_per_second"] = run["samples"] / run["seconds"]
        run["ingest_samples_per_second"] = run["samples"] / max(run["ingest_seconds"], 1e-9)
        run["overhead_per_task"] = max(0.0, (run["train_seconds"] * run["workers"] - sum(run["tile_seconds"])) / run["tiles"])
        run["speedup_train"] = base["train_seconds"] / run["train_seconds"]
        run["speedup_build"] = base["seconds"] / run["seconds"]
    tile_times = base["tile_seconds"]
    assemble = max(0.0, base["seconds"] - base["ingest_seconds"] - base["train_seconds"])
    extrapolation = []
    for machines in (1, 2, 4, 8, 16, 32, 64):
        n = machines * args.workers_per_machine
        network = 0.0 if machines == 1 else base["shard_bytes"] / (args.network_mb_s * 1e6)
        t = (base["ingest_seconds"] + makespan(tile_times, n) + overhead["per_task"] * base["tiles"] / n
             + network + assemble)
        extrapolation.append({"machines": machines, "workers": n, "seconds": t, "speedup": base["seconds"] / t})

    spread = sorted(tile_times)
    data = {"machine": c.machine(), "quick": q, "world": {"kind": "warehouse", **size}, "flags": flags,
            "simulate": sim, "runs": runs, "scheduler_noop": overhead, "extrapolation": extrapolation,
            "extrapolation_rests_on": (
                "independent tiles; the tile times measured on 1 worker here, scheduled longest first; remote "
                "cores as fast as this machine's; ingest serial on the client at the measured rate; every shard "
                f"shipped once at {args.network_mb_s:g} MB/s (assumed); scheduler overhead per task as measured "
                "with no-op tasks; assembly time as measured"),
            "requirement_samples": ">= 1e8 labelled samples (full size only)", "load_average": load,
            "samples_ok": base["samples"] >= 1e8}
    md = [f"# Tiled builds at scale{' (quick: not a measurement)' if q else ''}", "",
          f"Warehouse {size['width']:g} x {size['height']:g} m, {size['scans']} scans x {size['beams']} beams, "
          f"range {size['max_range']:g} m: **{base['samples']:,} labelled samples**"
          f"{'' if base['samples'] >= 1e8 else ' (below the 1e8 of the full benchmark)'}; tiles of {tile:g} m, "
          f"{base['tiles']} tiles, {base['hinges']:,} hinges, {min(base['tile_steps'])}-{max(base['tile_steps'])} steps "
          f"per tile ({'auto' if 'train.iterations' not in flags else '--iterations'}). "
          f"Simulation {sim['seconds']:.0f} s, peak {sim['peak_mb']:.0f} MB (streamed). Machine: "
          f"{data['machine']['cpu']}, {data['machine']['cores']} cores, shared: load average (1 / 5 / 15 min) "
          + "; ".join(f"{k} {v[0]:.2f} / {v[1]:.2f} / {v[2]:.2f}" for k, v in load.items()) + ".", ""]
    md += c.markdown_table(
        ["workers", "build s", "ingest s", "tiles s", "samples/s (build)", "samples/s (ingest)", "speed-up tiles",
         "speed-up build", "client peak MB", "worker peak MB (max)", "overhead s/task"],
        [[r["workers"], f"{r['seconds']:.1f}", f"{r['ingest_seconds']:.1f}", f"{r['train_seconds']:.1f}",
          f"{r['samples_per_second']:,.0f}", f"{r['ingest_samples_per_second']:,.0f}", f"{r['speedup_train']:.2f}",
          f"{r['speedup_build']:.2f}", f"{r['client_peak_mb']:.0f}", f"{max(r['worker_peak_mb']):.0f}",
          f"{r['overhead_per_task']:.3f}"] for r in runs])
    md += ["", f"Per-tile training time (1 worker): min {spread[0]:.2f} s, median {statistics.median(spread):.2f} s, "
               f"max {spread[-1]:.2f} s over {len(spread)} tiles; largest tile {base['largest_tile_samples']:,} samples. "
               f"Scheduler overhead with no-op tasks: {overhead['per_task'] * 1e3:.1f} ms per task "
               f"({overhead['tasks']} tasks on {overhead['workers']} workers).", "",
           f"Extrapolation to N machines of {args.workers_per_machine} workers (rests on: {data['extrapolation_rests_on']}):", ""]
    md += c.markdown_table(["machines", "workers", "build s", "speed-up"],
                           [[e["machines"], e["workers"], f"{e['seconds']:.0f}", f"{e['speedup']:.1f}"] for e in extrapolation])
    c.write_results(name, data, md)
    images = [
        charts.line_chart([("measured", [r["workers"] for r in runs], [r["speedup_train"] for r in runs]),
                      ("ideal", [r["workers"] for r in runs], [float(r["workers"]) for r in runs])],
                     title="tile phase speed-up", xlabel="workers", ylabel="speed-up"),
        charts.line_chart([("tile time", list(range(1, len(spread) + 1)), spread)], title="tile times, sorted (1 worker)",
                     xlabel="tile", ylabel="seconds"),
        charts.line_chart([("extrapolated", [e["machines"] for e in extrapolation], [e["seconds"] for e in extrapolation])],
                     title=f"build time vs machines ({args.workers_per_machine} workers each)", xlabel="machines",
                     ylabel="seconds", logx=True, logy=True),
    ]
    render.save_image(charts.side_by_side(images), c.RESULTS / f"{name}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

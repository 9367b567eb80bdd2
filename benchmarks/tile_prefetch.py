"""Should a tile's trainer prepare the next batch in a second thread inside a Dask worker?

    .venv/bin/python benchmarks/tile_prefetch.py [--steps 400] [--rounds 2] [--quick]

``Trainer.train`` prepares the next minibatch (points and neighbour pairs) in a helper thread while a
step runs, when the machine has two cores or more (12.6 ms a step against 17.3 without, untiled,
on this machine). A Dask worker of a tiled build runs one task per thread, one worker per core: the
helper thread then competes with the other workers for the cores. This script measures it on the two
largest tiles of Intel at ``--tile-size 15`` (the issue's bar set-up), ``--steps`` steps each, on an
embedded LocalCluster of two single-threaded workers:

- *pair*: both tiles at once, one per worker (every core busy, as in most of a build);
- *alone*: one tile on one worker while the other is idle (the tail of a build).

Each configuration runs ``--rounds`` times, with and without the helper thread alternating; the
tiles' posteriors must be identical either way (the helper prepares what the step would). Results:
benchmarks/results/tile_prefetch{,_quick}.{json,md}.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import _common as c


def fit_on_worker(shard: str, held: Any, settings: dict[str, Any], seed: int, region: Any, fraction: float,
                  prefetch: bool) -> dict[str, Any]:
    """On a worker: the tile's Samples from its shard, then ``fit_tile`` with or without the helper."""
    import numpy as np

    from abhm_cli.config import Settings
    from abhm_cli.distributed import fit_tile
    from abhm_cli.shards import read_shard, shard_samples

    samples = shard_samples(*read_shard(shard), np.asarray(held))
    started, cpu = time.monotonic(), time.process_time()
    arrays = fit_tile(samples, Settings.from_dict(settings), seed, tuple(region), fraction, prefetch=prefetch)
    seconds, cpu = time.monotonic() - started, time.process_time() - cpu
    return {"seconds": seconds, "cpu_seconds": cpu, "steps": int(arrays["steps"]), "samples": len(samples),
            "weights": arrays["weight_mean"].tobytes()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="20 steps, one round: checks the script")
    args = parser.parse_args()
    if c.intel_missing():
        return 0
    steps, rounds = (20, 1) if args.quick else (args.steps, args.rounds)
    load = os.getloadavg()

    import numpy as np
    from distributed import Client, LocalCluster

    from abhm_cli.config import parse_holdout, resolve_settings
    from abhm_cli.inputs import describe_inputs
    from abhm_cli.samples import holdout_blocks
    from abhm_cli.tiled_build import ingest, tile_margin
    from abhm_cli.tiles import TileGrid, tile_key, tile_seed

    settings = resolve_settings(None, c.intel_flags(**{"train.iterations": steps, "tiles.size": "15"}), environ={})
    with tempfile.TemporaryDirectory(prefix="abhm-prefetch-") as tmp:
        grid = TileGrid(15.0, tile_margin(settings))
        result = ingest(describe_inputs([c.INTEL]), settings, grid, Path(tmp) / "shards")
        fraction_spec = parse_holdout(settings.holdout.spec)
        assert fraction_spec is not None
        held = holdout_blocks(result.scans, fraction_spec[0], fraction_spec[1], settings.train.seed)
        keep = ~np.isin(result.scans, held)
        fraction = float(result.scan_occupied[keep].sum() / result.scan_samples[keep].sum())
        largest = sorted(result.counts, key=lambda k: -result.counts[k].samples)[:2]
        tasks = [(str(Path(tmp) / "shards" / f"{tile_key(k)}.shard"), held, settings.to_dict(),
                  tile_seed(0, k), grid.region(k), fraction) for k in largest]
        rows: list[dict[str, Any]] = []
        weights: dict[tuple[str, int], set[bytes]] = {}
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            client.run(lambda: __import__("abhm_cli.train"))
            workers = sorted(client.scheduler_info()["workers"])
            for r in range(rounds):
                for prefetch in ((False, True) if r % 2 == 0 else (True, False)):
                    for mode in ("pair", "alone"):
                        chosen = tasks if mode == "pair" else tasks[:1]
                        started = time.monotonic()
                        futures = [client.submit(fit_on_worker, *t, prefetch, workers=[workers[i]], pure=False)
                                   for i, t in enumerate(chosen)]
                        out = client.gather(futures)
                        wall = time.monotonic() - started
                        for i, o in enumerate(out):
                            weights.setdefault((mode, i), set()).add(o.pop("weights"))
                            rows.append({"round": r, "prefetch": prefetch, "mode": mode, "tile": tile_key(largest[i]),
                                         "wall": wall, "load": os.getloadavg()[0], **o,
                                         "ms_per_step": 1000 * o["seconds"] / max(o["steps"], 1),
                                         "cpu_ms_per_step": 1000 * o["cpu_seconds"] / max(o["steps"], 1)})
                        print(f"round {r} {mode:5s} prefetch={prefetch!s:5s} wall {wall:6.1f} s  " +
                              "  ".join(f"{o['seconds']:.1f} s ({1000 * o['seconds'] / o['steps']:.1f} ms/step, "
                                        f"CPU {1000 * o['cpu_seconds'] / o['steps']:.1f})" for o in out)
                              + f"  load {os.getloadavg()[0]:.2f}", flush=True)
    identical = all(len(v) == 1 for v in weights.values())
    summary: dict[str, Any] = {}
    for mode in ("pair", "alone"):
        for prefetch in (False, True):
            chosen = [row for row in rows if row["mode"] == mode and row["prefetch"] == prefetch]
            label = f"{mode}_{'helper' if prefetch else 'no_helper'}"
            summary[f"{label}_ms_per_step"] = statistics.median(row["ms_per_step"] for row in chosen)
            summary[f"{label}_ms_per_step_min"] = min(row["ms_per_step"] for row in chosen)
            summary[f"{label}_cpu_ms_per_step"] = statistics.median(row["cpu_ms_per_step"] for row in chosen)
    data = {"machine": c.machine(), "load_average_at_start": load, "steps": steps, "rounds": rounds,
            "tiles": [tile_key(k) for k in largest], "samples": [result.counts[k].samples for k in largest],
            "rows": rows, "summary": summary, "identical_with_and_without_helper": identical}
    name = "tile_prefetch_quick" if args.quick else "tile_prefetch"
    lines = [f"# Helper thread for the next batch inside a Dask worker{' (quick: not a measurement)' if args.quick else ''}",
             "", f"Intel, `--tile-size 15`, the two largest tiles ({', '.join(data['tiles'])}; "
             f"{', '.join(str(s) for s in data['samples'])} samples with margins, before the hold-out), {steps} steps "
             f"each, LocalCluster of 2 single-threaded workers, {rounds} rounds alternating. Machine: "
             f"{data['machine']['cpu']}, {data['machine']['cores']} cores (shared; load average "
             f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the start).", "",
             "Wall ms per step: median (best) over the rounds and tiles; CPU ms per step: the worker process's "
             "CPU time (both threads) per step, median.", "",
             "| mode | wall ms/step, no helper | wall ms/step, helper | CPU ms/step, no helper | CPU ms/step, helper |",
             "|---|---|---|---|---|"]
    for mode, text in (("pair", "both tiles at once (every core busy)"), ("alone", "one tile, the other worker idle")):
        a, b = f"{mode}_no_helper", f"{mode}_helper"
        lines.append(f"| {text} | {summary[a + '_ms_per_step']:.1f} ({summary[a + '_ms_per_step_min']:.1f}) | "
                     f"{summary[b + '_ms_per_step']:.1f} ({summary[b + '_ms_per_step_min']:.1f}) | "
                     f"{summary[a + '_cpu_ms_per_step']:.1f} | {summary[b + '_cpu_ms_per_step']:.1f} |")
    lines += ["", f"Posteriors identical with and without the helper: {identical}."]
    c.write_results(name, data, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

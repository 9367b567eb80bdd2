"""Unknown space in the published map: the bar of issue 12 on simulated worlds.

    .venv/bin/python benchmarks/unknown_space.py                         # rooms, 3000 and 200 steps; clutter
    .venv/bin/python benchmarks/unknown_space.py --quick                 # smoke test (tiny training)
    .venv/bin/python benchmarks/unknown_space.py --world corridors:0:3000

For each world (simulated, 300 scans, default settings otherwise) a model is built and its map at
0.05 m is scored against the simulator's ground truth, on the cells ``predict`` rasters by default
(the data bounds), aligned to the truth's cells, as ``abhm evaluate --ground-truth`` does:

- unknown_far: the share of cells more than 0.5 m from every cell the lidar observed that read
  unknown (bar: >= 0.95);
- free_clear: the share of observed free cells more than 0.15 m from a wall that read free (bar: >= 0.90).

Every variant of the publishing rule is scored on the same model: the defaults (observation record
and variance test), the record alone, the variance test alone (what a model without a record gets),
no test (abhm before the record: unknown only when p happened to fall between the thresholds), and
the old free threshold 0.196. Also the predictive variance's median in unobserved and observed
cells, and the time and size of the observation record. Writes
benchmarks/results/unknown_space.{json,md}.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from _common import QUICK_TRAIN, fmt, machine, markdown_table, workspace, write_results

from abhm_cli import inputs, map_evaluation, model_file, pipeline
from abhm_cli.config import resolve_settings
from abhm_cli.formats.ground_truth import load_ground_truth
from abhm_cli.observation import observe_samples
from abhm_cli.predict import raster_tiles
from abhm_cli.publish import MapRule
from abhm_cli.samples import SampleStats
from abhm_cli.simulate import SimulationSettings

DEFAULT_WORLDS = ["rooms:0:3000", "rooms:0:200", "clutter:1:3000"]
RESOLUTION = 0.05


def variants(default: MapRule) -> dict[str, tuple[MapRule, bool]]:
    """name -> (rule, use the observation record)."""
    return {
        "default (record + variance)": (default, True),
        "record only": (replace(default, max_variance=None), True),
        "variance only (no record)": (default, False),
        "no test (before the record)": (replace(default, max_variance=None), False),
        "default, free_thresh 0.196": (replace(default, free_thresh=0.196), True),
    }


def run_world(spec: str, work: Path, quick: bool) -> dict[str, Any]:
    world, seed, steps = spec.split(":")
    log = work / f"{world}{seed}.log"
    pipeline.simulate_log(log, SimulationSettings(world=world, seed=int(seed), scans=300), force=True)
    flags = {"train.iterations": int(steps)} if not quick else dict(QUICK_TRAIN)
    settings = resolve_settings(None, flags, environ={})
    out = work / f"{world}{seed}_{steps}"
    started = time.monotonic()
    result = pipeline.build([log], out, settings, force=True)
    build_seconds = time.monotonic() - started
    loaded = model_file.open_model(result.model_path)

    started = time.monotonic()
    files = inputs.describe_inputs([log])
    samples = inputs.load_samples(files, settings, SampleStats())
    read_seconds = time.monotonic() - started
    started = time.monotonic()
    record = observe_samples(samples, settings.observation.resolution)
    record_seconds = time.monotonic() - started

    truth = load_ground_truth(pipeline.truth_path_for(log))
    raster = map_evaluation.map_raster(loaded.meta.raster_bounds, RESOLUTION, truth)
    p = np.empty(raster.shape, dtype=np.float32)
    var = np.empty(raster.shape, dtype=np.float32)
    for rows, tile_p, tile_v in raster_tiles(loaded.model, raster):
        p[rows], var[rows] = tile_p, tile_v
    fractions = loaded.observation.fractions(raster)
    scorer = map_evaluation.MapScorer(raster, None, truth)
    rows: dict[str, Any] = {}
    for name, (rule, with_record) in variants(MapRule.from_settings(settings.map)).items():
        scorer.rule = rule
        published = rule.publish(p, var, fractions if with_record else None)
        rows[name] = scorer.score(published)
    observed = scorer.truth_observed
    inside = scorer.truth_inside
    return {
        "world": world, "seed": int(seed), "steps": int(steps) if not quick else QUICK_TRAIN["train.iterations"],
        "raster": list(raster.shape), "build_seconds": round(build_seconds, 1),
        "record": {**loaded.meta.to_dict()["observation"], "seconds": round(record_seconds, 3), "read_seconds": round(read_seconds, 3),
                   "bytes": record.nbytes()},
        "variance_median_unobserved": float(np.median(var[inside & ~observed])),
        "variance_median_observed": float(np.median(var[observed])),
        "variants": rows,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", action="append", help="WORLD:SEED:STEPS (repeatable); default: "
                        + ", ".join(DEFAULT_WORLDS))
    parser.add_argument("--quick", action="store_true", help="tiny training: checks that the script runs")
    parser.add_argument("--keep", type=Path, help="keep the logs and models here")
    args = parser.parse_args()
    worlds = args.world or DEFAULT_WORLDS
    with workspace(args.keep) as work:
        runs = [run_world(spec, work, args.quick) for spec in worlds]
    lines = ["# Unknown space in the published map (issue 12)", "",
             "Simulated worlds (300 scans), default settings but the steps; the map at 0.05 m on the data bounds, "
             "aligned to the truth's cells, scored against the ground truth. unknown_far: share of the cells more "
             "than 0.5 m from everything the lidar observed that read unknown (bar >= 0.95); free_clear: share of "
             "the observed free cells more than 0.15 m from a wall that read free (bar >= 0.90).", ""]
    if args.quick:
        lines += ["**--quick: a smoke test, not a measurement.**", ""]
    for run in runs:
        rec = run["record"]
        lines += [f"## {run['world']} seed {run['seed']}, {run['steps']} steps",  "",
                  f"- raster {run['raster'][1]} x {run['raster'][0]} cells; build {run['build_seconds']} s",
                  f"- observation record: {rec['cells']:,} cells of {rec['resolution']:g} m in {rec['runs']:,} runs "
                  f"({rec['bytes']:,} bytes), computed in {rec['seconds']:.2f} s (reading the log: "
                  f"{rec['read_seconds']:.2f} s)",
                  f"- predictive variance, median: {run['variance_median_unobserved']:.4g} in unobserved cells, "
                  f"{run['variance_median_observed']:.4g} in observed ones", ""]
        table = [[name, fmt(m["unknown_far"]), fmt(m["free_clear"]), m["free_cells"], m["occupied_cells"],
                  m["unknown_cells"], fmt(m["iou"]), f"{m['doors_passable']} of {m['doors']}"]
                 for name, m in run["variants"].items()]
        lines += markdown_table(["rule", "unknown_far", "free_clear", "free", "occupied", "unknown", "IoU",
                                 "doors passable"], table) + [""]
    write_results("unknown_space" + ("_quick" if args.quick else ""), {"machine": machine(), "runs": runs}, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Default settings on other buildings: ABHM vs the baselines on simulated buildings, held out by blocks.

    .venv/bin/python benchmarks/buildings.py                    # 3 worlds x 2 seeds, + a dynamic one
    .venv/bin/python benchmarks/buildings.py --quick            # smoke test (tiny training)
    .venv/bin/python benchmarks/buildings.py --baselines ogm,hm,bhm

The Intel log is the only real building we ship, and defaults must not be tuned to it. This runs
the *default* settings (nothing overridden but the hold-out split) on buildings the project's
simulator makes: rooms, corridors and clutter worlds with different seeds, and one world with moving
objects (like the paper's dynamic dataset). Each log is split like Intel (10 % of the scans in
blocks of 40, seed 0) and every method is scored on the same held-out test points (Ramos & Ott
rule). Then ABHM and the occupancy grid (OGM, 0.1 m) are scored against the simulator's ground truth
(`evaluate --ground-truth`): MNLL and AUC on points drawn in the observed cells, the occupied-cell IoU
at 0.05 m and the doors each leaves passable for a 0.4 m robot (GUIDE §8; formats/reports.md).
Writes benchmarks/results/buildings.{json,md}.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from _common import (QUICK_TRAIN, REPO, fmt, machine, markdown_table, result_name, workspace,
                     write_results)

WORLDS = [("rooms", 1, 0), ("rooms", 2, 0), ("corridors", 1, 0), ("corridors", 2, 0),
          ("clutter", 1, 0), ("clutter", 2, 0), ("rooms", 3, 4)]  # (world, seed, moving objects)


def simulate(path: Path, world: str, seed: int, moving: int, scans: int) -> None:
    command = [sys.executable, "-m", "abhm_cli", "simulate", "-o", str(path), "--world", world,
               "--seed", str(seed), "--scans", str(scans), "--moving-objects", str(moving), "--force"]
    subprocess.run(command, check=True, cwd=REPO, capture_output=True)


def run_world(log: Path, out: Path, baselines: list[str], quick: bool) -> dict[str, Any]:
    from abhm_cli.config import resolve_settings
    from abhm_cli.evaluate import EvaluateOptions, evaluate
    from abhm_cli.model_file import open_model
    from abhm_cli.pipeline import build

    flags: dict[str, Any] = {"holdout.spec": "blocks:0.1:40", "train.seed": 0}
    if quick:
        flags.update(QUICK_TRAIN)
    settings = resolve_settings(None, flags, environ={})
    started = time.monotonic()
    result = build([log], out / "model", settings, force=True)
    seconds = time.monotonic() - started
    report = evaluate(open_model(result.model_path), [log], out / "report",
                      options=EvaluateOptions(seed=0, baselines=baselines), force=True)
    methods = {}
    for row in report.data["results"]:
        methods[row["method"]] = {k: row[k] for k in ("auc", "mnll", "ece", "build_seconds")}
        methods[row["method"]].update(row.get("map", {}))
    methods["ABHM"]["build_seconds"] = seconds
    truth = evaluate(open_model(result.model_path), [], out / "truth_report", ground_truth=truth_path(log),
                     options=EvaluateOptions(seed=0, baselines=["ogm"]), force=True)
    against_truth = {row["method"]: {"auc": row["auc"], "mnll": row["mnll"], **row["map"]}
                     for row in truth.data["results"]}
    return {"samples": result.samples, "hinges": result.hinges, "test_points": report.data["test_points"]["count"],
            "methods": methods, "truth": against_truth, "doors": truth.data["map"]["truth"]["doors"]}


def truth_path(log: Path) -> Path:
    from abhm_cli.pipeline import truth_path_for

    return truth_path_for(log)


def walls(figures: dict[str, Any]) -> str:
    if "wall_precision" not in figures:
        return ""
    return (f"{fmt(figures['wall_precision'], 3)} / {fmt(figures['wall_recall'], 3)} / "
            f"{fmt(figures['area_ratio'], 1)}x")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny training: checks the script works")
    parser.add_argument("--baselines", default="ogm,hm,bhm")
    parser.add_argument("--scans", type=int, default=600, help="scans per simulated log")
    parser.add_argument("--name")
    args = parser.parse_args()
    baselines = [b for b in args.baselines.split(",") if b]
    worlds = WORLDS[:2] if args.quick else WORLDS
    rows: list[dict[str, Any]] = []
    with workspace() as tmp:
        for world, seed, moving in worlds:
            log = tmp / f"{world}_{seed}_{moving}.log"
            simulate(log, world, seed, moving, 120 if args.quick else args.scans)
            data = run_world(log, tmp / log.stem, baselines, args.quick)
            rows.append({"world": world, "seed": seed, "moving_objects": moving, **data})
            best = {m: v["auc"] for m, v in data["methods"].items()}
            print(f"{world:9s} seed {seed} moving {moving}: " + ", ".join(f"{m} AUC {a:.4f}" for m, a in best.items()),
                  flush=True)
    names = list(rows[0]["methods"])
    wins = {m: sum(r["methods"]["ABHM"]["auc"] > r["methods"][m]["auc"] and
                   r["methods"]["ABHM"]["mnll"] < r["methods"][m]["mnll"] for r in rows) for m in names[1:]}
    headers = ["world", "seed", "moving", "samples", "hinges"] + [f"{m} AUC / MNLL" for m in names]
    table = [[r["world"], r["seed"], r["moving_objects"], r["samples"], r["hinges"]]
             + [f"{fmt(r['methods'][m]['auc'])} / {fmt(r['methods'][m]['mnll'])}" for m in names] for r in rows]
    wall_headers = ["world", "seed", "moving"] + [f"{m} wall precision / recall / area" for m in names]
    wall_table = [[r["world"], r["seed"], r["moving_objects"]] + [walls(r["methods"][m]) for m in names] for r in rows]
    truth_headers = ["world", "seed", "moving", "doors"] + [f"{m} {k}" for m in ("ABHM", "OGM")
                                                           for k in ("MNLL", "IoU", "doors passable")]
    truth_table = [[r["world"], r["seed"], r["moving_objects"], r["doors"]]
                   + [cell for m in ("ABHM", "OGM") for cell in (fmt(r["truth"][m]["mnll"]), fmt(r["truth"][m]["iou"]),
                                                                 r["truth"][m].get("doors_passable", ""))]
                   for r in rows]
    truth_wins = {
        "mnll_and_iou": sum(r["truth"]["ABHM"]["mnll"] < r["truth"]["OGM"]["mnll"]
                            and r["truth"]["ABHM"]["iou"] > r["truth"]["OGM"]["iou"] for r in rows),
        "doors_at_least_grid": sum(r["truth"]["ABHM"].get("doors_passable", 0) >= r["truth"]["OGM"].get("doors_passable", 0)
                                   for r in rows),
    }
    md = [f"# Default settings on simulated buildings ({result_name(args, 'buildings')})", "",
          "Default settings, held out by blocks (10 % in blocks of 40, seed 0), Ramos & Ott test points.", "",
          *markdown_table(headers, table), "",
          "ABHM ahead on both AUC and MNLL: " + ", ".join(f"vs {m} in {w} of {len(rows)} buildings" for m, w in wins.items()),
          "", "Walls at 0.05 m against a counting grid of the training scans (GUIDE §8):", "",
          *markdown_table(wall_headers, wall_table), "",
          "Against the ground truth (`evaluate --ground-truth`: 200,000 points in observed cells, IoU of occupied "
          "cells at 0.05 m over observed cells, doors passable for a 0.4 m robot on the nav2 trinary map):", "",
          *markdown_table(truth_headers, truth_table), "",
          f"ABHM ahead of the grid on both ground-truth MNLL and IoU in {truth_wins['mnll_and_iou']} of {len(rows)} "
          f"buildings; leaves at least as many doors passable in {truth_wins['doors_at_least_grid']} of {len(rows)}.",
          "", f"Machine: {machine()}"]
    write_results(result_name(args, "buildings"), {"machine": machine(), "rows": rows, "wins": wins,
                                                   "truth_wins": truth_wins}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

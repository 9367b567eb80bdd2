"""Issue 10's two calibration bars against each other: Intel's held-out ECE and the simulator's ground truth.

    .venv/bin/python benchmarks/calibration_frontier.py
    .venv/bin/python benchmarks/calibration_frontier.py --quick     # smoke test (tiny training)

Issue 10 asks for a held-out ECE on Intel no worse than 275558b's (0.0064 on split seed 0) and a
ground-truth MNLL below the occupancy grid's in every simulated world. Both score p near walls, from
opposite sides. The held-out (Ramos & Ott) test points put no free point within 0.1 m of its beam's
hit, so there p is scored on hits only and wants to be high; the ground truth labels that band free
(it is in front of the surface) and wants p low. How far p stays high in front of a wall follows the
free evidence there: how close to the hit free samples reach (``samples.hit_margin``) and how many
there are (``samples.free_per_metre``).

Each configuration below is trained once on Intel (held out by blocks, split seed 0) and on the
simulated rooms and corridors worlds of seed 1 (500 scans, held out the same way, as
benchmarks/buildings.py has them), then scored with the mean-field predictive variance and with the
overlap-corrected one (``model/abhm.py``; the mean field by replacing ``overlap_corrected`` in this
process), and, for ``free_per_metre`` above the protocol's 0.5, also with the logit moved by
log(free_per_metre / 0.5): the odds read back at 0.5 free samples a metre, the density the held-out
test points have. Then, giving up the ground truth, hit margins alone on Intel's three split seeds
(corrected variance) against 275558b's ECE on each. Writes
benchmarks/results/calibration_frontier.{json,md}.
Needs ../shared/data/intel/intel.gfs.log (development checkouts only); exits 0 with a note if absent.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from _common import INTEL, QUICK_TRAIN, fmt, intel_flags, intel_missing, machine, markdown_table, \
    workspace, write_results
from buildings import simulate

import abhm_cli.model.abhm as abhm_module
from abhm_cli.config import resolve_settings
from abhm_cli.evaluate import EvaluateOptions, evaluate
from abhm_cli.model_file import open_model
from abhm_cli.pipeline import build, truth_path_for

CONFIGS: list[dict[str, Any]] = [
    {},                                                            # today's defaults (hit_margin 0)
    {"samples.hit_margin": 0.05},                                  # the previous default
    {"samples.hit_margin": 0.1},                                   # the held-out test points' own margin
    {"samples.hit_margin": 0.15},                                  # the best Intel ECE of a hit margin alone
    {"samples.free_per_metre": 1.0},
    {"samples.free_per_metre": 1.0, "samples.hit_margin": 0.1},
]
WORLDS = [("rooms", 1), ("corridors", 1)]
PROTOCOL_FREE_PER_METRE = 0.5
BASELINE_ECE = 0.0064  # 275558b, Intel held-out split seed 0 (make bench)
BASELINE_ECE_BY_SEED = {0: 0.0064, 1: 0.0098, 2: 0.0451}  # 275558b, split seeds 0-2 (intel_quality.md)
MARGINS_BY_SEED = (0.0, 0.1, 0.15, 0.2)  # hit margins trained on every split seed, Intel only


@contextmanager
def variance(mode: str) -> Iterator[None]:
    """``corrected``: the model as it is; ``mean-field``: the kernels' variance summed as the mean field has it."""
    original = abhm_module.overlap_corrected
    if mode == "mean-field":
        abhm_module.overlap_corrected = lambda var, *_: var  # type: ignore[assignment]
    try:
        yield
    finally:
        abhm_module.overlap_corrected = original


def shifted(path: Path, shift: float) -> Any:
    loaded = open_model(path)
    with torch.no_grad():
        loaded.model.bias_mean.add_(shift)
    return loaded


def score(models: dict[str, Path], logs: dict[str, Path], shift: float, mode: str, work: Path) -> dict[str, Any]:
    with variance(mode):
        row = evaluate(shifted(models["intel"], shift), [INTEL], work / "intel_report",
                       options=EvaluateOptions(seed=0), force=True).data["results"][0]
        out: dict[str, Any] = {"intel": {k: row[k] for k in ("auc", "mnll", "ece")} | {
            k: row["map"][k] for k in ("wall_precision", "wall_recall")}}
        for name, log in logs.items():
            report = evaluate(shifted(models[name], shift), [], work / f"{name}_truth",
                              ground_truth=truth_path_for(log), options=EvaluateOptions(seed=0, baselines=["ogm"]),
                              force=True).data
            rows = {r["method"]: r for r in report["results"]}
            out[name] = {"mnll": rows["ABHM"]["mnll"], "iou": rows["ABHM"]["map"]["iou"],
                         "doors_passable": rows["ABHM"]["map"].get("doors_passable"),
                         "grid_mnll": rows["OGM"]["mnll"], "grid_iou": rows["OGM"]["map"]["iou"],
                         "grid_doors_passable": rows["OGM"]["map"].get("doors_passable")}
    return out


def beats_grid(row: dict[str, Any]) -> bool:
    return all(row[f"{w}{s}"]["mnll"] < row[f"{w}{s}"]["grid_mnll"] for w, s in WORLDS)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny training: checks the script works")
    parser.add_argument("--name", default="calibration_frontier")
    args = parser.parse_args()
    if intel_missing():
        return 0
    quick = QUICK_TRAIN if args.quick else {}
    rows = []
    with workspace() as work:
        logs = {}
        for world, seed in WORLDS:
            logs[f"{world}{seed}"] = log = work / f"{world}{seed}.csv"
            simulate(log, world, seed, moving=0, scans=500)
        for i, config in enumerate(CONFIGS):
            models = {"intel": build([INTEL], work / f"c{i}_intel", resolve_settings(
                None, intel_flags(**config, **quick, **{"train.seed": 0}), environ={}), force=True).model_path}
            for name, log in logs.items():
                flags = {"holdout.spec": "blocks:0.1:40", "train.seed": 0, **config, **quick}
                models[name] = build([log], work / f"c{i}_{name}", resolve_settings(None, flags, environ={}),
                                     force=True).model_path
            density = float(config.get("samples.free_per_metre", PROTOCOL_FREE_PER_METRE))
            shifts = [0.0]
            if density != PROTOCOL_FREE_PER_METRE:
                shifts.append(math.log(density / PROTOCOL_FREE_PER_METRE))
            for shift in shifts:
                for mode in ("mean-field", "corrected"):
                    result = score(models, logs, shift, mode, work / f"c{i}")
                    rows.append({"config": config, "shift": shift, "variance": mode, **result})
                    print(f"{config or 'defaults'} shift {shift:.3f} {mode}: {result}", flush=True)
        by_seed = []
        for margin in MARGINS_BY_SEED:
            for seed in BASELINE_ECE_BY_SEED:
                flags = intel_flags(**{"samples.hit_margin": margin, **quick, "train.seed": seed})
                model = build([INTEL], work / f"m{margin:g}_s{seed}", resolve_settings(None, flags, environ={}),
                              force=True).model_path
                row = evaluate(open_model(model), [INTEL], work / "seed_report", options=EvaluateOptions(seed=0),
                               force=True).data["results"][0]
                by_seed.append({"hit_margin": margin, "split_seed": seed,
                                **{k: row[k] for k in ("auc", "mnll", "ece")},
                                **{k: row["map"][k] for k in ("wall_precision", "wall_recall")}})
                print(f"hit_margin {margin:g} split seed {seed}: {by_seed[-1]}", flush=True)
    seed_rows = [[fmt(m, 2), *[f"{fmt(r['ece'])} ({fmt(BASELINE_ECE_BY_SEED[r['split_seed']])})"
                               for r in by_seed if r["hit_margin"] == m]] for m in MARGINS_BY_SEED]
    met = [m for m in MARGINS_BY_SEED
           if all(r["ece"] <= BASELINE_ECE_BY_SEED[r["split_seed"]] for r in by_seed if r["hit_margin"] == m)]
    table = []
    for r in rows:
        settings = ", ".join(f"{k.split('.')[-1]} {v:g}" for k, v in r["config"].items()) or "defaults"
        intel = r["intel"]
        table.append([settings, r["variance"], fmt(r["shift"], 3), fmt(intel["ece"]), fmt(intel["auc"]),
                      fmt(intel["mnll"]), f"{fmt(intel['wall_precision'], 3)} / {fmt(intel['wall_recall'], 3)}",
                      *[f"{fmt(r[n]['mnll'])} ({fmt(r[n]['grid_mnll'])})" for n in logs],
                      *[f"{r[n]['doors_passable']} ({r[n]['grid_doors_passable']})" for n in logs]])
    lines = [
        "# Held-out ECE against ground-truth MNLL (calibration_frontier)", "",
        "Intel held out by blocks (10 % in blocks of 40, split seed 0; 275558b: ECE 0.0064, AUC 0.9876, MNLL "
        "0.1332); simulated rooms and corridors, seed 1, 500 scans, held out the same way, scored against their "
        "ground truth (the grid's figure in brackets). Each row: one training, scored with the mean-field or the "
        "corrected predictive variance, the logit shifted by the given amount (log(free_per_metre / 0.5)).", "",
        *markdown_table(["settings", "variance", "logit shift", "Intel ECE", "Intel AUC", "Intel MNLL",
                         "Intel wall precision / recall", *[f"{n} GT MNLL (grid)" for n in logs],
                         *[f"{n} doors (grid)" for n in logs]], table), "",
        f"Rows with an Intel ECE at or below 275558b's 0.0064: {sum(r['intel']['ece'] <= BASELINE_ECE for r in rows)}; "
        f"with a ground-truth MNLL below the grid's in both worlds: {sum(beats_grid(r) for r in rows)}; with both: "
        f"{sum(r['intel']['ece'] <= BASELINE_ECE and beats_grid(r) for r in rows)} of {len(rows)}.", "",
        "Hit margins alone on Intel's three split seeds (corrected variance), ECE (275558b's in brackets):", "",
        *markdown_table(["hit margin m", *[f"split seed {s}" for s in BASELINE_ECE_BY_SEED]], seed_rows), "",
        f"Hit margins at or below 275558b's ECE on every split seed: {', '.join(f'{m:g}' for m in met) or 'none'}.",
        "",
        f"Machine: {machine()}",
    ]
    write_results(args.name, {"machine": machine(), "rows": rows, "hit_margin_by_seed": by_seed}, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Intel Research Lab benchmark: ABHM vs occupancy grid, Hilbert maps and BHM on the held-out-blocks split.

    .venv/bin/python benchmarks/intel_quality.py [--iterations N] [--hinge-spacing S] [--set KEY=VALUE]
    .venv/bin/python benchmarks/intel_quality.py --baselines ogm        # quicker: the grid only
    .venv/bin/python benchmarks/intel_quality.py --against none          # without the side-by-side run

Builds with default settings and `--holdout blocks:0.1:40 --seed 0`, evaluates every method on the
same held-out test points (GUIDE §5; evaluate seed 0), the paper's Table 3 layout, with ABHM's
reliability table, and scores every method's map at 0.05 m against a counting grid of the training
scans (GUIDE §8: wall precision, recall and occupied-area ratio; the grid is the reference).
Then, side by side in the same run (`--against REV`, default 275558b, the code before the 4x
speed-up of issue 9; `git archive` of its abhm_cli/ into a temporary folder): a default build of
that revision and of this tree, each in a fresh process, alternating, for each split seed of
`--seeds` (default 0,1,2: the held-out blocks differ, so one split's figure moves by more than the
margins between methods), with AUC / MNLL / ECE, build time and the speed-up.
Writes benchmarks/results/NAME.{json,md} (default NAME intel_quality).
Needs ../shared/data/intel/intel.gfs.log (development checkouts only); exits 0 with a note if absent.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from _common import INTEL, INTEL_PROTOCOL, checkout, fmt, intel_flags, intel_missing, machine, markdown_table, \
    parse_sets, run_in_child, workspace, write_results

PAPER = {"auc": 0.994, "mnll": 0.093, "hinges": 7200, "points": 300_000, "minutes": 10, "gpu": "GTX 1080 Ti"}


def walls(row: dict[str, Any]) -> list[str]:
    figures = row.get("map", {})
    return [fmt(figures.get("occupied_cells")), fmt(figures.get("wall_precision"), 3),
            fmt(figures.get("wall_recall"), 3), fmt(figures.get("area_ratio"), 2)]


def side_by_side(revision: str, seeds: list[int], flags: dict[str, Any], tmp: Path) -> list[dict[str, Any]]:
    """Default builds of ``revision`` and of this tree per seed, each in a fresh process, alternating."""
    code = checkout(revision, tmp / "baseline_code")
    runs = []
    for i, seed in enumerate(seeds):
        row: dict[str, Any] = {"seed": seed}
        order = [("baseline", code), ("current", None)]
        for name, where in (order if i % 2 == 0 else order[::-1]):
            spec = {"logs": [str(INTEL)], "flags": {**flags, "train.seed": seed}, "out": str(tmp / f"{name}{seed}"),
                    "test": "held-out"}
            row[name] = run_in_child("_common", "build_task", spec, code=where)
        row["speedup"] = row["baseline"]["build_seconds"] / row["current"]["build_seconds"]
        runs.append(row)
        print(f"seed {seed}: baseline {row['baseline']['build_seconds']:.1f} s AUC {row['baseline']['auc']:.4f} "
              f"MNLL {row['baseline']['mnll']:.4f}; current {row['current']['build_seconds']:.1f} s "
              f"AUC {row['current']['auc']:.4f} MNLL {row['current']['mnll']:.4f}; x{row['speedup']:.2f}", flush=True)
    return runs


def side_by_side_lines(revision: str, runs: list[dict[str, Any]]) -> list[str]:
    rows = []
    for r in runs:
        b, c = r["baseline"], r["current"]
        rows.append([r["seed"], fmt(b["build_seconds"], 1), fmt(c["build_seconds"], 1), f"x{r['speedup']:.2f}",
                     f"{fmt(b['auc'])} / {fmt(c['auc'])}", f"{c['auc'] - b['auc']:+.4f}",
                     f"{fmt(b['mnll'])} / {fmt(c['mnll'])}", f"{c['mnll'] - b['mnll']:+.4f}",
                     f"{fmt(b['ece'])} / {fmt(c['ece'])}", f"{b['steps']} / {c['steps']}"])
    speedups = [r["speedup"] for r in runs]
    d_auc = [r["current"]["auc"] - r["baseline"]["auc"] for r in runs]
    d_mnll = [r["current"]["mnll"] - r["baseline"]["mnll"] for r in runs]
    return [
        f"## Against {revision}, side by side", "",
        "Default build (ingest, training, writing) of each revision in a fresh process, alternating, on the same "
        "machine in this run; each split seed scored on its own held-out blocks.", "",
        *markdown_table(["split seed", f"build s ({revision})", "build s (now)", "speed-up", "AUC then / now", "ΔAUC",
                         "MNLL then / now", "ΔMNLL", "ECE then / now", "steps then / now"], rows), "",
        f"Speed-up x{min(speedups):.2f} to x{max(speedups):.2f}; ΔAUC {min(d_auc):+.4f} to {max(d_auc):+.4f}, "
        f"ΔMNLL {min(d_mnll):+.4f} to {max(d_mnll):+.4f} over {len(runs)} split seeds.", "",
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int)
    parser.add_argument("--hinge-spacing", type=float)
    parser.add_argument("--baselines", default="ogm,hm,bhm")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any setting by its dotted name, e.g. samples.free_per_metre=0.5")
    parser.add_argument("--name", default="intel_quality")
    parser.add_argument("--against", default="275558b", help="revision to time side by side ('none': skip)")
    parser.add_argument("--seeds", default="0,1,2", help="split seeds of the side-by-side builds")
    args = parser.parse_args()
    if intel_missing():
        return 0
    from abhm_cli.config import resolve_settings
    from abhm_cli.evaluate import EvaluateOptions, evaluate
    from abhm_cli.model_file import open_model
    from abhm_cli.pipeline import build

    flags = intel_flags(**{"train.iterations": args.iterations, "model.hinge_spacing": args.hinge_spacing},
                        **parse_sets(args.set))
    settings = resolve_settings(None, flags, environ={})
    with workspace() as tmp:
        started = time.monotonic()
        result = build([INTEL], tmp / "model", settings)
        build_seconds = time.monotonic() - started
        baselines = [b for b in args.baselines.split(",") if b]
        started = time.monotonic()
        report = evaluate(open_model(result.model_path), [INTEL], tmp / "report",
                          options=EvaluateOptions(seed=0, baselines=baselines))
        evaluate_seconds = time.monotonic() - started
        against = [] if args.against == "none" else side_by_side(
            args.against, [int(v) for v in args.seeds.split(",")], flags, tmp)
    rows = report.data["results"]
    rows[0]["build_seconds"] = build_seconds
    abhm = rows[0]
    data: dict[str, Any] = {
        "dataset": INTEL.name, "protocol": INTEL_PROTOCOL, "settings": settings.to_dict(), "machine": machine(),
        "samples": result.samples, "train_samples": result.train_samples, "hinges": result.hinges,
        "held_out_scans": result.held_out_scans, "test_points": report.data["test_points"],
        "build_seconds": round(build_seconds, 1), "train_seconds": round(result.train.seconds, 1),
        "evaluate_seconds": round(evaluate_seconds, 1),
        "results": rows, "paper_abhm_intel": PAPER,
        "abhm_ahead_of_all": all(abhm["auc"] > r["auc"] and abhm["mnll"] < r["mnll"] for r in rows[1:]),
        "map": {k: v for k, v in report.data["map"].items() if k != "definitions"},
        "against": {"revision": args.against, "runs": against} if against else None,
    }
    table = [[r["method"], fmt(r["auc"]), fmt(r["mnll"]), fmt(r["ece"]), fmt(r["build_seconds"], 1), *walls(r)]
             for r in rows]
    table.append([f"paper ABHM ({PAPER['gpu']})", PAPER["auc"], PAPER["mnll"], "", f"~{PAPER['minutes'] * 60}",
                  "", "", "", ""])
    reference = report.data["map"]["reference"]
    reliability = [[f"{b['lo']:.1f}-{b['hi']:.1f}", b['count'], fmt(b['mean_predicted'], 3), fmt(b['observed_fraction'], 3)]
                   for b in abhm["reliability"]]
    md = [
        f"# Intel benchmark ({args.name})", "",
        f"Machine: {data['machine']['cpu']} ({data['machine']['cores']} cores), torch {data['machine']['torch']}.",
        f"Split: {INTEL_PROTOCOL}; {result.held_out_scans} held-out scans, "
        f"{data['test_points']['count']} test points.",
        f"ABHM: {result.hinges} hinges (spacing {settings.model.hinge_spacing} m), {result.train_samples} training "
        f"samples of {result.samples}, {result.train.steps} steps, free points "
        f"{settings.samples.free_per_metre} per metre.", "",
        *markdown_table(["method", "AUC", "MNLL", "ECE", "build s", "occupied cells", "wall precision",
                         "wall recall", "area ratio"], table), "",
        f"Walls: each map at {report.data['map']['resolution']:g} m over the model's data bounds against a counting "
        f"grid of the {reference['scans_used']} training scans ({reference['occupied_cells']} occupied cells; "
        f"GUIDE §8): precision = share of the map's occupied cells as published (known, p >= "
        f"{settings.map.occupied_thresh:g}; every method through the model's observation record) within 0.1 m of "
        f"a grid-occupied cell, "
        f"recall = share of grid-occupied cells within 0.05 m of the map's, area ratio = map / grid cells.", "",
        f"Distance to the paper's Intel figures: AUC {PAPER['auc'] - abhm['auc']:+.4f}, "
        f"MNLL {abhm['mnll'] - PAPER['mnll']:+.4f}. ABHM ahead of every baseline on AUC and MNLL: "
        f"{data['abhm_ahead_of_all']}.", "",
        "ABHM reliability (predicted vs observed occupancy by bin):", "",
        *markdown_table(["p bin", "points", "mean predicted", "observed"], reliability), "",
        *(side_by_side_lines(args.against, against) if against else []),
    ]
    write_results(args.name, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

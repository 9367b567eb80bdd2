"""Held-out test points against the ground truth on the same worlds: issue 10's ECE bar against its ground-truth bar.

    .venv/bin/python benchmarks/held_out_labels.py
    .venv/bin/python benchmarks/held_out_labels.py --quick     # smoke test (tiny training, two worlds)

Issue 10 asks both for a held-out ECE no worse than 275558b's (whose walls were 10x the grid's) and for
a ground-truth MNLL below the grid's in every simulated world. This benchmark scores both protocols on
the same worlds. Each world of benchmarks/buildings.py (500 scans) is built with the defaults, held out
by blocks as there, and its held-out test points (``evaluate`` on its own log: every hit of a held-out
scan, label 1, and free points uniform on [0, d - 0.1 m] of its beam, label 0) are split by the ground
truth's cell: occupied, the free cells touching an occupied one (the first free cell in front of a
surface, 0.05 m wide), and the other free cells. Three predictors are scored on those points (ECE,
MNLL) and on the ground truth's 200,000 points (MNLL, as ``evaluate --ground-truth``):

- ABHM, the default build;
- the ground truth itself (p 0.99 in its occupied cells, 0.01 in its free ones);
- the ground truth with every surface moved one cell (0.05 m) into free space;

between the two, the ground truth with its first free cells at p 0.01 ... 0.99; and, finer than a
cell, the ground truth with p 0.99 up to 0.01-0.05 m in front of every surface. Beside them, the
counting grid's ground-truth MNLL (the bar ABHM has to beat) and 275558b's Intel ECE (0.0064).

Range noise (0.01 m) puts about half of a surface's hits in the free cell in front of it, and the test
points never put a free point in the last 0.1 m of a beam, so the held-out labels there are almost all
1: the protocol scores a map calibrated when its walls are thicker than the truth's by the noise.
Writes benchmarks/results/held_out_labels.{json,md}. Needs no shared data.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from _common import QUICK_TRAIN, fmt, machine, markdown_table, workspace, write_results
from buildings import WORLDS, simulate

from abhm_cli.config import resolve_settings
from abhm_cli.evaluate import TEST_FREE_MARGIN, TEST_MAX_RANGE, EvaluateOptions, evaluate
from abhm_cli.formats.ground_truth import GroundTruth, load_ground_truth
from abhm_cli.inputs import describe_inputs, iter_scans
from abhm_cli.metrics import expected_calibration_error, mnll
from abhm_cli.model_file import LoadedModel, open_model
from abhm_cli.pipeline import build, truth_path_for
from abhm_cli.predict import predict_points
from abhm_cli.samples import evaluation_points

TRUTH_POINTS = 200_000      # evaluate's --ground-truth default
BASELINE_ECE = 0.0064      # 275558b, Intel held-out split seed 0 (make bench): issue 10's bar
SURE = 0.99                 # the oracles' p in the cells they call occupied (1 - SURE in the others)
BANDS = ("occupied", "first free cell", "other free")
FIRST_FREE_P = (0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99)  # the sweep: the truth, its first free cells at this p
SURFACE_BANDS = (0.01, 0.02, 0.03, 0.05)   # sub-cell oracles: p SURE up to this far (m) in front of a surface


def touching(occupied: np.ndarray) -> np.ndarray:
    """Free cells with an occupied one among their 8 neighbours."""
    padded = np.pad(occupied, 1)
    near = np.zeros_like(occupied)
    h, w = occupied.shape
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= padded[1 + dr : 1 + dr + h, 1 + dc : 1 + dc + w]
    return near & ~occupied


def surface_distance(truth: GroundTruth, xy: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Distance (m) from each point to the nearest occupied cell among its cell's 8 neighbours (as a
    square), 0 inside an occupied cell, inf where none is near."""
    h, w = truth.shape
    res, (ox, oy) = truth.resolution, truth.origin
    best = np.where(truth.occupied[rows, cols], 0.0, np.inf)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r, c = rows + dr, cols + dc
            ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
            occ = np.zeros(r.shape, bool)
            occ[ok] = truth.occupied[r[ok], c[ok]]
            x0, y0 = ox + c * res, oy + r * res
            gx = np.maximum(np.maximum(x0 - xy[:, 0], xy[:, 0] - (x0 + res)), 0.0)
            gy = np.maximum(np.maximum(y0 - xy[:, 1], xy[:, 1] - (y0 + res)), 0.0)
            best = np.where(occ, np.minimum(best, np.hypot(gx, gy)), best)
    return best


def cells(truth: GroundTruth, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows, cols, inside = truth.cell_index(xy)
    if not inside.all():
        raise SystemExit(f"{int((~inside).sum())} points fall outside the ground truth's raster")
    return rows, cols


def held_out_points(loaded: LoadedModel, log: Path) -> tuple[np.ndarray, np.ndarray]:
    """The held-out test points ``evaluate`` scores on the model's own log."""
    held = set(loaded.held_out_scans.tolist())
    scans = (s for s in iter_scans(describe_inputs([log]), loaded.settings) if s.index in held)
    points = evaluation_points(scans, 0, TEST_MAX_RANGE, TEST_FREE_MARGIN)
    return points.xy, points.occupied.astype(np.int64)


def run_world(log: Path, out: Path, quick: bool) -> dict[str, Any]:
    flags: dict[str, Any] = {"holdout.spec": "blocks:0.1:40", "train.seed": 0, **(QUICK_TRAIN if quick else {})}
    model = build([log], out, resolve_settings(None, flags, environ={}), force=True).model_path
    loaded = open_model(model)
    truth = load_ground_truth(truth_path_for(log))
    band_of = np.select([truth.occupied, touching(truth.occupied)], [0, 1], 2)

    held_xy, held_y = held_out_points(loaded, log)
    truth_xy, truth_labels = truth.sample_points(TRUTH_POINTS, 0, observed_only=True)
    truth_y = truth_labels.astype(np.int64)
    sets = [(held_xy, *cells(truth, held_xy)), (truth_xy, *cells(truth, truth_xy))]

    def scored(p_held: np.ndarray, p_truth: np.ndarray) -> dict[str, float]:
        return {"held_out_ece": expected_calibration_error(p_held, held_y), "held_out_mnll": mnll(p_held, held_y),
                "truth_mnll": mnll(p_truth, truth_y)}

    abhm = [predict_points(loaded.model, xy)[0] for xy, _, _ in sets]
    band = band_of[sets[0][1], sets[0][2]]
    bands = {}
    for k, name in enumerate(BANDS):
        inside = band == k
        bands[name] = {"points": int(inside.sum()), "share": float(inside.mean()),
                       "label_1": float(held_y[inside].mean()) if inside.any() else None,
                       "abhm_p": float(abhm[0][inside].mean()) if inside.any() else None}
    # p_first 0.01 is the ground truth itself, 0.99 the truth with its surfaces one cell thicker
    sweep = [{"p_first": p_first, **scored(*(np.choose(band_of[r, c], [SURE, p_first, 1 - SURE]) for _, r, c in sets))}
             for p_first in FIRST_FREE_P]
    distance = [surface_distance(truth, xy, r, c) for xy, r, c in sets]
    sub_cell = [{"reach": reach, **scored(*(np.where(d <= reach, SURE, 1 - SURE) for d in distance))}
                for reach in SURFACE_BANDS]
    report = evaluate(loaded, [], out / "truth_report", ground_truth=truth_path_for(log),
                      options=EvaluateOptions(seed=0, baselines=["ogm"]), force=True)
    grid_mnll = {row["method"]: row["mnll"] for row in report.data["results"]}["OGM"]
    return {"test_points": int(len(held_y)), "bands": bands, "abhm": scored(*abhm), "first_free_sweep": sweep,
            "sub_cell": sub_cell, "grid_truth_mnll": grid_mnll}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny training on two worlds: checks the script works")
    parser.add_argument("--name", default="held_out_labels")
    args = parser.parse_args()
    worlds = WORLDS[:2] if args.quick else WORLDS
    results = []
    with workspace() as work:
        for world, seed, moving in worlds:
            log = work / f"{world}{seed}.csv"
            simulate(log, world, seed, moving, scans=60 if args.quick else 500)
            figures = run_world(log, work / f"{world}{seed}", args.quick)
            results.append({"world": world, "seed": seed, "moving": moving, **figures})
            print(f"{world} {seed}: {figures}", flush=True)
    band_rows = [[r["world"], r["seed"], r["moving"], r["test_points"],
                  *[f"{fmt(r['bands'][b]['share'], 3)} / {fmt(r['bands'][b]['label_1'], 3)} / "
                    f"{fmt(r['bands'][b]['abhm_p'], 3)}" for b in BANDS]] for r in results]
    def three(figures: dict[str, float]) -> str:
        return f"{fmt(figures['held_out_ece'])} / {fmt(figures['held_out_mnll'])} / {fmt(figures['truth_mnll'])}"

    score_rows = [[r["world"], r["seed"], r["moving"], three(r["abhm"]), three(r["first_free_sweep"][0]),
                   three(r["first_free_sweep"][-1])] for r in results]
    truth_worse = sum(r["first_free_sweep"][0]["held_out_ece"] > r["abhm"]["held_out_ece"] for r in results)
    thick_better = sum(r["first_free_sweep"][-1]["held_out_ece"] < r["first_free_sweep"][0]["held_out_ece"]
                       for r in results)
    sweep_rows = [[r["world"], r["seed"], r["moving"], fmt(r["grid_truth_mnll"]),
                   *[f"{fmt(s['held_out_ece'])} / {fmt(s['truth_mnll'])}" for s in r["first_free_sweep"]]]
                  for r in results]
    sub_rows = [[r["world"], r["seed"], r["moving"], fmt(r["grid_truth_mnll"]),
                 *[f"{fmt(s['held_out_ece'])} / {fmt(s['truth_mnll'])}" for s in r["sub_cell"]]] for r in results]
    sub_both = [[s["reach"] for s in r["sub_cell"]
                 if s["held_out_ece"] <= BASELINE_ECE and s["truth_mnll"] < r["grid_truth_mnll"]] for r in results]
    both = [[s["p_first"] for s in r["first_free_sweep"]
             if s["held_out_ece"] <= BASELINE_ECE and s["truth_mnll"] < r["grid_truth_mnll"]] for r in results]
    first = [r["bands"]["first free cell"]["label_1"] for r in results]
    lines = [
        "# Held-out labels against the ground truth (held_out_labels)", "",
        "Each simulated world of buildings.py (500 scans), default build, held out by blocks (10 % in blocks of "
        "40, seed 0). Held-out test points as `evaluate` draws them on the world's own log (every hit of a held-out "
        "scan, label 1; free points uniform on [0, d - 0.1 m] of its beam, label 0), split by their ground-truth "
        "cell (0.05 m): occupied, free touching an occupied cell (the first free cell in front of a surface), other "
        "free.", "",
        "Share of the held-out test points / share of them labelled 1 / ABHM's mean p, by ground-truth cell:", "",
        *markdown_table(["world", "seed", "moving", "test points", *BANDS], band_rows), "",
        f"Predictors: ABHM; the ground truth itself (p {SURE:g} in its occupied cells, {1 - SURE:g} in its free "
        "ones); the ground truth with every surface one cell (0.05 m) thicker, into free space. Each as held-out "
        "ECE / held-out MNLL / ground-truth MNLL (200,000 points in observed cells, as `evaluate --ground-truth`):",
        "",
        *markdown_table(["world", "seed", "moving", "ABHM", "ground truth", "ground truth, surfaces 1 cell thicker"],
                        score_rows), "",
        "The ground truth with its first free cells at p (columns), as held-out ECE / ground-truth MNLL, beside "
        "the counting grid's ground-truth MNLL:", "",
        *markdown_table(["world", "seed", "moving", "grid GT MNLL", *[f"p {v:g}" for v in FIRST_FREE_P]],
                        sweep_rows), "",
        f"Worlds where some p gives both a held-out ECE at or below {BASELINE_ECE:g} (275558b's on Intel) and a "
        f"ground-truth MNLL below the grid's: {sum(bool(b) for b in both)} of {len(results)}.", "",
        "Finer than a cell: the ground truth with p 0.99 from each surface to this distance in front of it "
        "(p 0.01 beyond it; 0.05 m is nearly the thickened truth above), as held-out ECE / "
        "ground-truth MNLL:", "",
        *markdown_table(["world", "seed", "moving", "grid GT MNLL", *[f"{v:g} m" for v in SURFACE_BANDS]],
                        sub_rows), "",
        "Worlds where some distance gives both: "
        f"{sum(bool(b) for b in sub_both)} of {len(results)} (distances: "
        f"{', '.join(sorted({f'{v:g} m' for b in sub_both for v in b})) or 'none'}).", "",
        f"First free cells: {fmt(min(first), 3) if first else ''}-{fmt(max(first), 3) if first else ''} of their "
        f"held-out test points are labelled occupied. The ground truth itself scores a worse held-out ECE than ABHM "
        f"in {truth_worse} of {len(results)} worlds; thickening its surfaces by one cell improves its held-out ECE in "
        f"{thick_better} of {len(results)} and costs it the ground-truth MNLL.", "",
        f"Machine: {machine()}",
    ]
    write_results(args.name, {"machine": machine(), "worlds": results}, lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

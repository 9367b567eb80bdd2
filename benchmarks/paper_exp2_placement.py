"""Paper experiment 2 (hinge placement) on Intel: grid, Monte Carlo, Halton, generalised Halton, Sobol.

    .venv/bin/python benchmarks/paper_exp2_placement.py [--hinge-spacing S] [--iterations N]
        [--lengthscales 0.5,0.75,1,1.5] [--folds 1] [--cv-placement grid|each] [--quick]

Positions and lengthscales are frozen (model.learn_positions / learn_lengthscales false); only the
weights are learned, as in the paper. Every placement puts as many hinges as the grid at the
spacing would. The one fixed lengthscale is chosen by validation over ``--lengthscales``, inside
the TRAINING scans only: the Intel test blocks (blocks:0.1:40, seed 0) are removed first, the rest
is cut into blocks of 40 consecutive scans, and ``--folds 1`` validates on ``--val-fraction`` of
those blocks (``--folds K`` >= 2: K-fold over the blocks, as the paper's five-fold). The choice
maximises the mean validation AUC (the paper's criterion; ``--cv-metric mnll`` minimises MNLL),
made once with grid hinges (``--cv-placement each``: separately for every placement).
Then every placement is built under the Intel protocol and scored on the test blocks.
Writes benchmarks/results/paper_exp2_placement.{json,md}. Needs ../shared/data/intel/intel.gfs.log.
"""

from __future__ import annotations

import argparse
import statistics
import time

import _common as c

PLACEMENTS = ("grid", "mc", "halton", "ghalton", "sobol")
NAMES = {"grid": "grid", "mc": "Monte Carlo", "halton": "Halton", "ghalton": "generalised Halton", "sobol": "Sobol"}


def frozen(spacing: float, lengthscale: float, placement: str, train: dict[str, object]) -> dict[str, object]:
    return {"model.hinge_spacing": spacing, "model.placement": placement, "model.learn_positions": False,
            "model.learn_lengthscales": False, "model.priors.lengthscale": lengthscale, **train}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hinge-spacing", type=float, default=1.0)
    parser.add_argument("--iterations", type=int, help="SVI steps per build (default: the project default)")
    parser.add_argument("--lengthscales", default="0.5,0.75,1,1.5", help="candidate fixed lengthscales (m)")
    parser.add_argument("--placements", default=",".join(PLACEMENTS))
    parser.add_argument("--folds", type=int, default=1, help="1: one validation slice; K >= 2: K-fold")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="blocks validated on with --folds 1")
    parser.add_argument("--val-block", type=int, default=40, help="consecutive scans per validation block")
    parser.add_argument("--val-seed", type=int, default=1)
    parser.add_argument("--cv-metric", choices=("auc", "mnll"), default="auc")
    parser.add_argument("--cv-placement", default="grid", help="placement the lengthscale is chosen with, or 'each'")
    c.common_arguments(parser, "paper_exp2_placement")
    args = parser.parse_args()
    if c.intel_missing():
        return 0
    name = c.result_name(args, "paper_exp2_placement")
    placements = [p.strip() for p in args.placements.split(",") if p.strip()]
    candidates = [float(v) for v in args.lengthscales.split(",") if v.strip()]
    train: dict[str, object] = c.train_flags(args)
    if args.quick:
        candidates = candidates[:2]

    started = time.monotonic()

    with c.workspace() as work:
        scans, held = c.intel_training_scans()
        splits = c.validation_splits(scans, work / "validation", folds=args.folds, fraction=args.val_fraction,
                                     block=args.val_block, seed=args.val_seed)
        cv_for = placements if args.cv_placement == "each" else [args.cv_placement]
        cv: dict[str, list[dict[str, object]]] = {}
        chosen: dict[str, float] = {}
        for placement in cv_for:
            rows = []
            for lengthscale in candidates:
                folds = []
                for f, (fit, val) in enumerate(splits):
                    flags = {**frozen(args.hinge_spacing, lengthscale, placement, train), "train.seed": 0}
                    run = c.measure_build([fit], flags, work / f"cv_{placement}_{lengthscale}_{f}", test=[val],
                                          isolate=args.isolate)
                    folds.append({k: run[k] for k in ("auc", "mnll", "build_seconds", "hinges", "test_points")})
                    print(f"  validate {placement} l={lengthscale:g} fold {f}: AUC {run['auc']:.4f} "
                          f"MNLL {run['mnll']:.4f} ({run['build_seconds']:.1f} s)", flush=True)
                rows.append({
                    "lengthscale": lengthscale, "folds": folds,
                    "auc": statistics.fmean(r["auc"] for r in folds),
                    "auc_sd": statistics.stdev([r["auc"] for r in folds]) if len(folds) > 1 else None,
                    "mnll": statistics.fmean(r["mnll"] for r in folds),
                })
            best = (max(rows, key=lambda r: (r["auc"], -r["mnll"])) if args.cv_metric == "auc"
                    else min(rows, key=lambda r: (r["mnll"], -r["auc"])))
            cv[placement] = rows
            chosen[placement] = float(best["lengthscale"])  # type: ignore[arg-type]

        results = []
        for placement in placements:
            lengthscale = chosen.get(placement, chosen[cv_for[0]])
            flags = c.intel_flags(**frozen(args.hinge_spacing, lengthscale, placement, train))
            run = c.measure_build([c.INTEL], flags, work / f"test_{placement}", isolate=args.isolate)
            run.update(placement=placement, lengthscale=lengthscale)
            results.append(run)
            print(f"  test {placement} l={lengthscale:g}: AUC {run['auc']:.4f} MNLL {run['mnll']:.4f} "
                  f"({run['build_seconds']:.1f} s)", flush=True)

    first = results[0]
    data = {
        "experiment": "paper experiment 2: hinge placement, positions and lengthscales fixed",
        "dataset": "intel.gfs.log", "protocol": c.INTEL_PROTOCOL, "machine": c.machine(), "quick": args.quick,
        "hinge_spacing": args.hinge_spacing, "iterations": first["steps"],
        "validation": {
            "where": "training scans only (Intel test blocks removed first), blocks of "
                     f"{args.val_block} consecutive scans, seed {args.val_seed}",
            "folds": args.folds, "val_fraction": args.val_fraction if args.folds < 2 else None,
            "metric": args.cv_metric, "placement": args.cv_placement, "candidates": candidates,
            "training_scans": len(scans), "test_scans": len(held), "results": cv, "chosen": chosen,
        },
        "results": [{k: r.get(k) for k in ("placement", "lengthscale", "hinges", "auc", "mnll", "accuracy", "ece",
                                           "build_seconds", "train_seconds", "step_ms", "test_points", "peak_rss_mb")}
                    for r in results],
        "settings": first["settings"], "seconds": time.monotonic() - started,
    }
    split = f"{args.folds}-fold" if args.folds >= 2 else f"one validation slice ({args.val_fraction:.0%} of the blocks)"
    md = [
        f"# Paper experiment 2: hinge placement ({name})", "",
        f"Machine: {data['machine']['cpu']} ({data['machine']['cores']} cores), torch {data['machine']['torch']}."
        + (" **--quick: smoke test, not a measurement.**" if args.quick else ""),
        f"Intel, {c.INTEL_PROTOCOL}; {first['test_points']} test points. Positions and lengthscales fixed, "
        f"weights learned; hinge spacing {args.hinge_spacing:g} m, {first['steps']} iterations, batch "
        f"{first['settings']['train']['batch_size']}.",
        f"Lengthscale chosen on the training scans only ({len(scans)} scans after removing the {len(held)} test "
        f"scans; {split}, blocks of {args.val_block}) by {'highest mean AUC' if args.cv_metric == 'auc' else 'lowest mean MNLL'}"
        f" with {args.cv_placement} placement.", "",
        "## Validation", "",
    ]
    for placement, rows in cv.items():
        md += c.markdown_table(
            ["placement", "lengthscale m", "validation AUC", "AUC sd", "validation MNLL", "chosen"],
            [[placement, f"{r['lengthscale']:g}", c.fmt(r["auc"]), c.fmt(r["auc_sd"]), c.fmt(r["mnll"]),
              "yes" if r["lengthscale"] == chosen[placement] else ""] for r in rows]) + [""]
    md += ["## Test (Intel held-out blocks)", ""]
    md += c.markdown_table(
        ["placement", "hinges", "lengthscale m", "AUC", "MNLL", "ECE", "build s", "ms/step"] + c.peak_header(args),
        [[NAMES.get(r["placement"], r["placement"]), r["hinges"], f"{r['lengthscale']:g}", c.fmt(r["auc"]),
          c.fmt(r["mnll"]), c.fmt(r["ece"]), c.fmt(r["build_seconds"], 1), c.fmt(r["step_ms"], 1)] + c.peak_cell(args, r)
         for r in results])
    md += ["", "Paper (section 4.2): Monte Carlo hinges cluster and give a less accurate map; with fixed "
           "positions, hinges should be placed on a grid or quasi-randomly.", ""]
    c.write_results(name, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

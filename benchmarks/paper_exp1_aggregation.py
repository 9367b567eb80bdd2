"""Paper experiment 1 (kernel aggregation) on Intel: SE kernels of lengthscales 5, 1, 0.1 m hinged
together on every hinge, against each lengthscale alone.

    .venv/bin/python benchmarks/paper_exp1_aggregation.py [--lengthscales 5,1,0.1] [--hinge-spacing 2]
        [--iterations N] [--quick]

Hinges are fixed on a grid (model.learn_positions false) and the lengthscales are fixed
(model.aggregation_lengthscales: [5, 1, 0.1] for the aggregate, [l] for each single kernel); only
the weights are learned. Builds under the Intel protocol (blocks:0.1:40, seed 0), scored on the
held-out blocks. The mean |E[w]| per lengthscale of the aggregate shows how the weight is shared
between the scales (the paper's observation: differently learned weights per lengthscale).
Kernels are truncated at cutoff x the largest lengthscale (15 m for l = 5 at the default cutoff
3), for every kernel of a hinge: the aggregate's cost per step is about R times that of its widest
kernel alone, hence the coarse default spacing.
Writes benchmarks/results/paper_exp1_aggregation.{json,md}. Needs ../shared/data/intel/intel.gfs.log.
"""

from __future__ import annotations

import argparse
import time

import _common as c


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--lengthscales", default="5,1,0.1", help="the aggregated lengthscales (m)")
    parser.add_argument("--hinge-spacing", type=float, default=2.0)
    parser.add_argument("--iterations", type=int, help="SVI steps per build (default: the project default)")
    c.common_arguments(parser, "paper_exp1_aggregation")
    args = parser.parse_args()
    if c.intel_missing():
        return 0
    name = c.result_name(args, "paper_exp1_aggregation")
    scales = [float(v) for v in args.lengthscales.split(",") if v.strip()]
    spacing = args.hinge_spacing
    train: dict[str, object] = c.train_flags(args)
    if args.quick:
        spacing = max(spacing, 4.0)

    variants = [scales] + ([[l] for l in scales] if len(scales) > 1 else [])
    started = time.monotonic()
    results = []
    with c.workspace() as work:
        for kernels in variants:
            label = " + ".join(f"{l:g}" for l in kernels)
            flags = c.intel_flags(**{"model.hinge_spacing": spacing, "model.placement": "grid",  # the paper's grid
                                     "model.learn_positions": False, "model.aggregation_lengthscales": kernels},
                                  **train)
            run = c.measure_build([c.INTEL], flags, work / f"agg_{'_'.join(map(str, kernels))}", isolate=args.isolate)
            run.update(kernels=kernels, label=label, aggregated=len(kernels) > 1)
            results.append(run)
            print(f"  l = {label}: AUC {run['auc']:.4f} MNLL {run['mnll']:.4f} ({run['build_seconds']:.1f} s)",
                  flush=True)

    first = results[0]
    data = {
        "experiment": "paper experiment 1: kernel aggregation on fixed hinges",
        "dataset": "intel.gfs.log", "protocol": c.INTEL_PROTOCOL, "machine": c.machine(), "quick": args.quick,
        "hinge_spacing": spacing, "iterations": first["steps"],
        "results": [{k: r.get(k) for k in ("label", "kernels", "hinges", "kernels_per_hinge", "auc", "mnll", "accuracy",
                                           "ece", "build_seconds", "train_seconds", "step_ms",
                                           "mean_abs_weight_per_kernel", "peak_rss_mb")}
                    for r in results],
        "settings": first["settings"], "seconds": time.monotonic() - started,
    }
    md = [
        f"# Paper experiment 1: kernel aggregation ({name})", "",
        f"Machine: {data['machine']['cpu']} ({data['machine']['cores']} cores), torch {data['machine']['torch']}."
        + (" **--quick: smoke test, not a measurement.**" if args.quick else ""),
        f"Intel, {c.INTEL_PROTOCOL}; {first['test_points']} test points. Hinges fixed on a {spacing:g} m grid "
        f"({first['hinges']} hinges), lengthscales fixed, weights learned; {first['steps']} iterations, batch "
        f"{first['settings']['train']['batch_size']}, kernels truncated at {first['settings']['model']['cutoff']:g} x "
        "the largest lengthscale (or the prior lengthscale, the spacing, if larger).", "",
    ]
    md += c.markdown_table(
        ["lengthscales m", "kernels per hinge", "AUC", "MNLL", "ECE", "build s", "ms/step", "mean abs E[w] per kernel"]
        + c.peak_header(args),
        [[r["label"], r["kernels_per_hinge"], c.fmt(r["auc"]), c.fmt(r["mnll"]), c.fmt(r["ece"]),
          c.fmt(r["build_seconds"], 1), c.fmt(r["step_ms"], 1),
          ", ".join(f"{l:g} m: {w:.3g}" for l, w in zip(r["kernels"], r["mean_abs_weight_per_kernel"]))]
         + c.peak_cell(args, r) for r in results])
    md += ["", "Paper (section 4.1 and supplementary Figure 1a): the aggregate learns different weights per "
           "lengthscale depending on where the hinge is, i.e. the map is non-stationary.", ""]
    c.write_results(name, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

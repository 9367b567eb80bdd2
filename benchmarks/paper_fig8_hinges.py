"""Paper Figure 8 on Intel: AUC and build time against the number of hinges, fixed vs learned positions.

    .venv/bin/python benchmarks/paper_fig8_hinges.py [--spacings 2,1.4,1,0.7,0.5] [--iterations N] [--quick]

For every hinge spacing (the number of hinges follows from it and the map's extent) two builds under
the Intel protocol (blocks:0.1:40, seed 0), scored on the held-out blocks:
- fixed positions: hinges stay on the grid, lengthscales and weights learned (the paper's blue
  lines: "learning only the lengthscale keeping the kernels hinged on a grid");
- learned positions: the full ABHM, positions, lengthscales and weights (the paper's red lines).
``--fixed-lengthscales`` also freezes the lengthscales of the fixed-position variant.
Every build uses the same number of iterations. Writes benchmarks/results/paper_fig8_hinges.{json,md,png}.
Needs ../shared/data/intel/intel.gfs.log.
"""

from __future__ import annotations

import argparse
import time

import _common as c

from abhm_cli import charts, render

VARIANTS = {"fixed": "fixed positions", "learned": "learned positions"}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--spacings", default="2,1.4,1,0.7,0.5", help="hinge spacings (m), one point each")
    parser.add_argument("--iterations", type=int, help="SVI steps per build (default: the project default)")
    parser.add_argument("--fixed-lengthscales", action="store_true",
                        help="fixed-position variant also keeps lengthscales at the prior mode")
    c.common_arguments(parser, "paper_fig8_hinges")
    args = parser.parse_args()
    if c.intel_missing():
        return 0
    name = c.result_name(args, "paper_fig8_hinges")
    spacings = [float(v) for v in args.spacings.split(",") if v.strip()]
    train: dict[str, object] = c.train_flags(args)
    if args.quick:
        spacings = [s for s in spacings if s >= 1.0][:3] or spacings[:2]

    started = time.monotonic()
    results = []
    with c.workspace() as work:
        for spacing in spacings:
            for variant in VARIANTS:
                # the paper's set-up: a grid over the map (not the data placement of abhm's default)
                model = {"model.hinge_spacing": spacing, "model.placement": "grid",
                         "model.learn_positions": variant == "learned",
                         "model.learn_lengthscales": variant == "learned" or not args.fixed_lengthscales}
                run = c.measure_build([c.INTEL], c.intel_flags(**model, **train), work / f"{variant}_{spacing}",
                                      isolate=args.isolate)
                run.update(spacing=spacing, variant=variant)
                results.append(run)
                print(f"  s={spacing:g} {variant}: {run['hinges']} hinges, AUC {run['auc']:.4f} "
                      f"MNLL {run['mnll']:.4f} ({run['build_seconds']:.1f} s)", flush=True)

    results.sort(key=lambda r: (r["variant"], r["hinges"]))
    first = results[0]
    data = {
        "experiment": "paper Figure 8: performance vs number of hinges, fixed vs learned positions",
        "dataset": "intel.gfs.log", "protocol": c.INTEL_PROTOCOL, "machine": c.machine(), "quick": args.quick,
        "iterations": first["steps"], "fixed_variant_learns_lengthscales": not args.fixed_lengthscales,
        "results": [{k: r.get(k) for k in ("variant", "spacing", "hinges", "auc", "mnll", "accuracy", "ece",
                                           "build_seconds", "train_seconds", "step_ms", "peak_rss_mb")}
                    for r in results],
        "settings": first["settings"], "seconds": time.monotonic() - started,
    }
    series = {v: [r for r in results if r["variant"] == v] for v in VARIANTS}
    images = [
        charts.line_chart([(VARIANTS[v], [r["hinges"] for r in rs], [r["auc"] for r in rs])
                           for v, rs in series.items()],
                          title="AUC on the Intel held-out blocks", xlabel="number of hinges", ylabel="AUC"),
        charts.line_chart([(VARIANTS[v], [r["hinges"] for r in rs], [r["build_seconds"] for r in rs])
                           for v, rs in series.items()],
                          title=f"build time ({first['steps']} iterations)", xlabel="number of hinges", ylabel="seconds"),
    ]
    png = c.RESULTS / f"{name}.png"
    render.save_image(charts.side_by_side(images), png)
    fixed_what = "lengthscales and weights learned" if not args.fixed_lengthscales else "only weights learned"
    md = [
        f"# Paper Figure 8: AUC and build time vs number of hinges ({name})", "",
        f"Machine: {data['machine']['cpu']} ({data['machine']['cores']} cores), torch {data['machine']['torch']}."
        + (" **--quick: smoke test, not a measurement.**" if args.quick else ""),
        f"Intel, {c.INTEL_PROTOCOL}; {first['test_points']} test points; {first['steps']} iterations, batch "
        f"{first['settings']['train']['batch_size']} for every build. Fixed positions: grid hinges, {fixed_what}; "
        "learned positions: the full ABHM.", "",
    ]
    md += c.markdown_table(
        ["positions", "spacing m", "hinges", "AUC", "MNLL", "ECE", "build s", "ms/step"] + c.peak_header(args),
        [[VARIANTS[r["variant"]], f"{r['spacing']:g}", r["hinges"], c.fmt(r["auc"]), c.fmt(r["mnll"]), c.fmt(r["ece"]),
          c.fmt(r["build_seconds"], 1), c.fmt(r["step_ms"], 1)] + c.peak_cell(args, r) for r in results])
    md += ["", f"![AUC and build time vs hinges]({png.name})", "",
           "Paper (Figure 8, dataset 2 = Intel): time grows almost linearly with the number of hinges, AUC "
           "stops improving beyond some number, and learning positions reaches a given AUC with fewer hinges.", ""]
    c.write_results(name, data, md)
    print(f"plot: {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

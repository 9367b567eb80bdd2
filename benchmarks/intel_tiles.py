"""Issue 11's quality bar: Intel untiled against ``--tile-size 15`` on a real two-worker cluster.

    .venv/bin/python benchmarks/intel_tiles.py [--tile-size 15] [--workers 2] [--set KEY=VALUE] [--quick]

Both builds under the Intel protocol (``--holdout blocks:0.1:40 --seed 0``, default settings
otherwise), each in a fresh child process; the tiled one on an embedded LocalCluster of
``--workers`` single-threaded worker processes. Both draw the same held-out scans (the same
``holdout_blocks`` over the same scans) and are scored by the same ``abhm evaluate`` on them (Ramos &
Ott test points, seed 0, with the map metrics). The bar: held-out AUC within 0.003 and MNLL within
0.01 of the untiled build. Results: benchmarks/results/intel_tiles{,_quick}.{json,md}.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any

import _common as c

AUC_BAR, MNLL_BAR = 0.003, 0.01


def tiled_task(spec: dict[str, Any]) -> dict[str, Any]:
    from abhm_cli.config import resolve_settings
    from abhm_cli.evaluate import EvaluateOptions, evaluate
    from abhm_cli.model_file import open_model
    from abhm_cli.tiled_build import build_tiled

    settings = resolve_settings(None, spec["flags"], environ={})
    out = Path(spec["out"])
    started = time.monotonic()
    result = build_tiled([c.INTEL], out, settings, force=True, progress=False)
    seconds = time.monotonic() - started
    loaded = open_model(result.model_path)
    started = time.monotonic()
    report = evaluate(loaded, [c.INTEL], out / "report", options=EvaluateOptions(seed=0), force=True)
    tiles = loaded.model.meta["tiles"]["tiles"]
    return {"build_seconds": seconds, "train_seconds": result.train_seconds, "ingest_seconds": result.ingest_seconds,
            "eval_seconds": time.monotonic() - started, "tiles": result.tiles, "hinges": result.hinges,
            "samples": result.samples, "train_samples": result.train_samples, "held_out_scans": result.held_out_scans,
            "workers": result.workers, "tile_seconds": result.tile_seconds,
            "tile_steps": [t["steps"] for t in tiles], "tile_samples": [t["samples"] for t in tiles],
            "worker_peak_mb": [r / 2**20 for r in result.peak_rss], "client_peak_mb": c.peak_rss_mb(),
            **_scores(report.data)}


def untiled_task(spec: dict[str, Any]) -> dict[str, Any]:
    from abhm_cli.config import resolve_settings
    from abhm_cli.evaluate import EvaluateOptions, evaluate
    from abhm_cli.model_file import open_model
    from abhm_cli.pipeline import build

    settings = resolve_settings(None, spec["flags"], environ={})
    out = Path(spec["out"])
    started = time.monotonic()
    result = build([c.INTEL], out, settings, force=True)
    seconds = time.monotonic() - started
    started = time.monotonic()
    report = evaluate(open_model(result.model_path), [c.INTEL], out / "report", options=EvaluateOptions(seed=0),
                      force=True)
    return {"build_seconds": seconds, "train_seconds": result.train.seconds, "eval_seconds": time.monotonic() - started,
            "hinges": result.hinges, "samples": result.samples, "train_samples": result.train_samples,
            "held_out_scans": result.held_out_scans, "steps": result.train.steps, "peak_mb": c.peak_rss_mb(),
            **_scores(report.data)}


def _scores(report: dict[str, Any]) -> dict[str, Any]:
    abhm = report["results"][0]
    out = {k: abhm[k] for k in ("auc", "mnll", "ece", "accuracy", "brier")}
    out["test_points"] = report["test_points"]["count"]
    out["map"] = abhm.get("map")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tile-size", default="15")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a setting for both builds")
    parser.add_argument("--quick", action="store_true", help="50 steps: checks the script (not a measurement)")
    parser.add_argument("--name")
    parser.add_argument("--keep", type=Path)
    args = parser.parse_args()
    if c.intel_missing():
        return 0
    flags = c.intel_flags(**c.parse_sets(args.set))
    if args.quick:
        flags["train.iterations"] = 50
    name = args.name or ("intel_tiles_quick" if args.quick else "intel_tiles")
    load = [os.getloadavg()]
    with c.workspace(args.keep) as work:
        print("untiled ...", flush=True)
        untiled = c.run_in_child("intel_tiles", "untiled_task", {"flags": flags, "out": str(work / "untiled")})
        load.append(os.getloadavg())
        print(f"  AUC {untiled['auc']:.4f} MNLL {untiled['mnll']:.4f} in {untiled['build_seconds']:.0f} s", flush=True)
        print(f"tiled {args.tile_size} m on {args.workers} workers ...", flush=True)
        tiled = c.run_in_child("intel_tiles", "tiled_task", {"flags": {**flags, "tiles.size": args.tile_size,
                                                                       "tiles.workers": args.workers},
                                                             "out": str(work / "tiled")})
        load.append(os.getloadavg())
    d_auc, d_mnll = tiled["auc"] - untiled["auc"], tiled["mnll"] - untiled["mnll"]
    ok = abs(d_auc) <= AUC_BAR and abs(d_mnll) <= MNLL_BAR
    print(f"  AUC {tiled['auc']:.4f} MNLL {tiled['mnll']:.4f} in {tiled['build_seconds']:.0f} s: "
          f"dAUC {d_auc:+.4f} dMNLL {d_mnll:+.4f} -> {'within' if ok else 'OUTSIDE'} the bar", flush=True)
    data = {"machine": c.machine(), "quick": args.quick, "flags": flags, "tile_size": args.tile_size,
            "workers": args.workers, "untiled": untiled, "tiled": tiled, "delta_auc": d_auc, "delta_mnll": d_mnll,
            "bar": {"auc": AUC_BAR, "mnll": MNLL_BAR}, "within_bar": ok, "load_average": load,
            "protocol": c.INTEL_PROTOCOL, "date": time.strftime("%Y-%m-%d %H:%M")}

    def map_cells(r: dict[str, Any]) -> list[str]:
        m = r.get("map") or {}
        return [c.fmt(m.get("wall_precision"), 3), c.fmt(m.get("wall_recall"), 3)]

    times = sorted(tiled["tile_seconds"])
    md = [f"# Intel: untiled against `--tile-size {args.tile_size}` on {args.workers} workers"
          f"{' (quick: not a measurement)' if args.quick else ''}", "",
          f"{c.INTEL_PROTOCOL}; default settings{' except ' + ', '.join(args.set) if args.set else ''}"
          f"{' and 50 steps' if args.quick else ''}. Each build in a fresh child process; the tiled one on an embedded "
          f"LocalCluster of {args.workers} single-threaded worker processes. Measured {data['date']} on "
          f"{data['machine']['cpu']}, {data['machine']['cores']} cores, shared: load average (1 / 5 / 15 min) "
          + ", ".join(f"{a:.2f} / {b:.2f} / {cc:.2f}" for a, b, cc in load) + " before, between and after.", ""]
    md += c.markdown_table(
        ["build", "AUC", "MNLL", "ECE", "wall precision", "wall recall", "hinges", "steps", "build s (wall)"],
        [["untiled", f"{untiled['auc']:.4f}", f"{untiled['mnll']:.4f}", f"{untiled['ece']:.4f}", *map_cells(untiled),
          f"{untiled['hinges']:,}", str(untiled["steps"]), f"{untiled['build_seconds']:.0f}"],
         [f"`--tile-size {args.tile_size}`, {args.workers} workers", f"{tiled['auc']:.4f}", f"{tiled['mnll']:.4f}",
          f"{tiled['ece']:.4f}", *map_cells(tiled), f"{tiled['hinges']:,} ({tiled['tiles']} tiles)",
          f"{min(tiled['tile_steps'])}-{max(tiled['tile_steps'])} per tile",
          f"{tiled['build_seconds']:.0f} (tiles {tiled['train_seconds']:.0f})"]])
    md += ["", f"Difference (tiled - untiled): AUC {d_auc:+.4f} (bar +-{AUC_BAR}), MNLL {d_mnll:+.4f} (bar "
               f"+-{MNLL_BAR}): **{'within' if ok else 'outside'} the bar**. {untiled['test_points']:,} test points "
               f"({untiled['held_out_scans']} held-out scans; the tiled build held out {tiled['held_out_scans']}).", "",
           f"Tiles: {tiled['tiles']}, samples per tile (with margins, after the hold-out) "
           f"{min(tiled['tile_samples']):,}-{max(tiled['tile_samples']):,}, {tiled['train_samples']:,} in all against "
           f"{untiled['train_samples']:,} untiled; tile training time min {times[0]:.1f} s, median "
           f"{statistics.median(times):.1f} s, max {times[-1]:.1f} s (sum {sum(times):.0f} s); ingest "
           f"{tiled['ingest_seconds']:.1f} s; peak memory: untiled build {untiled['peak_mb']:.0f} MB, tiled client "
           f"{tiled['client_peak_mb']:.0f} MB, workers up to {max(tiled['worker_peak_mb']):.0f} MB."]
    c.write_results(name, data, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Scaling of build and predict: hinges, samples, raster cells. Three parts, each selectable:

    .venv/bin/python benchmarks/scaling.py [--hinges] [--samples] [--predict] [--quick]   # none given: all

--hinges  Intel, default settings under the Intel protocol, at hinge spacing S and S/2 (4x the
          hinges) with the same --iterations, --repeats times each, alternating: ratios of the
          median build and training-step times. Requirement: both at most 1.6x at S/2 what they
          are at S. --set model.placement=grid gives exactly 4x the hinges (data placement's
          surface hinges do not follow the spacing).
--samples Build time and peak memory (of the build's own process) at --sizes samples (default
          10^5, 10^6, 10^7) of simulated logs (abhm simulate's default 30 x 20 m rooms world, more
          scans along the same tour for more samples: the map and its hinges stay the same, only
          the data grows).
          --schedule epochs (default) trains for --epochs passes over the samples, so the SVI work
          is proportional to N: a step's cost depends on the batch and the hinge density, not on
          N, so with a fixed number of iterations the loop would cost the same at every N and the
          build time would only show the ingest. Fixed epochs is the regime where "linear growth"
          says something (per-step cost and ingest must both stay flat per sample);
          --schedule iterations keeps --iterations fixed instead (what a default build does).
          Requirements: log-log slope of build time vs N between the two largest sizes at most 1.1
          (linear), peak memory under 4 GB at 10^7 samples. Plot: scaling_samples.png.
--predict Cells per second of ``predict`` on a --cells x --cells raster (2000 x 2000) covering the
          model's data: the whole command's work (predict_raster: occupancy, variance, PNGs, nav2
          map, .npy files) and the model evaluation alone (raster_tiles), next to a numpy reference
          (exp + sum of 2^22 float32, same process) to read the speed as a ratio on a noisy
          machine. The model: --model, else the S model of --hinges when it ran, else a default
          build on Intel (a simulated log when Intel is absent). Requirement: >= 10^6 cells/s.

Every build and the predict run in a fresh child process (its peak memory is its VmHWM).
Writes benchmarks/results/scaling_{hinges,samples,predict}.{json,md} (+ _quick with --quick).
--hinges needs ../shared/data/intel/intel.gfs.log and is skipped with a note without it.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path
from typing import Any

import _common as c

from abhm_cli import charts, render

HINGE_RATIO_LIMIT = 1.6
SLOPE_LIMIT = 1.1
MEMORY_LIMIT_MB = 4096.0
MEMORY_AT = 1e7
PREDICT_LIMIT = 1e6


# -- (a) hinges --------------------------------------------------------------------------------
def hinges_part(args: argparse.Namespace, train: dict[str, Any], work: Path) -> tuple[dict[str, Any], Path]:
    runs = []
    spacings = (args.spacing, args.spacing / 2)
    for repeat in range(args.repeats):  # alternating, so a slow spell of the machine hits both spacings
        for spacing in spacings:
            flags = c.intel_flags(**{"model.hinge_spacing": spacing}, **train)
            run = c.measure_build([c.INTEL], flags, work / f"hinges_{spacing:g}_{repeat}", isolate=True)
            run["spacing"] = spacing
            runs.append(run)
            print(f"  s={spacing:g}: {run['hinges']} hinges, build {run['build_seconds']:.1f} s, "
                  f"{run['step_ms']:.1f} ms/step, AUC {run['auc']:.4f}", flush=True)

    def median(spacing: float, key: str) -> float:
        return float(statistics.median(r[key] for r in runs if r["spacing"] == spacing))

    coarse, fine = runs[0], runs[1]
    build_ratio = median(spacings[1], "build_seconds") / median(spacings[0], "build_seconds")
    step_ratio = median(spacings[1], "step_ms") / median(spacings[0], "step_ms")
    data = {
        "part": "hinge scaling", "dataset": "intel.gfs.log", "protocol": c.INTEL_PROTOCOL, "quick": args.quick,
        "iterations": coarse["steps"], "repeats": args.repeats,
        "runs": [{k: r.get(k) for k in ("spacing", "hinges", "build_seconds", "train_seconds", "other_seconds",
                                        "step_ms", "rebuilds", "auc", "mnll", "peak_rss_mb")} for r in runs],
        "hinge_ratio": fine["hinges"] / coarse["hinges"],
        "build_time_ratio": build_ratio,
        "step_time_ratio": step_ratio,
        "requirement": f"build time and step time ratios <= {HINGE_RATIO_LIMIT}",
        "pass": build_ratio <= HINGE_RATIO_LIMIT and step_ratio <= HINGE_RATIO_LIMIT,
        "settings": coarse["settings"],
    }
    md = [
        f"Intel, default settings, {c.INTEL_PROTOCOL}; {coarse['steps']} iterations, batch "
        f"{coarse['settings']['train']['batch_size']} at both spacings; each build in its own process, the two "
        f"spacings alternating, {args.repeats} time(s) each; ratios of the medians.", "",
    ]
    md += c.markdown_table(
        ["spacing m", "hinges", "build s", "SVI s", "other s", "ms/step", "list rebuilds", "AUC", "MNLL", "peak MB"],
        [[f"{r['spacing']:g}", r["hinges"], c.fmt(r["build_seconds"], 1), c.fmt(r["train_seconds"], 1),
          c.fmt(r["other_seconds"], 1), c.fmt(r["step_ms"], 1), r.get("rebuilds", ""), c.fmt(r["auc"]),
          c.fmt(r["mnll"]), c.fmt(r["peak_rss_mb"], 0)] for r in runs])
    md += ["", f"- hinges x{data['hinge_ratio']:.2f}: build time x{build_ratio:.2f}, training step x"
           f"{step_ratio:.2f} (medians)", f"- requirement build time and step time ratios <= {HINGE_RATIO_LIMIT}: "
           f"**{'PASS' if data['pass'] else 'FAIL'}**", "- other s: reading, sampling, hinge placement, model file "
           "(build minus the SVI loop)."]
    return {"data": data, "md": md}, Path(coarse["model_path"])


# -- (b) samples -------------------------------------------------------------------------------
# abhm simulate's default world: its tour (~167 m) is covered from ~420 scans (0.4 m a scan) on.
COVER_SCANS = 600


def _simulated_log(path: Path, scans: int, seed: int) -> Path:
    """A CARMEN log of ``scans`` simulated scans spread over the whole tour of the default world.

    From COVER_SCANS scans on, the simulator spaces the poses evenly along the full tour; fewer
    scans are an even subset of COVER_SCANS, so every size maps the same area (same hinges).
    """
    from abhm_cli.formats.carmen import write_carmen
    from abhm_cli.simulate import SimulationSettings, simulate

    scans = max(1, scans)
    sim = simulate(SimulationSettings(scans=max(scans, COVER_SCANS), seed=seed))
    chosen = sim.scans
    if scans < COVER_SCANS:
        chosen = [sim.scans[round(i * (COVER_SCANS - 1) / max(scans - 1, 1))] for i in range(scans)]
    write_carmen(path, chosen, kind="ROBOTLASER1")
    return path


def _count_samples(path: Path) -> int:
    from abhm_cli.config import resolve_settings
    from abhm_cli.inputs import describe_inputs, load_samples
    from abhm_cli.samples import SampleStats

    return len(load_samples(describe_inputs([path]), resolve_settings(None, {}, environ={}), SampleStats()))


def samples_part(args: argparse.Namespace, train: dict[str, Any], work: Path, name: str) -> dict[str, Any]:
    sizes = [int(float(v)) for v in args.sizes.split(",") if v.strip()]
    pilot_scans = 100
    per_scan = _count_samples(_simulated_log(work / "pilot.log", pilot_scans, args.sim_seed)) / pilot_scans
    runs = []
    batch = int(train.get("train.batch_size") or 4096)
    for size in sizes:
        started = time.monotonic()
        scans = math.ceil(size / per_scan)
        log = _simulated_log(work / f"sim_{size}.log", scans, args.sim_seed)
        simulate_seconds = time.monotonic() - started
        n = _count_samples(log)
        if args.schedule == "epochs":
            iterations = max(1, math.ceil(args.epochs * n / batch))
        else:
            iterations = int(train.get("train.iterations") or 3000)
        flags = {**train, "train.iterations": iterations, "train.seed": 0, "holdout.spec": "none"}
        run = c.measure_build([log], flags, work / f"samples_{size}", test=None, isolate=True)
        run.update(target=size, scans=scans, log_bytes=log.stat().st_size, simulate_seconds=simulate_seconds)
        runs.append(run)
        print(f"  N={run['samples']}: {iterations} iterations, build {run['build_seconds']:.1f} s "
              f"(SVI {run['train_seconds']:.1f} s), peak {run['peak_rss_mb']:.0f} MB", flush=True)
        _remove(work / f"samples_{size}")   # model and checkpoint: not needed, keep the disk use flat
        log.unlink()
    xs = [math.log(r["samples"]) for r in runs]
    ys = [math.log(r["build_seconds"]) for r in runs]
    slope = _slope(xs, ys) if len(runs) > 1 else float("nan")
    slopes = [(ys[i + 1] - ys[i]) / (xs[i + 1] - xs[i]) for i in range(len(runs) - 1)]
    largest = runs[-1]
    memory_checked = largest["samples"] >= 0.9 * MEMORY_AT
    data = {
        "part": "samples scaling", "data": f"abhm simulate (rooms 30 x 20 m, seed {args.sim_seed}), CARMEN logs",
        "quick": args.quick, "schedule": args.schedule, "epochs": args.epochs if args.schedule == "epochs" else None,
        "runs": [{k: r.get(k) for k in ("target", "samples", "scans", "hinges", "steps", "build_seconds", "train_seconds",
                                        "other_seconds", "step_ms", "rss_start_mb", "peak_rss_mb", "log_bytes")}
                 for r in runs],
        "loglog_slope": slope, "consecutive_slopes": slopes,
        "requirements": {"linear": f"log-log slope of build time vs samples between the two largest sizes <= {SLOPE_LIMIT}",
                         "memory": f"peak < {MEMORY_LIMIT_MB:.0f} MB at {MEMORY_AT:.0e} samples"},
        # judged between the two largest sizes: at small N a build's fixed costs hide the growth
        "pass_linear": bool(slopes[-1] <= SLOPE_LIMIT) if slopes else None,
        "pass_memory": (largest["peak_rss_mb"] < MEMORY_LIMIT_MB) if memory_checked else None,
        "settings": largest["settings"],
    }
    schedule = (f"fixed epochs ({args.epochs:g} pass{'es' if args.epochs != 1 else ''} over the samples, batch {batch})"
                if args.schedule == "epochs" else f"fixed iterations ({runs[0]['steps']})")
    hinges = sorted({r["hinges"] for r in runs})
    md = [f"Simulated rooms world (30 x 20 m, seed {args.sim_seed}; "
          + (f"{hinges[0]} hinges at every size" if len(hinges) == 1 else "hinges per size in the table")
          + f"), default settings, no hold-out; {schedule}; each build in its own process, peak = its VmHWM "
          f"(after import: {largest['rss_start_mb']:.0f} MB).", ""]
    md += c.markdown_table(
        ["samples", "scans", "hinges", "iterations", "build s", "SVI s", "other s", "ms/step", "s per 10^6 samples",
         "peak MB"],
        [[r["samples"], r["scans"], r["hinges"], r["steps"], c.fmt(r["build_seconds"], 1), c.fmt(r["train_seconds"], 1),
          c.fmt(r["other_seconds"], 1), c.fmt(r["step_ms"], 1), c.fmt(1e6 * r["build_seconds"] / r["samples"], 2),
          c.fmt(r["peak_rss_mb"], 0)] for r in runs])
    md += ["", f"- log-log slope of build time vs samples: {', '.join(f'{s:.2f}' for s in slopes)} between "
           f"consecutive sizes, {slope:.2f} fitted over all; requirement <= {SLOPE_LIMIT} between the two largest "
           f"(fixed costs hide the growth at small N): **{_verdict(data['pass_linear'])}**",
           f"- peak memory at {largest['samples']} samples: {largest['peak_rss_mb']:.0f} MB; requirement < "
           f"{MEMORY_LIMIT_MB:.0f} MB at 10^7: **{_verdict(data['pass_memory'])}**"
           + ("" if memory_checked else " (largest size below 10^7)"),
           f"", f"![build time and peak memory vs samples]({name}.png)"]
    first = runs[0]
    reference = [first["build_seconds"] * r["samples"] / first["samples"] for r in runs]
    images = [
        charts.line_chart([("build", [r["samples"] for r in runs], [r["build_seconds"] for r in runs]),
                           ("SVI loop", [r["samples"] for r in runs], [r["train_seconds"] for r in runs]),
                           ("linear from the smallest", [r["samples"] for r in runs], reference)],
                          title=f"build time, {'fixed epochs' if args.schedule == 'epochs' else 'fixed iterations'}",
                          xlabel="samples", ylabel="seconds", logx=True, logy=True),
        charts.line_chart([("peak resident memory", [r["samples"] for r in runs], [r["peak_rss_mb"] for r in runs])],
                          title="peak memory of the build process", xlabel="samples", ylabel="MB", logx=True,
                          hlines=[(MEMORY_LIMIT_MB, "4 GB")] if memory_checked else []),
    ]
    render.save_image(charts.side_by_side(images), c.RESULTS / f"{name}.png")
    return {"data": data, "md": md}


def _remove(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


def _slope(xs: list[float], ys: list[float]) -> float:
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)


def _verdict(value: bool | None) -> str:
    return "n/a" if value is None else "PASS" if value else "FAIL"


# -- (c) predict -------------------------------------------------------------------------------
def predict_task(spec: dict[str, Any]) -> dict[str, Any]:
    """In a child: time raster_tiles and predict_raster (the map as `abhm predict` publishes it, with
    the model's observation record) over a cells x cells raster, and numpy."""
    import numpy as np
    import torch

    from abhm_cli.model_file import open_model
    from abhm_cli.predict import RasterGrid, predict_points, predict_raster, raster_tiles

    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    rss_start = c.rss_mb()
    loaded = open_model(Path(spec["model"]))
    xmin, ymin, xmax, ymax = loaded.meta.raster_bounds
    n = int(spec["cells"])
    side = max(xmax - xmin, ymax - ymin)
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    grid = RasterGrid((cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2), side / n)
    h, w = grid.shape
    predict_points(loaded.model, grid.row_centres(slice(0, 8)))     # warm-up
    started = time.monotonic()
    for _ in raster_tiles(loaded.model, grid):
        pass
    compute = time.monotonic() - started
    started = time.monotonic()
    from abhm_cli.publish import MapRule

    rule = MapRule.from_settings(loaded.settings.map)   # what `abhm predict` publishes
    outputs = predict_raster(loaded.model, Path(spec["out"]) / "map", grid, force=True, rule=rule,
                             observation=loaded.coverage, frame_id=loaded.frame_id)
    whole = time.monotonic() - started
    x = np.random.default_rng(0).random(1 << 22, dtype=np.float32)
    buf = np.empty_like(x)
    np.exp(-x, out=buf)
    reps = 10
    started = time.monotonic()
    for _ in range(reps):
        np.exp(-x, out=buf)
        float(buf.sum())
    numpy_rate = reps * x.size / (time.monotonic() - started)
    return {
        "shape": [h, w], "cells": h * w, "resolution": side / n, "hinges": loaded.model.hinges,
        "files": len(outputs.files), "compute_seconds": compute, "predict_seconds": whole,
        "compute_cells_per_s": h * w / compute, "predict_cells_per_s": h * w / whole,
        "numpy_exp_per_s": numpy_rate, "torch_threads": torch.get_num_threads(),
        "rss_start_mb": rss_start, "peak_rss_mb": c.peak_rss_mb(),
    }


def predict_part(args: argparse.Namespace, train: dict[str, Any], work: Path, model: Path | None) -> dict[str, Any]:
    source = "given"
    if args.model:
        model = Path(args.model)
    elif model is None:
        if c.INTEL.exists():
            log, flags, source = c.INTEL, c.intel_flags(**train), "Intel, default settings"
        else:
            from abhm_cli.pipeline import simulate_log
            from abhm_cli.simulate import SimulationSettings

            log = work / "predict_sim.log"
            simulate_log(log, SimulationSettings(scans=300), force=True)
            flags, source = {**train, "holdout.spec": "none"}, "simulated rooms world, default settings"
        run = c.measure_build([log], flags, work / "predict_model", test=None, isolate=True)
        model = Path(run["model_path"])
        source += f", {run['steps']} iterations"
    else:
        source = f"the --hinges build at spacing {args.spacing:g} m"
    out = work / "predict_out"
    out.mkdir(parents=True, exist_ok=True)
    r = c.run_in_child("scaling", "predict_task", {"model": str(model), "cells": args.cells, "out": str(out),
                                                   "threads": train.get("train.threads")})
    print(f"  {r['shape'][0]} x {r['shape'][1]}: predict {r['predict_cells_per_s']:.3g} cells/s, model alone "
          f"{r['compute_cells_per_s']:.3g} cells/s, numpy exp {r['numpy_exp_per_s']:.3g}/s", flush=True)
    data = {
        "part": "predict speed", "quick": args.quick, "model": source, **r,
        "predict_per_numpy_exp": r["predict_cells_per_s"] / r["numpy_exp_per_s"],
        "compute_per_numpy_exp": r["compute_cells_per_s"] / r["numpy_exp_per_s"],
        "requirement": f"predict >= {PREDICT_LIMIT:.0e} cells/s", "pass": r["predict_cells_per_s"] >= PREDICT_LIMIT,
    }
    md = [f"Model: {source} ({r['hinges']} hinges). Raster {r['shape'][0]} x {r['shape'][1]} cells at "
          f"{r['resolution']:.4g} m over the model's data extent; torch threads {r['torch_threads']}; in its own "
          "process.", ""]
    md += c.markdown_table(
        ["what", "seconds", "cells/s", "per numpy exp element/s", "peak MB"],
        [["predict_raster (every output file)", c.fmt(r["predict_seconds"], 2), f"{r['predict_cells_per_s']:.3g}",
          c.fmt(data["predict_per_numpy_exp"], 5), c.fmt(r["peak_rss_mb"], 0)],
         ["raster_tiles (model evaluation only)", c.fmt(r["compute_seconds"], 2), f"{r['compute_cells_per_s']:.3g}",
          c.fmt(data["compute_per_numpy_exp"], 5), ""],
         ["numpy exp + sum of 2^22 float32 (reference)", "", f"{r['numpy_exp_per_s']:.3g}", "1", ""]])
    md += ["", f"- requirement predict >= 10^6 cells/s: **{'PASS' if data['pass'] else 'FAIL'}**"]
    return {"data": data, "md": md}


# -- main --------------------------------------------------------------------------------------
def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hinges", action="store_true", help="part (a): hinge scaling on Intel")
    parser.add_argument("--samples", action="store_true", help="part (b): samples scaling, simulated logs")
    parser.add_argument("--predict", action="store_true", help="part (c): predict speed")
    parser.add_argument("--spacing", type=float, help="(a) the coarser hinge spacing S (m); default: the default")
    parser.add_argument("--repeats", type=int, default=3, help="(a) builds at each spacing, alternating (medians)")
    parser.add_argument("--iterations", type=int,
                        help="SVI steps of (a), of the (c) model and of (b) with --schedule iterations (default: project's)")
    parser.add_argument("--sizes", default="1e5,1e6,1e7", help="(b) sample counts")
    parser.add_argument("--schedule", choices=("epochs", "iterations"), default="epochs")
    parser.add_argument("--epochs", type=float, default=1.0, help="(b) passes over the samples with --schedule epochs")
    parser.add_argument("--sim-seed", type=int, default=0)
    parser.add_argument("--cells", type=int, default=2000, help="(c) raster side in cells")
    parser.add_argument("--model", help="(c) model.npz to predict with")
    parser.add_argument("--name", help="results file prefix (default scaling, or scaling_quick with --quick)")
    parser.add_argument("--quick", action="store_true",
                        help="tiny sizes and iterations: checks that the script works (not a measurement)")
    parser.add_argument("--threads", type=int,
                        help="torch CPU threads of every child (default: torch's; 1 with --quick)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any setting by its dotted name, applied to every build")
    args = parser.parse_args()
    parts = [p for p in ("hinges", "samples", "predict") if getattr(args, p)] or ["hinges", "samples", "predict"]
    train: dict[str, Any] = c.train_flags(args)
    if args.quick:
        if args.sizes == parser.get_default("sizes"):
            args.sizes = "1e4,2e4,5e4"
        if args.cells == parser.get_default("cells"):
            args.cells = 300
        if args.spacing is None:
            args.spacing = 1.0
    if args.spacing is None:
        from abhm_cli.config import ModelSettings

        args.spacing = ModelSettings().hinge_spacing
    prefix = args.name or ("scaling_quick" if args.quick else "scaling")
    machine = c.machine()
    header = (f"Machine: {machine['cpu']} ({machine['cores']} cores), torch {machine['torch']}."
              + (" **--quick: smoke test, not a measurement.**" if args.quick else ""))
    model = None
    with c.workspace() as work:
        for part in parts:
            name = f"{prefix}_{part}"
            started = time.monotonic()
            print(f"{part}:", flush=True)
            if part == "hinges":
                if c.intel_missing():
                    continue
                out, model = hinges_part(args, train, work)
                title = "Hinge scaling"
            elif part == "samples":
                out = samples_part(args, train, work, name)
                title = "Samples scaling"
            else:
                out = predict_part(args, train, work, model)
                title = "Predict speed"
            out["data"].update(machine=machine, seconds=time.monotonic() - started)
            c.write_results(name, out["data"], [f"# {title} ({name})", "", header, *out["md"], ""])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

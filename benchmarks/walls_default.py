"""Issue 10's wall measurement on a default build: the map at 0.05 m against a counting grid of the same scans.

    .venv/bin/python benchmarks/walls_default.py                   # this tree and 275558b, Intel
    .venv/bin/python benchmarks/walls_default.py --against none    # this tree only
    .venv/bin/python benchmarks/walls_default.py --log other.log   # any log

For each revision (a fresh process; ``--against`` checks that revision's abhm_cli out with git archive):
a default build of the log (no hold-out: every scan trains), the map predicted at 0.05 m over the
model's data bounds, as it is published (this tree: occupied where known and p >= map.occupied_thresh;
revisions without an observation record: p >= 0.65 everywhere, as their nav2 maps had it), and the
counting grid of GUIDE §8 (abhm_cli/baselines/counting_grid.py) of the same scans on the same cells.
Reports occupied cells, wall precision (share of the map's occupied cells within 0.1 m of a
grid-occupied cell), wall recall (share of the grid's within 0.05 m of the map's) and the area
ratio, plus precision / recall at other thresholds of p for reference; saves the rasters and draws
crops of a wall and a doorway (``--wall``, ``--door``: world boxes) beside the grid as
benchmarks/results/NAME.png. Writes benchmarks/results/NAME.{json,md} (default NAME walls_default).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

import _common as c

THRESHOLDS = (0.65, 0.8, 0.9, 0.95)


def walls_task(spec: dict[str, Any]) -> dict[str, Any]:
    """A default build and its map at 0.05 m, as published, with whatever abhm_cli this process imports
    (saved as .npy files; the parent scores them with this tree's counting grid)."""
    import time

    from abhm_cli.config import resolve_settings
    from abhm_cli.pipeline import build
    from abhm_cli.predict import raster_tiles

    try:
        from abhm_cli.model_file import open_model
    except ImportError:  # a revision before abhm_cli/model_file.py (275558b)
        from abhm_cli.pipeline import open_model  # type: ignore[attr-defined,no-redef]

    try:
        from abhm_cli.raster import RasterGrid
    except ImportError:  # before the raster module (275558b)
        from abhm_cli.predict import RasterGrid  # type: ignore[attr-defined,no-redef]
    log = Path(spec["log"])
    settings = resolve_settings(None, spec.get("flags") or {}, environ={})
    started = time.monotonic()
    result = build([log], Path(spec["out"]), settings)
    seconds = time.monotonic() - started
    loaded = open_model(result.model_path)
    meta = loaded.meta  # a typed ModelMeta since the model_file refactor, a dict before (275558b)
    raster = RasterGrid(tuple(meta["data_bounds"] if isinstance(meta, dict) else meta.data_bounds), 0.05)
    p = np.vstack([tile for _, tile, _ in raster_tiles(loaded.model, raster)])
    known = np.ones(p.shape, dtype=bool)
    occupied_thresh = 0.65
    try:  # a revision with an observation record publishes the map: unknown where no beam looked
        from abhm_cli.predict import published_tiles
        from abhm_cli.publish import MapRule

        rule = MapRule.from_settings(loaded.settings.map)
        published = np.vstack([t for _, t, _ in published_tiles(loaded.model, raster, rule, loaded.coverage)])
        known, occupied_thresh = ~np.isnan(published), rule.occupied_thresh
    except ImportError:
        pass
    out = Path(spec["out"])
    np.save(out / "p.npy", p.astype(np.float32))
    np.save(out / "known.npy", known)
    return {"seconds": seconds, "hinges": result.hinges, "bounds": list(raster.bounds),
            "occupied_thresh": occupied_thresh, "published_known": bool((~known).any()),
            "p": str(out / "p.npy"), "known": str(out / "known.npy")}


def score(run: dict[str, Any], log: Path) -> None:
    """The counting grid of the log's scans on the run's cells, and the run's wall figures against it."""
    from abhm_cli.baselines.counting_grid import CountingGrid, CountingGridSettings
    from abhm_cli.config import Settings
    from abhm_cli.map_metrics import wall_scores
    from abhm_cli.inputs import describe_inputs, iter_scans
    from abhm_cli.raster import RasterGrid

    settings = Settings()
    raster = RasterGrid(tuple(run["bounds"]), 0.05)
    s = settings.samples
    grid = CountingGrid(raster, CountingGridSettings(max_range=s.max_range, no_return_free_cap=s.no_return_free_cap))
    reference = grid.integrate(iter_scans(describe_inputs([log]), settings)).occupied()
    p, known = np.load(run["p"]), np.load(run["known"])
    scores = wall_scores(known & (p >= run["occupied_thresh"]), reference)
    run.update(map_cells=scores.map_cells, grid_cells=scores.reference_cells, precision=scores.precision,
               recall=scores.recall, area_ratio=scores.map_cells / max(scores.reference_cells, 1), sweep={})
    for t in THRESHOLDS:
        raw, masked = wall_scores(p >= t, reference), wall_scores(known & (p >= t), reference)
        run["sweep"][str(t)] = {"precision": raw.precision, "recall": raw.recall,
                                "known_precision": masked.precision, "known_recall": masked.recall}
    run["published"] = np.where(known, p, np.nan)
    run["grid"] = reference


def crops(runs: dict[str, dict[str, Any]], boxes: list[tuple[str, tuple[float, ...]]], path: Path) -> None:
    """One row per box: each revision's published map (occupied black, free white, unknown grey) and the grid."""
    from PIL import Image

    first = next(iter(runs.values()))
    xmin, ymin = first["bounds"][0], first["bounds"][1]
    grid = first["grid"]
    rows = []
    for _, (x0, y0, x1, y1) in boxes:
        c0, c1 = int((x0 - xmin) / 0.05), int((x1 - xmin) / 0.05)
        r0, r1 = int((y0 - ymin) / 0.05), int((y1 - ymin) / 0.05)
        panels = []
        for run in runs.values():  # every run's raster starts at the same data bounds (the same scans)
            p = run["published"][r0:r1, c0:c1]
            img = np.full(p.shape, 205, dtype=np.uint8)
            img[p <= 0.25] = 254
            img[p >= run["occupied_thresh"]] = 0
            panels.append(img)
        g = np.full(grid[r0:r1, c0:c1].shape, 254, dtype=np.uint8)
        g[grid[r0:r1, c0:c1]] = 0
        panels.append(g)
        gap = np.full((panels[0].shape[0], 6), 128, dtype=np.uint8)
        row = np.concatenate([x for panel in panels for x in (panel, gap)][:-1], axis=1)[::-1]
        rows.append(np.kron(row, np.ones((4, 4), dtype=np.uint8)))
    width = max(r.shape[1] for r in rows)
    image = np.concatenate([np.pad(r, ((0, 12), (0, width - r.shape[1])), constant_values=255) for r in rows])
    Image.fromarray(image).save(path)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--log", type=Path, default=c.INTEL)
    parser.add_argument("--against", default="275558b", help="revision measured beside this tree ('none': skip)")
    parser.add_argument("--wall", default="-9.5,-19.8,-6,-18", help="X0,Y0,X1,Y1 of a wall crop (m)")
    parser.add_argument("--door", default="2.0,-20.8,5.5,-18.6", help="X0,Y0,X1,Y1 of a doorway crop (m)")
    parser.add_argument("--name", default="walls_default")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a setting of this tree's build by its dotted name, e.g. model.surface_min_scans=2")
    args = parser.parse_args()
    if args.log == c.INTEL and c.intel_missing():
        return 0
    runs: dict[str, dict[str, Any]] = {}
    with c.workspace() as work:
        if args.against != "none":
            code = c.checkout(args.against, work / "baseline_code")
            runs[args.against] = c.run_in_child("walls_default", "walls_task",
                                                {"log": str(args.log), "out": str(work / "before")}, code=code)
        runs["this tree"] = c.run_in_child("walls_default", "walls_task",
                                           {"log": str(args.log), "out": str(work / "after"),
                                            "flags": c.parse_sets(args.set)})
        for run in runs.values():
            score(run, args.log)
        boxes = [("wall", tuple(float(v) for v in args.wall.split(","))),
                 ("door", tuple(float(v) for v in args.door.split(",")))]
        crops(runs, boxes, c.RESULTS / f"{args.name}.png")
    table = [[k, r["hinges"], f"{r['occupied_thresh']:g}" + (" (known cells)" if r["published_known"] else ""),
              r["map_cells"], r["grid_cells"], c.fmt(r["precision"], 3), c.fmt(r["recall"], 3),
              c.fmt(r["area_ratio"], 2)] for k, r in runs.items()]
    sweep = [[k, t, c.fmt(v["precision"], 3), c.fmt(v["recall"], 3), c.fmt(v["known_precision"], 3),
              c.fmt(v["known_recall"], 3)] for k, r in runs.items() for t, v in r["sweep"].items()]
    md = [f"# Walls of a default build ({args.name})", "",
          f"Log `{args.log.name}`, default settings, no hold-out; the map at 0.05 m over the model's data bounds "
          f"against the counting grid of the same scans (GUIDE §8). Machine: {c.machine()['cpu']}.", "",
          *c.markdown_table(["code", "hinges", "occupied: p >=", "map cells", "grid cells", "wall precision",
                             "wall recall", "area ratio"], table), "",
          "Precision / recall at other thresholds of p, over every cell and over the known (observed) cells:", "",
          *c.markdown_table(["code", "p >=", "precision", "recall", "precision (known)", "recall (known)"], sweep), "",
          f"Crops (`{args.name}.png`; rows: the wall {args.wall}, the doorway {args.door}; columns: "
          + ", ".join(runs) + ", the counting grid): occupied black, free white, unknown grey.", ""]
    for run in runs.values():
        for key in ("published", "grid", "p", "known"):
            run.pop(key)
    c.write_results(args.name, {"log": str(args.log), "runs": runs}, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

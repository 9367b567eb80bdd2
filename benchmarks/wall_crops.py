"""Side-by-side crops of a wall and a doorway: each model's map next to the counting grid, as one PNG.

    .venv/bin/python benchmarks/wall_crops.py before/model.npz after/model.npz --label before --label after \\
        --wall X0,Y0,X1,Y1 --door X0,Y0,X1,Y1 -o benchmarks/results/wall_crops.png

One row per region (``--wall``, ``--door``: world boxes in metres, any number of either), one column per
model and a last column for the counting grid (GUIDE §8) of the first model's training scans, its
held-out scans removed (``--log`` to give the logs instead). Every panel shows the cells ``evaluate``
scores: the crop is snapped onto the first model's 0.05 m raster (its data bounds). ``--style trinary``
(default) draws what nav2 reads: occupied (p >= 0.65) black, free (p <= 0.196) white, otherwise grey;
``--style grey`` draws p itself. Under each panel: the occupied cells in the crop. ``--truth`` adds the
simulator's ground truth as a column. A 1 m bar sits in the first panel of each row. Runs in seconds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

BENCH = Path(__file__).resolve().parent
sys.path.insert(0, str(BENCH.parent))

from abhm_cli import render  # noqa: E402
from abhm_cli.baselines.counting_grid import CountingGrid, CountingGridSettings  # noqa: E402
from abhm_cli.formats.ground_truth import load_ground_truth  # noqa: E402
from abhm_cli.formats.nav2 import trinary_classes  # noqa: E402
from abhm_cli.inputs import InputFile, describe_inputs, iter_scans  # noqa: E402
from abhm_cli.model_file import LoadedModel, open_model  # noqa: E402
from abhm_cli.predict import raster_tiles  # noqa: E402
from abhm_cli.raster import RasterGrid  # noqa: E402

PAD = 8
TEXT = 16


def font(size: int = 12) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except (OSError, ValueError, TypeError):  # a Pillow without FreeType
        return ImageFont.load_default()


def parse_box(text: str) -> tuple[float, float, float, float]:
    try:
        x0, y0, x1, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X0,Y0,X1,Y1 in metres") from None
    if not (x1 > x0 and y1 > y0):
        raise argparse.ArgumentTypeError(f"{text!r}: need X1 > X0 and Y1 > Y0")
    return x0, y0, x1, y1


def crop_raster(box: tuple[float, float, float, float], lattice: RasterGrid) -> RasterGrid:
    """``box`` snapped outwards onto the cells of ``lattice``."""
    return RasterGrid(box, lattice.resolution).aligned_to(lattice.origin)


def model_crop(loaded: LoadedModel, raster: RasterGrid) -> np.ndarray:
    out = np.empty(raster.shape, dtype=np.float32)
    for rows, p, _ in raster_tiles(loaded.model, raster):
        out[rows] = p
    return out


def grid_crops(loaded: LoadedModel, logs: list[Path] | None, rasters: list[RasterGrid]) -> list[np.ndarray]:
    """The counting grid's p = (hits + 0.5) / (hits + visits + 1) in each crop, built once over their union."""
    res = rasters[0].resolution
    union = RasterGrid((min(r.bounds[0] for r in rasters), min(r.bounds[1] for r in rasters),
                        max(r.bounds[2] for r in rasters), max(r.bounds[3] for r in rasters)), res)
    samples = loaded.settings.samples
    grid = CountingGrid(union, CountingGridSettings(samples.max_range, samples.no_return_free_cap))
    if logs:
        grid.integrate(iter_scans(describe_inputs(logs), loaded.settings))
    else:
        inputs = [InputFile(Path(i.path), i.format, i.sha256) for i in loaded.meta.inputs]
        held = set(loaded.held_out_scans.tolist())
        grid.integrate(s for s in iter_scans(inputs, loaded.settings) if s.index not in held)
    p = grid.probability()                       # p >= 0.65 only with a hit: the grid's occupied cells
    p[~grid.observed()] = np.nan                 # never seen: unknown, whatever the style
    out = []
    for r in rasters:
        c0 = round((r.bounds[0] - union.bounds[0]) / res)
        r0 = round((r.bounds[1] - union.bounds[1]) / res)
        h, w = r.shape
        out.append(p[r0:r0 + h, c0:c0 + w])
    return out


def truth_crop(path: Path, raster: RasterGrid) -> np.ndarray:
    truth = load_ground_truth(path)
    xs, ys = raster.axis_centres()
    gx, gy = np.meshgrid(xs, ys)
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1)
    return truth.occupancy_at(xy).reshape(raster.shape).astype(np.float32)


def panel(p: np.ndarray, style: str, scale: int) -> Image.Image:
    if style == "trinary":
        free, occupied = trinary_classes(p)
        q = np.full(p.shape, np.nan)
        q[free], q[occupied] = 0.0, 1.0
        image = render.grey_image(q)
    else:
        image = render.grey_image(p)
    return image.resize((image.width * scale, image.height * scale), Image.NEAREST)


def compose(rows: list[tuple[str, list[tuple[np.ndarray, str]]]], columns: list[str], style: str, scale: int,
            resolution: float) -> Image.Image:
    """Rows of panels: a title line (column names on the first row), the panels, a caption under each."""
    panels = [[panel(p, style, scale) for p, _ in cells] for _, cells in rows]
    col_w = [max(max(panels[r][c].width for r in range(len(rows))), 8 * len(columns[c])) for c in range(len(columns))]
    row_h = [max(im.height for im in row) for row in panels]
    width = sum(col_w) + PAD * (len(columns) + 1)
    height = sum(2 * TEXT + h + TEXT + PAD for h in row_h) + PAD
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    y = PAD
    for r, (title, cells) in enumerate(rows):
        draw.text((PAD, y), title, fill=(0, 0, 0), font=font(12))
        x = PAD
        for c, im in enumerate(panels[r]):
            draw.text((x, y + TEXT), columns[c], fill=(60, 60, 60), font=font(12))
            top = y + 2 * TEXT
            sheet.paste(im, (x, top))
            draw.rectangle([x - 1, top - 1, x + im.width, top + im.height], outline=(120, 120, 120))
            draw.text((x, top + im.height + 2), cells[c][1], fill=(0, 0, 0), font=font(11))
            bar = round(1.0 / resolution * scale)
            if c == 0 and bar < im.width - 40:   # a 1 m scale bar in the lower left of the first panel
                by = top + im.height - 6
                draw.rectangle([x + 4, by - 3, x + 4 + bar, by], fill=(220, 30, 30))
                draw.text((x + 8 + bar, by - 12), "1 m", fill=(220, 30, 30), font=font(11))
            x += col_w[c] + PAD
        y += 2 * TEXT + row_h[r] + TEXT + PAD
    return sheet


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("models", nargs="+", type=Path, help="model.npz files, one column each")
    parser.add_argument("--label", action="append", default=[], help="column titles, in the models' order")
    parser.add_argument("--wall", action="append", default=[], type=parse_box, help="X0,Y0,X1,Y1 of a wall region")
    parser.add_argument("--door", action="append", default=[], type=parse_box, help="X0,Y0,X1,Y1 of a doorway")
    parser.add_argument("--log", action="append", type=Path,
                        help="logs of the counting grid (default: the first model's training scans, held-out removed)")
    parser.add_argument("--truth", type=Path, help="a simulator ground truth (.npz) to show as a column")
    parser.add_argument("--resolution", type=float, default=0.05)
    parser.add_argument("--style", choices=["trinary", "grey"], default="trinary")
    parser.add_argument("--scale", type=int, default=6, help="pixels per cell")
    parser.add_argument("-o", "--out", type=Path, required=True, help="the PNG to write")
    args = parser.parse_args()
    boxes = [("wall", b) for b in args.wall] + [("doorway", b) for b in args.door]
    if not boxes:
        parser.error("give at least one --wall or --door region")
    if args.label and len(args.label) != len(args.models):
        parser.error(f"{len(args.label)} --label for {len(args.models)} models")
    labels = args.label or [m.parent.name or m.stem for m in args.models]
    models = [open_model(m) for m in args.models]
    lattice = RasterGrid(models[0].meta.raster_bounds, args.resolution)
    rasters = [crop_raster(box, lattice) for _, box in boxes]
    grids = grid_crops(models[0], args.log, rasters)
    rows = []
    for (kind, box), raster, grid in zip(boxes, rasters, grids):
        cells = []
        for loaded in models:
            p = model_crop(loaded, raster)
            cells.append((p, f"{int((p >= 0.65).sum())} occupied"))
        cells.append((grid, f"{int((grid >= 0.65).sum())} occupied"))
        if args.truth:
            truth = truth_crop(args.truth, raster)
            cells.append((truth, f"{int(truth.sum())} occupied"))
        x0, y0, x1, y1 = raster.bounds
        rows.append((f"{kind}: x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f} m ({args.style}, "
                     f"{args.resolution:g} m cells)", cells))
    columns = labels + ["counting grid"] + (["ground truth"] if args.truth else [])
    sheet = compose(rows, columns, args.style, args.scale, args.resolution)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    render.save_image(sheet, args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Map images with Pillow only (no matplotlib); the plots are charts.py.

Raster convention: arrays are (H, W) with row 0 at the LOWEST y (world convention, as everywhere in
abhm); images have their top row at the highest y, so every raster is flipped vertically here.
Probabilities are of "occupied"; NaN means unknown and is drawn grey.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from abhm_cli.atomic import atomic_path
from abhm_cli.formats.png import PNG_COMPRESS_LEVEL
from abhm_cli.errors import UsageError

__all__ = [
    "PALETTE",
    "font",
    "text_size",
    "grey_image",
    "colour_image",
    "variance_image",
    "grey_pixels",
    "colour_pixels",
    "variance_pixels",
    "variance_scale",
    "hinge_image",
    "save_image",
]

UNKNOWN_GREY = 205  # the map_server "unknown" grey
NAN_RGB = (160, 160, 160)
# hinge_image keeps the larger side of the map at most this many pixels (lowering pixels_per_metre).
MAX_SIDE = 8000
# Marker radius = MARKER_SCALE * lengthscale: the marker's diameter is one lengthscale.
MARKER_SCALE = 0.5

# Colour maps as evenly spaced anchors, interpolated linearly into 256-entry lookup tables.
# Occupancy: ColorBrewer RdYlBu reversed (blue free, pale yellow uncertain, red occupied).
_OCCUPANCY_ANCHORS = (
    "313695", "4575b4", "74add1", "abd9e9", "e0f3f8", "ffffbf",
    "fee090", "fdae61", "f46d43", "d73027", "a50026",
)
# Variance: viridis (perceptually uniform), sampled at 0, 0.1, ..., 1.
_VIRIDIS_ANCHORS = (
    "440154", "482475", "414487", "355f8d", "2a788e", "21918c",
    "22a884", "44bf70", "7ad151", "bddf26", "fde725",
)
# Lengthscales: a jet-like blue -> cyan -> green -> yellow -> red ramp that stays visible on white.
_LENGTHSCALE_ANCHORS = ("1c1ca0", "0050ff", "00b4f0", "30c060", "f0d000", "ff7800", "c80000")
PALETTE = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (255, 127, 14), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


def _lut(anchors: tuple[str, ...]) -> np.ndarray:
    rgb = np.array([[int(h[i:i + 2], 16) for i in (0, 2, 4)] for h in anchors], dtype=np.float64)
    at = np.linspace(0.0, 1.0, len(anchors))
    grid = np.linspace(0.0, 1.0, 256)
    table = np.stack([np.interp(grid, at, rgb[:, c]) for c in range(3)], axis=1)
    return np.rint(table).astype(np.uint8)


OCCUPANCY_LUT = _lut(_OCCUPANCY_ANCHORS)
VIRIDIS_LUT = _lut(_VIRIDIS_ANCHORS)
LENGTHSCALE_LUT = _lut(_LENGTHSCALE_ANCHORS)


def _raster(values: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} must be a non-empty (H, W) raster, got shape {arr.shape}")
    return arr


def _apply_lut(unit: np.ndarray, lut: np.ndarray) -> np.ndarray:
    """(H, W) values in [0, 1] (NaN allowed) -> (H, W, 3) uint8 colours, NaN grey."""
    nan = np.isnan(unit)
    index = np.rint(np.clip(np.where(nan, 0.0, unit), 0.0, 1.0) * 255).astype(np.intp)
    rgb = lut[index]
    rgb[nan] = NAN_RGB
    return rgb


def grey_pixels(prob: np.ndarray) -> np.ndarray:
    """(H, W) uint8 255 * (1 - p), occupied black, free white, NaN grey 205; rows as given."""
    p = _raster(prob, "prob")
    nan = np.isnan(p)
    grey = np.rint(255.0 * (1.0 - np.clip(np.where(nan, 0.0, p), 0.0, 1.0))).astype(np.uint8)
    grey[nan] = UNKNOWN_GREY
    return grey


def colour_pixels(prob: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: blue free -> pale yellow uncertain -> red occupied; rows as given."""
    return _apply_lut(_raster(prob, "prob"), OCCUPANCY_LUT)


def variance_scale(var: np.ndarray) -> float:
    """The top of the variance colour scale: the 99th percentile of the finite values (else their
    largest positive value, else 1)."""
    v = np.asarray(var, dtype=np.float64)
    finite = v[np.isfinite(v)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    if not math.isfinite(vmax) or vmax <= 0:
        positive = finite[finite > 0]
        vmax = float(positive.max()) if positive.size else 1.0
    return vmax


def variance_pixels(var: np.ndarray, vmax: float) -> np.ndarray:
    """(H, W, 3) uint8 viridis from 0 to ``vmax``; rows as given."""
    v = _raster(var, "var")
    unit = np.where(np.isfinite(v), v / vmax, np.nan)
    return _apply_lut(unit, VIRIDIS_LUT)


def grey_image(prob: np.ndarray) -> Image.Image:
    """Greyscale map: 255 * (1 - p), occupied black, free white, NaN grey 205; top row = highest y."""
    return Image.fromarray(np.ascontiguousarray(grey_pixels(prob)[::-1]))


def colour_image(prob: np.ndarray) -> Image.Image:
    """Occupancy in colour: blue free -> pale yellow uncertain -> red occupied (RGB)."""
    return Image.fromarray(np.ascontiguousarray(colour_pixels(prob)[::-1]))


def variance_image(var: np.ndarray, vmax: float | None = None) -> Image.Image:
    """Variance (or any non-negative field) on viridis from 0 to ``vmax`` (default: 99th percentile)."""
    v = _raster(var, "var")
    if vmax is None:
        vmax = variance_scale(v)
    elif not math.isfinite(vmax) or vmax <= 0:
        positive = v[np.isfinite(v) & (v > 0)]
        vmax = float(positive.max()) if positive.size else 1.0
    return Image.fromarray(np.ascontiguousarray(variance_pixels(v, vmax)[::-1]))


@functools.lru_cache(maxsize=8)
def font(size: int) -> ImageFont.ImageFont | ImageFont.FreeTypeFont:
    try:
        return ImageFont.load_default(size=size)
    except (OSError, ValueError, TypeError):  # a Pillow built without FreeType
        return ImageFont.load_default()


def text_size(draw: ImageDraw.ImageDraw, text: str, size: int) -> tuple[int, int]:
    left, top, right, bottom = draw.textbbox((0, 0), text, font=font(size))
    return int(right - left), int(bottom - top)


def hinge_image(positions: np.ndarray, lengthscales: np.ndarray, bounds: tuple[float, float, float, float],
                pixels_per_metre: float = 20.0, background: np.ndarray | None = None) -> Image.Image:
    """Learned hinges (paper Figure 2e): an ellipse per hinge, coloured and sized by its lengthscale.

    ``positions`` (M, 2) in metres; ``lengthscales`` (M, 2) per axis (x, y) or (M,) isotropic;
    ``bounds`` (xmin, ymin, xmax, ymax). Each marker's per-axis radius is MARKER_SCALE times the
    lengthscale (clipped to [1 px, 5 % of the larger image side]); colour by the mean of the two
    lengthscales from blue (smallest) to red (largest). Large markers are drawn first so small ones
    stay visible. ``background``: an occupancy raster (row 0 lowest y) covering ``bounds``, drawn
    faintly. A colour bar with tick labels in metres sits on the right.
    """
    pos, ls = _hinge_arrays(positions, lengthscales)
    xmin, ymin, xmax, ymax = (float(b) for b in bounds)
    if not (xmax > xmin and ymax > ymin) or pixels_per_metre <= 0:
        raise ValueError("bounds must be (xmin, ymin, xmax, ymax) with xmax > xmin, ymax > ymin")
    ppm = min(float(pixels_per_metre), MAX_SIDE / max(xmax - xmin, ymax - ymin))
    width = max(1, math.ceil((xmax - xmin) * ppm))
    height = max(1, math.ceil((ymax - ymin) * ppm))
    bar_width = 96
    image = Image.new("RGB", (width + bar_width, max(height, 160)), "white")
    image.paste(_faint_background(background, (width, height)), (0, 0))

    mean_ls = ls.mean(axis=1)
    ok = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(ls), axis=1) & (mean_ls > 0)
    lo, hi = _value_range(mean_ls[ok])
    draw = ImageDraw.Draw(image)
    max_radius = max(2.0, 0.05 * max(width, height))
    radii = np.clip(ls * ppm * MARKER_SCALE, 1.0, max_radius)
    centres = np.stack([(pos[:, 0] - xmin) * ppm, (ymax - pos[:, 1]) * ppm], axis=1)
    colours = LENGTHSCALE_LUT[np.rint(np.clip((mean_ls - lo) / (hi - lo), 0, 1) * 255).astype(np.intp)] \
        if ok.any() else np.zeros((len(pos), 3), np.uint8)
    for i in np.flatnonzero(ok)[np.argsort(-mean_ls[ok], kind="stable")]:
        (cx, cy), (rx, ry) = centres[i], radii[i]
        fill = tuple(int(c) for c in colours[i])
        outline = tuple(int(c * 0.6) for c in colours[i]) if min(rx, ry) >= 3 else None
        draw.ellipse([cx - rx, cy - ry, cx + rx, cy + ry], fill=fill, outline=outline)
    _colour_bar(image, draw, (width + 14, 10, width + 30, image.height - 10), lo, hi)
    return image


def _hinge_arrays(positions: np.ndarray, lengthscales: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(positions, np.float64)
    ls = np.asarray(lengthscales, np.float64)
    if ls.ndim == 1:
        ls = np.repeat(ls[:, None], 2, axis=1)
    if pos.ndim != 2 or pos.shape[1] != 2 or ls.shape != pos.shape:
        raise ValueError(f"positions {pos.shape} and lengthscales {ls.shape} must both be (M, 2)")
    return pos, ls


def _value_range(values: np.ndarray) -> tuple[float, float]:
    if values.size == 0:
        return 0.0, 1.0
    lo, hi = float(values.min()), float(values.max())
    if hi - lo <= 1e-9 * max(hi, 1e-12):
        return lo * 0.9, hi * 1.1
    return lo, hi


def _faint_background(background: np.ndarray | None, size: tuple[int, int]) -> Image.Image:
    white = Image.new("RGB", size, "white")
    if background is None:
        return white
    grey = grey_image(background).convert("RGB").resize(size, Image.Resampling.NEAREST)
    return Image.blend(white, grey, 0.35)


def _colour_bar(image: Image.Image, draw: ImageDraw.ImageDraw, box: tuple[int, int, int, int],
                lo: float, hi: float, font_size: int = 11) -> None:
    x0, y0, x1, y1 = box
    rows = y1 - y0
    unit = np.linspace(1.0, 0.0, rows)  # top = largest
    strip = LENGTHSCALE_LUT[np.rint(unit * 255).astype(np.intp)]
    image.paste(Image.fromarray(np.repeat(strip[:, None, :], x1 - x0, axis=1)), (x0, y0))
    draw.rectangle([x0, y0, x1, y1], outline=(0, 0, 0))
    for value in np.linspace(lo, hi, 5):
        y = y1 - (value - lo) / (hi - lo) * rows
        draw.line([(x1, y), (x1 + 4, y)], fill=(0, 0, 0))
        label = f"{value:.3g} m"
        _, h = text_size(draw, label, font_size)
        draw.text((x1 + 7, y - h / 2 - 2), label, fill=(0, 0, 0), font=font(font_size))


def save_image(image: Image.Image, path: Path) -> None:
    """Write ``image`` atomically; the format comes from the file's suffix (.png, .jpg, .pgm, ...)."""
    target = Path(path)
    fmt = Image.registered_extensions().get(target.suffix.lower())
    if fmt is None:
        raise UsageError(target, f"unknown image type {target.suffix or '(no suffix)'}; use .png")
    if fmt == "JPEG" and image.mode not in ("L", "RGB"):
        image = image.convert("RGB")
    with atomic_path(target) as tmp:
        image.save(tmp, format=fmt, **({"compress_level": PNG_COMPRESS_LEVEL} if fmt == "PNG" else {}))

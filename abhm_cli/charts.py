"""Charts with Pillow only (no matplotlib): the ROC curves of ``evaluate``, the ELBO curve of
``build`` and the line charts of the benchmarks (several series, log axes, reference lines), all on
one set of axes (``_Axes``: data -> pixels, ticks, frame).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
from PIL import Image, ImageDraw

from abhm_cli.render import PALETTE, font, text_size

__all__ = ["roc_image", "line_plot", "line_chart", "side_by_side"]

# One line of a chart: its legend label, x values, y values.
Series = tuple[str, Sequence[float], Sequence[float]]


def _vertical_text(image: Image.Image, text: str, centre: tuple[int, int], size: int) -> None:
    """Paste ``text`` rotated 90 degrees (reading upwards) centred at ``centre``."""
    probe = ImageDraw.Draw(image)
    w, h = text_size(probe, text, size)
    label = Image.new("RGBA", (w + 4, h + 6), (255, 255, 255, 0))
    ImageDraw.Draw(label).text((2, 0), text, fill=(0, 0, 0, 255), font=font(size))
    label = label.rotate(90, expand=True)
    image.paste(label, (centre[0] - label.width // 2, centre[1] - label.height // 2), label)


def _nice_ticks(lo: float, hi: float, count: int = 5) -> np.ndarray:
    span = hi - lo
    raw = span / max(count, 1)
    magnitude = 10.0 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * magnitude >= raw * 0.999)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = np.arange(first, hi + step * 1e-6, step)
    return np.round(ticks / step) * step


def _tick_label(value: float, ticks: np.ndarray) -> str:
    """Fixed-point with as many decimals as the tick step needs; scientific for huge or tiny ranges."""
    step = float(ticks[1] - ticks[0]) if ticks.size > 1 else 1.0
    largest = float(np.max(np.abs(ticks))) if ticks.size else 1.0
    if abs(value) < step * 1e-6:
        value = 0.0
    if largest >= 1e7 or step < 1e-4:
        digits = max(2, min(10, int(math.ceil(math.log10(max(largest / step, 1.0)))) + 1))
        return f"{value:.{digits}g}"
    decimals = 0
    while decimals < 6 and abs(round(step, decimals) - step) > 1e-9 * step:
        decimals += 1
    return f"{value:.{decimals}f}"


def _padded_range(values: np.ndarray, pad: float) -> tuple[float, float]:
    lo, hi = float(values.min()), float(values.max())
    if hi - lo <= 1e-12 * max(1.0, abs(lo), abs(hi)):
        half = max(abs(lo) * 0.1, 0.5)
        return lo - half, hi + half
    margin = (hi - lo) * pad
    return lo - margin, hi + margin


class _Axes:
    """A rectangle of the image with linear data -> pixel maps, a frame and labelled ticks."""

    def __init__(self, image: Image.Image, box: tuple[int, int, int, int],
                 xrange: tuple[float, float], yrange: tuple[float, float]) -> None:
        self.image = image
        self.draw = ImageDraw.Draw(image)
        self.left, self.top, self.right, self.bottom = box
        self.xrange, self.yrange = xrange, yrange

    def pixels(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        (x0, x1), (y0, y1) = self.xrange, self.yrange
        px = self.left + (np.asarray(x, np.float64) - x0) / (x1 - x0) * (self.right - self.left)
        py = self.bottom - (np.asarray(y, np.float64) - y0) / (y1 - y0) * (self.bottom - self.top)
        return np.stack([px, py], axis=1)

    def frame(self, xticks: np.ndarray, yticks: np.ndarray, font_size: int = 11,
              xlabel: Callable[[float], str] | None = None, ylabel: Callable[[float], str] | None = None) -> None:
        """Grid lines and labelled ticks at ``xticks`` / ``yticks`` (axis units); ``xlabel`` /
        ``ylabel``: the label of a tick (default: fixed point as the tick step needs)."""
        d = self.draw
        for t in xticks:
            (px, _), = self.pixels(np.array([t]), np.array([self.yrange[0]]))
            d.line([(px, self.top), (px, self.bottom)], fill=(232, 232, 232))
            d.line([(px, self.bottom), (px, self.bottom + 4)], fill=(0, 0, 0))
            label = xlabel(float(t)) if xlabel else _tick_label(float(t), xticks)
            w, _ = text_size(d, label, font_size)
            d.text((px - w / 2, self.bottom + 6), label, fill=(0, 0, 0), font=font(font_size))
        for t in yticks:
            (_, py), = self.pixels(np.array([self.xrange[0]]), np.array([t]))
            d.line([(self.left, py), (self.right, py)], fill=(232, 232, 232))
            d.line([(self.left - 4, py), (self.left, py)], fill=(0, 0, 0))
            label = ylabel(float(t)) if ylabel else _tick_label(float(t), yticks)
            w, h = text_size(d, label, font_size)
            d.text((self.left - 7 - w, py - h / 2 - 2), label, fill=(0, 0, 0), font=font(font_size))
        d.rectangle([self.left, self.top, self.right, self.bottom], outline=(0, 0, 0))

    def polyline(self, x: np.ndarray, y: np.ndarray, colour: tuple[int, int, int], width: int = 2) -> None:
        points = np.rint(self.pixels(x, y)).astype(np.int64)
        # Consecutive points on the same pixel add nothing: 10^7-point curves shrink to ~W + H points.
        keep = np.ones(len(points), dtype=bool)
        keep[1:] = np.any(points[1:] != points[:-1], axis=1)
        points = points[keep]
        if len(points) == 1:
            x0, y0 = points[0]
            self.draw.ellipse([x0 - width, y0 - width, x0 + width, y0 + width], fill=colour)
        elif len(points) > 1:
            self.draw.line([tuple(p) for p in points.tolist()], fill=colour, width=width, joint="curve")

    def dashed(self, start: tuple[float, float], end: tuple[float, float], colour: tuple[int, int, int]) -> None:
        (ax, ay), (bx, by) = self.pixels(np.array([start[0], end[0]]), np.array([start[1], end[1]]))
        length = math.hypot(bx - ax, by - ay)
        dash = 6.0
        for s in np.arange(0.0, length, 2 * dash):
            e = min(s + dash, length)
            self.draw.line([(ax + (bx - ax) * s / length, ay + (by - ay) * s / length),
                            (ax + (bx - ax) * e / length, ay + (by - ay) * e / length)], fill=colour)


def roc_image(curves: dict[str, tuple[np.ndarray, np.ndarray, float]], size: int = 480) -> Image.Image:
    """ROC curves, one per method: axes, chance diagonal and a legend "name (AUC 0.973)"."""
    if size < 160:
        raise ValueError("size must be at least 160 pixels")
    image = Image.new("RGB", (size, size), "white")
    axes = _Axes(image, (52, 14, size - 14, size - 44), (0.0, 1.0), (0.0, 1.0))
    ticks = np.linspace(0.0, 1.0, 6)
    axes.frame(ticks, ticks)
    axes.dashed((0.0, 0.0), (1.0, 1.0), (150, 150, 150))
    entries: list[tuple[str, tuple[int, int, int]]] = []
    for i, (name, (fpr, tpr, auc)) in enumerate(curves.items()):
        colour = PALETTE[i % len(PALETTE)]
        fpr, tpr = np.asarray(fpr, np.float64), np.asarray(tpr, np.float64)
        ok = np.isfinite(fpr) & np.isfinite(tpr)
        if ok.any():
            axes.polyline(fpr[ok], tpr[ok], colour)
        entries.append((f"{name} (AUC {auc:.3f})", colour))
    draw = axes.draw
    _label_axes(image, axes, "false positive rate", "true positive rate")
    _legend(draw, entries, (axes.right - 8, axes.bottom - 8))
    return image


def _label_axes(image: Image.Image, axes: _Axes, xlabel: str, ylabel: str, font_size: int = 12) -> None:
    draw = axes.draw
    w, _ = text_size(draw, xlabel, font_size)
    draw.text(((axes.left + axes.right - w) / 2, axes.bottom + 22), xlabel, fill=(0, 0, 0), font=font(font_size))
    _vertical_text(image, ylabel, (10, (axes.top + axes.bottom) // 2), font_size)


def _legend_size(draw: ImageDraw.ImageDraw, entries: list[tuple[str, tuple[int, int, int]]],
                 font_size: int = 11) -> tuple[int, int]:
    return max(text_size(draw, text, font_size)[0] for text, _ in entries) + 34, 16 * len(entries) + 8


def _legend(draw: ImageDraw.ImageDraw, entries: list[tuple[str, tuple[int, int, int]]],
            bottom_right: tuple[int, int], font_size: int = 11) -> None:
    if not entries:
        return
    line_h = 16
    width, height = _legend_size(draw, entries, font_size)
    x1, y1 = bottom_right
    x0, y0 = x1 - width, y1 - height
    draw.rectangle([x0, y0, x1, y1], fill=(255, 255, 255), outline=(120, 120, 120))
    for i, (text, colour) in enumerate(entries):
        y = y0 + 4 + i * line_h
        draw.line([(x0 + 6, y + line_h / 2), (x0 + 24, y + line_h / 2)], fill=colour, width=3)
        draw.text((x0 + 30, y + 1), text, fill=(0, 0, 0), font=font(font_size))


def line_plot(xs: np.ndarray, ys: np.ndarray, title: str, xlabel: str, ylabel: str,
              size: tuple[int, int] = (640, 400)) -> Image.Image:
    """A single line with labelled axes (used for the ELBO curve); non-finite points are skipped."""
    width, height = size
    if width < 200 or height < 150:
        raise ValueError("size must be at least 200 x 150 pixels")
    x = np.asarray(xs, np.float64).ravel()
    y = np.asarray(ys, np.float64).ravel()
    if x.shape != y.shape:
        raise ValueError(f"{x.size} x values for {y.size} y values")
    ok = np.isfinite(x) & np.isfinite(y)
    image = Image.new("RGB", (width, height), "white")
    xr = _padded_range(x[ok], 0.0) if ok.any() else (0.0, 1.0)
    yr = _padded_range(y[ok], 0.05) if ok.any() else (0.0, 1.0)
    axes = _Axes(image, (78, 30, width - 18, height - 46), xr, yr)
    axes.frame(_nice_ticks(*xr), _nice_ticks(*yr))
    if ok.any():
        axes.polyline(x[ok], y[ok], PALETTE[0])
    else:
        axes.draw.text((axes.left + 10, axes.top + 10), "no finite values", fill=(200, 0, 0), font=font(12))
    tw, _ = text_size(axes.draw, title, 14)
    axes.draw.text(((width - tw) / 2, 8), title, fill=(0, 0, 0), font=font(14))
    _label_axes(image, axes, xlabel, ylabel)
    return image


def _log_ticks(lo: float, hi: float) -> np.ndarray:
    """Tick positions (log10 units) of a log axis spanning 10**lo .. 10**hi: the decades, or
    1, 2, 5 times them when fewer than two decades fall inside."""
    decades = range(math.floor(lo), math.ceil(hi) + 1)
    ticks = [float(d) for d in decades if lo - 1e-9 <= d <= hi + 1e-9]
    if len(ticks) < 2:
        ticks = [math.log10(m) + d for d in decades for m in (1, 2, 5) if lo - 1e-9 <= math.log10(m) + d <= hi + 1e-9]
    return np.array(ticks)


def _log_label(position: float) -> str:
    value = 10.0 ** position
    if abs(value) >= 1e5 or abs(value) < 1e-3:
        mantissa, exponent = f"{value:.0e}".split("e")
        return f"{mantissa}e{int(exponent)}"
    return f"{value:.4g}"


def line_chart(series: Sequence[Series], *, title: str, xlabel: str, ylabel: str, logx: bool = False,
               logy: bool = False, hlines: Sequence[tuple[float, str]] = (),
               size: tuple[int, int] = (560, 380)) -> Image.Image:
    """Lines with markers, one per (label, xs, ys), a legend in the corner they leave most free, and
    dashed horizontal reference lines ``hlines`` (value, label). Points that are not finite (or not
    positive on a log axis) are left out."""
    width, height = size
    image = Image.new("RGB", size, "white")

    def axis(values: Sequence[float], log: bool) -> np.ndarray:
        v = np.asarray([np.nan if x is None else x for x in values], dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(v > 0, np.log10(np.where(v > 0, v, 1.0)), np.nan) if log else v

    lines = [(label, axis(xs, logx), axis(ys, logy)) for label, xs, ys in series]
    lines = [(label, x[ok], y[ok]) for label, x, y in lines for ok in [np.isfinite(x) & np.isfinite(y)]]
    refs = [(float(y), label) for (y, label), v in zip(hlines, axis([y for y, _ in hlines], logy)) if np.isfinite(v)]
    ref_values = axis([y for y, _ in refs], logy)
    xs = np.concatenate([x for _, x, _ in lines] + [np.zeros(0)])
    ys = np.concatenate([y for _, _, y in lines] + [ref_values])
    box = (74, 30, width - 16, height - 50)
    if not xs.size or not ys.size:
        ImageDraw.Draw(image).text((box[0], box[1]), "no data", fill=(200, 0, 0), font=font(12))
        return image
    axes = _Axes(image, box, _padded_range(xs, 0.06), _padded_range(ys, 0.06))
    axes.frame(_log_ticks(*axes.xrange) if logx else _nice_ticks(*axes.xrange),
               _log_ticks(*axes.yrange) if logy else _nice_ticks(*axes.yrange),
               xlabel=_log_label if logx else None, ylabel=_log_label if logy else None)
    # what is drawn, to place the legend where it hides least: the lines' points, 10 points along every
    # segment, and the reference lines with their labels
    drawn = [np.zeros((0, 2))]
    for (_, label), y in zip(refs, ref_values):
        axes.dashed((axes.xrange[0], y), (axes.xrange[1], y), (120, 120, 120))
        (_, py), = axes.pixels(np.array([axes.xrange[0]]), np.array([y]))
        axes.draw.text((axes.left + 6, py - 14), label, fill=(90, 90, 90), font=font(11))
        drawn.append(np.column_stack([np.linspace(axes.left, axes.right, 40), np.full(40, py - 7.0)]))
    entries: list[tuple[str, tuple[int, int, int]]] = []
    for i, (label, x, y) in enumerate(lines):
        colour = PALETTE[i % len(PALETTE)]
        if x.size > 1:
            axes.polyline(x, y, colour)
        points = axes.pixels(x, y)
        for cx, cy in points:
            axes.draw.ellipse([cx - 3, cy - 3, cx + 3, cy + 3], fill=colour)
        steps = np.linspace(0.0, 1.0, 11)[:, None, None]
        drawn.append((points[:-1] + steps * (points[1:] - points[:-1])).reshape(-1, 2) if len(points) > 1 else points)
        entries.append((label, colour))
    if entries:
        along = np.concatenate(drawn)
        w, h = _legend_size(axes.draw, entries)
        corners = [(axes.left + 8 + w, axes.top + 8 + h), (axes.right - 8, axes.top + 8 + h),
                   (axes.right - 8, axes.bottom - 8), (axes.left + 8 + w, axes.bottom - 8)]

        def covered(corner: tuple[int, int]) -> int:
            x1, y1 = corner
            inside = (along[:, 0] >= x1 - w - 4) & (along[:, 0] <= x1 + 4) & (along[:, 1] >= y1 - h - 4) & \
                (along[:, 1] <= y1 + 4)
            return int(inside.sum())

        _legend(axes.draw, entries, min(corners, key=covered))
    tw, _ = text_size(axes.draw, title, 13)
    axes.draw.text(((width - tw) / 2, 8), title, fill=(0, 0, 0), font=font(13))
    _label_axes(image, axes, xlabel, ylabel, font_size=11)
    return image


def side_by_side(images: Sequence[Image.Image]) -> Image.Image:
    """The images in one row, top-aligned on white."""
    sheet = Image.new("RGB", (sum(im.width for im in images), max(im.height for im in images)), "white")
    x = 0
    for im in images:
        sheet.paste(im, (x, 0))
        x += im.width
    return sheet

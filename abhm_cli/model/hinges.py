"""Hinge placement (paper section 3.1, experiment 2): grid, Monte Carlo and quasi-random sequences."""

from __future__ import annotations

import math

import numpy as np
import torch

Bounds = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax

# Faure & Lemieux (2009) multipliers for the generalised (scrambled) Halton sequence, one per base.
_FAURE_LEMIEUX = {2: 1, 3: 2}


def grid_shape(bounds: Bounds, spacing: float) -> tuple[int, int]:
    xmin, ymin, xmax, ymax = bounds
    nx = max(1, int(math.floor((xmax - xmin) / spacing)) + 1)
    ny = max(1, int(math.floor((ymax - ymin) / spacing)) + 1)
    return nx, ny


def grid(bounds: Bounds, spacing: float) -> np.ndarray:
    """A regular grid at ``spacing``, centred in the bounds."""
    xmin, ymin, xmax, ymax = bounds
    nx, ny = grid_shape(bounds, spacing)
    x0 = xmin + ((xmax - xmin) - (nx - 1) * spacing) / 2
    y0 = ymin + ((ymax - ymin) - (ny - 1) * spacing) / 2
    gx, gy = np.meshgrid(x0 + spacing * np.arange(nx), y0 + spacing * np.arange(ny))
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def _radical_inverse(indices: np.ndarray, base: int, multiplier: int = 1) -> np.ndarray:
    """Van der Corput radical inverse; digits permuted by d -> (multiplier * d) mod base."""
    result = np.zeros(indices.shape, dtype=np.float64)
    remaining = indices.astype(np.int64).copy()
    scale = 1.0 / base
    while np.any(remaining > 0):
        digit = remaining % base
        result += ((multiplier * digit) % base) * scale
        remaining //= base
        scale /= base
    return result


def halton(count: int, bounds: Bounds, *, generalised: bool = False, skip: int = 20) -> np.ndarray:
    indices = np.arange(skip, skip + count)
    unit = np.stack(
        [_radical_inverse(indices, b, _FAURE_LEMIEUX[b] if generalised else 1) for b in (2, 3)], axis=1
    )
    return _scale(unit, bounds)


def sobol(count: int, bounds: Bounds, seed: int) -> np.ndarray:
    engine = torch.quasirandom.SobolEngine(2, scramble=True, seed=seed)
    return _scale(engine.draw(count, dtype=torch.float64).numpy(), bounds)


def monte_carlo(count: int, bounds: Bounds, seed: int) -> np.ndarray:
    return _scale(np.random.default_rng(seed).random((count, 2)), bounds)


def _scale(unit: np.ndarray, bounds: Bounds) -> np.ndarray:
    xmin, ymin, xmax, ymax = bounds
    return np.stack([xmin + unit[:, 0] * (xmax - xmin), ymin + unit[:, 1] * (ymax - ymin)], axis=1)


def place_hinges(method: str, bounds: Bounds, spacing: float, seed: int) -> np.ndarray:
    """(M, 2) hinge positions. Every method places as many hinges as the grid at ``spacing`` would."""
    if method == "grid":
        return grid(bounds, spacing)
    nx, ny = grid_shape(bounds, spacing)
    count = nx * ny
    if method == "mc":
        return monte_carlo(count, bounds, seed)
    if method == "halton":
        return halton(count, bounds)
    if method == "ghalton":
        return halton(count, bounds, generalised=True)
    if method == "sobol":
        return sobol(count, bounds, seed)
    raise ValueError(f"unknown placement {method!r}")


# -- placement from the data -------------------------------------------------------------------
CELL_KEY_LIMIT = 1 << 30  # cells per axis: coordinates must stay within +-2^30 cells of the origin


def _cell_keys(xy: np.ndarray, spacing: float) -> np.ndarray:
    cells = np.floor(np.asarray(xy, dtype=np.float64) / spacing).astype(np.int64)
    return (cells[:, 0] + CELL_KEY_LIMIT) * (2 * CELL_KEY_LIMIT) + (cells[:, 1] + CELL_KEY_LIMIT)


def _key_centres(keys: np.ndarray, spacing: float) -> np.ndarray:
    ix = keys // (2 * CELL_KEY_LIMIT) - CELL_KEY_LIMIT
    iy = keys % (2 * CELL_KEY_LIMIT) - CELL_KEY_LIMIT
    return np.stack([(ix + 0.5) * spacing, (iy + 0.5) * spacing], axis=1)


def surface_hinges(hits: np.ndarray, spacing: float, scans: np.ndarray | None = None, min_scans: int = 1) -> np.ndarray:
    """One hinge per ``spacing`` cell holding hits (of at least ``min_scans`` distinct scans), at the mean
    of its hits: kernels on the surfaces the beams ended on, sorted by cell."""
    if hits.shape[0] == 0:
        return np.zeros((0, 2))
    keys, inverse, counts = np.unique(_cell_keys(hits, spacing), return_inverse=True, return_counts=True)
    centres = np.stack([np.bincount(inverse, hits[:, 0]) / counts, np.bincount(inverse, hits[:, 1]) / counts], axis=1)
    if min_scans > 1 and scans is not None:
        seen = np.unique(np.stack([inverse.astype(np.int64), np.asarray(scans, dtype=np.int64)], axis=1), axis=0)
        centres = centres[np.bincount(seen[:, 0], minlength=keys.shape[0]) >= min_scans]
    return centres


BITMAP_CELLS = 1 << 26  # a bounding box of at most this many cells is marked in a bitmap, not sorted


def swept_cells(origins: np.ndarray, directions: np.ndarray, lengths: np.ndarray, spacing: float,
                chunk: int = 1 << 18) -> np.ndarray:
    """Centres of the ``spacing`` cells that the segments origin + d * direction, d in [0, length],
    pass through (sampled every half cell, both ends included), sorted by cell.

    Cells are marked in a bitmap over the segments' bounding box when it is small (the usual case,
    no sort), else collected as sorted unique keys, so that one far outlier costs time, not memory."""
    if lengths.shape[0] == 0:
        return np.zeros((0, 2))
    lengths = np.maximum(lengths, 0)
    ends = origins + lengths[:, None] * directions
    lo = np.floor(np.minimum(origins.min(axis=0), ends.min(axis=0)) / spacing)
    hi = np.floor(np.maximum(origins.max(axis=0), ends.max(axis=0)) / spacing)
    nx, ny = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
    bitmap = np.zeros(nx * ny, dtype=bool) if nx * ny <= BITMAP_CELLS else None
    # in cell units relative to the box, so each sample is one multiply-add per axis
    ox, oy = origins[:, 0] / spacing - lo[0], origins[:, 1] / spacing - lo[1]
    step = 0.5
    ux, uy = directions[:, 0] * step, directions[:, 1] * step
    counts = np.floor(lengths / (spacing * step)).astype(np.int64) + 1
    last = lengths / spacing
    found: list[np.ndarray] = []
    total = np.cumsum(counts)
    cuts = np.searchsorted(total, np.arange(chunk, int(total[-1]), chunk), side="right")
    edges = np.unique(np.concatenate([[0], cuts, [lengths.shape[0]]]))
    for start, stop in zip(edges[:-1].tolist(), edges[1:].tolist()):
        n = counts[start:stop]
        owner = np.repeat(np.arange(start, stop), n)
        k = np.arange(owner.shape[0]) - np.repeat(np.cumsum(n) - n, n)
        ix = np.floor(ox[owner] + k * ux[owner]).astype(np.int64)
        iy = np.floor(oy[owner] + k * uy[owner]).astype(np.int64)
        # the far end of each segment too (the samples stop up to half a cell before it)
        ex = np.floor(ox[start:stop] + last[start:stop] * directions[start:stop, 0]).astype(np.int64)
        ey = np.floor(oy[start:stop] + last[start:stop] * directions[start:stop, 1]).astype(np.int64)
        ix, iy = np.concatenate([ix, ex]), np.concatenate([iy, ey])
        np.clip(ix, 0, nx - 1, out=ix)
        np.clip(iy, 0, ny - 1, out=iy)
        if bitmap is not None:
            bitmap[ix * ny + iy] = True
        else:
            found.append(np.unique(ix * ny + iy))
            if len(found) > 8:
                found = [np.unique(np.concatenate(found))]
    flat = np.flatnonzero(bitmap) if bitmap is not None else np.unique(np.concatenate(found))
    return np.stack([(flat // ny + lo[0] + 0.5) * spacing, (flat % ny + lo[1] + 0.5) * spacing], axis=1)


def occupied_cells(points: np.ndarray, spacing: float) -> np.ndarray:
    """Centres of the ``spacing`` cells holding points, sorted by cell."""
    if points.shape[0] == 0:
        return np.zeros((0, 2))
    return _key_centres(np.unique(_cell_keys(points, spacing)), spacing)

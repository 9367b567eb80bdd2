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

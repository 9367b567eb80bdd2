"""Construct an ABHM from the training samples and the model settings.

Placement ``data`` (the default) puts hinges only where the samples are, so memory follows the mapped
area and never the bounding box of the data (one stray point costs a hinge, not a bounding box):

- open-space hinges at the centres of the ``hinge_spacing`` cells that beams swept or ended in;
- surface hinges, one per ``surface_spacing`` cell holding hits, at the mean of its hits: small kernels
  that can draw a wall as thin as the evidence for it.

Each hinge's priors follow from the spacing it was placed at (model/priors.py): a prior lengthscale
of 0.7 spacings, a position std of one spacing, kernels truncated at ``cutoff`` prior lengthscales.
The other placements (grid, mc, halton, ghalton, sobol) fill the bounding box, as in the paper's
experiments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from abhm_cli.config import ModelSettings
from abhm_cli.limits import require_memory
from abhm_cli.model.abhm import ABHM
from abhm_cli.model.hinges import (BITMAP_CELLS, Bounds, grid_shape, occupied_cells, place_hinges, surface_hinges,
                                   swept_cells)
from abhm_cli.model.priors import derive_priors
from abhm_cli.scan import Samples


def hinge_bounds(xy: np.ndarray, margin: float) -> Bounds:
    lo = xy.min(axis=0) - margin
    hi = xy.max(axis=0) + margin
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


ISOLATED = 2.0  # metres: an open-space hinge with no other in its or the 8 neighbouring cells this size is stray


@dataclass
class HingePlan:
    """Where the hinges go and the spacing each was placed at."""

    positions: np.ndarray   # (M, 2)
    spacing: np.ndarray     # (M,)
    open_hinges: int
    surface_hinges: int

    def isolated(self, cell: float = ISOLATED) -> np.ndarray:
        """Positions of the open-space hinges with no other hinge in their ``cell``-sized cell or the 8
        around it: samples far from all others (a bad pose or point, or a stray long beam)."""
        opened = self.positions[: self.open_hinges]
        cells = np.floor(opened / cell).astype(np.int64)
        own = cells[:, 0] * (1 << 32) + cells[:, 1]
        keys, counts = np.unique(own, return_counts=True)
        company = counts[np.searchsorted(keys, own)] > 1
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                if (dx or dy) and keys.size:
                    near = own + dx * (1 << 32) + dy
                    company |= keys[np.minimum(np.searchsorted(keys, near), keys.size - 1)] == near
        return opened[~company]


def bounding_box_hinges(bounds: Bounds, settings: ModelSettings) -> int:
    """How many hinges a bounding-box placement of ``settings`` puts in ``bounds``."""
    nx, ny = grid_shape(bounds, settings.hinge_spacing)
    return nx * ny


# Bytes a parameter row of a hinge holds while a model trains (``ABHM.theta`` has 6 R + 4 rows for R
# kernels): the parameter, its Adam moments and gradients, its rows of the hinge table and of its
# gradient (float32), measured with margin: 400 bytes a hinge of one kernel.
BYTES_PER_ROW = 40


def hinge_bytes(kernels: int) -> int:
    """Bytes a hinge of ``kernels`` kernels holds while the model trains."""
    return BYTES_PER_ROW * (6 * kernels + 4)


def require_hinges(count: int, what: str, advice: str, kernels: int = 1) -> None:
    """Refuse, before allocating, a model of ``count`` hinges of ``kernels`` kernels each that would not
    fit in memory."""
    require_memory(count * hinge_bytes(kernels), f"{what} ({count:,} hinges"
                   + (f" of {kernels} kernels" if kernels > 1 else "") + ")", advice)


SEGMENTS_PER_SWEEP = 1 << 18   # free segments swept at once: bounds the float64 copies (40 B a segment)


def plan_hinges(samples: Samples, bounds: Bounds, settings: ModelSettings, seed: int) -> HingePlan:
    if settings.placement != "data":
        xmin, ymin, xmax, ymax = bounds
        require_hinges(bounding_box_hinges(bounds, settings),
                       f"a {settings.placement} placement over the {xmax - xmin:.4g} x {ymax - ymin:.4g} m "
                       f"bounding box at model.hinge_spacing {settings.hinge_spacing:g} m",
                       "use model.placement data (hinges only where the samples are), a coarser model.hinge_spacing "
                       "or a smaller model.bounds_margin" + _fewer_kernels(settings), kernels_of(settings))
        positions = place_hinges(settings.placement, bounds, settings.hinge_spacing, seed)
        return HingePlan(positions, np.full(positions.shape[0], settings.hinge_spacing), positions.shape[0], 0)
    hits = samples.points.xy[samples.points.occupied == 1]
    free_points = samples.points.xy[samples.points.occupied == 0]
    free = samples.free
    sweep = float(np.sum(np.floor(np.maximum(free.length, 0) / (settings.hinge_spacing / 2)) + 2))
    nx, ny = grid_shape(bounds, settings.hinge_spacing)
    if nx * ny > BITMAP_CELLS:  # no bitmap: the cells are collected as keys, at most one a sample point
        require_memory(16 * sweep, f"finding the cells the beams swept at model.hinge_spacing "
                                   f"{settings.hinge_spacing:g} m ({sweep:.3g} sample points)",
                       "use a coarser model.hinge_spacing")
    swept = []
    for start in range(0, len(free.scan), SEGMENTS_PER_SWEEP):  # float64 copies of a chunk at a time
        part = free.select(slice(start, start + SEGMENTS_PER_SWEEP))
        swept.append(swept_cells(np.stack([part.ox, part.oy], axis=1),
                                 np.stack([part.dx, part.dy], axis=1).astype(np.float64),
                                 part.length.astype(np.float64), settings.hinge_spacing))
    reached = occupied_cells(np.concatenate([hits, free_points, *swept]), settings.hinge_spacing)
    parts = [reached]
    spacing = [np.full(reached.shape[0], settings.hinge_spacing)]
    surface = np.zeros((0, 2))
    if settings.surface_spacing > 0 and not settings.aggregation_lengthscales:
        hit_scans = samples.points.scan[samples.points.occupied == 1]
        surface = surface_hinges(hits, settings.surface_spacing, hit_scans, settings.surface_min_scans)
        parts.append(surface)
        spacing.append(np.full(surface.shape[0], settings.surface_spacing))
    plan = HingePlan(np.concatenate(parts), np.concatenate(spacing), reached.shape[0], surface.shape[0])
    require_hinges(plan.positions.shape[0], f"a model of {plan.open_hinges:,} open-space hinges at "
                   f"model.hinge_spacing {settings.hinge_spacing:g} m and {plan.surface_hinges:,} surface hinges at "
                   f"model.surface_spacing {settings.surface_spacing:g} m",
                   "use a coarser model.hinge_spacing or model.surface_spacing" + _fewer_kernels(settings),
                   kernels_of(settings))
    return plan


def kernels_of(settings: ModelSettings) -> int:
    """Kernels per hinge: one learned kernel, or the aggregated lengthscales."""
    return max(1, len(settings.aggregation_lengthscales))


def _fewer_kernels(settings: ModelSettings) -> str:
    return ", or fewer model.aggregation_lengthscales" if len(settings.aggregation_lengthscales) > 1 else ""


def make_model(plan: HingePlan, settings: ModelSettings, occupied_fraction: float) -> ABHM:
    priors = derive_priors(settings.priors, settings.hinge_spacing)
    scale = plan.spacing / settings.hinge_spacing
    if settings.aggregation_lengthscales:
        radius = np.full(plan.spacing.shape[0], settings.cutoff * max(settings.aggregation_lengthscales))
    else:
        radius = settings.cutoff * priors.lengthscale * scale
    fraction = min(max(occupied_fraction, 1e-3), 1 - 1e-3)
    return ABHM(
        plan.positions,
        priors,
        radius=radius,
        hinge_spacing=plan.spacing,
        priors_spacing=settings.hinge_spacing,
        fixed_lengthscales=settings.aggregation_lengthscales or None,
        learn_positions=settings.learn_positions,
        learn_lengthscales=settings.learn_lengthscales,
        bias=math.log(fraction / (1 - fraction)),
    )

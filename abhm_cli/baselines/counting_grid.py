"""Counting grid: the wall-sharpness reference of GUIDE §8, on a map's own raster cells.

Per beam (a valid range: finite and positive, from a scan with a finite pose):
- a beam shorter than the max range (the smaller of the settings' and the scan's) is a hit: the
  cell holding its endpoint gets one hit;
- points are sampled every half cell along the beam, at d = 0, res/2, res, ... up to half a cell
  before the hit (d <= r - res/2); every distinct cell they fall in gets one visit (once per beam,
  even when several samples of the beam fall in it), except the beam's own endpoint cell: that cell
  gets the beam's hit, not also a visit from it;
- a no-return beam (at or beyond the max range) has no hit and visits the cells sampled up to
  ``no_return_free_cap`` (d <= min(r, cap)), the cap the training samples use.
A cell is occupied when it has a hit and (hits + 0.5) / (hits + visits + 1) >= ``OCCUPIED``.

Why the endpoint cell is left out of its own beam's visits: read literally ("sampled up to half a cell
before the hit"), a beam whose endpoint lies more than half a cell into its cell would visit that
cell too, so a wall face lying in the far half of its cells would fail the test: the grid then
depended on where the wall fell in its cells (on the demo world 5,117 occupied cells, 3,760 with the
raster shifted by (0.022, 0.014) m) and left most of Intel's wall cells out (5,505 of 830 training
scans; 7,072 with the endpoint cell left out, which also reproduces issue 10's measurement of the
old defaults: precision 0.44 against its 0.45, 10.7x against its 10.3x the grid's area).

Scans are processed in batches and the beams of a batch in chunks of at most ``CHUNK_SAMPLES``
sample points, so memory is the two count arrays (8 bytes a cell) plus a fixed working set.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from abhm_cli.batching import batched
from abhm_cli.errors import UsageError
from abhm_cli.limits import require_memory
from abhm_cli.raster import RasterGrid
from abhm_cli.scan import Scan

__all__ = ["CountingGrid", "CountingGridSettings", "OCCUPIED", "RULE"]

OCCUPIED = 0.65
PRIOR_HITS = 0.5          # (hits + 0.5) / (hits + visits + 1)
PRIOR_TOTAL = 1.0
BATCH_SCANS = 256
CHUNK_SAMPLES = 1 << 19   # sample points per vectorised step
BYTES_PER_SAMPLE = 120    # working set per sample point of a chunk (float64 / int64 temporaries)
RULE = ("a beam's endpoint cell gets a hit; every other cell sampled each half cell along the beam up to half a "
        "cell before the hit (no-return beams: up to samples.no_return_free_cap) gets a visit, once per beam; "
        f"occupied: hits > 0 and (hits + {PRIOR_HITS}) / (hits + visits + {PRIOR_TOTAL:g}) >= {OCCUPIED}")


@dataclass(frozen=True)
class CountingGridSettings:
    max_range: float = 40.0           # samples.max_range: beams at or beyond are no-returns
    no_return_free_cap: float = 10.0  # samples.no_return_free_cap: how far a no-return visits

    def validate(self) -> None:
        if not (0 < self.max_range < math.inf and 0 <= self.no_return_free_cap < math.inf):
            raise UsageError(None, "counting grid: max_range must be positive and finite, no_return_free_cap "
                                   "finite and >= 0")


class CountingGrid:
    """Hit and visit counts on the cells of ``raster``; ``occupied()`` is the reference wall map."""

    def __init__(self, raster: RasterGrid, settings: CountingGridSettings | None = None) -> None:
        self.settings = settings or CountingGridSettings()
        self.settings.validate()
        self.raster = raster
        self.height, self.width = raster.shape
        require_memory(self.memory_needed(raster), f"a counting grid of {self.width} x {self.height} cells",
                       "use a coarser resolution or smaller bounds")
        self.hits = np.zeros(raster.cells, dtype=np.int32)
        self.visits = np.zeros(raster.cells, dtype=np.int32)
        self.scans_used = 0
        self.beams_used = 0
        self.beams_no_return = 0

    @staticmethod
    def memory_needed(raster: RasterGrid) -> int:
        """Bytes the grid holds: two int32 counts a cell, plus one chunk's working set."""
        return 8 * raster.cells + BYTES_PER_SAMPLE * CHUNK_SAMPLES

    def integrate(self, scans: Iterable[Scan]) -> "CountingGrid":
        for batch in batched(scans, BATCH_SCANS):
            self._integrate(batch)
        return self

    def probability(self) -> np.ndarray:
        """(H, W) float32 (hits + 0.5) / (hits + visits + 1): 0.5 where no beam came, row 0 at the lowest y."""
        hits = self.hits.astype(np.float32)
        total = hits + self.visits.astype(np.float32) + np.float32(PRIOR_TOTAL)
        return ((hits + np.float32(PRIOR_HITS)) / total).reshape(self.height, self.width)

    def occupied(self) -> np.ndarray:
        """(H, W) bool: a hit and (hits + 0.5) / (hits + visits + 1) >= OCCUPIED (in float64, multiplied out)."""
        hits = self.hits.astype(np.float64)
        occupied = (self.hits > 0) & (hits + PRIOR_HITS >= OCCUPIED * (hits + self.visits + PRIOR_TOTAL))
        return occupied.reshape(self.height, self.width)

    def observed(self) -> np.ndarray:
        """(H, W) bool: cells with a hit or a visit."""
        return ((self.hits > 0) | (self.visits > 0)).reshape(self.height, self.width)

    def summary(self) -> dict[str, object]:
        return {"cells": [self.height, self.width], "resolution": self.raster.resolution,
                "scans_used": self.scans_used, "beams_used": self.beams_used,
                "beams_no_return": self.beams_no_return, "occupied_cells": int(self.occupied().sum()),
                "max_range": self.settings.max_range, "no_return_free_cap": self.settings.no_return_free_cap,
                "rule": RULE}

    def _integrate(self, batch: list[Scan]) -> None:
        counts = np.array([s.ranges.shape[0] for s in batch])
        owner = np.repeat(np.arange(len(batch)), counts)
        r = np.concatenate([s.ranges for s in batch]).astype(np.float64, copy=False)
        heading = np.concatenate([s.angles + s.theta for s in batch])
        pose = np.array([[s.x, s.y, s.theta, s.max_range] for s in batch], dtype=np.float64)
        with np.errstate(invalid="ignore"):
            usable = np.isfinite(r) & (r > 0) & np.isfinite(heading) & np.isfinite(pose[owner, :2]).all(axis=1)
        owner, r, heading = owner[usable], r[usable], heading[usable]
        self.scans_used += int(np.unique(owner).size)
        self.beams_used += int(r.size)
        if r.size == 0:
            return
        hit = r < np.minimum(pose[owner, 3], self.settings.max_range)
        self.beams_no_return += int(r.size - np.count_nonzero(hit))
        ox, oy = pose[owner, 0], pose[owner, 1]
        dx, dy = np.cos(heading), np.sin(heading)
        res = self.raster.resolution
        step = res / 2
        endpoint = np.full(r.size, -1, dtype=np.int64)
        endpoint[hit] = self._cells(ox[hit] + r[hit] * dx[hit], oy[hit] + r[hit] * dy[hit])
        self._add_hits(endpoint[hit])
        reach = np.where(hit, r - step, np.minimum(r, self.settings.no_return_free_cap))
        samples = np.where(reach >= 0, np.floor(reach / step + 1e-9).astype(np.int64) + 1, 0)
        ends = np.cumsum(samples)
        start = 0
        while start < r.size:
            # beams [start, stop) hold at most CHUNK_SAMPLES samples (one long beam at least)
            before = ends[start - 1] if start else 0
            stop = max(start + 1, int(np.searchsorted(ends, before + CHUNK_SAMPLES, side="right")))
            part = slice(start, stop)
            self._add_visits(ox[part], oy[part], dx[part], dy[part], samples[part], endpoint[part], step)
            start = stop

    def _cells(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat cell index of each point, -1 outside the raster."""
        xmin, ymin = self.raster.origin
        res = self.raster.resolution
        col = np.floor((x - xmin) / res)
        row = np.floor((y - ymin) / res)
        inside = (col >= 0) & (col < self.width) & (row >= 0) & (row < self.height)
        return np.where(inside, row * self.width + col, -1).astype(np.int64)

    def _add_hits(self, cells: np.ndarray) -> None:
        np.add.at(self.hits, cells[cells >= 0], 1)

    def _add_visits(self, ox: np.ndarray, oy: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                    samples: np.ndarray, endpoint: np.ndarray, step: float) -> None:
        beam = np.repeat(np.arange(samples.size), samples)
        k = np.arange(beam.size) - np.repeat(np.cumsum(samples) - samples, samples)
        d = k * step
        cells = self._cells(ox[beam] + d * dx[beam], oy[beam] + d * dy[beam])
        # A straight beam meets a (convex) cell in one run of consecutive samples: keeping the first
        # sample of each run counts a cell once per beam.
        first = np.ones(cells.size, dtype=bool)
        first[1:] = (cells[1:] != cells[:-1]) | (k[1:] == 0)
        cells = cells[first & (cells >= 0) & (cells != endpoint[beam])]
        np.add.at(self.visits, cells, 1)

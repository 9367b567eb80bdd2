"""Square tiles over the map: geometry, per-tile seeds, blending weights and the automatic size (GUIDE §8).

Tile (i, j) has the *core* [ox + i s, ox + (i+1) s) x [oy + j s, oy + (j+1) s), s = ``size``, on a grid
anchored at ``origin`` (0, 0 by default, so a tile's index does not depend on the data: a second
session over the same place lands in the same tiles). It trains on the samples in its *region*, the
core grown by ``margin`` (at least the kernel radius: the kernels near the core see all their data).
Neighbours are blended across each core edge over [edge - h, edge + h], h = ``margin / 2``: the
weight of tile i along an axis is S(x; e_i) - S(x; e_{i+1}) with S a C2 ramp (quintic smootherstep)
from 0 at e - h to 1 at e + h, so along an axis the weights telescope to exactly 1, and the 2-D
weight a_i(x) b_j(y) sums to 1 as well (a partition of unity): values and gradients of the blended
map are continuous. A tile's weight is zero outside its *support*, the core grown by h, where its
model still has data within h of every point.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

Bounds = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax
TileIndex = tuple[int, int]


def tile_key(index: TileIndex) -> str:
    """The name of a tile in files: ``3_-1``."""
    return f"{index[0]}_{index[1]}"


def parse_tile_key(key: str) -> TileIndex:
    i, j = key.split("_")
    return int(i), int(j)


def tile_seed(seed: int, index: TileIndex) -> int:
    """A seed for tile ``index`` that depends only on the build's seed and the tile's index, never on
    which worker trains it or in which order (a SeedSequence over the three numbers)."""
    words = [seed % 2**32, (seed // 2**32) % 2**32, (index[0] + 2**31) % 2**32, (index[1] + 2**31) % 2**32]
    return int(np.random.SeedSequence(words).generate_state(1, np.uint32)[0] >> 1)


def smootherstep(t: np.ndarray) -> np.ndarray:
    """6t^5 - 15t^4 + 10t^3 on [0, 1], 0 below and 1 above: value, slope and curvature continuous."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


@dataclass(frozen=True)
class TileGrid:
    size: float
    margin: float
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not self.size > 0 or not self.margin > 0:
            raise ValueError("tile size and margin must be positive")
        if self.size < self.margin:
            # The ramps of a tile's two edges must not overlap, or the weights stop telescoping.
            raise ValueError(f"tile size {self.size:g} m is smaller than the margin {self.margin:g} m")

    @property
    def blend(self) -> float:
        """Half-width of the blending ramp around each core edge."""
        return self.margin / 2.0

    def core(self, index: TileIndex) -> Bounds:
        x0 = self.origin[0] + index[0] * self.size
        y0 = self.origin[1] + index[1] * self.size
        return x0, y0, x0 + self.size, y0 + self.size

    def grown(self, index: TileIndex, by: float) -> Bounds:
        x0, y0, x1, y1 = self.core(index)
        return x0 - by, y0 - by, x1 + by, y1 + by

    def region(self, index: TileIndex) -> Bounds:
        """The samples a tile trains on lie in its core grown by the margin."""
        return self.grown(index, self.margin)

    def support(self, index: TileIndex) -> Bounds:
        """Where the tile's blending weight is not zero."""
        return self.grown(index, self.blend)

    def index_span(self, lo: float, hi: float, axis: int, pad: float) -> tuple[int, int]:
        """First and last index along ``axis`` whose core grown by ``pad`` meets [lo, hi]."""
        o = self.origin[axis]
        first = math.floor((lo - pad - o) / self.size)
        last = math.floor((hi + pad - o) / self.size)
        # Half-open cores: a value exactly on e_{i+1} + pad is outside tile i.
        if o + (first + 1) * self.size + pad <= lo:
            first += 1
        return first, max(first, last)

    def tiles_meeting(self, bounds: Bounds, pad: float) -> list[TileIndex]:
        """Tiles whose core grown by ``pad`` meets ``bounds``, row by row."""
        i0, i1 = self.index_span(bounds[0], bounds[2], 0, pad)
        j0, j1 = self.index_span(bounds[1], bounds[3], 1, pad)
        return [(i, j) for j in range(j0, j1 + 1) for i in range(i0, i1 + 1)]

    def axis_weight(self, coords: np.ndarray, index: int, axis: int) -> np.ndarray:
        """Blending weight of tile column (axis 0) or row (axis 1) ``index`` at ``coords``."""
        h = self.blend
        edge = self.origin[axis] + index * self.size
        c = np.asarray(coords, dtype=np.float64)
        return smootherstep((c - edge + h) / (2 * h)) - smootherstep((c - edge - self.size + h) / (2 * h))

    def weight(self, xy: np.ndarray, index: TileIndex) -> np.ndarray:
        """Blending weight of tile ``index`` at the points ``xy`` (N, 2); the weights of all tiles sum to 1."""
        xy = np.asarray(xy, dtype=np.float64)
        return self.axis_weight(xy[:, 0], index[0], 0) * self.axis_weight(xy[:, 1], index[1], 1)

    def to_dict(self) -> dict[str, object]:
        return {"size": self.size, "margin": self.margin, "blend": self.blend, "origin": list(self.origin)}


def union(boxes: Iterable[Bounds]) -> Bounds:
    boxes = list(boxes)
    return (min(b[0] for b in boxes), min(b[1] for b in boxes), max(b[2] for b in boxes), max(b[3] for b in boxes))


def intersect(a: Bounds, b: Bounds) -> Bounds | None:
    out = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return out if out[0] < out[2] and out[1] < out[3] else None


# -- memory estimate and the automatic size --------------------------------------------------------
# Bytes a worker holds while it trains a tile, counted from the arrays each unit lives in (not fitted):
# a labelled point is a 33-byte shard record, its copy after the hold-out filter, 33 bytes of
# LabelledPoints columns and 12 of trainer tensors; a free segment 48 + 48 bytes of records, 44 of
# FreeSegments columns and 36 of trainer tensors; a hinge 48 bytes of parameters, as much again for
# gradients, two Adam moments and the posterior copy. The base is what a warmed worker process
# (python, torch, dask) held at its peak after small tiles: 367-396 MB in benchmarks/scale_tiles.py
# --quick, rounded up.
BYTES_PER_POINT = 112
BYTES_PER_SEGMENT = 176
BYTES_PER_HINGE = 256
WORKER_BASE_BYTES = 450 << 20
AUTO_SIZES = (5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 40.0, 60.0, 80.0, 120.0, 160.0, 240.0)
# Tiles of up to about the Intel map's hinges (17 k): the default steps are validated at that scale.
AUTO_MAX_HINGES = 20_000


def tile_memory(points: int, segments: int, hinges: int) -> int:
    """Estimated peak bytes of a worker training a tile of that many samples and hinges."""
    return WORKER_BASE_BYTES + BYTES_PER_POINT * points + BYTES_PER_SEGMENT * segments + BYTES_PER_HINGE * hinges


def hinges_in(region_side: float, spacing: float) -> int:
    return (int(region_side / spacing) + 1) ** 2


class DensityHistogram:
    """Samples per ``cell`` metres square, streamed: hits at their cells, a segment's free samples
    spread over ``SPREAD`` evenly spaced points along it. Memory grows with the area seen, not with
    the log's length."""

    SPREAD = 8

    def __init__(self, cell: float = 2.5) -> None:
        self.cell = cell
        self.keys: np.ndarray = np.zeros(0, np.int64)
        self.points: np.ndarray = np.zeros(0, np.float64)     # hits (and given labelled points)
        self.segments: np.ndarray = np.zeros(0, np.float64)   # free segments touching the cell (counted once each)
        self.free: np.ndarray = np.zeros(0, np.float64)       # free samples

    def _key(self, xy: np.ndarray) -> np.ndarray:
        c = np.floor(xy / self.cell).astype(np.int64)
        return (c[:, 0] + (1 << 28)) * (1 << 30) + (c[:, 1] + (1 << 28))

    def _merge(self, keys: np.ndarray, points: np.ndarray, segments: np.ndarray, free: np.ndarray) -> None:
        allk = np.concatenate([self.keys, keys])
        uniq, inverse = np.unique(allk, return_inverse=True)
        n = uniq.shape[0]
        self.points = np.bincount(inverse, np.concatenate([self.points, points]), n)
        self.segments = np.bincount(inverse, np.concatenate([self.segments, segments]), n)
        self.free = np.bincount(inverse, np.concatenate([self.free, free]), n)
        self.keys = uniq

    def add(self, hits: np.ndarray, origins: np.ndarray, directions: np.ndarray, lengths: np.ndarray,
            counts: np.ndarray) -> None:
        keys = [self._key(hits)] if len(hits) else []
        pts = [np.ones(len(hits))] if len(hits) else []
        segs = [np.zeros(len(hits))] if len(hits) else []
        free = [np.zeros(len(hits))] if len(hits) else []
        if len(lengths):
            frac = (np.arange(self.SPREAD) + 0.5) / self.SPREAD
            along = origins[:, None, :] + (lengths[:, None] * frac)[:, :, None] * directions[:, None, :]
            keys.append(self._key(along.reshape(-1, 2)))
            pts.append(np.zeros(along.shape[0] * self.SPREAD))
            segs.append(np.full(along.shape[0] * self.SPREAD, 1.0 / self.SPREAD))
            free.append(np.repeat(counts.astype(np.float64) / self.SPREAD, self.SPREAD))
        if keys:
            self._merge(np.concatenate(keys), np.concatenate(pts), np.concatenate(segs), np.concatenate(free))

    def cells(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(cell centres (K, 2), points, segments, free samples) per cell seen."""
        cx = (self.keys // (1 << 30)) - (1 << 28)
        cy = (self.keys % (1 << 30)) - (1 << 28)
        centres = (np.stack([cx, cy], axis=1).astype(np.float64) + 0.5) * self.cell
        return centres, self.points, self.segments, self.free


@dataclass
class AutoChoice:
    size: float
    tiles: int
    worst_memory: int
    worst_hinges: int
    reason: str


def auto_tile_size(histogram: DensityHistogram, spacing: float, margin: float, budget_per_worker: int,
                   workers: int) -> AutoChoice | None:
    """The largest of ``AUTO_SIZES`` whose worst tile fits ``budget_per_worker`` (``tile_memory``)
    and has at most ``AUTO_MAX_HINGES`` hinges, preferring sizes that give every worker a tile.
    None when not even the smallest fits."""
    centres, points, segments, _ = histogram.cells()
    if centres.shape[0] == 0:
        return None
    fitting: list[AutoChoice] = []
    for size in AUTO_SIZES:
        if size < margin:
            continue
        grid = TileGrid(size, margin)
        # A cell counts in its own core tile; the region's margin adds the share of its neighbours'
        # samples within the margin, taken as the area ratio of the region to the core.
        ij = np.floor(centres / size).astype(np.int64)
        _, inverse = np.unique(ij, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        grow = ((size + 2 * margin) / size) ** 2
        per_points = np.bincount(inverse, points) * grow
        per_segments = np.bincount(inverse, segments) * grow
        hinges = hinges_in(size + 2 * grid.margin, spacing)
        worst = int(max(tile_memory(int(p), int(s), hinges) for p, s in zip(per_points, per_segments)))
        if worst <= budget_per_worker and hinges <= AUTO_MAX_HINGES:
            fitting.append(AutoChoice(size, int(per_points.shape[0]), worst, hinges, ""))
    if not fitting:
        return None
    parallel = [c for c in fitting if c.tiles >= workers]
    best = max(parallel or fitting, key=lambda c: c.size)
    best.reason = (f"largest of {', '.join(f'{s:g}' for s in AUTO_SIZES)} m whose worst tile fits "
                   f"{budget_per_worker / 2**30:.1f} GB per worker and has at most {AUTO_MAX_HINGES} hinges"
                   + (f", with at least {workers} tiles" if parallel else ""))
    return best

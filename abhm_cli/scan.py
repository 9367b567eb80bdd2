"""Plain data passed between stages: scans in a fixed frame and labelled points."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scan:
    """One planar lidar scan with the laser's pose in the fixed frame.

    ``angles`` are beam directions relative to the laser heading ``theta`` (radians);
    ``ranges`` are raw (may hold NaN, inf, zero or negative values: samples.py drops and counts
    them). A range at or beyond ``max_range`` is a no-return beam.
    """

    index: int
    t: float
    x: float
    y: float
    theta: float
    angles: np.ndarray
    ranges: np.ndarray
    max_range: float = float("inf")
    source: str = ""

    def __post_init__(self) -> None:
        self.angles = np.asarray(self.angles, dtype=np.float64)
        self.ranges = np.asarray(self.ranges, dtype=np.float64)
        if self.angles.shape != self.ranges.shape:
            raise ValueError(f"{self.angles.shape[0]} angles for {self.ranges.shape[0]} ranges")


@dataclass
class LabelledPoints:
    """Labelled samples: ``occupied`` is 1 for a hit, 0 for free space.

    ``scan`` is the index of the scan each point came from (the hold-out split works on it);
    for a labelled-points CSV input, points sharing a ``t`` form one scan.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    occupied: np.ndarray
    scan: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=np.float64)
        self.x = np.asarray(self.x, dtype=np.float64)
        self.y = np.asarray(self.y, dtype=np.float64)
        self.occupied = np.asarray(self.occupied, dtype=np.uint8)
        if self.scan.size == 0 and self.t.size:
            _, self.scan = np.unique(self.t, return_inverse=True)
        self.scan = np.asarray(self.scan, dtype=np.int64)

    def __len__(self) -> int:
        return int(self.x.shape[0])

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x, self.y], axis=1)

    def select(self, mask: np.ndarray) -> "LabelledPoints":
        return LabelledPoints(self.t[mask], self.x[mask], self.y[mask], self.occupied[mask], self.scan[mask])

    @staticmethod
    def concatenate(parts: list["LabelledPoints"]) -> "LabelledPoints":
        if not parts:
            return LabelledPoints(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, np.uint8), np.zeros(0, np.int64))
        return LabelledPoints(
            np.concatenate([p.t for p in parts]),
            np.concatenate([p.x for p in parts]),
            np.concatenate([p.y for p in parts]),
            np.concatenate([p.occupied for p in parts]),
            np.concatenate([p.scan for p in parts]),
        )


@dataclass
class FreeSegments:
    """Free space along beams, kept as segments rather than points.

    Segment i starts at the laser position of scan ``scan[i]`` (``scan_x``, ``scan_y``, indexed by
    scan index) and stands for ``count[i]`` free samples drawn uniformly on origin + d * (dx, dy),
    d in [0, length). Training draws fresh points every epoch; ``draw`` materialises one seeded set
    (for ``abhm samples``). 20 bytes a segment plus 24 a scan.
    """

    scan: np.ndarray       # (S,) int32 scan index
    dx: np.ndarray         # (S,) float32 unit direction in the fixed frame
    dy: np.ndarray
    length: np.ndarray     # (S,) float32 metres
    count: np.ndarray      # (S,) int32 free samples the segment stands for
    scan_t: np.ndarray     # (n_scans,) float64 time of each scan index
    scan_x: np.ndarray     # (n_scans,) float64 laser position of each scan index
    scan_y: np.ndarray

    def __len__(self) -> int:
        return int(self.scan.shape[0])

    @property
    def points(self) -> int:
        return int(self.count.sum(dtype=np.int64))

    @property
    def ox(self) -> np.ndarray:
        return self.scan_x[self.scan]

    @property
    def oy(self) -> np.ndarray:
        return self.scan_y[self.scan]

    def select(self, mask: np.ndarray) -> "FreeSegments":
        return FreeSegments(self.scan[mask], self.dx[mask], self.dy[mask], self.length[mask], self.count[mask],
                            self.scan_t, self.scan_x, self.scan_y)

    @staticmethod
    def empty() -> "FreeSegments":
        f64, i32, f32 = np.zeros(0), np.zeros(0, np.int32), np.zeros(0, np.float32)
        return FreeSegments(i32, f32, f32, f32, i32, f64, f64, f64)

    @staticmethod
    def from_chunks(chunks: list[tuple[np.ndarray, ...]], scan_t: np.ndarray, scan_x: np.ndarray,
                    scan_y: np.ndarray) -> "FreeSegments":
        """From per-batch (scan, dx, dy, length, count) arrays, concatenated once."""
        if not chunks:
            empty = FreeSegments.empty()
            return FreeSegments(empty.scan, empty.dx, empty.dy, empty.length, empty.count, scan_t, scan_x, scan_y)
        columns = [np.concatenate([c[i] for c in chunks]) for i in range(5)]
        return FreeSegments(*columns, scan_t, scan_x, scan_y)

    def draw(self, rng: np.random.Generator) -> LabelledPoints:
        owner = np.repeat(np.arange(len(self)), self.count)
        d = rng.random(owner.shape[0]) * self.length[owner]
        scan = self.scan[owner]
        return LabelledPoints(self.scan_t[scan], self.scan_x[scan] + d * self.dx[owner],
                              self.scan_y[scan] + d * self.dy[owner], np.zeros(owner.shape[0], np.uint8), scan)

    def far_ends(self) -> np.ndarray:
        return np.stack([self.ox + self.length * self.dx, self.oy + self.length * self.dy], axis=1)


@dataclass
class Samples:
    """Training data: explicit labelled points (beam endpoints, labelled-point inputs) plus free segments."""

    points: LabelledPoints
    free: FreeSegments

    def __len__(self) -> int:
        return len(self.points) + self.free.points

    @property
    def occupied(self) -> int:
        return int(self.points.occupied.sum())

    @property
    def occupied_fraction(self) -> float:
        return self.occupied / max(len(self), 1)

    def scan_indices(self) -> np.ndarray:
        return np.concatenate([self.points.scan, self.free.scan])

    def without_scans(self, scans: np.ndarray) -> "Samples":
        return Samples(self.points.select(~np.isin(self.points.scan, scans)),
                       self.free.select(~np.isin(self.free.scan, scans)))

    def extent_points(self) -> np.ndarray:
        """Every point the samples reach: explicit points, laser positions and the free segments' far ends."""
        used = np.unique(self.free.scan)
        origins = np.stack([self.free.scan_x[used], self.free.scan_y[used]], axis=1)
        return np.concatenate([self.points.xy, origins, self.free.far_ends()])

    def materialise(self, seed: int) -> LabelledPoints:
        return LabelledPoints.concatenate([self.points, self.free.draw(np.random.default_rng(seed))])

    @staticmethod
    def concatenate(parts: list["Samples"]) -> "Samples":
        """Join samples; at most one part may carry free segments (they index its own scans)."""
        with_free = [p.free for p in parts if len(p.free)]
        if len(with_free) > 1:
            raise ValueError("only one part may carry free segments")
        return Samples(LabelledPoints.concatenate([p.points for p in parts]),
                       with_free[0] if with_free else FreeSegments.empty())

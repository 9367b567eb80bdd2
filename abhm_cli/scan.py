"""Plain data passed between stages: scans in a fixed frame and labelled points."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scan:
    """One planar lidar scan with the laser's pose in the fixed frame.

    ``angles`` are beam directions relative to the laser heading ``theta`` (radians);
    ``ranges`` are raw (may hold NaN, inf, zero or negative values: samples.py drops and counts
    them). A range at or beyond ``max_range`` is a no-return beam. Ranges stay float32 when given
    as float32 (ROS stores them so; the sampler works in float32), otherwise they become float64.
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
    frame: str = ""   # the laser's frame (ROS header.frame_id); "" for CARMEN and CSV scans

    def __post_init__(self) -> None:
        self.angles = np.asarray(self.angles, dtype=np.float64)
        ranges = np.asarray(self.ranges)
        self.ranges = ranges if ranges.dtype == np.float32 else ranges.astype(np.float64, copy=False)
        if self.angles.shape != self.ranges.shape:
            raise ValueError(f"{self.angles.shape[0]} angles for {self.ranges.shape[0]} ranges")


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles (radians) brought into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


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

    def select(self, mask: np.ndarray | slice) -> "FreeSegments":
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
        scan, dx, dy, length, count = (np.concatenate([c[i] for c in chunks]) for i in range(5))
        return FreeSegments(scan, dx, dy, length, count, scan_t, scan_x, scan_y)

    def draw(self, rng: np.random.Generator) -> LabelledPoints:
        owner = np.repeat(np.arange(len(self)), self.count)
        d = rng.random(owner.shape[0]) * self.length[owner]
        scan = self.scan[owner]
        return LabelledPoints(self.scan_t[scan], self.scan_x[scan] + d * self.dx[owner],
                              self.scan_y[scan] + d * self.dy[owner], np.zeros(owner.shape[0], np.uint8), scan)

    def far_ends(self) -> np.ndarray:
        return np.stack([self.ox + self.length * self.dx, self.oy + self.length * self.dy], axis=1)


class Beams:
    """Valid beams in the fixed frame, the compact form of the labelled samples they give.

    Beam i of scan ``scan[i]`` leaves the laser at (``scan_x``, ``scan_y``)[scan] in direction
    (dx, dy) with range r; ``hit`` beams end in an occupied sample. Free space runs to
    ``r - hit_margin`` for a hit, to ``min(r, no_return_free_cap)`` otherwise, standing for
    ``max(rint(length * free_per_metre), min_free_per_beam)`` samples. 17 bytes a beam.
    The per-beam columns may be given as lists of chunks: they are joined on first use, so reading
    a log never copies them.
    """

    COLUMNS = ("scan", "dx", "dy", "r", "hit")

    def __init__(self, scan: np.ndarray | list[np.ndarray], dx: np.ndarray | list[np.ndarray],
                 dy: np.ndarray | list[np.ndarray], r: np.ndarray | list[np.ndarray],
                 hit: np.ndarray | list[np.ndarray], scan_t: np.ndarray, scan_x: np.ndarray, scan_y: np.ndarray,
                 *, hit_margin: float, no_return_free_cap: float, free_per_metre: float,
                 min_free_per_beam: int) -> None:
        self._columns: dict[str, np.ndarray | list[np.ndarray]] = dict(zip(self.COLUMNS, (scan, dx, dy, r, hit)))
        self.scan_t, self.scan_x, self.scan_y = scan_t, scan_x, scan_y
        self.hit_margin = hit_margin
        self.no_return_free_cap = no_return_free_cap
        self.free_per_metre = free_per_metre
        self.min_free_per_beam = min_free_per_beam

    def _column(self, name: str) -> np.ndarray:
        value = self._columns[name]
        if isinstance(value, list):
            dtype = {"scan": np.int32, "hit": bool}.get(name, np.float32)
            value = np.concatenate(value) if value else np.zeros(0, dtype)
            self._columns[name] = value
        return value

    scan = property(lambda self: self._column("scan"))
    dx = property(lambda self: self._column("dx"))
    dy = property(lambda self: self._column("dy"))
    r = property(lambda self: self._column("r"))
    hit = property(lambda self: self._column("hit"))

    def __len__(self) -> int:
        return int(self.scan.shape[0])

    def select(self, mask: np.ndarray) -> "Beams":
        return Beams(self.scan[mask], self.dx[mask], self.dy[mask], self.r[mask], self.hit[mask], self.scan_t,
                     self.scan_x, self.scan_y, hit_margin=self.hit_margin, no_return_free_cap=self.no_return_free_cap,
                     free_per_metre=self.free_per_metre, min_free_per_beam=self.min_free_per_beam)

    def free_lengths(self) -> tuple[np.ndarray, np.ndarray]:
        """(length, count) of every beam's free segment, float32 and int32."""
        length = np.where(self.hit, self.r - np.float32(self.hit_margin),
                          np.minimum(self.r, np.float32(self.no_return_free_cap)))
        np.maximum(length, 0, out=length)
        count = np.rint(length * np.float32(self.free_per_metre)).astype(np.int32)
        np.maximum(count, self.min_free_per_beam, out=count)
        count[length <= 0] = 0
        return length.astype(np.float32, copy=False), count

    @property
    def free_points(self) -> int:
        return int(self.free_lengths()[1].sum(dtype=np.int64))

    def hits(self) -> LabelledPoints:
        scan = self.scan[self.hit]
        r = self.r[self.hit]
        x = self.scan_x[scan] + r * self.dx[self.hit]
        y = self.scan_y[scan] + r * self.dy[self.hit]
        return LabelledPoints(self.scan_t[scan], x, y, np.ones(scan.shape[0], np.uint8), scan.astype(np.int64))

    def free(self) -> FreeSegments:
        length, count = self.free_lengths()
        keep = count > 0
        return FreeSegments(self.scan[keep], self.dx[keep], self.dy[keep], length[keep], count[keep],
                            self.scan_t, self.scan_x, self.scan_y)


class Samples:
    """Training data: labelled points (given, plus the hits of ``beams``) and free segments (given,
    or those of ``beams``). Built from beams, the points and segments are derived on first use."""

    def __init__(self, points: LabelledPoints | None = None, free: FreeSegments | None = None,
                 beams: Beams | None = None) -> None:
        if beams is not None and free is not None and len(free):
            raise ValueError("free segments come either from beams or given, not both")
        self._given = points if points is not None else LabelledPoints.concatenate([])
        self._given_free = free
        self.beams = beams
        self._points: LabelledPoints | None = None
        self._free: FreeSegments | None = None

    @property
    def points(self) -> LabelledPoints:
        if self._points is None:
            self._points = (LabelledPoints.concatenate([self._given, self.beams.hits()]) if self.beams is not None
                            else self._given)
        return self._points

    @property
    def free(self) -> FreeSegments:
        if self._free is None:
            self._free = (self.beams.free() if self.beams is not None
                          else self._given_free if self._given_free is not None else FreeSegments.empty())
        return self._free

    def __len__(self) -> int:
        return self.occupied + int((self.points.occupied == 0).sum()) + self.free.points

    @property
    def occupied(self) -> int:
        return int(self.points.occupied.sum())

    @property
    def occupied_fraction(self) -> float:
        return self.occupied / max(len(self), 1)

    def scan_indices(self) -> np.ndarray:
        return np.concatenate([self._given.scan, self.beams.scan.astype(np.int64) if self.beams is not None
                               else self.free.scan.astype(np.int64)])

    def without_scans(self, scans: np.ndarray) -> "Samples":
        """These samples less those of ``scans``; itself when there are none to drop (no copy of the
        beams, and what was derived from them is shared)."""
        if scans.size == 0:
            return self
        given = self._given.select(~np.isin(self._given.scan, scans))
        if self.beams is not None:
            return Samples(given, beams=self.beams.select(~np.isin(self.beams.scan, scans)))
        return Samples(given, self.free.select(~np.isin(self.free.scan, scans)))

    def extent_points(self) -> np.ndarray:
        """Every point the samples reach: labelled points, laser positions and the free segments' far ends."""
        free = self.free
        used = np.unique(free.scan)
        origins = np.stack([free.scan_x[used], free.scan_y[used]], axis=1)
        return np.concatenate([self.points.xy, origins, free.far_ends()])

    def materialise(self, seed: int) -> LabelledPoints:
        return LabelledPoints.concatenate([self.points, self.free.draw(np.random.default_rng(seed))])

    @staticmethod
    def concatenate(parts: list["Samples"]) -> "Samples":
        """Join samples; at most one part may carry beams or free segments (they index its own scans)."""
        with_beams = [p for p in parts if p.beams is not None or len(p.free)]
        if len(with_beams) > 1:
            raise ValueError("only one part may carry beams or free segments")
        given = LabelledPoints.concatenate([p._given for p in parts])
        if not with_beams:
            return Samples(given)
        only = with_beams[0]
        return Samples(given, beams=only.beams) if only.beams is not None else Samples(given, only.free)

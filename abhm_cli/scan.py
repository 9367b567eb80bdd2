"""Plain data passed between stages: scans in a fixed frame and labelled points."""

from __future__ import annotations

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

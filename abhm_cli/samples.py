"""Scans -> labelled free/occupied points, the hold-out split and the evaluation test points.

Training samples: the endpoint of every valid beam shorter than the max range is occupied; free
points are drawn uniformly at random along the beam (``free_per_metre``, at least
``min_free_per_beam``) up to ``hit_margin`` before the hit. A beam at or beyond the max range has no
endpoint and gives free points up to ``no_return_free_cap``. NaN, inf, zero and negative ranges are
dropped and counted. Beams are processed in batches of scans so the cost per scan stays small.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field

import numpy as np

from abhm_cli.config import SampleSettings
from abhm_cli.scan import LabelledPoints, Scan

BATCH_SCANS = 512


@dataclass
class SampleStats:
    scans_read: int = 0
    scans_used: int = 0
    scans_without_valid_beams: int = 0
    beams_read: int = 0
    beams_used: int = 0
    beams_dropped_nan: int = 0
    beams_dropped_inf: int = 0
    beams_dropped_nonpositive: int = 0
    beams_no_return: int = 0
    occupied_points: int = 0
    free_points: int = 0
    sources: dict[str, int] = field(default_factory=dict)
    reader: str = ""                                              # what a ROS read used (topic, poses)
    scans_skipped: dict[str, int] = field(default_factory=dict)   # scans the reader could not use, by reason
    warnings: list[str] = field(default_factory=list)             # recoverable damage in the inputs

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    def summary(self) -> str:
        dropped = self.beams_dropped_nan + self.beams_dropped_inf + self.beams_dropped_nonpositive
        skipped = ""
        if self.scans_skipped:
            skipped = " (skipped before sampling: " + ", ".join(f"{k} {v}" for k, v in sorted(self.scans_skipped.items())) + ")"
        return (
            f"scans read {self.scans_read}, used {self.scans_used}, without valid beams "
            f"{self.scans_without_valid_beams}{skipped}; beams read {self.beams_read}, used {self.beams_used}, "
            f"dropped {dropped} (NaN {self.beams_dropped_nan}, inf {self.beams_dropped_inf}, "
            f"zero/negative {self.beams_dropped_nonpositive}), no return {self.beams_no_return}; "
            f"samples {self.occupied_points} occupied + {self.free_points} free"
        )


@dataclass
class _Beams:
    """Valid beams of a batch of scans in the fixed frame."""

    ox: np.ndarray
    oy: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    r: np.ndarray
    t: np.ndarray
    scan: np.ndarray


def _batches(scans: Iterable[Scan], size: int) -> Iterator[list[Scan]]:
    batch: list[Scan] = []
    for scan in scans:
        batch.append(scan)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _valid_beams(batch: list[Scan], stats: SampleStats | None) -> tuple[_Beams, np.ndarray]:
    """Concatenate a batch's beams, drop invalid ranges; returns beams and each beam's max range."""
    counts = np.array([s.ranges.shape[0] for s in batch])
    ranges = np.concatenate([s.ranges for s in batch]) if batch else np.zeros(0)
    angles = np.concatenate([s.angles + s.theta for s in batch]) if batch else np.zeros(0)
    owner = np.repeat(np.arange(len(batch)), counts)
    nan = np.isnan(ranges)
    inf = np.isinf(ranges)
    nonpos = ~nan & ~inf & (ranges <= 0)
    valid = ~(nan | inf | nonpos)
    if stats is not None:
        stats.scans_read += len(batch)
        stats.beams_read += int(ranges.shape[0])
        stats.beams_dropped_nan += int(nan.sum())
        stats.beams_dropped_inf += int(inf.sum())
        stats.beams_dropped_nonpositive += int(nonpos.sum())
        per_scan_valid = np.bincount(owner[valid], minlength=len(batch))
        stats.scans_used += int((per_scan_valid > 0).sum())
        stats.scans_without_valid_beams += int((per_scan_valid == 0).sum())
        stats.beams_used += int(valid.sum())
        for s in batch:
            stats.sources[s.source] = stats.sources.get(s.source, 0) + 1
    owner = owner[valid]
    ox = np.array([s.x for s in batch])[owner]
    oy = np.array([s.y for s in batch])[owner]
    a = angles[valid]
    beams = _Beams(
        ox=ox,
        oy=oy,
        dx=np.cos(a),
        dy=np.sin(a),
        r=ranges[valid],
        t=np.array([s.t for s in batch])[owner],
        scan=np.array([s.index for s in batch], dtype=np.int64)[owner],
    )
    max_ranges = np.array([s.max_range for s in batch])[owner]
    return beams, max_ranges


def _points_along(beams: _Beams, select: np.ndarray, lengths: np.ndarray, counts: np.ndarray, rng: np.random.Generator) -> LabelledPoints:
    rep = np.repeat(np.flatnonzero(select), counts)
    d = rng.random(rep.shape[0]) * np.repeat(lengths, counts)
    return LabelledPoints(
        beams.t[rep], beams.ox[rep] + d * beams.dx[rep], beams.oy[rep] + d * beams.dy[rep],
        np.zeros(rep.shape[0], np.uint8), beams.scan[rep],
    )


def build_samples(
    scans: Iterable[Scan], settings: SampleSettings, seed: int, stats: SampleStats | None = None
) -> LabelledPoints:
    rng = np.random.default_rng(seed)
    parts: list[LabelledPoints] = []
    for batch in _batches(scans, BATCH_SCANS):
        beams, sensor_max = _valid_beams(batch, stats)
        limit = np.minimum(sensor_max, settings.max_range)
        hit = beams.r < limit
        if stats is not None:
            stats.beams_no_return += int((~hit).sum())
        parts.append(
            LabelledPoints(
                beams.t[hit], beams.ox[hit] + beams.r[hit] * beams.dx[hit], beams.oy[hit] + beams.r[hit] * beams.dy[hit],
                np.ones(int(hit.sum()), np.uint8), beams.scan[hit],
            )
        )
        free_len = np.where(hit, beams.r - settings.hit_margin, np.minimum(beams.r, settings.no_return_free_cap))
        free_len = np.maximum(free_len, 0.0)
        counts = np.maximum(np.rint(free_len * settings.free_per_metre).astype(np.int64), settings.min_free_per_beam)
        counts[free_len <= 0] = 0
        parts.append(_points_along(beams, counts > 0, free_len[counts > 0], counts[counts > 0], rng))
    points = LabelledPoints.concatenate(parts)
    if stats is not None:
        stats.occupied_points += int(points.occupied.sum())
        stats.free_points += int(len(points) - points.occupied.sum())
    return points


def evaluation_points(scans: Iterable[Scan], seed: int, max_range: float = 40.0, margin: float = 0.1) -> LabelledPoints:
    """The Intel benchmark's test points (Ramos & Ott's reference code), the default of ``evaluate``.

    Every valid beam shorter than ``max_range`` gives its endpoint (label 1) and max(1, int(d / 2))
    free points uniformly on [0, d - margin] (label 0). Beams at or beyond ``max_range`` give nothing.
    """
    rng = np.random.default_rng(seed)
    parts: list[LabelledPoints] = []
    for batch in _batches(scans, BATCH_SCANS):
        beams, _ = _valid_beams(batch, None)
        keep = beams.r < max_range
        r = beams.r[keep]
        sel = np.flatnonzero(keep)
        parts.append(
            LabelledPoints(
                beams.t[sel], beams.ox[sel] + r * beams.dx[sel], beams.oy[sel] + r * beams.dy[sel],
                np.ones(sel.shape[0], np.uint8), beams.scan[sel],
            )
        )
        counts = np.maximum(1, (r / 2).astype(np.int64))
        parts.append(_points_along(beams, keep, np.maximum(r - margin, 0.0), counts, rng))
    return LabelledPoints.concatenate(parts)


def holdout_blocks(scan_indices: np.ndarray, fraction: float, length: int, seed: int) -> np.ndarray:
    """Held-out scan indices: random aligned blocks of ``length`` consecutive scans, ``fraction`` of all.

    Blocks are [k*length, (k+1)*length) over the sorted distinct scan indices; round(fraction * n /
    length) of them (at least one, never all) are drawn without replacement with ``seed``.
    """
    unique = np.unique(scan_indices)
    n_blocks = int(np.ceil(unique.shape[0] / length))
    k = int(round(fraction * unique.shape[0] / length))
    k = min(max(k, 1), max(n_blocks - 1, 1))
    chosen = np.sort(np.random.default_rng(seed).choice(n_blocks, size=k, replace=False))
    return np.concatenate([unique[b * length : (b + 1) * length] for b in chosen]).astype(np.int64)

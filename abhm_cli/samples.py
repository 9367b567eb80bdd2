"""Scans -> labelled free/occupied points, the hold-out split and the evaluation test points.

Training samples: the endpoint of every valid beam shorter than the max range is occupied; free
points lie uniformly at random along the beam (``free_per_metre``, at least ``min_free_per_beam``)
up to ``hit_margin`` before the hit. A beam at or beyond the max range has no endpoint and gives
free points up to ``no_return_free_cap``. NaN, inf, zero and negative ranges are dropped and counted.
The samples are kept compactly as the valid beams (``scan.Beams``): hits and free segments
(``FreeSegments``, with their counts) derive from them, training draws fresh free points from the
segments every epoch, and ``Samples.materialise`` draws one seeded set. Beams are processed
in batches of scans, with the beam directions' trigonometry shared by scans of one geometry.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field

import numpy as np

from abhm_cli.batching import batched
from abhm_cli.config import SampleSettings
from abhm_cli.scan import Beams, LabelledPoints, Samples, Scan

# Scans per sampling batch: fewer, larger numpy calls contend less with the reader thread (about 10 %
# faster than 512, measured).
BATCH_SCANS = 2048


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
    frame_id: str = ""                                            # the fixed frame of the poses

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    def summary(self) -> str:
        dropped = self.beams_dropped_nan + self.beams_dropped_inf + self.beams_dropped_nonpositive
        skipped = ""
        if self.scans_skipped:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.scans_skipped.items()))
            skipped = f" (skipped before sampling: {reasons})"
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
    max_range: np.ndarray


_END = object()


def prefetched_batches(scans: Iterable[Scan], size: int, depth: int = 4) -> Iterator[list[Scan]]:
    """``batched`` with the reader running in a background thread.

    Decoding is mostly Python (it holds the GIL) while the sampler's large numpy operations release
    it, so the two overlap on a second core. Order is kept; a reader's exception is re-raised here.
    """
    out: queue.Queue[object] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for batch in batched(scans, size):
                if not put(batch):
                    return
            put(_END)
        except BaseException as exc:  # noqa: BLE001 - handed to the consumer
            put(exc)

    worker = threading.Thread(target=produce, name="abhm-reader", daemon=True)
    worker.start()
    try:
        while True:
            item = out.get()
            if item is _END:
                return
            if isinstance(item, BaseException):
                raise item
            yield item  # type: ignore[misc]
    finally:
        stop.set()
        worker.join(timeout=5)


def _directions(batch: list[Scan]) -> tuple[np.ndarray, np.ndarray]:
    """cos / sin of every beam's direction in the fixed frame. Scans sharing one angle array (readers
    share them between scans of one geometry) are rotated together: cos(a + theta) by the sum formula."""
    theta = np.array([s.theta for s in batch])
    first = batch[0].angles
    if all(s.angles is first for s in batch):
        c, sn = np.cos(first), np.sin(first)
        ct, st = np.cos(theta)[:, None], np.sin(theta)[:, None]
        return (c * ct - sn * st).ravel(), (sn * ct + c * st).ravel()
    a = np.concatenate([s.angles + s.theta for s in batch])
    return np.cos(a), np.sin(a)


def _valid_beams(batch: list[Scan], stats: SampleStats | None) -> _Beams:
    """Concatenate a batch's beams, drop invalid ranges, rotate beam directions into the fixed frame."""
    counts = np.array([s.ranges.shape[0] for s in batch])
    ranges = np.concatenate([s.ranges for s in batch]).astype(np.float64, copy=False)
    dx, dy = _directions(batch)
    owner = np.repeat(np.arange(len(batch)), counts)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(ranges) & (ranges > 0)
    n_valid = int(valid.sum())
    if stats is not None:
        stats.scans_read += len(batch)
        stats.beams_read += int(ranges.shape[0])
        stats.beams_used += n_valid
        if n_valid < ranges.shape[0]:
            nan = int(np.isnan(ranges).sum())
            inf = int(np.isinf(ranges).sum())
            stats.beams_dropped_nan += nan
            stats.beams_dropped_inf += inf
            stats.beams_dropped_nonpositive += int(ranges.shape[0]) - n_valid - nan - inf
            per_scan_valid = np.bincount(owner[valid], minlength=len(batch))
            without = int((per_scan_valid == 0).sum())
        else:
            without = 0
        stats.scans_used += len(batch) - without
        stats.scans_without_valid_beams += without
        for s in batch:
            stats.sources[s.source] = stats.sources.get(s.source, 0) + 1
    if n_valid < ranges.shape[0]:
        owner, ranges, dx, dy = owner[valid], ranges[valid], dx[valid], dy[valid]
    return _Beams(
        ox=np.array([s.x for s in batch])[owner],
        oy=np.array([s.y for s in batch])[owner],
        dx=dx,
        dy=dy,
        r=ranges,
        t=np.array([s.t for s in batch])[owner],
        scan=np.array([s.index for s in batch], dtype=np.int64)[owner],
        max_range=np.array([s.max_range for s in batch])[owner],
    )


def _points_along(beams: _Beams, select: np.ndarray, lengths: np.ndarray, counts: np.ndarray,
                  rng: np.random.Generator) -> LabelledPoints:
    rep = np.repeat(np.flatnonzero(select), counts)
    d = rng.random(rep.shape[0]) * np.repeat(lengths, counts)
    return LabelledPoints(
        beams.t[rep], beams.ox[rep] + d * beams.dx[rep], beams.oy[rep] + d * beams.dy[rep],
        np.zeros(rep.shape[0], np.uint8), beams.scan[rep],
    )


def build_samples(scans: Iterable[Scan], settings: SampleSettings, stats: SampleStats | None = None) -> Samples:
    """The labelled samples of the scans, as valid beams (hits and free segments derive from them).

    Scan indices must count 0, 1, 2, ... in the order given (``inputs.iter_scans`` does this).
    ``stats.free_points`` is left to the caller (``count_free``): it needs the joined beams.
    """
    columns: list[tuple[np.ndarray, ...]] = []
    per_scan: list[tuple[np.ndarray, ...]] = []
    seen = 0
    for batch in prefetched_batches(scans, BATCH_SCANS):
        if batch[0].index != seen or batch[-1].index != seen + len(batch) - 1:
            raise ValueError("scan indices must count 0, 1, 2, ... in order")
        seen += len(batch)
        per_scan.append((np.array([s.t for s in batch]), np.array([s.x for s in batch]),
                         np.array([s.y for s in batch])))
        first = batch[0].angles
        uniform = all(s.angles is first for s in batch)
        columns.append(_uniform_batch(batch, first, settings, stats) if uniform
                       else _mixed_batch(batch, settings, stats))
        if stats is not None:
            stats.occupied_points += int(columns[-1][4].sum())

    def join(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts) if parts else np.zeros(0)

    chunks = [[c[i] for c in columns] for i in range(5)]  # chunk lists: joined on first use, not here
    scan_t, scan_x, scan_y = (join([p[i] for p in per_scan]) for i in range(3))
    beams = Beams(
        chunks[0], chunks[1], chunks[2], chunks[3], chunks[4], scan_t, scan_x, scan_y,
        hit_margin=settings.hit_margin, no_return_free_cap=settings.no_return_free_cap,
        free_per_metre=settings.free_per_metre, min_free_per_beam=settings.min_free_per_beam,
    )
    return Samples(beams=beams)


def _uniform_batch(batch: list[Scan], angles: np.ndarray, settings: SampleSettings,
                   stats: SampleStats | None) -> tuple[np.ndarray, ...]:
    """Scans sharing one angle array, as (scans, beams) grids: no per-beam gathers."""
    n = len(batch)
    # one C-level concatenate (np.stack loops in Python, holding the GIL the reader thread needs)
    r = np.concatenate([s.ranges for s in batch]).astype(np.float32, copy=False).reshape(n, -1)
    theta = np.array([s.theta for s in batch])
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(r) & (r > 0)
        limit = np.minimum(np.array([s.max_range for s in batch]), settings.max_range).astype(np.float32)[:, None]
        hit = r < limit
    all_valid = int(np.count_nonzero(valid)) == r.size
    if stats is not None:
        _count(stats, batch, r, valid, int(np.count_nonzero(hit if all_valid else hit & valid)))
    # cos(a + theta), sin(a + theta) for all (scan, beam) pairs as one (2n x 2) @ (2 x beams) product:
    # several times faster than the broadcast sum formula
    ct, st = np.cos(theta)[:, None], np.sin(theta)[:, None]
    rotation = np.concatenate([np.hstack([ct, -st]), np.hstack([st, ct])]).astype(np.float32)
    directions = rotation @ np.stack([np.cos(angles), np.sin(angles)]).astype(np.float32)
    dx, dy = directions[:n], directions[n:]
    rows = np.broadcast_to(np.arange(batch[0].index, batch[0].index + n, dtype=np.int32)[:, None], r.shape)
    if all_valid:
        return rows.ravel(), dx.ravel(), dy.ravel(), r.ravel(), hit.ravel()
    return rows[valid], dx[valid], dy[valid], r[valid], hit[valid]


def _mixed_batch(batch: list[Scan], settings: SampleSettings, stats: SampleStats | None) -> tuple[np.ndarray, ...]:
    """Scans of differing geometry: beams concatenated, per-beam gathers of the scan values."""
    beams = _valid_beams(batch, stats)
    hit = beams.r < np.minimum(beams.max_range, settings.max_range)
    if stats is not None:
        stats.beams_no_return += int(hit.shape[0] - hit.sum())
    return (beams.scan.astype(np.int32), beams.dx.astype(np.float32), beams.dy.astype(np.float32),
            beams.r.astype(np.float32), hit)


def _count(stats: SampleStats, batch: list[Scan], r: np.ndarray, valid: np.ndarray, hits: int) -> None:
    n_valid = int(np.count_nonzero(valid))
    stats.scans_read += len(batch)
    stats.beams_read += int(r.size)
    stats.beams_used += n_valid
    stats.beams_no_return += n_valid - hits
    without = 0
    if n_valid < r.size:
        nan = int(np.count_nonzero(np.isnan(r)))
        inf = int(np.count_nonzero(np.isinf(r)))
        stats.beams_dropped_nan += nan
        stats.beams_dropped_inf += inf
        stats.beams_dropped_nonpositive += int(r.size) - n_valid - nan - inf
        without = int((~valid.any(axis=1)).sum())
    stats.scans_used += len(batch) - without
    stats.scans_without_valid_beams += without
    for s in batch:
        stats.sources[s.source] = stats.sources.get(s.source, 0) + 1


def evaluation_points(scans: Iterable[Scan], seed: int, max_range: float = 40.0, margin: float = 0.1) -> LabelledPoints:
    """The Intel benchmark's test points (Ramos & Ott's reference code), the default of ``evaluate``.

    Every valid beam shorter than ``max_range`` gives its endpoint (label 1) and max(1, int(d / 2))
    free points uniformly on [0, d - margin] (label 0). Beams at or beyond ``max_range`` give nothing.
    """
    rng = np.random.default_rng(seed)
    parts: list[LabelledPoints] = []
    for batch in batched(scans, BATCH_SCANS):
        beams = _valid_beams(batch, None)
        keep = beams.r < np.minimum(beams.max_range, max_range)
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


def count_free(samples: Samples, stats: SampleStats) -> None:
    """Add the free samples the beams stand for to ``stats`` (derives the free segments)."""
    stats.free_points += samples.free.points


"""Per-tile sample shards: the labelled samples of a streamed log, split by tile and spilled to disk.

Scans arrive in log order, not tile order. Each batch's beams (``scan.Beams``) are routed to every
tile whose region (core + margin, ``tiles.TileGrid.region``) they reach and appended to that tile's
shard file, so the ingest holds one batch at a time whatever the log's length. A shard holds what
``scan.Samples`` trains on, cut to the tile's region:

- labelled points (hits, and the points of labelled-point inputs) inside the region;
- free segments clipped to the region: a segment that lies wholly inside keeps its sample count; a
  clipped one stands for its share ``count * clipped / length``, rounded so that within each tile
  the running total of the shares is kept exactly (error below one sample per tile, deterministic
  for a given log).

Shard file (little-endian): 16 bytes ``ABHMSHD1`` + 8 reserved, then frames of a 16-byte header
``(kind, n)`` as two uint64 (kind 1: n ``POINT`` records, kind 2: n ``SEGMENT`` records) and the
records. A shard travels to a worker as its path (a shared disk) or as its bytes. The writer
keeps each shard's size and CRC-32 (``ShardWriter.records``), which the build's manifest records
with its counts; ``read_shard`` checks a shard against them and every record's values before the
tile trains on it (formats/tiled-state.md).
"""

from __future__ import annotations

import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from abhm_cli.scan import Beams, FreeSegments, LabelledPoints, Samples
from abhm_cli.tiles import Bounds, TileGrid, TileIndex, tile_key

MAGIC = b"ABHMSHD1" + bytes(8)
POINTS, SEGMENTS = 1, 2
POINT = np.dtype([("x", "<f8"), ("y", "<f8"), ("t", "<f8"), ("scan", "<i8"), ("occupied", "u1")])
SEGMENT = np.dtype([("ox", "<f8"), ("oy", "<f8"), ("t", "<f8"), ("scan", "<i8"), ("dx", "<f4"), ("dy", "<f4"),
                    ("length", "<f4"), ("count", "<i4")])
ROUTE_CHUNK = 1 << 17   # beams routed at a time: bounds the (beam, tile) pairs held at once


@dataclass
class TileCounts:
    points: int = 0
    occupied: int = 0
    segments: int = 0
    free: int = 0

    @property
    def samples(self) -> int:
        return self.points + self.free

    def to_dict(self) -> dict[str, int]:
        return {"points": self.points, "occupied": self.occupied, "segments": self.segments, "free": self.free}


@dataclass(frozen=True)
class ShardRecord:
    """What the manifest records of a shard: its size, CRC-32 and counts (checked by ``read_shard``)."""

    bytes: int
    crc32: int
    counts: TileCounts


_OFFSET, _SHIFT = 1 << 24, 1 << 26   # tile indices within +-16 million: keys fit an int64


def _pack(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    return (i.astype(np.int64) + _OFFSET) * _SHIFT + (j.astype(np.int64) + _OFFSET)


def _unpack(key: int) -> TileIndex:
    return int(key // _SHIFT - _OFFSET), int(key % _SHIFT - _OFFSET)


@dataclass
class Extent:
    lo: np.ndarray = field(default_factory=lambda: np.full(2, np.inf))
    hi: np.ndarray = field(default_factory=lambda: np.full(2, -np.inf))

    def add(self, xy: np.ndarray) -> None:
        if len(xy):
            self.lo = np.minimum(self.lo, xy.min(axis=0))
            self.hi = np.maximum(self.hi, xy.max(axis=0))

    @property
    def empty(self) -> bool:
        return not np.all(np.isfinite(self.lo))

    def bounds(self) -> Bounds:
        return float(self.lo[0]), float(self.lo[1]), float(self.hi[0]), float(self.hi[1])


class ShardWriter:
    """Routes samples to tiles and appends them to ``directory/<key>.shard``."""

    def __init__(self, directory: Path | None, grid: TileGrid) -> None:
        """``directory`` None only counts (``abhm inspect``)."""
        self.directory = directory
        self.grid = grid
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
        self.counts: dict[TileIndex, TileCounts] = {}
        self.carry: dict[int, float] = {}     # fractional free samples not yet given out, per tile
        self.extent = Extent()
        self._sums: dict[TileIndex, tuple[int, int]] = {}   # bytes and CRC-32 written to each shard

    def path(self, index: TileIndex) -> Path:
        assert self.directory is not None
        return self.directory / f"{tile_key(index)}.shard"

    def _append(self, index: TileIndex, kind: int, records: np.ndarray) -> None:
        if self.directory is None:
            return
        size, crc = self._sums.get(index, (0, 0))
        chunks = [np.array([kind, records.shape[0]], dtype="<u8").tobytes(), records.tobytes()]
        if size == 0:
            chunks.insert(0, MAGIC)
        with open(self.path(index), "ab") as handle:
            for chunk in chunks:
                handle.write(chunk)
                size, crc = size + len(chunk), zlib.crc32(chunk, crc)
        self._sums[index] = (size, crc)

    def records(self) -> dict[TileIndex, ShardRecord]:
        """Size, CRC-32 and counts of every shard written."""
        return {index: ShardRecord(size, crc, self.counts[index]) for index, (size, crc) in self._sums.items()}

    def _counts(self, index: TileIndex) -> TileCounts:
        return self.counts.setdefault(index, TileCounts())

    # -- labelled points ---------------------------------------------------------------------------
    def add_points(self, x: np.ndarray, y: np.ndarray, t: np.ndarray, scan: np.ndarray, occupied: np.ndarray) -> None:
        if not len(x):
            return
        self.extent.add(np.stack([x, y], axis=1))
        g, m = self.grid, self.grid.margin
        i0 = np.floor((x - m - g.origin[0]) / g.size).astype(np.int64)
        j0 = np.floor((y - m - g.origin[1]) / g.size).astype(np.int64)
        i1 = np.floor((x + m - g.origin[0]) / g.size).astype(np.int64)
        j1 = np.floor((y + m - g.origin[1]) / g.size).astype(np.int64)
        # margin <= size: at most two tiles per axis hold a point in their regions.
        keys, rows = [], []
        for di in (0, 1):
            for dj in (0, 1):
                ok = (i0 + di <= i1) & (j0 + dj <= j1)
                keys.append(_pack(i0[ok] + di, j0[ok] + dj))
                rows.append(np.flatnonzero(ok))
        key = np.concatenate(keys)
        row = np.concatenate(rows)
        order = np.argsort(key, kind="stable")
        key, row = key[order], row[order]
        uniq, starts = np.unique(key, return_index=True)
        ends = np.append(starts[1:], key.shape[0])
        for k, a, b in zip(uniq.tolist(), starts.tolist(), ends.tolist()):
            sel = row[a:b]
            rec = np.empty(sel.shape[0], POINT)
            rec["x"], rec["y"], rec["t"] = x[sel], y[sel], t[sel]
            rec["scan"], rec["occupied"] = scan[sel], occupied[sel]
            index = _unpack(k)
            self._append(index, POINTS, rec)
            c = self._counts(index)
            c.points += int(sel.shape[0])
            c.occupied += int(occupied[sel].sum())

    # -- free segments -----------------------------------------------------------------------------
    def add_segments(self, ox: np.ndarray, oy: np.ndarray, t: np.ndarray, scan: np.ndarray, dx: np.ndarray,
                     dy: np.ndarray, length: np.ndarray, count: np.ndarray) -> None:
        keep = count > 0
        if not keep.all():
            ox, oy, t, scan, dx, dy, length, count = (a[keep] for a in (ox, oy, t, scan, dx, dy, length, count))
        for lo in range(0, ox.shape[0], ROUTE_CHUNK):
            part = slice(lo, lo + ROUTE_CHUNK)
            self._route_segments(ox[part], oy[part], t[part], scan[part], dx[part], dy[part], length[part], count[part])

    def _route_segments(self, ox: np.ndarray, oy: np.ndarray, t: np.ndarray, scan: np.ndarray, dx: np.ndarray,
                        dy: np.ndarray, length: np.ndarray, count: np.ndarray) -> None:
        n = ox.shape[0]
        if n == 0:
            return
        L = length.astype(np.float64)
        ddx, ddy = dx.astype(np.float64), dy.astype(np.float64)
        ex, ey = ox + L * ddx, oy + L * ddy
        self.extent.add(np.stack([ox, oy], axis=1))
        self.extent.add(np.stack([ex, ey], axis=1))
        g, m = self.grid, self.grid.margin
        i0 = np.floor((np.minimum(ox, ex) - m - g.origin[0]) / g.size).astype(np.int64)
        i1 = np.floor((np.maximum(ox, ex) + m - g.origin[0]) / g.size).astype(np.int64)
        j0 = np.floor((np.minimum(oy, ey) - m - g.origin[1]) / g.size).astype(np.int64)
        j1 = np.floor((np.maximum(oy, ey) + m - g.origin[1]) / g.size).astype(np.int64)
        ni, nj = i1 - i0 + 1, j1 - j0 + 1
        per = ni * nj
        seg = np.repeat(np.arange(n), per)
        k = np.arange(seg.shape[0]) - np.repeat(np.cumsum(per) - per, per)
        ti = i0[seg] + k % ni[seg]
        tj = j0[seg] + k // ni[seg]
        # Slab clip of origin + d * direction, d in [0, L), to each candidate tile's region.
        x_lo = g.origin[0] + ti * g.size - m
        y_lo = g.origin[1] + tj * g.size - m
        d0 = np.zeros(seg.shape[0])
        d1 = L[seg].copy()
        for o, d, lo_edge in ((ox[seg], ddx[seg], x_lo), (oy[seg], ddy[seg], y_lo)):
            hi_edge = lo_edge + g.size + 2 * m
            with np.errstate(divide="ignore", invalid="ignore"):
                ta, tb = (lo_edge - o) / d, (hi_edge - o) / d
            parallel = d == 0
            inside = (o >= lo_edge) & (o < hi_edge)
            enter = np.where(parallel, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
            leave = np.where(parallel, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
            np.maximum(d0, enter, out=d0)
            np.minimum(d1, leave, out=d1)
        hit = d1 > d0
        seg, ti, tj, d0, d1 = seg[hit], ti[hit], tj[hit], d0[hit], d1[hit]
        whole = (d0 <= 0) & (d1 >= L[seg])
        share = np.where(whole, 0.0, count[seg] * (d1 - d0) / np.maximum(L[seg], 1e-12))
        key = _pack(ti, tj)
        order = np.argsort(key, kind="stable")
        seg, d0, d1, share, whole, key = seg[order], d0[order], d1[order], share[order], whole[order], key[order]
        uniq, starts = np.unique(key, return_index=True)
        ends = np.append(starts[1:], key.shape[0])
        for kk, a, b in zip(uniq.tolist(), starts.tolist(), ends.tolist()):
            s = seg[a:b]
            running = self.carry.get(kk, 0.0) + np.cumsum(share[a:b])
            clipped_count = (np.floor(running) - np.floor(running - share[a:b])).astype(np.int32)
            self.carry[kk] = float(running[-1] - np.floor(running[-1])) if b > a else self.carry.get(kk, 0.0)
            c_out = np.where(whole[a:b], count[s], clipped_count)
            use = c_out > 0
            if not use.any():
                continue
            s, start, stop, c_out = s[use], d0[a:b][use], d1[a:b][use], c_out[use]
            rec = np.empty(s.shape[0], SEGMENT)
            rec["ox"] = ox[s] + start * ddx[s]
            rec["oy"] = oy[s] + start * ddy[s]
            rec["t"], rec["scan"], rec["dx"], rec["dy"] = t[s], scan[s], dx[s], dy[s]
            rec["length"] = (stop - start).astype(np.float32)
            rec["count"] = c_out
            index = _unpack(kk)
            self._append(index, SEGMENTS, rec)
            cnt = self._counts(index)
            cnt.segments += int(s.shape[0])
            cnt.free += int(c_out.sum(dtype=np.int64))

    # -- whole batches ------------------------------------------------------------------------------
    def add_beams(self, beams: Beams, scan_offset: int = 0) -> None:
        """The hits and free segments of ``beams`` (scan indices shifted by ``scan_offset``)."""
        if len(beams) == 0:
            return
        scan = beams.scan.astype(np.int64)
        ox, oy, t = beams.scan_x[scan], beams.scan_y[scan], beams.scan_t[scan]
        hit = beams.hit
        r = beams.r.astype(np.float64)
        hx = ox[hit] + r[hit] * beams.dx[hit]
        hy = oy[hit] + r[hit] * beams.dy[hit]
        self.add_points(hx, hy, t[hit], scan[hit] + scan_offset, np.ones(hx.shape[0], np.uint8))
        length, count = beams.free_lengths()
        self.add_segments(ox, oy, t, scan + scan_offset, beams.dx, beams.dy, length, count)
        used = np.unique(scan)
        self.extent.add(np.stack([beams.scan_x[used], beams.scan_y[used]], axis=1))

    def add_labelled(self, points: LabelledPoints) -> None:
        self.add_points(points.x, points.y, points.t, points.scan, points.occupied)


# -- reading ---------------------------------------------------------------------------------------
class ShardError(ValueError):
    """A shard that is not what the ingest wrote."""


# Slack on the region bounds: records lie in the region up to float rounding of the clipping.
REGION_SLACK = 1e-6


def read_shard(source: Path | str | bytes, record: ShardRecord | None = None,
               region: tuple[float, float, float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(POINT records, SEGMENT records) of a shard given as a path or as its bytes.

    With ``record`` (the manifest's), the size is checked before the file is read, then its CRC-32,
    the frames and the counts; with ``region``, every record's values (finite, inside the tile's
    region, labels 0 / 1, unit directions, positive lengths and counts). ShardError says what is wrong."""
    if isinstance(source, bytes):
        data = source
    else:
        with open(source, "rb") as handle:
            size = os.fstat(handle.fileno()).st_size
            if record is not None and size != record.bytes:   # before the file is read
                raise ShardError(f"{size} bytes, but the ingest wrote {record.bytes}")
            data = handle.read()
    if record is not None:
        if len(data) != record.bytes:
            raise ShardError(f"{len(data)} bytes, but the ingest wrote {record.bytes}")
        if zlib.crc32(data) != record.crc32:
            raise ShardError("its CRC-32 is not the one the ingest recorded (the file changed)")
    if data[:8] != MAGIC[:8]:
        raise ShardError("not an abhm shard")
    points: list[np.ndarray] = []
    segments: list[np.ndarray] = []
    at = len(MAGIC)
    while at < len(data):
        if at + 16 > len(data):
            raise ShardError(f"a damaged frame header at byte {at}")
        kind, n = (int(v) for v in np.frombuffer(data, "<u8", 2, at))
        at += 16
        if kind not in (POINTS, SEGMENTS):
            raise ShardError(f"a frame of unknown kind {kind} at byte {at - 16}")
        dtype = POINT if kind == POINTS else SEGMENT
        if n > (len(data) - at) // dtype.itemsize:
            raise ShardError(f"a frame at byte {at - 16} declares {n} records, more than the file holds")
        (points if kind == POINTS else segments).append(np.frombuffer(data, dtype, n, at))
        at += n * dtype.itemsize
    join = lambda parts, dtype: np.concatenate(parts) if parts else np.zeros(0, dtype)  # noqa: E731
    point_records, segment_records = join(points, POINT), join(segments, SEGMENT)
    if record is not None:
        _check_counts(point_records, segment_records, record.counts)
    if region is not None:
        _check_values(point_records, segment_records, region)
    return point_records, segment_records


def _check_counts(points: np.ndarray, segments: np.ndarray, counts: TileCounts) -> None:
    found = TileCounts(int(points.shape[0]), int(points["occupied"].sum(dtype=np.int64)), int(segments.shape[0]),
                       int(segments["count"].sum(dtype=np.int64)))
    if found != counts:
        raise ShardError(f"holds {found.to_dict()}, but the ingest recorded {counts.to_dict()}")


def _check_values(points: np.ndarray, segments: np.ndarray, region: tuple[float, float, float, float]) -> None:
    x0, y0, x1, y1 = region
    slack = REGION_SLACK * max(1.0, abs(x0), abs(y0), abs(x1), abs(y1))

    def inside(x: np.ndarray, y: np.ndarray) -> bool:
        return bool(np.all((x >= x0 - slack) & (x <= x1 + slack) & (y >= y0 - slack) & (y <= y1 + slack)))

    if not all(np.all(np.isfinite(points[k])) for k in ("x", "y", "t")):
        raise ShardError("a point with a non-finite coordinate or time")
    if not inside(points["x"], points["y"]):
        raise ShardError(f"a point outside the tile's region {list(region)}")
    if np.any(points["occupied"] > 1) or np.any(points["scan"] < 0) or np.any(segments["scan"] < 0):
        raise ShardError("a label other than 0 / 1, or a negative scan index")
    if not all(np.all(np.isfinite(segments[k])) for k in ("ox", "oy", "t", "dx", "dy", "length")):
        raise ShardError("a free segment with a non-finite value")
    norm = np.hypot(segments["dx"].astype(np.float64), segments["dy"].astype(np.float64))
    if np.any(np.abs(norm - 1) > 1e-3) or np.any(segments["length"] <= 0) or np.any(segments["count"] < 1):
        raise ShardError("a free segment without a unit direction, a positive length and a sample")
    length = segments["length"].astype(np.float64)
    if not (inside(segments["ox"], segments["oy"])
            and inside(segments["ox"] + length * segments["dx"], segments["oy"] + length * segments["dy"])):
        raise ShardError(f"a free segment outside the tile's region {list(region)}")


def shard_samples(points: np.ndarray, segments: np.ndarray, held: np.ndarray | None = None) -> Samples:
    """The shard's records as ``Samples`` for the trainer, the scans in ``held`` left out.

    Clipped segments do not start at their laser, so each segment is its own origin entry of the
    ``FreeSegments`` (its ``scan`` column numbers them 0..S-1)."""
    if held is not None and held.size:
        points = points[~np.isin(points["scan"], held)]
        segments = segments[~np.isin(segments["scan"], held)]
    labelled = LabelledPoints(points["t"], points["x"], points["y"], points["occupied"],
                              points["scan"].astype(np.int64))
    s = segments.shape[0]
    free = FreeSegments(np.arange(s, dtype=np.int32), segments["dx"].astype(np.float32),
                        segments["dy"].astype(np.float32), segments["length"].astype(np.float32),
                        segments["count"].astype(np.int32), segments["t"].astype(np.float64),
                        segments["ox"].astype(np.float64), segments["oy"].astype(np.float64))
    return Samples(labelled, free)


def shard_size(path: Path) -> int:
    return os.path.getsize(path) if path.exists() else 0

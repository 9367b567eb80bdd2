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
records. A shard travels to a worker as its path (a shared disk) or as its bytes.
"""

from __future__ import annotations

import os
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

    def path(self, index: TileIndex) -> Path:
        assert self.directory is not None
        return self.directory / f"{tile_key(index)}.shard"

    def _append(self, index: TileIndex, kind: int, records: np.ndarray) -> None:
        if self.directory is None:
            return
        path = self.path(index)
        with open(path, "ab") as handle:
            if handle.tell() == 0:
                handle.write(MAGIC)
            handle.write(np.array([kind, records.shape[0]], dtype="<u8").tobytes())
            handle.write(records.tobytes())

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
def read_shard(source: Path | str | bytes) -> tuple[np.ndarray, np.ndarray]:
    """(POINT records, SEGMENT records) of a shard given as a path or as its bytes."""
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    if data[:8] != MAGIC[:8]:
        raise ValueError("not an abhm shard")
    points: list[np.ndarray] = []
    segments: list[np.ndarray] = []
    at = len(MAGIC)
    while at < len(data):
        kind, n = (int(v) for v in np.frombuffer(data, "<u8", 2, at))
        at += 16
        dtype = POINT if kind == POINTS else SEGMENT
        if kind not in (POINTS, SEGMENTS) or at + n * dtype.itemsize > len(data):
            raise ValueError("damaged shard frame")
        (points if kind == POINTS else segments).append(np.frombuffer(data, dtype, n, at))
        at += n * dtype.itemsize
    join = lambda parts, dtype: np.concatenate(parts) if parts else np.zeros(0, dtype)  # noqa: E731
    return join(points, POINT), join(segments, SEGMENT)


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

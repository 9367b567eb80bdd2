"""Neighbour lists: each point only touches the hinges whose truncation window can contain it.

Hinge m is relevant to the points within ``reach[m]`` of it on both axes (its truncation radius plus a
slack for the movement allowed between rebuilds). Hinges are grouped into levels of similar reach;
within a level, space is cut into square cells of side ``reach / CELLS_PER_REACH`` and every cell
that some hinge's window overlaps lists those hinges. A point's candidates are then the one list of
its own cell in each level: no 3 x 3 union of cells, so the candidates exceed the true neighbours only
by the cell's margin. Cells are kept in a sorted hash (keys + searchsorted), so memory follows the
hinges, never the bounding box of the map.

The lists are stored unpadded (CSR: one array of members, per-cell offsets), which is all ``pairs``
needs; the padded (cells, widest list) table of ``candidates`` (padding index ``M``, a dummy hinge
the model masks out) is built on its first use only. A rebuild is one sort of the (cell, hinge)
entries, packed into one int64 each where the level's cells fit in 31 bits.
"""

from __future__ import annotations

import math

import numpy as np
import torch

CELLS_PER_REACH = 3.0
# A level holds reaches within this factor of its smallest, so its cell size suits all of them.
LEVEL_RATIO = 2.0
BYTES_PER_ENTRY = 40  # key, hinge id and sort temporaries per (cell, hinge) pair while building
_PACKED_CELLS = 2**31 - 1  # levels with fewer cells in their bounding box sort packed (cell, hinge) keys


def index_entries(positions: torch.Tensor, reach: torch.Tensor) -> int:
    """How many (cell, hinge) pairs a ``HingeIndex`` of these hinges holds (for memory estimates)."""
    total = 0
    for members, cell in _levels(reach):
        r = reach[members].to(torch.float64)
        per_axis = torch.floor(2 * r / cell) + 2
        total += int((per_axis * per_axis).sum())
    return total


def _levels(reach: torch.Tensor) -> list[tuple[torch.Tensor, float]]:
    """(member indices, cell size) per level of similar reach."""
    if reach.numel() == 0:
        return []
    r = reach.to(torch.float64)
    smallest = float(r.min())
    level = torch.floor(torch.log(r / smallest) / math.log(LEVEL_RATIO) + 1e-9).to(torch.int64)
    out = []
    for value in torch.unique(level).tolist():
        members = torch.nonzero(level == value).squeeze(1)
        out.append((members, float(r[members].max()) / CELLS_PER_REACH))
    return out


def _entries(lo: torch.Tensor, span: torch.Tensor, stride: int, ids: torch.Tensor,
             packed: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(cell key, hinge id) of every cell in every hinge's window, ``lo`` its first cell (relative to the
    level's origin) and ``span`` its cells per axis; ``packed``: as one int64 key << 32 | id per entry
    (and None). Generated per window shape (a level holds few: usually one or two), so no per-entry
    division or mask."""
    base = lo[:, 0] * stride + lo[:, 1]
    shift = 32 if packed else 0
    if packed:
        base = (base << shift) | ids
    ny = int(span[:, 1].max()) + 1
    code = span[:, 0] * ny + span[:, 1]
    keys, owners = [], []
    for shape in torch.unique(code).tolist():
        sx, sy = divmod(shape, ny)
        sel = torch.nonzero(code == shape).squeeze(1)
        offsets = (((torch.arange(sx) * stride)[:, None] + torch.arange(sy)).view(-1)) << shift
        keys.append((base.index_select(0, sel)[:, None] + offsets).view(-1))
        if not packed:
            owners.append(ids.index_select(0, sel).repeat_interleave(sx * sy))
    key = keys[0] if len(keys) == 1 else torch.cat(keys)
    if packed:
        return key, None
    return key, owners[0] if len(owners) == 1 else torch.cat(owners)


class _CellLists:
    """One level's cell lists: cell ``c`` (row ``c`` of ``keys``) holds ``members[offsets[c]:offsets[c + 1]]``;
    a last, empty cell stands for every cell no hinge reaches."""

    def __init__(self, positions: torch.Tensor, reach: torch.Tensor, ids: torch.Tensor, cell: float,
                 pad: int) -> None:
        self.cell = cell
        self.pad = pad
        lo = torch.floor((positions - reach[:, None]) / cell).to(torch.int64)
        hi = torch.floor((positions + reach[:, None]) / cell).to(torch.int64)
        self.ix0, self.iy0 = (int(v) for v in lo.min(0).values)
        self.stride = int(hi[:, 1].max()) - self.iy0 + 1
        cells = (int(hi[:, 0].max()) - self.ix0 + 1) * self.stride
        origin = torch.tensor([self.ix0, self.iy0])
        key, owner = _entries(lo - origin, hi - lo + 1, self.stride, ids, cells <= _PACKED_CELLS)
        if owner is None:
            # (cell, hinge) packed into one int64 is unique, so any sort orders it the same way (within a
            # cell by hinge id); numpy's SIMD sort of packed keys takes about a third of the time of
            # torch's stable sort of the keys with their order (measured, 3.4 M entries).
            packed = np.sort(key.numpy())
            key = torch.from_numpy(packed >> 32)
            self.members = torch.from_numpy(packed & 0xFFFFFFFF)
        else:  # the same order by two stable sorts: by hinge, then by cell
            by_owner = torch.sort(owner, stable=True).indices
            key, order = torch.sort(key.index_select(0, by_owner), stable=True)
            self.members = owner.index_select(0, by_owner.index_select(0, order))
        keys, counts = torch.unique_consecutive(key, return_counts=True)
        self.keys = keys.to(torch.int64)
        self.width = int(counts.max())
        self.offsets = torch.zeros(self.keys.shape[0] + 2, dtype=torch.int64)
        torch.cumsum(counts, 0, out=self.offsets[1:-1])
        self.offsets[-1] = self.offsets[-2]
        self._table: torch.Tensor | None = None

    @property
    def table(self) -> torch.Tensor:
        """The lists padded to the widest with ``pad``, one row per cell and a last, empty row."""
        if self._table is None:
            counts = self.offsets[1:] - self.offsets[:-1]
            cell_of = torch.repeat_interleave(torch.arange(counts.shape[0]), counts)
            slot = torch.arange(cell_of.shape[0]) - self.offsets[:-1].index_select(0, cell_of)
            table = torch.full((counts.shape[0], self.width), self.pad, dtype=torch.int64)
            table[cell_of, slot] = self.members
            self._table = table
        return self._table

    def rows(self, xy: torch.Tensor) -> torch.Tensor:
        """The cell (row of ``table``) of each point; the empty last row where no hinge reaches."""
        empty = self.keys.shape[0]
        cells = torch.floor(xy.detach().to(torch.float64) / self.cell).to(torch.int64)
        ix, iy = cells[:, 0] - self.ix0, cells[:, 1] - self.iy0
        key = torch.where((ix >= 0) & (iy >= 0) & (iy < self.stride), ix * self.stride + iy, -1)
        at = torch.searchsorted(self.keys, key).clamp_(max=empty - 1)
        return torch.where(self.keys.index_select(0, at) == key, at, empty)

    def candidates(self, xy: torch.Tensor) -> torch.Tensor:
        return self.table[self.rows(xy)]


class HingeIndex:
    """``candidates(xy)``: (B, K) hinge indices whose window (``reach``) may hold each point;
    ``pairs(xy)``: the same without padding, as (point, hinge) pairs."""

    def __init__(self, positions: torch.Tensor, reach: torch.Tensor | float) -> None:
        pos = positions.detach().to(torch.float64)
        self.count = int(pos.shape[0])
        r = torch.as_tensor(reach, dtype=torch.float64).expand(self.count).clone()
        self.positions = pos
        self.reach = r
        self._lists = [_CellLists(pos.index_select(0, members), r.index_select(0, members), members, cell,
                                  self.count)
                       for members, cell in _levels(r)]
        # All levels' members in one array (level l's from _bases[l]), so pairs is one gather.
        self._bases = [0]
        for lists in self._lists:
            self._bases.append(self._bases[-1] + lists.members.shape[0])
        self._members = (torch.cat([lists.members for lists in self._lists]) if len(self._lists) > 1 else
                         self._lists[0].members if self._lists else torch.zeros(0, dtype=torch.int64))

    @property
    def width(self) -> int:
        return sum(lists.width for lists in self._lists)

    def candidates(self, xy: torch.Tensor) -> torch.Tensor:
        if not self._lists:
            return torch.full((xy.shape[0], 1), self.count, dtype=torch.int64)
        parts = [lists.candidates(xy) for lists in self._lists]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    def pairs(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(point, hinge) pairs of every point and each of its candidates, without padding: level by
        level, within a level grouped by point in point order, each point's hinges in list order."""
        n = xy.shape[0]
        if not self._lists:
            empty = torch.zeros(0, dtype=torch.int64)
            return empty, empty
        # One segment per (level, point): its list's start in _members and its length.
        starts, counts = [], []
        for base, lists in zip(self._bases, self._lists):
            rows = lists.rows(xy)
            start = lists.offsets.index_select(0, rows)
            counts.append(lists.offsets.index_select(0, rows + 1) - start)
            starts.append(start + base)
        start, count = (starts[0], counts[0]) if len(starts) == 1 else (torch.cat(starts), torch.cat(counts))
        segment = torch.repeat_interleave(count)
        # pair j of segment s reads _members[start[s] + j - first[s]], first[s] its first pair
        shift = start - (torch.cumsum(count, 0) - count)
        at = torch.arange(segment.shape[0]).add_(shift.index_select(0, segment))
        point = segment if len(starts) == 1 else torch.arange(n).repeat(len(starts)).index_select(0, segment)
        return point, self._members.index_select(0, at)

"""Neighbour lists: each point only touches the hinges whose truncation window can contain it.

Hinge m is relevant to the points within ``reach[m]`` of it on both axes (its truncation radius plus a
slack for the movement allowed between rebuilds). Hinges are grouped into levels of similar reach;
within a level, space is cut into square cells of side ``reach / CELLS_PER_REACH`` and every cell
that some hinge's window overlaps lists those hinges, padded to the level's widest list. A point's
candidates are then the one list of its own cell in each level: no 3 x 3 union of cells, so the
candidates exceed the true neighbours only by the cell's margin. Cells are kept in a sorted hash
(keys + searchsorted), so memory follows the hinges, never the bounding box of the map. The padding
index is ``M`` (a dummy hinge the model masks out).
"""

from __future__ import annotations

import math

import torch

CELLS_PER_REACH = 3.0
# A level holds reaches within this factor of its smallest, so its cell size suits all of them.
LEVEL_RATIO = 2.0
BYTES_PER_ENTRY = 40  # key, hinge id and sort temporaries per (cell, hinge) pair while building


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


class _CellLists:
    def __init__(self, positions: torch.Tensor, reach: torch.Tensor, ids: torch.Tensor, cell: float,
                 pad: int) -> None:
        self.cell = cell
        self.pad = pad
        lo = torch.floor((positions - reach[:, None]) / cell).to(torch.int64)
        hi = torch.floor((positions + reach[:, None]) / cell).to(torch.int64)
        span = hi - lo + 1
        per_hinge = span[:, 0] * span[:, 1]
        owner = torch.repeat_interleave(torch.arange(ids.shape[0]), per_hinge)
        rank = torch.arange(owner.shape[0]) - (torch.cumsum(per_hinge, 0) - per_hinge)[owner]
        ny = span[owner, 1]
        ix = lo[owner, 0] + torch.div(rank, ny, rounding_mode="floor")
        iy = lo[owner, 1] + torch.remainder(rank, ny)
        self.ix0 = int(ix.min()) if ix.numel() else 0
        self.iy0 = int(iy.min()) if iy.numel() else 0
        self.stride = (int(iy.max()) - self.iy0 + 1) if iy.numel() else 1
        key = (ix - self.ix0) * self.stride + (iy - self.iy0)
        order = torch.argsort(key, stable=True)
        key, members = key[order], ids[owner[order]]
        self.keys, counts = torch.unique_consecutive(key, return_counts=True)
        self.width = int(counts.max()) if counts.numel() else 1
        starts = torch.cumsum(counts, 0) - counts
        cell_of = torch.repeat_interleave(torch.arange(self.keys.shape[0]), counts)
        slot = torch.arange(key.shape[0]) - starts[cell_of]
        table = torch.full((self.keys.shape[0] + 1, self.width), pad, dtype=torch.int64)
        table[cell_of, slot] = members
        self.table = table  # last row: the empty list of cells no hinge reaches
        # The same lists without padding (CSR): cell c's hinges are members[offsets[c]:offsets[c + 1]].
        self.members = members
        self.offsets = torch.zeros(self.keys.shape[0] + 2, dtype=torch.int64)
        self.offsets[1 : self.keys.shape[0] + 1] = torch.cumsum(counts, 0)
        self.offsets[-1] = self.offsets[-2]

    def rows(self, xy: torch.Tensor) -> torch.Tensor:
        """The cell (row of ``table``) of each point; the empty last row where no hinge reaches."""
        empty = self.keys.shape[0]
        if empty == 0:
            return torch.zeros(xy.shape[0], dtype=torch.int64)
        cells = torch.floor(xy.detach().to(torch.float64) / self.cell).to(torch.int64)
        ix, iy = cells[:, 0] - self.ix0, cells[:, 1] - self.iy0
        key = torch.where((ix >= 0) & (iy >= 0) & (iy < self.stride), ix * self.stride + iy, -1)
        at = torch.searchsorted(self.keys, key).clamp(max=empty - 1)
        return torch.where(self.keys[at] == key, at, empty)

    def candidates(self, xy: torch.Tensor) -> torch.Tensor:
        return self.table[self.rows(xy)]

    def pairs(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(point, hinge) index pairs, grouped by point: the unpadded ``candidates``."""
        rows = self.rows(xy)
        start = self.offsets[rows]
        count = self.offsets[rows + 1] - start
        point = torch.repeat_interleave(torch.arange(xy.shape[0]), count)
        first = torch.cumsum(count, 0) - count
        at = torch.arange(point.shape[0]) - first[point] + start[point]
        return point, self.members[at]


class HingeIndex:
    """``candidates(xy)``: (B, K) hinge indices whose window (``reach``) may hold each point."""

    def __init__(self, positions: torch.Tensor, reach: torch.Tensor | float) -> None:
        pos = positions.detach().to(torch.float64)
        self.count = int(pos.shape[0])
        r = torch.as_tensor(reach, dtype=torch.float64).expand(self.count).clone()
        self.positions = pos
        self.reach = r
        self._lists = [_CellLists(pos[members], r[members], members, cell, self.count)
                       for members, cell in _levels(r)]

    @property
    def width(self) -> int:
        return sum(lists.width for lists in self._lists)

    def candidates(self, xy: torch.Tensor) -> torch.Tensor:
        if not self._lists:
            return torch.full((xy.shape[0], 1), self.count, dtype=torch.int64)
        parts = [lists.candidates(xy) for lists in self._lists]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    def pairs(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(point, hinge) pairs of every point and each of its candidates, without padding."""
        if not self._lists:
            empty = torch.zeros(0, dtype=torch.int64)
            return empty, empty
        parts = [lists.pairs(xy) for lists in self._lists]
        if len(parts) == 1:
            return parts[0]
        return torch.cat([p for p, _ in parts]), torch.cat([h for _, h in parts])

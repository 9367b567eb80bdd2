"""Neighbour lists from a spatial hash: each point only touches hinges within the cutoff radius.

Hinges are binned into square cells of side ``radius``; a point's candidates are the hinges of its own
cell and the 8 around it, padded to a fixed width so a minibatch is one dense (B, K) gather. The
padding index is ``M`` (a dummy hinge the model masks out); cells off the table read an empty row. Cost
per point depends on hinge density per cell, never on the total number of hinges.
"""

from __future__ import annotations

import torch


class CellTable:
    def __init__(self, positions: torch.Tensor, radius: float) -> None:
        self.radius = float(radius)
        self.count = int(positions.shape[0])
        pos = positions.detach().to(torch.float64)
        self.origin = pos.min(dim=0).values - radius
        cells = torch.floor((pos - self.origin) / radius).to(torch.int64)
        self.shape = (int(cells[:, 0].max()) + 2, int(cells[:, 1].max()) + 2)
        flat = cells[:, 0] * self.shape[1] + cells[:, 1]
        order = torch.argsort(flat, stable=True)
        sorted_flat = flat[order]
        n_cells = self.shape[0] * self.shape[1]
        counts = torch.bincount(sorted_flat, minlength=n_cells)
        width = int(counts.max()) if self.count else 1
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.arange(self.count) - starts[sorted_flat]
        table = torch.full((n_cells + 1, width), self.count, dtype=torch.int64)
        table[sorted_flat, rank] = order
        self.table = table
        self.width = width

    def candidates(self, xy: torch.Tensor) -> torch.Tensor:
        """(B, 9 * width) hinge indices near each point; ``count`` marks padding."""
        cells = torch.floor((xy.detach().to(torch.float64) - self.origin) / self.radius).to(torch.int64)
        offsets = torch.tensor([-1, 0, 1])
        nx = cells[:, 0, None, None] + offsets[None, :, None]
        ny = cells[:, 1, None, None] + offsets[None, None, :]
        inside = (nx >= 0) & (nx < self.shape[0]) & (ny >= 0) & (ny < self.shape[1])
        # Cells off the table map to the empty row at the end: no hinge there, no duplicates.
        flat = torch.where(inside, nx * self.shape[1] + ny, self.table.shape[0] - 1).reshape(-1, 9)
        return self.table[flat].reshape(xy.shape[0], -1)

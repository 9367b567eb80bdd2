"""Fixed RBF features on a hinge grid, evaluated sparsely for the HM and BHM baselines.

phi_m(x) = exp(-|x - h_m|^2 / (2 l^2)) for hinges h_m on a regular grid, truncated to 0 beyond
``radius`` (as the ABHM truncates its kernels). A point's candidate hinges come from the model's
spatial hash (``model.neighbours.HingeIndex``), so the cost per point depends on the hinge density,
never on the number of hinges, and the design matrix Phi (N x M) is held sparse (CSR, with a CSR copy
of its transpose for Phi^T u): about 8 bytes per non-zero, never N x M. Torch only, no I/O.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from abhm_cli.errors import UsageError
from abhm_cli.model.hinges import Bounds, grid
from abhm_cli.model.neighbours import HingeIndex

__all__ = ["RBFGridSettings", "RBFFeatures", "SparseDesign", "spatial_order"]

CHUNK = 16384  # points per feature evaluation: (CHUNK, candidates per point) temporaries


@dataclass
class RBFGridSettings:
    """The feature settings the HM and BHM baselines share."""

    spacing: float = 0.5      # hinge grid spacing (m)
    lengthscale: float = 0.5  # l of exp(-|x - h|^2 / (2 l^2)) (m)
    cutoff: float = 3.0       # kernels truncated beyond cutoff * lengthscale

    def check_positive(self, method: str, *names: str) -> None:
        """The grid settings and ``names`` must be positive and finite (UsageError naming ``method``)."""
        for name in ("spacing", "lengthscale", "cutoff", *names):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise UsageError(None, f"{method} {name} must be positive and finite, not {value!r}")


def _csr(crow: torch.Tensor, col: torch.Tensor, val: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    with warnings.catch_warnings():  # "sparse CSR support is in beta"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, col, val, size=shape, check_invariants=False)


class SparseDesign:
    """Phi (N x M, float32) as CSR, plus the CSR of Phi^T; products with float32 vectors."""

    def __init__(self, crow: torch.Tensor, col: torch.Tensor, val: torch.Tensor, shape: tuple[int, int]) -> None:
        n, m = shape
        self.shape = shape
        self.nnz = int(val.shape[0])
        index = torch.int32 if max(self.nnz, n, m) < 2**31 - 1 else torch.int64
        col64 = col.to(torch.int64)
        row = torch.repeat_interleave(torch.arange(n, dtype=index), torch.diff(crow.to(torch.int64)))
        order = torch.argsort(col64, stable=True)  # rows of Phi^T in increasing point order
        crow_t = torch.zeros(m + 1, dtype=torch.int64)
        crow_t[1:] = torch.cumsum(torch.bincount(col64, minlength=m), 0)
        self._phi = _csr(crow.to(index), col.to(index), val, shape)
        self._phi_t = _csr(crow_t.to(index), row[order], val[order], (m, n))
        self._squared: tuple[torch.Tensor, torch.Tensor] | None = None

    def mv(self, v: torch.Tensor) -> torch.Tensor:
        """Phi v: (M,) -> (N,)."""
        return torch.mv(self._phi, v.to(torch.float32))

    def rmv(self, u: torch.Tensor) -> torch.Tensor:
        """Phi^T u: (N,) -> (M,)."""
        return torch.mv(self._phi_t, u.to(torch.float32))

    def _squares(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Phi o Phi and its transpose, built on first use."""
        if self._squared is None:
            self._squared = tuple(_csr(a.crow_indices(), a.col_indices(), a.values() ** 2,
                                       (int(a.shape[0]), int(a.shape[1])))
                                  for a in (self._phi, self._phi_t))  # type: ignore[assignment]
        assert self._squared is not None
        return self._squared

    def mv_squared(self, v: torch.Tensor) -> torch.Tensor:
        """(Phi o Phi) v, elementwise-squared features."""
        return torch.mv(self._squares()[0], v.to(torch.float32))

    def rmv_squared(self, u: torch.Tensor) -> torch.Tensor:
        """(Phi o Phi)^T u."""
        return torch.mv(self._squares()[1], u.to(torch.float32))


@dataclass
class RBFFeatures:
    """Isotropic squared-exponential features of fixed lengthscale on fixed hinges."""

    hinges: torch.Tensor  # (M, 2)
    lengthscale: float
    radius: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lengthscale) and self.lengthscale > 0 and self.radius > 0):
            raise ValueError("lengthscale and radius must be positive and finite")
        self.table = HingeIndex(self.hinges, self.radius)

    @classmethod
    def on_grid(cls, bounds: Bounds, spacing: float, lengthscale: float, cutoff: float) -> "RBFFeatures":
        """Hinges on the ABHM's grid (``model.hinges.grid``), kernels truncated at cutoff * lengthscale."""
        positions = torch.as_tensor(grid(bounds, spacing), dtype=torch.float64)
        return cls(positions, float(lengthscale), float(cutoff * lengthscale))

    @property
    def count(self) -> int:
        return int(self.hinges.shape[0])

    def chunks(self, xy: np.ndarray | torch.Tensor, chunk: int = CHUNK) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Per chunk of points: candidate hinge indices (B, K), ``count`` for padding, and phi (B, K)
        in float32 (distances in float64, so large map coordinates lose no precision)."""
        pts = torch.as_tensor(np.asarray(xy, dtype=np.float64)).reshape(-1, 2)
        padded = torch.cat([self.hinges.to(torch.float64), torch.full((1, 2), float("nan"), dtype=torch.float64)])
        scale = -0.5 / self.lengthscale**2
        for start in range(0, pts.shape[0], chunk):
            part = pts[start : start + chunk]
            idx = self.table.candidates(part)
            h = padded[idx]
            d2 = (part[:, None, 0] - h[..., 0]) ** 2 + (part[:, None, 1] - h[..., 1]) ** 2
            inside = d2 < self.radius**2  # NaN (padding) compares False
            phi = torch.where(inside, torch.exp(scale * d2), torch.zeros((), dtype=torch.float64))
            yield torch.where(inside, idx, self.count), phi.to(torch.float32)

    def design(self, xy: np.ndarray | torch.Tensor) -> SparseDesign:
        """The sparse design matrix Phi of the points (rows in the order given)."""
        crows, cols, vals = [torch.zeros(1, dtype=torch.int64)], [], []
        total = 0
        for idx, phi in self.chunks(xy):
            inside = idx < self.count
            counts = inside.sum(1)
            crows.append(total + torch.cumsum(counts, 0))
            total += int(counts.sum())
            cols.append(idx[inside])
            vals.append(phi[inside])
        n = int(np.asarray(xy).reshape(-1, 2).shape[0])
        col = torch.cat(cols) if cols else torch.zeros(0, dtype=torch.int64)
        val = torch.cat(vals) if vals else torch.zeros(0)
        return SparseDesign(torch.cat(crows), col, val, (n, self.count))

    def project(self, xy: np.ndarray | torch.Tensor, mean: torch.Tensor,
                variance: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Per point: sum_m mean_m phi_m(x) and, given ``variance``, sum_m variance_m phi_m(x)^2."""
        pad = torch.zeros(1)
        w = torch.cat([mean.to(torch.float32), pad])
        v = torch.cat([variance.to(torch.float32), pad]) if variance is not None else None
        means, variances = [torch.zeros(0)], [torch.zeros(0)]
        for idx, phi in self.chunks(xy):
            means.append((phi * w[idx]).sum(1))
            if v is not None:
                variances.append((phi**2 * v[idx]).sum(1))
        return torch.cat(means), (torch.cat(variances) if v is not None else None)


def spatial_order(xy: np.ndarray, cell: float) -> np.ndarray:
    """A stable permutation grouping points by square cells of side ``cell`` (row-major).

    Rows of nearby points then touch nearby hinges, which keeps the sparse products cache-friendly.
    """
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    cells = np.floor((pts - pts.min(axis=0)) / cell).astype(np.int64)
    key = cells[:, 1] * (int(cells[:, 0].max()) + 1) + cells[:, 0]
    return np.argsort(key, kind="stable")

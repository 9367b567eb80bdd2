"""The truncated kernel sum at a minibatch, forward and backward by hand.

For points x_b and candidate hinges m = idx[b, k] (``M`` is padding), with per-hinge rows of
``table`` = [x_m, y_m, gamma_x (R), gamma_y (R), w_mean (R), w_var (R), radius^2]:

    phi_bkr = exp(-(gamma_x dx^2 + gamma_y dy^2)) [|dx| < radius and |dy| < radius]
    mean_b = sum_kr phi_bkr w_mean,   var_b = sum_kr phi_bkr^2 w_var

Autograd through the dozen gathers and elementwise steps of that formula costs several times its
arithmetic (one index_select per column forward and one scatter per column backward, plus every
intermediate kept). Here the forward is one gather of whole rows, the backward one ``index_add_``
of whole gradient rows, which on the CPU adds in index order, so results are bit-reproducible
without torch's deterministic-algorithm penalty. Torch only, no I/O.
"""

from __future__ import annotations

from typing import Any

import torch


def table_columns(kernels: int) -> int:
    """Columns of the hinge table for R kernels per hinge."""
    return 3 + 4 * kernels


class TruncatedKernelSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx: Any, xy: torch.Tensor, idx: torch.Tensor, table: torch.Tensor,  # type: ignore[override]
                kernels: int) -> tuple[torch.Tensor, torch.Tensor]:
        r = kernels
        b, k = idx.shape
        rows = table.index_select(0, idx.reshape(-1)).view(b, k, -1)
        dx = xy[:, 0:1] - rows[..., 0]
        dy = xy[:, 1:2] - rows[..., 1]
        dx2, dy2 = dx * dx, dy * dy
        r2 = rows[..., 2 + 4 * r]
        inside = ((dx2 < r2) & (dy2 < r2)).to(dx.dtype)
        gx, gy = rows[..., 2 : 2 + r], rows[..., 2 + r : 2 + 2 * r]
        wm, wv = rows[..., 2 + 2 * r : 2 + 3 * r], rows[..., 2 + 3 * r : 2 + 4 * r]
        phi = torch.exp(-(gx * dx2[..., None] + gy * dy2[..., None])) * inside[..., None]
        mean = (phi * wm).sum((1, 2))
        var = (phi * phi * wv).sum((1, 2))
        ctx.save_for_backward(idx, rows, dx, dy, phi)
        ctx.kernels = r
        ctx.table_shape = table.shape
        return mean, var

    @staticmethod
    def backward(ctx: Any, grad_mean: torch.Tensor, grad_var: torch.Tensor) -> tuple[Any, ...]:  # type: ignore[override]
        idx, rows, dx, dy, phi = ctx.saved_tensors
        r = ctx.kernels
        gx, gy = rows[..., 2 : 2 + r], rows[..., 2 + r : 2 + 2 * r]
        wm, wv = rows[..., 2 + 2 * r : 2 + 3 * r], rows[..., 2 + 3 * r : 2 + 4 * r]
        gm = grad_mean[:, None, None]
        gv = grad_var[:, None, None]
        d_wm = gm * phi
        d_wv = gv * phi * phi
        # d loss / d quad, quad = gamma_x dx^2 + gamma_y dy^2 (phi = exp(-quad) inside the window)
        d_quad = -phi * (gm * wm + 2.0 * gv * phi * wv)
        dx2, dy2 = dx * dx, dy * dy
        d_gx = d_quad * dx2[..., None]
        d_gy = d_quad * dy2[..., None]
        # quad depends on the hinge position through dx = x - x_m: d quad / d x_m = -2 gamma_x dx
        d_x = -2.0 * dx * (d_quad * gx).sum(-1)
        d_y = -2.0 * dy * (d_quad * gy).sum(-1)
        grad_rows = torch.cat([d_x[..., None], d_y[..., None], d_gx, d_gy, d_wm, d_wv,
                               torch.zeros_like(d_x)[..., None]], dim=-1)
        grad_table = torch.zeros(ctx.table_shape, dtype=grad_rows.dtype)
        grad_table.index_add_(0, idx.reshape(-1), grad_rows.reshape(-1, grad_rows.shape[-1]))
        return None, None, grad_table, None


def kernel_sum(xy: torch.Tensor, idx: torch.Tensor, table: torch.Tensor, kernels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, var) of the weighted kernel sum at ``xy`` (B, 2) over candidates ``idx`` (B, K)."""
    return TruncatedKernelSum.apply(xy, idx, table, kernels)  # type: ignore[no-any-return]


class TruncatedKernelSumPairs(torch.autograd.Function):
    """``TruncatedKernelSum`` over unpadded (point, hinge) pairs."""

    @staticmethod
    def forward(ctx: Any, xy: torch.Tensor, point: torch.Tensor, hinge: torch.Tensor,  # type: ignore[override]
                table: torch.Tensor, kernels: int) -> tuple[torch.Tensor, torch.Tensor]:
        r = kernels
        rows = table.index_select(0, hinge)
        at = xy.index_select(0, point)
        dx = at[:, 0] - rows[:, 0]
        dy = at[:, 1] - rows[:, 1]
        dx2, dy2 = dx * dx, dy * dy
        r2 = rows[:, 2 + 4 * r]
        inside = ((dx2 < r2) & (dy2 < r2)).to(dx.dtype)
        gx, gy = rows[:, 2 : 2 + r], rows[:, 2 + r : 2 + 2 * r]
        wm, wv = rows[:, 2 + 2 * r : 2 + 3 * r], rows[:, 2 + 3 * r : 2 + 4 * r]
        phi = torch.exp(-(gx * dx2[:, None] + gy * dy2[:, None])) * inside[:, None]
        both = torch.stack([(phi * wm).sum(1), (phi * phi * wv).sum(1)], dim=1)
        out = torch.zeros(xy.shape[0], 2, dtype=xy.dtype).index_add_(0, point, both)
        ctx.save_for_backward(point, hinge, rows, dx, dy, phi)
        ctx.kernels = r
        ctx.table_shape = table.shape
        return out[:, 0], out[:, 1]

    @staticmethod
    def backward(ctx: Any, grad_mean: torch.Tensor, grad_var: torch.Tensor) -> tuple[Any, ...]:  # type: ignore[override]
        point, hinge, rows, dx, dy, phi = ctx.saved_tensors
        r = ctx.kernels
        gx, gy = rows[:, 2 : 2 + r], rows[:, 2 + r : 2 + 2 * r]
        wm, wv = rows[:, 2 + 2 * r : 2 + 3 * r], rows[:, 2 + 3 * r : 2 + 4 * r]
        g = torch.stack([grad_mean, grad_var], dim=1).index_select(0, point)
        gm, gv = g[:, 0:1], g[:, 1:2]
        d_wm = gm * phi
        d_wv = gv * phi * phi
        d_quad = -phi * (gm * wm + 2.0 * gv * phi * wv)
        d_gx = d_quad * (dx * dx)[:, None]
        d_gy = d_quad * (dy * dy)[:, None]
        d_x = -2.0 * dx * (d_quad * gx).sum(1)
        d_y = -2.0 * dy * (d_quad * gy).sum(1)
        grad_rows = torch.cat([d_x[:, None], d_y[:, None], d_gx, d_gy, d_wm, d_wv, torch.zeros_like(d_x)[:, None]],
                              dim=1)
        grad_table = torch.zeros(ctx.table_shape, dtype=grad_rows.dtype).index_add_(0, hinge, grad_rows)
        return None, None, None, grad_table, None


def kernel_sum_pairs(xy: torch.Tensor, point: torch.Tensor, hinge: torch.Tensor, table: torch.Tensor,
                     kernels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, var) of the weighted kernel sum at ``xy`` (B, 2) over (point, hinge) pairs."""
    return TruncatedKernelSumPairs.apply(xy, point, hinge, table, kernels)  # type: ignore[no-any-return]

"""The truncated kernel sum over (point, hinge) pairs, forward and backward by hand.

For pairs (b, m) from ``HingeIndex.pairs`` and per-hinge rows of ``table`` =
[x_m, y_m, gamma_x (R), gamma_y (R), w_mean (R), w_var (R), radius^2] (its last row a zero padding hinge):

    phi_bmr = exp(-(gamma_x dx^2 + gamma_y dy^2)) [dx^2 < radius^2 and dy^2 < radius^2]
    mean_b = sum_mr phi_bmr w_mean,   var_b = sum_mr phi_bmr^2 w_var

Autograd through the dozen gathers and elementwise steps of that formula costs several times its
arithmetic. Here the table is read as contiguous columns (an elementwise op on a strided column
view of a (pairs, C) gather is several times slower than on a contiguous one), the window is tested
first on every pair and the rest runs on the pairs inside it only (about half the candidates), and
the backward scatters every gradient column with one ``index_add_``. On the CPU those add in index
order, so results are bit-reproducible without torch's deterministic-algorithm penalty.

Training calls ``kernel_sum_forward`` / ``kernel_sum_backward`` directly on the table of the hinges a
minibatch touches (model/elbo.py); ``kernel_sum_pairs`` is the same through autograd. Prediction also
needs sum_mr phi and sum_mr phi^2 (``ABHM.logit_moments``, the overlap correction), which
``kernel_overlap_sums`` returns from the same pass. Torch only, no I/O.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch


def table_columns(kernels: int) -> int:
    """Columns of the hinge table for R kernels per hinge."""
    return 3 + 4 * kernels


def _over_kernels(t: torch.Tensor) -> torch.Tensor:
    """Sum of an (R, P) array over its R kernels (a view for R = 1)."""
    return t[0] if t.shape[0] == 1 else t.sum(0)


class KernelSumSaved(NamedTuple):
    """What ``kernel_sum_backward`` needs from the forward pass: the pairs inside the window only."""

    point: torch.Tensor
    hinge: torch.Tensor
    geo: torch.Tensor   # (4, pairs) dx, dy, dx^2, dy^2
    phi: torch.Tensor   # (R, pairs)
    phi2: torch.Tensor
    par: torch.Tensor   # (4R, pairs) gamma_x, gamma_y, w_mean, w_var


def kernel_sum_forward(xs: torch.Tensor, point: torch.Tensor, hinge: torch.Tensor, cols: torch.Tensor,
                       kernels: int) -> tuple[torch.Tensor, torch.Tensor, KernelSumSaved]:
    """(mean, var, saved) at the points ``xs`` (2, B) given the hinge table as columns ``cols``
    (C, hinges), both contiguous and of one dtype."""
    r = kernels
    dtype = cols.dtype
    # Window test on every pair: dx, dy, dx^2, dy^2 as the rows of one array.
    geo = torch.empty(4, point.shape[0], dtype=dtype)
    dx, dy, dx2, dy2 = geo.unbind(0)
    torch.index_select(xs[0], 0, point, out=dx).sub_(cols[0].index_select(0, hinge))
    torch.index_select(xs[1], 0, point, out=dy).sub_(cols[1].index_select(0, hinge))
    torch.mul(dx, dx, out=dx2)
    torch.mul(dy, dy, out=dy2)
    # max(dx^2, dy^2) < r^2 is the two tests (a NaN fails both ways); pairs outside add exact zeros
    keep = (torch.maximum(dx2, dy2) < cols[-1].index_select(0, hinge)).nonzero().squeeze(1)
    point = point.index_select(0, keep)
    hinge = hinge.index_select(0, keep)
    geo = geo.index_select(1, keep)
    dx, dy, dx2, dy2 = geo.unbind(0)
    par = cols[2 : 2 + 4 * r].index_select(1, hinge)  # (4R, pairs inside)
    gx, gy, wm, wv = par.split(r)
    phi = torch.mul(gx, dx2).addcmul_(gy, dy2).neg_().exp_()
    phi2 = phi * phi
    n = xs.shape[1]
    mean = torch.zeros(n, dtype=dtype).index_add_(0, point, _over_kernels(phi * wm))
    var = torch.zeros(n, dtype=dtype).index_add_(0, point, _over_kernels(phi2.mul(wv)))
    return mean, var, KernelSumSaved(point, hinge, geo, phi, phi2, par)


def kernel_overlap_sums(xs: torch.Tensor, point: torch.Tensor, hinge: torch.Tensor, cols: torch.Tensor,
                        kernels: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(mean, var, sum phi, sum phi^2) at ``xs`` (2, B), as ``kernel_sum_forward`` takes them; the two
    sums from its pass's kernel values (prediction only)."""
    mean, var, saved = kernel_sum_forward(xs, point, hinge, cols, kernels)
    n = xs.shape[1]
    sum_phi = torch.zeros(n, dtype=cols.dtype).index_add_(0, saved.point, _over_kernels(saved.phi))
    sum_phi2 = torch.zeros(n, dtype=cols.dtype).index_add_(0, saved.point, _over_kernels(saved.phi2))
    return mean, var, sum_phi, sum_phi2


def kernel_sum_backward(saved: KernelSumSaved, grad_mean: torch.Tensor, grad_var: torch.Tensor,
                        hinges: int) -> torch.Tensor:
    """Gradient rows per hinge, (2 + 4R, hinges): d x_m, d y_m, d gamma_x (R), d gamma_y (R),
    d w_mean (R), d w_var (R), for the loss gradients ``grad_mean`` / ``grad_var`` at the points."""
    point, hinge, geo, phi, phi2, par = saved
    r = phi.shape[0]
    gx, gy, wm, wv = par.split(r)
    dx, dy, dx2, dy2 = geo.unbind(0)
    src = torch.empty(2 + 4 * r, phi.shape[1], dtype=phi.dtype)
    d_wm = torch.mul(phi, grad_mean.to(phi.dtype).index_select(0, point), out=src[2 + 2 * r : 2 + 3 * r])
    d_wv = torch.mul(phi2, grad_var.to(phi.dtype).index_select(0, point), out=src[2 + 3 * r :])
    # d loss / d quad, quad = gamma_x dx^2 + gamma_y dy^2 (phi = exp(-quad) inside the window)
    d_quad = torch.mul(d_wm, wm).addcmul_(d_wv, wv, value=2.0).neg_()
    torch.mul(d_quad, dx2, out=src[2 : 2 + r])
    torch.mul(d_quad, dy2, out=src[2 + r : 2 + 2 * r])
    # quad depends on the hinge position through dx = x - x_m: d quad / d x_m = -2 gamma_x dx
    torch.mul(_over_kernels(d_quad * gx), dx, out=src[0]).mul_(-2.0)
    torch.mul(_over_kernels(d_quad * gy), dy, out=src[1]).mul_(-2.0)
    return torch.zeros(2 + 4 * r, hinges, dtype=phi.dtype).index_add_(1, hinge, src)


class TruncatedKernelSum(torch.autograd.Function):
    """``kernel_sum_forward`` / ``kernel_sum_backward`` for autograd, on a row-per-hinge table."""

    @staticmethod
    def forward(ctx: Any, xy: torch.Tensor, point: torch.Tensor, hinge: torch.Tensor,
                table: torch.Tensor, kernels: int) -> tuple[torch.Tensor, torch.Tensor]:
        dtype = torch.promote_types(xy.dtype, table.dtype)
        cols = table.to(dtype).t().contiguous()  # (C, M + 1)
        mean, var, saved = kernel_sum_forward(xy.to(dtype).t().contiguous(), point, hinge, cols, kernels)
        ctx.save_for_backward(*saved)
        ctx.table_shape = table.shape
        ctx.table_dtype = table.dtype
        return mean, var

    @staticmethod
    def backward(ctx: Any, grad_mean: torch.Tensor, grad_var: torch.Tensor) -> tuple[Any, ...]:
        saved = KernelSumSaved(*ctx.saved_tensors)
        rows, columns = ctx.table_shape
        grad = torch.zeros(columns, rows, dtype=saved.phi.dtype)  # transposed: the radius column stays zero
        grad[:-1] = kernel_sum_backward(saved, grad_mean, grad_var, rows)
        return None, None, None, grad.t().to(ctx.table_dtype), None


def kernel_sum_pairs(xy: torch.Tensor, point: torch.Tensor, hinge: torch.Tensor, table: torch.Tensor,
                     kernels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean, var) of the weighted kernel sum at ``xy`` (B, 2) over (point, hinge) pairs."""
    return TruncatedKernelSum.apply(xy, point, hinge, table, kernels)

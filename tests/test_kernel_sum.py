from __future__ import annotations

import pytest
import torch

from abhm_cli.model.kernel_sum import kernel_sum_pairs, table_columns
from abhm_cli.model.neighbours import HingeIndex


def hinge_table(m: int, kernels: int, radius: torch.Tensor, seed: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """[x, y, gamma_x (R), gamma_y (R), w_mean (R), w_var (R), radius^2] per hinge, a zero padding row last."""
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(m, 2, generator=g, dtype=dtype) * 4
    gamma = torch.exp(torch.randn(m, 2 * kernels, generator=g, dtype=dtype) * 0.5) * 2
    w_mean = torch.randn(m, kernels, generator=g, dtype=dtype)
    w_var = torch.rand(m, kernels, generator=g, dtype=dtype) + 0.1
    rows = torch.cat([pos, gamma, w_mean, w_var, (radius.to(dtype) ** 2)[:, None]], dim=1)
    assert rows.shape[1] == table_columns(kernels)
    return torch.cat([rows, torch.zeros(1, rows.shape[1], dtype=dtype)])


def dense(xy: torch.Tensor, table: torch.Tensor, kernels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The kernel sum over every (point, hinge), by plain autograd-able tensor maths."""
    r = kernels
    rows = table[:-1]
    d = xy[:, None, :] - rows[None, :, :2]
    d2 = d * d
    r2 = rows[:, 2 + 4 * r]
    inside = ((d2[..., 0] < r2) & (d2[..., 1] < r2)).to(xy.dtype)
    gx, gy = rows[:, 2 : 2 + r], rows[:, 2 + r : 2 + 2 * r]
    wm, wv = rows[:, 2 + 2 * r : 2 + 3 * r], rows[:, 2 + 3 * r : 2 + 4 * r]
    phi = torch.exp(-(gx * d2[..., 0:1] + gy * d2[..., 1:2])) * inside[..., None]
    return (phi * wm).sum((1, 2)), (phi * phi * wv).sum((1, 2))


def case(kernels: int, seed: int = 0, m: int = 60, n: int = 80, dtype: torch.dtype = torch.float64):
    g = torch.Generator().manual_seed(seed + 100)
    radius = torch.where(torch.rand(m, generator=g) < 0.5, 0.4, 1.1).to(torch.float64)
    table = hinge_table(m, kernels, radius, seed, dtype)
    xy = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 5 - 0.5).to(dtype)
    index = HingeIndex(table[:-1, :2], radius * 1.2)
    return xy, table, index


@pytest.mark.parametrize("kernels", [1, 2])
def test_forward_and_gradients_match_a_dense_computation(kernels: int) -> None:
    xy, table, index = case(kernels)
    point, hinge = index.pairs(xy)
    leaf = table.clone().requires_grad_(True)
    mean, var = kernel_sum_pairs(xy, point, hinge, leaf, kernels)
    ref_leaf = table.clone().requires_grad_(True)
    ref_mean, ref_var = dense(xy, ref_leaf, kernels)
    torch.testing.assert_close(mean, ref_mean, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(var, ref_var, rtol=1e-12, atol=1e-12)
    assert float((mean != 0).float().mean()) > 0.5  # most points see some hinge
    g = torch.Generator().manual_seed(5)
    gm, gv = torch.randn(xy.shape[0], generator=g, dtype=xy.dtype), torch.randn(xy.shape[0], generator=g, dtype=xy.dtype)
    torch.autograd.backward([mean, var], [gm, gv])
    torch.autograd.backward([ref_mean, ref_var], [gm, gv])
    assert leaf.grad is not None and ref_leaf.grad is not None
    torch.testing.assert_close(leaf.grad, ref_leaf.grad, rtol=1e-11, atol=1e-12)
    assert torch.all(leaf.grad[:, -1] == 0) and torch.all(leaf.grad[-1] == 0)  # radius and padding row


@pytest.mark.parametrize("kernels", [1, 2])
def test_gradcheck(kernels: int) -> None:
    xy, table, index = case(kernels, seed=1, m=12, n=20)
    point, hinge = index.pairs(xy)
    radius2 = table[:, -1:].clone()

    def f(params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return kernel_sum_pairs(xy, point, hinge, torch.cat([params, radius2], dim=1), kernels)

    params = table[:, :-1].clone().requires_grad_(True)
    # no point sits within the finite-difference step of a window edge here (the window is a step)
    assert torch.autograd.gradcheck(f, (params,), eps=1e-7, atol=1e-6, rtol=1e-5)


def test_extra_candidates_and_padding_change_nothing() -> None:
    xy, table, index = case(1, seed=2)
    point, hinge = index.pairs(xy)
    m = table.shape[0] - 1
    mean, var = kernel_sum_pairs(xy, point, hinge, table, 1)
    # every (point, hinge) pair, plus padding pairs: the same sums, since pairs outside a window add nothing
    n = xy.shape[0]
    every_point = torch.arange(n).repeat_interleave(m + 1)
    every_hinge = torch.arange(m + 1).repeat(n)
    mean_all, var_all = kernel_sum_pairs(xy, every_point, every_hinge, table, 1)
    torch.testing.assert_close(mean_all, mean, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(var_all, var, rtol=1e-12, atol=1e-14)


def test_no_pairs_gives_zeros_and_zero_gradients() -> None:
    xy, table, _ = case(1, seed=3)
    empty = torch.zeros(0, dtype=torch.int64)
    leaf = table.clone().requires_grad_(True)
    mean, var = kernel_sum_pairs(xy, empty, empty, leaf, 1)
    assert torch.all(mean == 0) and torch.all(var == 0) and mean.shape == (xy.shape[0],)
    (mean.sum() + var.sum()).backward()
    assert leaf.grad is not None and torch.all(leaf.grad == 0)


def test_float32_agrees_with_float64() -> None:
    xy, table, index = case(1, seed=4, m=400, n=500)
    point, hinge = index.pairs(xy)
    m64, v64 = kernel_sum_pairs(xy, point, hinge, table, 1)
    m32, v32 = kernel_sum_pairs(xy.float(), point, hinge, table.float(), 1)
    assert m32.dtype == torch.float32
    torch.testing.assert_close(m32.double(), m64, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(v32.double(), v64, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("threads", [1, 2])
def test_bit_identical_across_runs(threads: int) -> None:
    xy, table, index = case(2, seed=6, m=1000, n=4096, dtype=torch.float32)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        results = []
        for _ in range(2):
            point, hinge = index.pairs(xy)
            leaf = table.clone().requires_grad_(True)
            mean, var = kernel_sum_pairs(xy, point, hinge, leaf, 2)
            (mean * torch.linspace(-1, 1, xy.shape[0]) + var).sum().backward()
            assert leaf.grad is not None
            results.append((mean, var, leaf.grad))
    finally:
        torch.set_num_threads(before)
    for a, b in zip(*results):
        assert torch.equal(a, b)

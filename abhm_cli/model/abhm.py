"""Automorphing Bayesian Hilbert Map: hinged SE kernels with learned positions, shapes and weights.

Mean-field variational posterior (paper Table 1):
    q(w_{m,r}) = N(mu, sigma^2),  q(log gamma_{m,r,d}) = N(mu, sigma^2) (gamma LogNormal),
    q(x_m) = N(mu, diag sigma^2),  softplus keeps every sigma positive.
Feature phi_{m,r}(x) = exp(-sum_d gamma_{m,r,d} (x_d - x_{m,d})^2), truncated where
|x_d - x_{m,d}| >= ``radius`` on either axis (a square window: the feature stays a product of one
factor per axis, so a raster is two matrix products, see ``grid_moments``);
logit f(x) = b + sum_{m,r} w_{m,r} phi_{m,r}(x).  R > 1 is kernel aggregation (section 3.1) with
fixed lengthscales.

Prediction integrates the weights out at the posterior means of positions and lengthscales: f(x) is
Gaussian with mean b + sum w_mean phi and, under the mean field, variance sum w_var phi^2. That sum
over-counts where kernels overlap and the data tie their weights: k identical kernels are one
feature whose weights' sum the data fix, yet each mean-field weight keeps the variance of its own
conditional, and the sum of k of them is about k times the true variance of f. The predictive
variance therefore uses k(x) = (sum phi)^2 / sum phi^2, the effective number of kernels at x, and
the prior's variance there V0 = weight_var sum phi^2: 1 / V = k / V_mf - (k - 1) / V0
(``overlap_corrected``: exact for k identical kernels, V0 where the weights are still at the prior,
V_mf where one kernel reaches). On Intel (held-out split, seeds 0-2, hit_margin 0.05) it took ECE
from 0.020 / 0.026 / 0.045 to 0.012 / 0.012 / 0.044 (the maps were under-confident above p 0.7);
benchmarks/results/calibration_frontier.md, README, issue 10.

Every per-hinge variational parameter lives in one (P, M) array ``theta``, one row per parameter
component and one column per hinge (``ParameterRows`` names the rows), so the work a training step
does over every hinge (the KL and its gradient, Adam, the divergence checks) is a few passes over
contiguous rows instead of dozens of small ops per parameter; ``weight_mean`` etc. are views of it in
the shapes of formats/model-npz.md. Training computes its gradient by hand (model/elbo.py). Torch
only, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn.functional import softplus

from abhm_cli.model.kernel_sum import kernel_overlap_sums
from abhm_cli.model.neighbours import HingeIndex
from abhm_cli.model.priors import Priors

# Gauss-Hermite nodes for E[sigmoid(f)] and E[sigmoid(f)^2] under f ~ N(mean, var).
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(24)
_GH_W = _GH_W / _GH_W.sum()
POSITION_NOISE_CAP = 0.1  # of a hinge's radius
# Memory bounds of prediction, whatever the hinges' density, radius or kernel count: (point, hinge,
# kernel) triples in flight in ``predict`` (about 64 bytes each), kernel rows of a block's features
# in ``grid_moments`` (each a row of a block's columns and one of its rows, and their squares).
PREDICT_PAIR_KERNELS = 1 << 20
GRID_KERNEL_ROWS = 4096


def inverse_softplus(value: float) -> float:
    return float(value + math.log(-math.expm1(-value)))


def _inverse_softplus(value: torch.Tensor) -> torch.Tensor:
    return value + torch.log(-torch.expm1(-value))


class ParameterRows:
    """Which rows of ``ABHM.theta`` hold which parameter, for R kernels per hinge: the weights, then
    the log gammas (x axis rows for the R kernels, then y axis), then the positions (x, y). The weight
    rows, and the kernel rows (lengthscales and positions), are each one contiguous block."""

    def __init__(self, kernels: int) -> None:
        r = kernels
        self.kernels = r
        self.weight_mean = slice(0, r)
        self.weight_rho = slice(r, 2 * r)
        self.log_gamma_mean = slice(2 * r, 4 * r)
        self.log_gamma_rho = slice(4 * r, 6 * r)
        self.position_offset = slice(6 * r, 6 * r + 2)
        self.position_rho = slice(6 * r + 2, 6 * r + 4)
        self.count = 6 * r + 4


PARAMETER_NAMES = ("weight_mean", "weight_rho", "log_gamma_mean", "log_gamma_rho", "position_offset", "position_rho")


def _per_hinge(value: float | np.ndarray | None, m: int, default: float) -> torch.Tensor:
    if value is None:
        value = default
    return torch.as_tensor(np.broadcast_to(np.asarray(value, dtype=np.float32), (m,)).copy())


class ABHM(nn.Module):
    """Per hinge m: ``hinge_spacing[m]`` is the spacing it was placed at, from which its priors follow
    (``priors`` hold the values at ``priors_spacing``: lengthscale and position std scale with the
    spacing, see model/priors.py), and ``hinge_radius[m]`` truncates its kernels."""

    # Buffers, registered in __init__ (nn.Module's attribute lookup would type them Tensor | Module).
    hinge_spacing: torch.Tensor
    hinge_radius: torch.Tensor
    gamma_rate: torch.Tensor
    prior_position_var: torch.Tensor
    log_gamma_floor: torch.Tensor
    prior_positions: torch.Tensor
    bias_mean: torch.Tensor
    bias_rho: torch.Tensor

    def __init__(
        self,
        positions: np.ndarray,
        priors: Priors,
        *,
        radius: float | np.ndarray,
        hinge_spacing: float | np.ndarray | None = None,
        priors_spacing: float | None = None,
        fixed_lengthscales: list[float] | None = None,
        learn_positions: bool = True,
        learn_lengthscales: bool = True,
        bias: float = 0.0,
        init_weight_std: float = 0.1,
        init_position_std: float | None = None,
        init_log_gamma_std: float = 0.05,
    ) -> None:
        super().__init__()
        m = positions.shape[0]
        self.priors = priors
        self.aggregated = bool(fixed_lengthscales)
        self.learn_positions = learn_positions
        self.learn_lengthscales = learn_lengthscales and not self.aggregated
        self.priors_spacing = float(priors_spacing) if priors_spacing else 1.0
        spacing = _per_hinge(hinge_spacing, m, self.priors_spacing)
        scale = spacing / self.priors_spacing
        self.register_buffer("hinge_spacing", spacing)
        self.register_buffer("hinge_radius", _per_hinge(radius, m, 1.0))
        prior_lengthscale = priors.lengthscale * scale
        gamma_mode = 1.0 / (2.0 * prior_lengthscale**2)
        alpha = priors.gamma_shape
        self.register_buffer("gamma_rate", ((alpha - 1.0) if alpha > 1.0 else alpha) / gamma_mode)
        self.register_buffer("prior_position_var", priors.position_var * scale**2)
        # Learned lengthscales are capped at half the truncation radius so a kernel never becomes a
        # flat disc; fixed (aggregated) lengthscales are the caller's choice.
        self.register_buffer("log_gamma_floor", torch.log(1.0 / (2.0 * (self.hinge_radius / 2.0) ** 2))[:, None, None])

        if fixed_lengthscales:
            log_gamma = torch.tensor([[math.log(1.0 / (2.0 * ls * ls)) for ls in fixed_lengthscales]] * m,
                                     dtype=torch.float32)
        else:
            log_gamma = torch.log(gamma_mode)[:, None]
        r = int(log_gamma.shape[1])
        if init_position_std is not None:
            position_std = torch.full((m, 2), float(init_position_std))
        else:
            position_std = (0.05 * torch.sqrt(self.prior_position_var))[:, None].expand(m, 2)
        pos = torch.as_tensor(positions, dtype=torch.float32)
        self.register_buffer("prior_positions", pos.clone())
        self.rows = ParameterRows(r)
        self.theta = nn.Parameter(torch.empty(self.rows.count, m), requires_grad=False)
        with torch.no_grad():
            # Positions are learned as offsets from the prior in units of the hinge's own spacing, so one
            # learning rate moves a 0.1 m surface hinge and a 0.35 m open-space hinge alike relative to
            # their neighbours; position_mean / position_std are in metres.
            self.position_offset.zero_()
            self.position_rho.copy_(_inverse_softplus(position_std / spacing[:, None]))
            self.log_gamma_mean.copy_(log_gamma[:, :, None].expand(m, r, 2))
            self.log_gamma_rho.fill_(inverse_softplus(init_log_gamma_std))
            self.weight_mean.fill_(float(priors.weight_mean))
            self.weight_rho.fill_(inverse_softplus(init_weight_std))
        # The bias is the logit where no kernel reaches: space no beam observed. It stays at the given
        # prior (the training samples' occupied fraction) instead of being learned: learned, it sank
        # to the logit of free space (sigmoid(b) = 0.02 on Intel), so space first seen in the held-out
        # scans was predicted free (held-out MNLL 0.122 and ECE 0.020 learned, 0.105 and 0.008 fixed).
        self.register_buffer("bias_mean", torch.tensor(float(bias)))
        self.register_buffer("bias_rho", torch.tensor(inverse_softplus(init_weight_std)))

    # Views of theta in the shapes of the model file: (M, R), (M, R, 2) and (M, 2).
    @property
    def weight_mean(self) -> torch.Tensor:
        return self.theta[self.rows.weight_mean].t()

    @property
    def weight_rho(self) -> torch.Tensor:
        return self.theta[self.rows.weight_rho].t()

    def _axes(self, rows: slice) -> torch.Tensor:
        return self.theta[rows].view(2, self.rows.kernels, -1).permute(2, 1, 0)

    @property
    def log_gamma_mean(self) -> torch.Tensor:
        return self._axes(self.rows.log_gamma_mean)

    @property
    def log_gamma_rho(self) -> torch.Tensor:
        return self._axes(self.rows.log_gamma_rho)

    @property
    def position_offset(self) -> torch.Tensor:
        return self.theta[self.rows.position_offset].t()

    @property
    def position_rho(self) -> torch.Tensor:
        return self.theta[self.rows.position_rho].t()

    def trainable_rows(self) -> dict[str, slice]:
        """The rows of ``theta`` training updates, by group: ``weights`` always, ``kernels`` (one
        contiguous block of lengthscale and / or position rows) unless both are frozen."""
        groups = {"weights": slice(self.rows.weight_mean.start, self.rows.weight_rho.stop)}
        first = self.rows.log_gamma_mean.start if self.learn_lengthscales else self.rows.position_offset.start
        last = self.rows.position_rho.stop if self.learn_positions else self.rows.log_gamma_rho.stop
        if self.learn_lengthscales or self.learn_positions:
            groups["kernels"] = slice(first, last)
        return groups

    @property
    def hinges(self) -> int:
        return int(self.theta.shape[1])  # one column per hinge

    @property
    def kernels_per_hinge(self) -> int:
        return int(self.weight_mean.shape[1])

    @property
    def radius(self) -> float:
        """The largest truncation radius of any hinge."""
        return float(self.hinge_radius.max()) if self.hinges else 0.0

    @property
    def position_mean(self) -> torch.Tensor:
        return self.prior_positions + self.hinge_spacing[:, None] * self.position_offset

    def position_std(self) -> torch.Tensor:
        return self.hinge_spacing[:, None] * softplus(self.position_rho)

    def set_positions(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Set the position posterior (metres)."""
        with torch.no_grad():
            s = self.hinge_spacing[:, None]
            self.position_offset.copy_((mean - self.prior_positions) / s)
            self.position_rho.copy_(_inverse_softplus((std / s).clamp(min=1e-12)))

    def log_gamma_std(self) -> torch.Tensor:
        return softplus(self.log_gamma_rho)

    def weight_std(self) -> torch.Tensor:
        return softplus(self.weight_rho)

    def table(self, slack: torch.Tensor | float = 0.0) -> HingeIndex:
        """Neighbour lists of the hinges at their posterior means; ``slack`` (per hinge or one value)
        widens each window for the movement a trainer allows before rebuilding."""
        return HingeIndex(self.position_mean.detach(), self.hinge_radius + slack)

    def _kernel_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions (M, 2) and gammas (M, R, 2) at the posterior means (lengthscales capped)."""
        log_gamma: torch.Tensor = self.log_gamma_mean
        if self.learn_lengthscales:
            log_gamma = torch.maximum(log_gamma, self.log_gamma_floor)
        return self.position_mean, torch.exp(log_gamma)

    def hinge_table(self) -> torch.Tensor:
        """The hinge table for ``kernel_overlap_sums`` at the posterior means, with a zero padding row.
        (Training draws its own table for the hinges a batch touches: model/elbo.py.)"""
        pos, gamma = self._kernel_params()
        rows = torch.cat([pos, gamma[:, :, 0], gamma[:, :, 1], self.weight_mean, self.weight_std() ** 2,
                          (self.hinge_radius**2)[:, None]], dim=1)
        return torch.cat([rows, torch.zeros(1, rows.shape[1])])

    def logit_moments(self, xy: torch.Tensor,
                      pairs: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance of the logit at ``xy`` (B, 2) given (point, candidate hinge) ``pairs``
        (``HingeIndex.pairs``), positions and lengthscales at their posterior means, the weights
        integrated out (the variance corrected for overlapping kernels: module docstring)."""
        cols = self.hinge_table().t().contiguous()
        mean, var, sum_phi, sum_phi2 = kernel_overlap_sums(xy.to(cols.dtype).t().contiguous(), pairs[0], pairs[1],
                                                           cols, self.kernels_per_hinge)
        var = overlap_corrected(var, sum_phi, sum_phi2, self.priors.weight_var)
        return mean + self.bias_mean, var + softplus(self.bias_rho) ** 2

    @torch.no_grad()
    def predict(self, xy: torch.Tensor, table: HingeIndex, chunk: int = 65536) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive occupancy E[sigmoid(f)] and its variance, integrating q(w) by Gauss-Hermite, at
        most ``chunk`` points at a time, fewer where each pairs with many hinges and kernels (every
        point's value is the same whatever the chunk: its sums run over its own pairs)."""
        chunk = max(1, min(chunk, PREDICT_PAIR_KERNELS // max(1, table.width * self.kernels_per_hinge)))
        probs, variances = [], []
        for start in range(0, xy.shape[0], chunk):
            part = xy[start : start + chunk]
            p, v = gauss_hermite_sigmoid(*self.logit_moments(part, table.pairs(part)))
            probs.append(p)
            variances.append(v)
        if not probs:
            return torch.zeros(0), torch.zeros(0)
        return torch.cat(probs), torch.cat(variances)

    def grid_kernels(self) -> GridKernels:
        return GridKernels(self)

    @torch.no_grad()
    def grid_moments(self, xs: torch.Tensor, ys: torch.Tensor,
                     kernels: GridKernels | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Logit mean and variance (posterior means of positions and lengthscales) at every (y, x)
        of the grid ``ys`` x ``xs``, as (len(ys), len(xs)) arrays; equal to ``logit_moments`` there.
        ``kernels``: ``grid_kernels()`` made once for many calls (a raster's blocks).

        Features are separable, phi(x, y) = kx(x) ky(y) with the truncation per axis, so the sums over
        hinges are matrix products Ky^T diag(w) Kx over the hinges near the block only.
        """
        k = kernels if kernels is not None else GridKernels(self)
        near = k.near(xs, ys)
        bias_var = softplus(self.bias_rho) ** 2
        shape = (ys.shape[0], xs.shape[0])
        if near.numel() == 0:
            return torch.full(shape, float(self.bias_mean)), torch.full(shape, float(bias_var))
        # The hinges near the block in groups of at most GRID_KERNEL_ROWS kernels, so memory does not
        # grow with their density, radius or number of kernels; a block's groups are always the same,
        # so a cell's value does not depend on how the raster is tiled.
        per_group = max(1, GRID_KERNEL_ROWS // self.kernels_per_hinge)
        sums = [torch.zeros(shape) for _ in range(4)]
        for start in range(0, near.numel(), per_group):
            group = near[start : start + per_group]
            p, g, r2 = k.positions[group], k.gamma[group], (k.radius[group] ** 2)[:, None]   # (m, 2), (m, R, 2), (m, 1)
            kx, ky = _axis_factor(xs, p, g, r2, 0), _axis_factor(ys, p, g, r2, 1)
            w = k.weight_mean[group].reshape(-1, 1)
            s2 = k.weight_var[group].reshape(-1, 1)
            kx2, ky2 = kx * kx, ky * ky
            for total, part in zip(sums, (ky.T @ (w * kx), ky2.T @ (s2 * kx2), ky.T @ kx, ky2.T @ kx2)):
                total += part
        mean, var, sum_phi, sum_phi2 = sums
        return mean + self.bias_mean, overlap_corrected(var, sum_phi, sum_phi2, self.priors.weight_var) + bias_var

    @torch.no_grad()
    def predict_grid(self, xs: torch.Tensor, ys: torch.Tensor, block: int = 256,
                     kernels: GridKernels | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``predict`` at every (y, x) of the grid ``ys`` x ``xs``, computed in blocks of columns so
        that only the hinges near each block enter its matrix products."""
        k = kernels if kernels is not None else GridKernels(self)
        probs, variances = [], []
        for start in range(0, xs.shape[0], block):
            p, v = gauss_hermite_sigmoid(*self.grid_moments(xs[start : start + block], ys, k))
            probs.append(p)
            variances.append(v)
        return torch.cat(probs, dim=1), torch.cat(variances, dim=1)

    def lengthscales(self) -> np.ndarray:
        """(M, R, 2) lengthscales at the posterior mean of log gamma: l = 1/sqrt(2 gamma)."""
        lg = self.log_gamma_mean.detach()
        if self.learn_lengthscales:
            lg = torch.maximum(lg, self.log_gamma_floor)
        return (1.0 / torch.sqrt(2.0 * torch.exp(lg))).numpy()


class GridKernels:
    """What ``ABHM.grid_moments`` needs of every hinge (posterior means, lengthscales capped), made
    once for all the blocks of a raster, with the hinges sorted by x so that the ones near a block
    are found by bisection instead of a pass over all of them."""

    def __init__(self, model: ABHM) -> None:
        with torch.no_grad():
            pos, gamma = model._kernel_params()
            order = torch.argsort(pos[:, 0], stable=True)
            self.positions, self.gamma, self.radius = pos[order], gamma[order], model.hinge_radius[order]
            self.weight_mean = model.weight_mean[order]
            self.weight_var = model.weight_std()[order] ** 2
        self.x = self.positions[:, 0].contiguous()
        self.max_radius = float(self.radius.max()) if len(order) else 0.0

    def near(self, xs: torch.Tensor, ys: torch.Tensor) -> torch.Tensor:
        """Indices (in this object's order) of the hinges whose window meets the block ``ys`` x ``xs``."""
        x0, x1, y0, y1 = xs.min(), xs.max(), ys.min(), ys.max()
        lo = int(torch.searchsorted(self.x, (x0 - self.max_radius).reshape(1)))
        hi = int(torch.searchsorted(self.x, (x1 + self.max_radius).reshape(1), right=True))
        p, r = self.positions[lo:hi], self.radius[lo:hi]
        inside = (p[:, 0] > x0 - r) & (p[:, 0] < x1 + r) & (p[:, 1] > y0 - r) & (p[:, 1] < y1 + r)
        return inside.nonzero().squeeze(1) + lo


def _axis_factor(coords: torch.Tensor, p: torch.Tensor, g: torch.Tensor, r2: torch.Tensor, axis: int) -> torch.Tensor:
    """(m * R, len(coords)): each kernel's factor along one axis, zero outside its window."""
    d2 = (coords[None, :] - p[:, axis : axis + 1]) ** 2
    inside = (d2 < r2).to(d2.dtype)
    return (torch.exp(-g[:, :, axis, None] * d2[:, None, :]) * inside[:, None, :]).reshape(-1, coords.shape[0])


def overlap_corrected(var: torch.Tensor, sum_phi: torch.Tensor, sum_phi2: torch.Tensor,
                      prior_var: float) -> torch.Tensor:
    """The kernels' logit variance at x, from the mean-field one ``var`` = sum w_var phi^2, corrected
    for overlapping kernels (module docstring): with k = (sum phi)^2 / sum phi^2 the effective number
    of kernels at x and V0 = prior_var * sum phi^2 the prior's variance there,
    1 / V = k / var - (k - 1) / V0. Exact for k identical kernels (their weights independent a priori,
    tied by the data); V = V0 where no data moved the weights, about var / k where the data dominate."""
    tiny = torch.finfo(var.dtype).tiny
    overlap = torch.where(sum_phi2 > 0, sum_phi * sum_phi / sum_phi2.clamp(min=tiny), 1.0).clamp(min=1.0)
    prior = (prior_var * sum_phi2).clamp(min=tiny)
    mean_field = torch.minimum(var, prior)  # a weight wider than its prior adds no correlation to undo
    precision = overlap / mean_field.clamp(min=tiny) - (overlap - 1.0) / prior
    return torch.where(var > 0, 1.0 / precision, var)


def gauss_hermite_sigmoid(mean: torch.Tensor, var: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """E[sigmoid(f)] and Var[sigmoid(f)] for f ~ N(mean, var), elementwise, by 24-point Gauss-Hermite."""
    nodes = torch.as_tensor(_GH_X, dtype=mean.dtype)
    weights = torch.as_tensor(_GH_W, dtype=mean.dtype)
    s = torch.sigmoid(mean[..., None] + var.clamp(min=0.0).sqrt()[..., None] * nodes)
    p = s @ weights
    return p, ((s * s) @ weights - p * p).clamp(min=0.0)


POSTERIOR_ARRAYS = (
    "position_mean", "position_std", "prior_positions", "log_gamma_mean", "log_gamma_std",
    "weight_mean", "weight_std", "bias",
)
# Per-hinge truncation radius and placement spacing (model schema 2); schema 1 files have one radius
# and one spacing for every hinge.
HINGE_ARRAYS = ("hinge_radius", "hinge_spacing")


def posterior_arrays(model: ABHM) -> dict[str, np.ndarray]:
    """The variational posterior as plain float32 arrays (the model file's content)."""
    with torch.no_grad():
        return {
            "position_mean": model.position_mean.numpy().copy(),
            "position_std": model.position_std().numpy().copy(),
            "prior_positions": model.prior_positions.numpy().copy(),
            "log_gamma_mean": model.log_gamma_mean.numpy().copy(),
            "log_gamma_std": model.log_gamma_std().numpy().copy(),
            "weight_mean": model.weight_mean.numpy().copy(),
            "weight_std": model.weight_std().numpy().copy(),
            "bias": np.array([model.bias_mean.item(), softplus(model.bias_rho).item()], dtype=np.float32),
            "hinge_radius": model.hinge_radius.numpy().copy(),
            "hinge_spacing": model.hinge_spacing.numpy().copy(),
        }


def model_from_arrays(arrays: dict[str, np.ndarray], priors: Priors, radius: float, *, aggregated: bool,
                      learn_positions: bool, learn_lengthscales: bool, priors_spacing: float | None = None) -> ABHM:
    """Rebuild an ABHM whose posterior equals the stored arrays (inverse of ``posterior_arrays``).
    ``radius`` and ``priors_spacing`` stand for every hinge where the arrays have no per-hinge values."""
    lengthscales = None
    if aggregated:
        lengthscales = [float(v) for v in 1.0 / np.sqrt(2.0 * np.exp(arrays["log_gamma_mean"][0, :, 0]))]
    model = ABHM(arrays["prior_positions"], priors, radius=arrays.get("hinge_radius", radius),
                 hinge_spacing=arrays.get("hinge_spacing"), priors_spacing=priors_spacing,
                 fixed_lengthscales=lengthscales, learn_positions=learn_positions,
                 learn_lengthscales=learn_lengthscales)

    def rho(std: np.ndarray) -> torch.Tensor:
        s = torch.as_tensor(std, dtype=torch.float32).clamp(min=1e-12)
        return s + torch.log(-torch.expm1(-s))

    with torch.no_grad():
        model.set_positions(torch.as_tensor(arrays["position_mean"]), torch.as_tensor(arrays["position_std"]))
        model.log_gamma_mean.copy_(torch.as_tensor(arrays["log_gamma_mean"]))
        model.log_gamma_rho.copy_(rho(arrays["log_gamma_std"]))
        model.weight_mean.copy_(torch.as_tensor(arrays["weight_mean"]))
        model.weight_rho.copy_(rho(arrays["weight_std"]))
        model.bias_mean.fill_(float(arrays["bias"][0]))
        model.bias_rho.copy_(rho(np.asarray(arrays["bias"][1:2]))[0])
    return model

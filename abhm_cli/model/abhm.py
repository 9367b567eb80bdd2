"""Automorphing Bayesian Hilbert Map: hinged SE kernels with learned positions, shapes and weights.

Mean-field variational posterior (paper Table 1):
    q(w_{m,r}) = N(mu, sigma^2),  q(log gamma_{m,r,d}) = N(mu, sigma^2) (gamma LogNormal),
    q(x_m) = N(mu, diag sigma^2),  softplus keeps every sigma positive.
Feature phi_{m,r}(x) = exp(-sum_d gamma_{m,r,d} (x_d - x_{m,d})^2), truncated where
|x_d - x_{m,d}| >= ``radius`` on either axis (a square window: the feature stays a product of one
factor per axis, so a raster is two matrix products, see ``grid_moments``);
logit f(x) = b + sum_{m,r} w_{m,r} phi_{m,r}(x).  R > 1 is kernel aggregation (section 3.1) with
fixed lengthscales. Torch only, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn.functional import softplus

from abhm_cli.model.neighbours import CellTable
from abhm_cli.model.priors import Priors

# Gauss-Hermite nodes for E[sigmoid(f)] and E[sigmoid(f)^2] under f ~ N(mean, var).
_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(24)
_GH_W = _GH_W / _GH_W.sum()


def inverse_softplus(value: float) -> float:
    return float(value + math.log(-math.expm1(-value)))


def kl_normal(mean: torch.Tensor, std: torch.Tensor, prior_mean: torch.Tensor | float, prior_var: float) -> torch.Tensor:
    return (0.5 * math.log(prior_var) - torch.log(std) + (std**2 + (mean - prior_mean) ** 2) / (2 * prior_var) - 0.5).sum()


def kl_lognormal_gamma(mu: torch.Tensor, sigma: torch.Tensor, shape: float, rate: float) -> torch.Tensor:
    """KL(LogNormal(mu, sigma) || Gamma(shape, rate)), in closed form."""
    entropy = mu + 0.5 + torch.log(sigma) + 0.5 * math.log(2 * math.pi)
    expected_log_prior = (
        shape * math.log(rate) - math.lgamma(shape) + (shape - 1) * mu - rate * torch.exp(mu + 0.5 * sigma**2)
    )
    return (-entropy - expected_log_prior).sum()


class ABHM(nn.Module):
    def __init__(
        self,
        positions: np.ndarray,
        priors: Priors,
        *,
        radius: float,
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
        self.radius = float(radius)
        self.aggregated = bool(fixed_lengthscales)
        lengthscales = list(fixed_lengthscales) if fixed_lengthscales else [priors.lengthscale]
        r = len(lengthscales)
        self.learn_positions = learn_positions
        self.learn_lengthscales = learn_lengthscales and not self.aggregated
        position_std = init_position_std if init_position_std is not None else 0.05 * math.sqrt(priors.position_var)

        pos = torch.as_tensor(positions, dtype=torch.float32)
        self.register_buffer("prior_positions", pos.clone())
        self.position_mean = nn.Parameter(pos.clone(), requires_grad=learn_positions)
        self.position_rho = nn.Parameter(torch.full((m, 2), inverse_softplus(position_std)), requires_grad=learn_positions)
        log_gamma = torch.tensor([math.log(1.0 / (2.0 * l * l)) for l in lengthscales], dtype=torch.float32)
        self.log_gamma_mean = nn.Parameter(
            log_gamma[None, :, None].expand(m, r, 2).clone(), requires_grad=self.learn_lengthscales
        )
        self.log_gamma_rho = nn.Parameter(
            torch.full((m, r, 2), inverse_softplus(init_log_gamma_std)), requires_grad=self.learn_lengthscales
        )
        self.weight_mean = nn.Parameter(torch.full((m, r), float(priors.weight_mean)))
        self.weight_rho = nn.Parameter(torch.full((m, r), inverse_softplus(init_weight_std)))
        self.bias_mean = nn.Parameter(torch.tensor(float(bias)))
        self.bias_rho = nn.Parameter(torch.tensor(inverse_softplus(init_weight_std)))
        # Learned lengthscales are capped at half the truncation radius so a kernel never becomes a
        # flat disc; fixed (aggregated) lengthscales are the caller's choice.
        self.log_gamma_floor = math.log(1.0 / (2.0 * (self.radius / 2.0) ** 2))

    @property
    def hinges(self) -> int:
        return int(self.position_mean.shape[0])

    @property
    def kernels_per_hinge(self) -> int:
        return int(self.weight_mean.shape[1])

    def position_std(self) -> torch.Tensor:
        return softplus(self.position_rho)

    def log_gamma_std(self) -> torch.Tensor:
        return softplus(self.log_gamma_rho)

    def weight_std(self) -> torch.Tensor:
        return softplus(self.weight_rho)

    def table(self) -> CellTable:
        return CellTable(self.position_mean.detach(), self.radius)

    def _kernel_params(self, generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions (M, 2) and gammas (M, R, 2): a reparameterised draw, or the posterior means."""
        pos = self.position_mean
        log_gamma = self.log_gamma_mean
        if generator is not None and self.learn_positions:
            pos = pos + self.position_std() * torch.randn(pos.shape, generator=generator)
        if generator is not None and self.learn_lengthscales:
            log_gamma = log_gamma + self.log_gamma_std() * torch.randn(log_gamma.shape, generator=generator)
        if self.learn_lengthscales:
            log_gamma = torch.clamp(log_gamma, min=self.log_gamma_floor)
        return pos, torch.exp(log_gamma)

    def logit_moments(
        self, xy: torch.Tensor, idx: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and variance of the logit at ``xy`` (B, 2) given candidate hinges ``idx`` (B, K).

        With a generator, positions and lengthscales are one reparameterised sample (training); the
        weights are integrated out analytically (local reparameterisation).
        """
        pos, gamma = self._kernel_params(generator)
        b, k = idx.shape
        r = self.kernels_per_hinge
        flat = idx.reshape(-1)

        def gather(values: torch.Tensor) -> torch.Tensor:
            # Row M is padding: zero weight and variance, so it adds nothing wherever it is gathered.
            padded = torch.cat([values, torch.zeros(1, *values.shape[1:], dtype=values.dtype)])
            return padded.index_select(0, flat).view(b, k, *values.shape[1:])

        # x and y kept apart: (B, K) tensors are faster than a trailing axis of 2 (measured).
        dx2 = (xy[:, 0:1] - gather(pos[:, 0])) ** 2
        dy2 = (xy[:, 1:2] - gather(pos[:, 1])) ** 2
        r2 = self.radius**2
        inside = ((dx2 < r2) & (dy2 < r2)).to(dx2.dtype)
        quad = gather(gamma[:, :, 0]) * dx2[..., None] + gather(gamma[:, :, 1]) * dy2[..., None]  # (B, K, R)
        phi = torch.exp(-quad) * inside[..., None]
        mean = (phi * gather(self.weight_mean)).sum((1, 2)) + self.bias_mean
        var = (phi**2 * gather(self.weight_std() ** 2)).sum((1, 2)) + softplus(self.bias_rho) ** 2
        return mean, var

    def kl(self) -> torch.Tensor:
        p = self.priors
        total = kl_normal(self.weight_mean, self.weight_std(), p.weight_mean, p.weight_var)
        total = total + kl_normal(self.bias_mean, softplus(self.bias_rho), p.weight_mean, p.weight_var)
        if self.learn_positions:
            total = total + kl_normal(self.position_mean, self.position_std(), self.prior_positions, p.position_var)
        if self.learn_lengthscales:
            total = total + kl_lognormal_gamma(self.log_gamma_mean, self.log_gamma_std(), p.gamma_shape, p.gamma_rate)
        return total

    @torch.no_grad()
    def predict(self, xy: torch.Tensor, table: CellTable, chunk: int = 65536) -> tuple[torch.Tensor, torch.Tensor]:
        """Predictive occupancy E[sigmoid(f)] and its variance, integrating q(w) by Gauss-Hermite."""
        probs, variances = [], []
        for start in range(0, xy.shape[0], chunk):
            part = xy[start : start + chunk]
            p, v = gauss_hermite_sigmoid(*self.logit_moments(part, table.candidates(part)))
            probs.append(p)
            variances.append(v)
        if not probs:
            return torch.zeros(0), torch.zeros(0)
        return torch.cat(probs), torch.cat(variances)

    @torch.no_grad()
    def grid_moments(self, xs: torch.Tensor, ys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Logit mean and variance (posterior means of positions and lengthscales) at every (y, x)
        of the grid ``ys`` x ``xs``, as (len(ys), len(xs)) arrays; equal to ``logit_moments`` there.

        Features are separable, phi(x, y) = kx(x) ky(y) with the truncation per axis, so the sums over
        hinges are matrix products Ky^T diag(w) Kx over the hinges near the block only.
        """
        pos, gamma = self._kernel_params(None)
        r = self.radius
        near = ((pos[:, 0] > xs.min() - r) & (pos[:, 0] < xs.max() + r)
                & (pos[:, 1] > ys.min() - r) & (pos[:, 1] < ys.max() + r)).nonzero().squeeze(1)
        bias_var = softplus(self.bias_rho) ** 2
        if near.numel() == 0:
            shape = (ys.shape[0], xs.shape[0])
            return torch.full(shape, float(self.bias_mean)), torch.full(shape, float(bias_var))
        p, g = pos[near], gamma[near]                                        # (m, 2), (m, R, 2)

        def factor(coords: torch.Tensor, axis: int) -> torch.Tensor:      # (m * R, len(coords))
            d2 = (coords[None, :] - p[:, axis : axis + 1]) ** 2
            inside = (d2 < r * r).to(d2.dtype)
            return (torch.exp(-g[:, :, axis, None] * d2[:, None, :]) * inside[:, None, :]).reshape(-1, coords.shape[0])

        kx, ky = factor(xs, 0), factor(ys, 1)
        w = self.weight_mean[near].reshape(-1, 1)
        s2 = (self.weight_std()[near] ** 2).reshape(-1, 1)
        mean = ky.T @ (w * kx) + self.bias_mean
        var = (ky * ky).T @ (s2 * (kx * kx)) + bias_var
        return mean, var

    @torch.no_grad()
    def predict_grid(self, xs: torch.Tensor, ys: torch.Tensor, block: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
        """``predict`` at every (y, x) of the grid ``ys`` x ``xs``, computed in blocks of columns so
        that only the hinges near each block enter its matrix products."""
        probs, variances = [], []
        for start in range(0, xs.shape[0], block):
            p, v = gauss_hermite_sigmoid(*self.grid_moments(xs[start : start + block], ys))
            probs.append(p)
            variances.append(v)
        return torch.cat(probs, dim=1), torch.cat(variances, dim=1)

    def lengthscales(self) -> np.ndarray:
        """(M, R, 2) lengthscales at the posterior mean of log gamma: l = 1/sqrt(2 gamma)."""
        lg = self.log_gamma_mean.detach()
        if self.learn_lengthscales:
            lg = torch.clamp(lg, min=self.log_gamma_floor)
        return (1.0 / torch.sqrt(2.0 * torch.exp(lg))).numpy()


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
        }


def model_from_arrays(arrays: dict[str, np.ndarray], priors: Priors, radius: float, *, aggregated: bool,
                      learn_positions: bool, learn_lengthscales: bool) -> ABHM:
    """Rebuild an ABHM whose posterior equals the stored arrays (inverse of ``posterior_arrays``)."""
    lengthscales = None
    if aggregated:
        lengthscales = [float(v) for v in 1.0 / np.sqrt(2.0 * np.exp(arrays["log_gamma_mean"][0, :, 0]))]
    model = ABHM(arrays["prior_positions"], priors, radius=radius, fixed_lengthscales=lengthscales,
                 learn_positions=learn_positions, learn_lengthscales=learn_lengthscales)

    def rho(std: np.ndarray) -> torch.Tensor:
        s = torch.as_tensor(std, dtype=torch.float32).clamp(min=1e-12)
        return s + torch.log(-torch.expm1(-s))

    with torch.no_grad():
        model.position_mean.copy_(torch.as_tensor(arrays["position_mean"]))
        model.position_rho.copy_(rho(arrays["position_std"]))
        model.log_gamma_mean.copy_(torch.as_tensor(arrays["log_gamma_mean"]))
        model.log_gamma_rho.copy_(rho(arrays["log_gamma_std"]))
        model.weight_mean.copy_(torch.as_tensor(arrays["weight_mean"]))
        model.weight_rho.copy_(rho(arrays["weight_std"]))
        model.bias_mean.fill_(float(arrays["bias"][0]))
        model.bias_rho.copy_(rho(np.asarray(arrays["bias"][1:2]))[0])
    return model

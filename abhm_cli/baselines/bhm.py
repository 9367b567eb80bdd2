"""Bayesian Hilbert maps baseline (Senanayake & Ramos, "Bayesian Hilbert maps for dynamic continuous
occupancy mapping", CoRL 2017, PMLR 78; reference [5] of the ABHM paper).

The features are HM's (``features.RBFFeatures``: fixed hinges on the ABHM's grid, one fixed isotropic
lengthscale, sparse neighbour lists). The weights w_m and a bias (prior N(mu0, s0^2) each, the ABHM's
weight prior) get a mean-field Gaussian posterior q = prod_m N(mu_m, s_m^2), fitted by the EM-style
variational updates of the BHM paper under the Jaakkola-Jordan bound

    sigmoid(f) >= sigmoid(xi) exp((f - xi) / 2 - lambda(xi) (f^2 - xi^2)),
    lambda(xi) = tanh(xi / 2) / (4 xi),

each step maximising the bounded ELBO in one block of variables:

- variances (the diagonal approximation of the BHM authors' sequential code):
  1 / s_m^2 = 1 / s0^2 + 2 sum_n lambda(xi_n) phi_m(x_n)^2;
- means: the quadratic bound couples all of them, and its maximiser solves
  (diag(1 / s0^2) + 2 Phi^T Lambda Phi) mu = mu0 / s0^2 + Phi^T (y - 1/2),
  by preconditioned conjugate gradients (Jacobi preconditioner = the precisions above, warm start).
  This is the mean of the full-covariance BHM posterior; the authors' code instead takes
  mu_m = s_m^2 (mu0 / s0^2 + sum_n phi_m(x_n) (y_n - 1/2)), which ignores the overlap of
  neighbouring kernels and is over-confident when they overlap as much as here;
- local variational parameters: xi_n^2 = E_q[f_n^2] = (phi_n^T mu)^2 + sum_m phi_m(x_n)^2 s_m^2.

Predictive occupancy by the probit approximation: p(y=1|x) = sigmoid(mu_a / sqrt(1 + pi s_a^2 / 8)),
mu_a = phi(x)^T mu, s_a^2 = sum_m phi_m(x)^2 s_m^2 (bias included in both).

The ABHM with ``learn_positions=False`` and ``learn_lengthscales=False`` is the same model, but fitted
by stochastic gradients (many steps on Intel); the closed-form updates here converge in a few
iterations, which is the point of BHM.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from abhm_cli.baselines.features import RBFFeatures, RBFGridSettings, SparseDesign, spatial_order
from abhm_cli.errors import UsageError
from abhm_cli.model.hinges import Bounds

__all__ = ["BayesianHilbertMapSettings", "BayesianHilbertMap"]


@dataclass
class BayesianHilbertMapSettings(RBFGridSettings):
    prior_mean: float = 0.0     # of every weight and the bias
    prior_var: float = 100.0
    iterations: int = 8         # EM iterations (xi, variances, means)
    cg_iterations: int = 25     # conjugate-gradient iterations per mean update, at most
    cg_tolerance: float = 1e-4  # relative residual that stops a mean update early

    def validate(self) -> None:
        self.check_positive("bhm", "prior_var")
        if not math.isfinite(self.prior_mean):
            raise UsageError(None, "bhm prior_mean must be finite")
        if self.iterations < 1 or self.cg_iterations < 1 or not self.cg_tolerance > 0:
            raise UsageError(None, "bhm iterations and cg_iterations must be >= 1, cg_tolerance positive")


def jaakkola_jordan_lambda(xi: torch.Tensor) -> torch.Tensor:
    """lambda(xi) = tanh(xi / 2) / (4 xi), with its limit 1/8 at xi = 0."""
    xi = xi.abs()
    small = xi < 1e-4
    safe = torch.where(small, torch.ones_like(xi), xi)
    return torch.where(small, torch.full_like(xi, 0.125), torch.tanh(safe / 2) / (4 * safe))


class BayesianHilbertMap:
    """A BHM over ``bounds`` = (xmin, ymin, xmax, ymax); call ``fit`` before predicting."""

    def __init__(self, settings: BayesianHilbertMapSettings, bounds: Bounds) -> None:
        settings.validate()
        self.settings = settings
        self.features = RBFFeatures.on_grid(bounds, settings.spacing, settings.lengthscale, settings.cutoff)
        m = self.features.count
        # Index m is the bias.
        self.mean = torch.full((m + 1,), settings.prior_mean, dtype=torch.float64)
        self.variance = torch.full((m + 1,), settings.prior_var, dtype=torch.float64)
        self.training_points = 0
        self.cg_steps: list[int] = []

    def fit(self, xy: np.ndarray, occupied: np.ndarray) -> "BayesianHilbertMap":
        """Fit q(w) to labelled points ``xy`` (N, 2), ``occupied`` (N,) in {0, 1}."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        labels = np.asarray(occupied, dtype=np.float64).reshape(-1)
        if xy.shape[0] == 0 or labels.shape[0] != xy.shape[0]:
            raise ValueError("fit needs as many labels as points, and at least one point")
        s = self.settings
        order = spatial_order(xy, self.features.radius)
        design = self.features.design(xy[order])
        y = torch.as_tensor(labels[order])
        m = self.features.count
        prior_precision = 1.0 / s.prior_var
        rhs = torch.cat([design.rmv(y - 0.5).to(torch.float64), (y - 0.5).sum()[None]])
        rhs += s.prior_mean * prior_precision
        mean = self.mean.clone()
        xi = torch.ones(xy.shape[0], dtype=torch.float64)  # as the BHM code starts
        self.cg_steps = []
        for _ in range(s.iterations):
            lam = jaakkola_jordan_lambda(xi)
            precision = prior_precision + 2.0 * torch.cat([design.rmv_squared(lam).to(torch.float64),
                                                           lam.sum()[None]])
            variance = 1.0 / precision
            mean, steps = _conjugate_gradients(design, lam, prior_precision, rhs, mean, variance,
                                               s.cg_iterations, s.cg_tolerance)
            self.cg_steps.append(steps)
            f = design.mv(mean[:m]).to(torch.float64) + mean[m]
            xi = torch.sqrt(f**2 + design.mv_squared(variance[:m]).to(torch.float64) + variance[m])
        self.mean, self.variance = mean, variance
        self.training_points = int(xy.shape[0])
        return self

    def logit_moments(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the logit f(x) under q at points (N, 2)."""
        m = self.features.count
        mu, var = self.features.project(xy, self.mean[:m], self.variance[:m])
        assert var is not None
        return (mu.to(torch.float64).numpy() + float(self.mean[m]),
                var.to(torch.float64).numpy() + float(self.variance[m]))

    def probability(self, xy: np.ndarray) -> np.ndarray:
        """(N,) predictive occupancy by the probit approximation."""
        mu, var = self.logit_moments(xy)
        return 1.0 / (1.0 + np.exp(-mu / np.sqrt(1.0 + math.pi * var / 8.0)))

    def details(self) -> dict[str, Any]:
        return {**asdict(self.settings), "hinges": self.features.count, "training_points": self.training_points,
                "optimiser": "EM under the Jaakkola-Jordan bound (diagonal variances, CG means)",
                "cg_steps": list(self.cg_steps)}


def _conjugate_gradients(design: SparseDesign, lam: torch.Tensor, prior_precision: float, rhs: torch.Tensor,
                         start: torch.Tensor, inverse_diagonal: torch.Tensor, iterations: int,
                         tolerance: float) -> tuple[torch.Tensor, int]:
    """Solve (prior_precision I + 2 [Phi 1]^T diag(lam) [Phi 1]) x = rhs by Jacobi-preconditioned CG."""
    m = design.shape[1]

    def apply(x: torch.Tensor) -> torch.Tensor:
        g = 2.0 * lam * (design.mv(x[:m]).to(torch.float64) + x[m])
        return prior_precision * x + torch.cat([design.rmv(g).to(torch.float64), g.sum()[None]])

    x = start.clone()
    r = rhs - apply(x)
    target = tolerance * float(torch.linalg.vector_norm(rhs))
    z = inverse_diagonal * r
    p = z.clone()
    rz = torch.dot(r, z)
    steps = 0
    for steps in range(1, iterations + 1):
        if float(torch.linalg.vector_norm(r)) <= target:
            return x, steps - 1
        ap = apply(p)
        alpha = rz / torch.dot(p, ap)
        x = x + alpha * p
        r = r - alpha * ap
        z = inverse_diagonal * r
        rz_new = torch.dot(r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, steps

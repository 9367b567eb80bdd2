"""Hilbert maps baseline (Ramos & Ott, "Hilbert maps: scalable continuous occupancy mapping with
stochastic gradient descent", RSS 2015).

Logistic regression on fixed features: hinges on the ABHM's regular grid, one isotropic squared
exponential kernel of fixed lengthscale l, truncated beyond ``cutoff * l`` (``features.RBFFeatures``,
sparse neighbour-list evaluation). The weights w and an unpenalised bias b minimise

    (1/N) sum_n [log(1 + exp(f_n)) - y_n f_n] + l2 / (2N) |w|^2,   f_n = b + phi(x_n)^T w,

by full-batch L-BFGS (strong Wolfe line search) for at most ``iterations`` iterations: convex,
deterministic, and a few hundred sparse products on the Intel log. Ramos & Ott fitted the same model
by one pass of SGD with an elastic-net penalty; the L2 penalty alone keeps the objective smooth for
L-BFGS. The default ``l2`` is 1 / the ABHM's weight prior variance, i.e. HM is the MAP estimate
under the ABHM's weight prior. A point estimate: p(y=1|x) = sigmoid(f(x)), no uncertainty.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch.nn.functional import softplus

from abhm_cli.baselines.features import RBFFeatures, RBFGridSettings, spatial_order
from abhm_cli.errors import UsageError
from abhm_cli.model.hinges import Bounds

__all__ = ["HilbertMapSettings", "HilbertMap"]


@dataclass
class HilbertMapSettings(RBFGridSettings):
    l2: float = 0.01          # penalty l2 / 2 |w|^2 on the summed log loss
    iterations: int = 100     # L-BFGS iterations (at most 1.25x as many objective evaluations)

    def validate(self) -> None:
        self.check_positive("hm")
        if not (math.isfinite(self.l2) and self.l2 >= 0):
            raise UsageError(None, "hm l2 must be finite and >= 0")
        if self.iterations < 1:
            raise UsageError(None, "hm iterations must be >= 1")


class HilbertMap:
    """A Hilbert map over ``bounds`` = (xmin, ymin, xmax, ymax); call ``fit`` before predicting."""

    def __init__(self, settings: HilbertMapSettings, bounds: Bounds) -> None:
        settings.validate()
        self.settings = settings
        self.features = RBFFeatures.on_grid(bounds, settings.spacing, settings.lengthscale, settings.cutoff)
        self.weights = torch.zeros(self.features.count, dtype=torch.float64)
        self.bias = 0.0
        self.iterations = 0
        self.evaluations = 0
        self.training_points = 0
        self.final_loss = math.nan

    def fit(self, xy: np.ndarray, occupied: np.ndarray) -> "HilbertMap":
        """Fit the weights to labelled points ``xy`` (N, 2), ``occupied`` (N,) in {0, 1}."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        labels = np.asarray(occupied, dtype=np.float64).reshape(-1)
        if xy.shape[0] == 0 or labels.shape[0] != xy.shape[0]:
            raise ValueError("fit needs as many labels as points, and at least one point")
        order = spatial_order(xy, self.features.radius)
        design = self.features.design(xy[order])
        y = torch.as_tensor(labels[order])
        n, m = xy.shape[0], self.features.count
        l2 = self.settings.l2
        fraction = float(np.clip(labels.mean(), 1e-3, 1 - 1e-3))
        theta = torch.zeros(m + 1, dtype=torch.float64, requires_grad=True)
        with torch.no_grad():
            theta[m] = math.log(fraction / (1 - fraction))
        optimizer = torch.optim.LBFGS([theta], lr=1.0, max_iter=self.settings.iterations, history_size=20,
                                      tolerance_grad=1e-9, tolerance_change=1e-12, line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            with torch.no_grad():
                w, b = theta[:m], theta[m]
                f = design.mv(w).to(torch.float64) + b
                loss = (softplus(f) - y * f).mean() + l2 / (2 * n) * torch.dot(w, w)
                residual = (torch.sigmoid(f) - y) / n
                grad_w = design.rmv(residual).to(torch.float64) + (l2 / n) * w
                theta.grad = torch.cat([grad_w, residual.sum()[None]])
            return loss

        optimizer.step(closure)
        state = optimizer.state[theta]
        self.iterations = int(state.get("n_iter", 0))
        self.evaluations = int(state.get("func_evals", 0))
        self.final_loss = float(closure())
        self.weights = theta.detach()[:m].clone()
        self.bias = float(theta.detach()[m])
        self.training_points = n
        return self

    def logit(self, xy: np.ndarray) -> np.ndarray:
        mean, _ = self.features.project(xy, self.weights)
        return mean.to(torch.float64).numpy() + self.bias

    def probability(self, xy: np.ndarray) -> np.ndarray:
        """(N,) occupancy probability sigmoid(f(x)) at points (N, 2)."""
        return 1.0 / (1.0 + np.exp(-self.logit(xy)))

    def details(self) -> dict[str, Any]:
        return {**asdict(self.settings), "hinges": self.features.count, "training_points": self.training_points,
                "optimiser": "L-BFGS (full batch, strong Wolfe)", "iterations_run": self.iterations,
                "objective_evaluations": self.evaluations, "final_loss_per_point": self.final_loss}

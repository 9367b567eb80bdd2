from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from abhm_cli import metrics
from abhm_cli.baselines.bhm import BayesianHilbertMap, BayesianHilbertMapSettings, jaakkola_jordan_lambda
from abhm_cli.errors import UsageError


def _dense(model: BayesianHilbertMap, xy: np.ndarray) -> np.ndarray:
    f = model.features
    h = f.hinges.numpy().astype(np.float64)
    d2 = ((xy[:, None, :] - h[None, :, :]) ** 2).sum(-1)
    return np.where(d2 < f.radius**2, np.exp(-d2 / (2 * f.lengthscale**2)), 0.0)


def test_bhm_separates_occupied_from_free(baseline_world: dict) -> None:
    bhm = BayesianHilbertMap(BayesianHilbertMapSettings(iterations=20), baseline_world["bounds"]).fit(baseline_world["xy"], baseline_world["y"])
    p = bhm.probability(baseline_world["test_xy"])
    assert p.shape == (4000,) and ((p > 0) & (p < 1)).all()
    assert metrics.roc_auc(p, baseline_world["test_y"]) > 0.95
    assert metrics.mnll(p, baseline_world["test_y"]) < 0.3
    assert bhm.details()["training_points"] == len(baseline_world["y"]) and len(bhm.details()["cg_steps"]) == 20


def test_bhm_is_deterministic(baseline_world: dict) -> None:
    settings = BayesianHilbertMapSettings(iterations=5)
    a = BayesianHilbertMap(settings, baseline_world["bounds"]).fit(baseline_world["xy"], baseline_world["y"])
    b = BayesianHilbertMap(settings, baseline_world["bounds"]).fit(baseline_world["xy"], baseline_world["y"])
    assert np.array_equal(a.probability(baseline_world["test_xy"]), b.probability(baseline_world["test_xy"]))
    assert torch.equal(a.variance, b.variance)


def test_variance_is_small_where_data_is_dense() -> None:
    """Data on the left half of the hinge grid only: the logit variance grows towards the empty right."""
    rng = np.random.default_rng(0)
    xy = np.column_stack([rng.uniform(0.0, 4.0, 3000), rng.uniform(0.0, 4.0, 3000)])
    y = (np.abs(xy[:, 0] - 2.0) < 0.2).astype(np.uint8)  # a wall at x = 2
    bhm = BayesianHilbertMap(BayesianHilbertMapSettings(iterations=10), (0.0, 0.0, 10.0, 4.0)).fit(xy, y)
    probe_y = np.linspace(0.5, 3.5, 7)
    _, var_dense = bhm.logit_moments(np.column_stack([np.full(7, 1.0), probe_y]))
    _, var_edge = bhm.logit_moments(np.column_stack([np.full(7, 5.0), probe_y]))
    _, var_far = bhm.logit_moments(np.column_stack([np.full(7, 8.0), probe_y]))
    assert (var_dense < var_edge).all() and (var_edge < var_far).all()
    assert var_far.min() > 10 * var_dense.max()
    # Far from the data the weights keep their prior: probability near the bias's, uncertain.
    p_far = bhm.probability(np.array([[8.0, 2.0]]))[0]
    assert abs(p_far - 0.5) < abs(bhm.probability(np.array([[1.0, 2.0]]))[0] - 0.5)


def test_one_em_step_is_the_closed_form_update() -> None:
    """From xi = 1: variances 1 / (1/s0 + 2 sum lambda phi^2), means the solution of the bounded normal
    equations (dense reference on a tiny problem)."""
    rng = np.random.default_rng(4)
    xy = rng.uniform(0.0, 3.0, (400, 2))
    y = (xy[:, 0] + 0.3 * rng.normal(size=400) > 1.5).astype(np.float64)
    settings = BayesianHilbertMapSettings(spacing=1.0, lengthscale=0.7, prior_mean=0.5, prior_var=4.0, iterations=1,
                                          cg_iterations=500, cg_tolerance=1e-9)
    bhm = BayesianHilbertMap(settings, (0.0, 0.0, 3.0, 3.0)).fit(xy, y)
    phi = np.column_stack([_dense(bhm, xy), np.ones(400)])
    lam = math.tanh(0.5) / 4.0
    precision = np.eye(phi.shape[1]) / settings.prior_var + 2 * lam * phi.T @ phi
    mean = np.linalg.solve(precision, settings.prior_mean / settings.prior_var + phi.T @ (y - 0.5))
    np.testing.assert_allclose(bhm.variance.numpy(), 1.0 / np.diag(precision), rtol=1e-4)
    np.testing.assert_allclose(bhm.mean.numpy(), mean, rtol=1e-3, atol=1e-3)
    # Probit approximation of the predictive.
    q = rng.uniform(0.0, 3.0, (5, 2))
    phi_q = np.column_stack([_dense(bhm, q), np.ones(5)])
    mu_a, var_a = phi_q @ bhm.mean.numpy(), phi_q**2 @ bhm.variance.numpy()
    expected = 1 / (1 + np.exp(-mu_a / np.sqrt(1 + np.pi * var_a / 8)))
    np.testing.assert_allclose(bhm.probability(q), expected, rtol=1e-4)


def test_jaakkola_jordan_lambda() -> None:
    xi = torch.tensor([0.0, 1e-6, 1.0, -1.0, 30.0], dtype=torch.float64)
    lam = jaakkola_jordan_lambda(xi).numpy()
    assert lam[0] == 0.125 and lam[1] == pytest.approx(0.125)
    assert lam[2] == pytest.approx(math.tanh(0.5) / 4) and lam[3] == lam[2]
    assert lam[4] == pytest.approx(1 / 120)


def test_bad_settings_raise() -> None:
    for bad in (BayesianHilbertMapSettings(prior_var=0.0), BayesianHilbertMapSettings(iterations=0),
                BayesianHilbertMapSettings(lengthscale=-1.0), BayesianHilbertMapSettings(cg_tolerance=0.0)):
        with pytest.raises(UsageError):
            BayesianHilbertMap(bad, (0.0, 0.0, 1.0, 1.0))

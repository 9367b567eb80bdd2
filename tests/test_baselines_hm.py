from __future__ import annotations

import numpy as np
import pytest
import torch

from abhm_cli import metrics
from abhm_cli.baselines.features import RBFFeatures, spatial_order
from abhm_cli.baselines.hm import HilbertMap, HilbertMapSettings
from abhm_cli.baselines.validation import choose_lengthscale, validation_mask
from abhm_cli.errors import UsageError


def _dense(features: RBFFeatures, xy: np.ndarray) -> np.ndarray:
    h = features.hinges.numpy().astype(np.float64)
    d2 = ((xy[:, None, :] - h[None, :, :]) ** 2).sum(-1)
    return np.where(d2 < features.radius**2, np.exp(-d2 / (2 * features.lengthscale**2)), 0.0)


def test_sparse_design_matches_dense_features() -> None:
    rng = np.random.default_rng(0)
    features = RBFFeatures.on_grid((0.0, 0.0, 6.0, 4.0), 0.5, 0.6, 2.5)
    xy = rng.uniform(-1.0, 7.0, (700, 2))  # some points beyond the hinges
    dense = _dense(features, xy)
    design = features.design(xy)
    assert design.shape == (700, features.count) and design.nnz == int((dense > 0).sum())
    v = torch.as_tensor(rng.normal(size=features.count))
    u = torch.as_tensor(rng.normal(size=700))
    np.testing.assert_allclose(design.mv(v).numpy(), dense @ v.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(design.rmv(u).numpy(), dense.T @ u.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(design.mv_squared(v).numpy(), dense**2 @ v.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(design.rmv_squared(u).numpy(), (dense**2).T @ u.numpy(), rtol=1e-4, atol=1e-4)
    mean, var = features.project(xy, v, v.abs())
    np.testing.assert_allclose(mean.numpy(), dense @ v.numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(var.numpy(), dense**2 @ v.abs().numpy(), rtol=1e-4, atol=1e-4)
    order = spatial_order(xy, 1.0)
    assert sorted(order.tolist()) == list(range(700))


def test_hm_separates_occupied_from_free(baseline_world: dict) -> None:
    hm = HilbertMap(HilbertMapSettings(), baseline_world["bounds"]).fit(baseline_world["xy"], baseline_world["y"])
    p = hm.probability(baseline_world["test_xy"])
    assert p.shape == (4000,) and ((p > 0) & (p < 1)).all()
    assert metrics.roc_auc(p, baseline_world["test_y"]) > 0.95
    assert metrics.mnll(p, baseline_world["test_y"]) < 0.3
    details = hm.details()
    assert details["hinges"] == hm.features.count and details["training_points"] == len(baseline_world["y"])
    assert 0 < details["iterations_run"] <= 100


def test_hm_is_deterministic(baseline_world: dict) -> None:
    a = HilbertMap(HilbertMapSettings(iterations=30), baseline_world["bounds"]).fit(baseline_world["xy"], baseline_world["y"])
    b = HilbertMap(HilbertMapSettings(iterations=30), baseline_world["bounds"]).fit(baseline_world["xy"], baseline_world["y"])
    assert np.array_equal(a.probability(baseline_world["test_xy"]), b.probability(baseline_world["test_xy"]))


def test_hm_is_penalised_logistic_regression() -> None:
    """On a tiny problem the L-BFGS optimum is scikit-learn's L2 logistic regression on dense features."""
    linear_model = pytest.importorskip("sklearn.linear_model")
    rng = np.random.default_rng(3)
    xy = rng.uniform(0.0, 4.0, (600, 2))
    y = ((xy[:, 0] - 2.0) ** 2 + (xy[:, 1] - 2.0) ** 2 < 1.0).astype(np.uint8)
    flip = rng.random(600) < 0.1
    y[flip] = 1 - y[flip]
    settings = HilbertMapSettings(spacing=1.0, lengthscale=0.8, cutoff=3.0, l2=2.0, iterations=500)
    hm = HilbertMap(settings, (0.0, 0.0, 4.0, 4.0)).fit(xy, y)
    reference = linear_model.LogisticRegression(C=1.0 / settings.l2, tol=1e-10, max_iter=10_000)
    reference.fit(_dense(hm.features, xy), y)
    np.testing.assert_allclose(hm.weights.numpy(), reference.coef_[0], atol=2e-3)
    assert hm.bias == pytest.approx(reference.intercept_[0], abs=2e-3)


def test_lengthscale_chosen_on_held_out_scans(baseline_world: dict) -> None:
    mask = validation_mask(baseline_world["scan"], seed=0)
    scans = np.unique(baseline_world["scan"][mask])
    assert 0 < scans.size < np.unique(baseline_world["scan"]).size
    assert not np.isin(baseline_world["scan"][~mask], scans).any()  # whole scans
    assert np.array_equal(mask, validation_mask(baseline_world["scan"], seed=0))

    def fit(lengthscale: float, xy: np.ndarray, y: np.ndarray):
        return HilbertMap(HilbertMapSettings(lengthscale=lengthscale, iterations=30), baseline_world["bounds"]).fit(xy, y).probability

    choice = choose_lengthscale(fit, baseline_world["xy"], baseline_world["y"], mask, [0.25, 2.0])
    assert choice.lengthscale == 0.25  # a 2 m kernel cannot draw 10 x 7 m rooms
    assert set(choice.validation_mnll) == {"0.25", "2"} and choice.validation_points == int(mask.sum())


def test_bad_settings_raise() -> None:
    for bad in (HilbertMapSettings(lengthscale=0.0), HilbertMapSettings(l2=-1.0), HilbertMapSettings(iterations=0),
                HilbertMapSettings(spacing=float("nan"))):
        with pytest.raises(UsageError):
            HilbertMap(bad, (0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError):
        HilbertMap(HilbertMapSettings(), (0.0, 0.0, 1.0, 1.0)).fit(np.zeros((0, 2)), np.zeros(0))

from __future__ import annotations

import math

import numpy as np
import pytest
from sklearn import metrics as skm

from abhm_cli import metrics


def _tied_data(n: int = 5000, seed: int = 0, occupied: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    y = (rng.random(n) < occupied).astype(np.uint8)
    # Scores rounded to 0.05 so there are many ties, correlated with the label.
    p = np.clip(0.35 * y + rng.random(n) * 0.65, 0, 1)
    return np.round(p * 20) / 20, y


# Both fractions: the implementation searches whichever class is smaller.
@pytest.mark.parametrize("occupied", [0.3, 0.8])
def test_roc_auc_matches_sklearn_with_ties(occupied: float) -> None:
    p, y = _tied_data(occupied=occupied)
    assert metrics.roc_auc(p, y) == pytest.approx(skm.roc_auc_score(y, p), abs=1e-12)


def test_roc_auc_hand_cases() -> None:
    assert metrics.roc_auc(np.array([0.1, 0.9]), np.array([0, 1])) == 1.0
    assert metrics.roc_auc(np.array([0.9, 0.1]), np.array([0, 1])) == 0.0
    assert metrics.roc_auc(np.array([0.5, 0.5, 0.5]), np.array([0, 1, 1])) == 0.5
    assert math.isnan(metrics.roc_auc(np.array([0.2, 0.3]), np.array([1, 1])))


@pytest.mark.parametrize("occupied", [0.3, 0.8])
def test_roc_curve_matches_sklearn(occupied: float) -> None:
    p, y = _tied_data(seed=1, occupied=occupied)
    fpr, tpr, thr = metrics.roc_curve(p, y)
    sk_fpr, sk_tpr, sk_thr = skm.roc_curve(y, p, drop_intermediate=False)
    np.testing.assert_allclose(fpr, sk_fpr)
    np.testing.assert_allclose(tpr, sk_tpr)
    assert thr[0] == np.inf
    np.testing.assert_allclose(thr[1:], sk_thr[1:])
    # The trapezoid area under our curve is the tie-averaged AUC.
    trapezoid = getattr(np, "trapezoid", None) or np.trapz  # numpy < 2 names it trapz
    assert trapezoid(tpr, fpr) == pytest.approx(metrics.roc_auc(p, y), abs=1e-12)


def test_mnll_matches_sklearn_log_loss_with_clipping() -> None:
    p, y = _tied_data(seed=2)
    p[:10] = 0.0  # exercises the clipping at both ends
    p[10:20] = 1.0
    eps = 1e-6
    expected = skm.log_loss(y, np.clip(p, eps, 1 - eps), labels=[0, 1])
    assert metrics.mnll(p, y) == pytest.approx(expected, rel=1e-12)
    assert metrics.mnll(np.array([0.0]), np.array([1])) == pytest.approx(-math.log(1e-6))


def test_reliability_and_ece_by_hand() -> None:
    p = np.array([0.05, 0.15, 0.12, 0.55, 0.95, 1.0])
    y = np.array([0, 1, 0, 1, 1, 1])
    table = metrics.reliability(p, y, bins=2)
    assert [(row["lo"], row["hi"], row["count"]) for row in table] == [(0.0, 0.5, 3), (0.5, 1.0, 3)]
    assert table[0]["mean_predicted"] == pytest.approx((0.05 + 0.15 + 0.12) / 3)
    assert table[0]["observed_fraction"] == pytest.approx(1 / 3)
    assert table[1]["mean_predicted"] == pytest.approx((0.55 + 0.95 + 1.0) / 3)
    assert table[1]["observed_fraction"] == 1.0
    gap0 = abs((0.05 + 0.15 + 0.12) / 3 - 1 / 3)
    gap1 = abs((0.55 + 0.95 + 1.0) / 3 - 1.0)
    assert metrics.expected_calibration_error(p, y, bins=2) == pytest.approx(0.5 * gap0 + 0.5 * gap1)
    ten = metrics.reliability(p, y)
    assert [row["count"] for row in ten] == [1, 2, 0, 0, 0, 1, 0, 0, 0, 2]
    assert math.isnan(ten[2]["mean_predicted"])


def test_accuracy_and_brier() -> None:
    p = np.array([0.2, 0.5, 0.7, 0.4])
    y = np.array([0, 1, 0, 1])
    assert metrics.accuracy(p, y) == 0.5
    assert metrics.accuracy(p, y, threshold=0.3) == 0.75
    assert metrics.brier(p, y) == pytest.approx((0.04 + 0.25 + 0.49 + 0.36) / 4)
    assert metrics.brier(p, y) == pytest.approx(skm.brier_score_loss(y, p))


def test_bad_inputs_raise() -> None:
    with pytest.raises(ValueError, match="labels"):
        metrics.mnll(np.array([0.1, 0.2]), np.array([0, 2]))
    with pytest.raises(ValueError, match="predictions for"):
        metrics.roc_auc(np.array([0.1, 0.2]), np.array([0]))
    with pytest.raises(ValueError, match="NaN"):
        metrics.brier(np.array([np.nan]), np.array([1]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        metrics.mnll(np.array([1.5]), np.array([1]))


def test_ten_million_points_with_ties() -> None:
    rng = np.random.default_rng(3)
    n = 10_000_000
    y = rng.random(n) < 0.2
    p = np.round(rng.random(n), 3)  # heavy ties
    auc = metrics.roc_auc(p, y)
    fpr, tpr, _ = metrics.roc_curve(p, y)
    loss = metrics.mnll(p, y)
    assert auc == pytest.approx(0.5, abs=0.01)
    assert fpr[-1] == 1.0 and tpr[-1] == 1.0
    assert math.isfinite(loss)

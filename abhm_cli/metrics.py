"""Classification metrics for occupancy maps: plain functions ``(prediction, target) -> float``.

``p`` is the predicted probability of "occupied" (for the ROC functions any real score works),
``y`` the label (1 occupied, 0 free). Inputs of any shape are flattened; they must have the same
number of elements, ``p`` must hold no NaN and ``y`` only 0 and 1 (a ``ValueError`` otherwise).
Everything is vectorised and sorting-based: 10^7 points take a few seconds at most.

Definitions (written into every evaluation report):
- ROC AUC: the Mann-Whitney statistic with tied scores given their average rank, i.e. the
  probability that a random occupied point scores higher than a random free one, ties counting
  one half. NaN when either class is absent.
- MNLL: mean over points of -[y log p + (1 - y) log(1 - p)] with p clipped to [eps, 1 - eps].
- Reliability: ``bins`` equal-width bins on [0, 1]; bin b holds lo <= p < hi (the last bin also
  holds p = 1). ECE = sum over non-empty bins of count/N * |mean_predicted - observed_fraction|.
- Accuracy: a point is predicted occupied when p >= threshold.
- Brier: mean of (p - y)^2.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "roc_auc",
    "roc_curve",
    "mnll",
    "reliability",
    "expected_calibration_error",
    "accuracy",
    "brier",
]


def _prepare(p: np.ndarray, y: np.ndarray, *, probabilities: bool) -> tuple[np.ndarray, np.ndarray]:
    """Flatten and validate; returns float64 predictions and bool labels."""
    p = np.asarray(p, dtype=np.float64).ravel()
    y_arr = np.asarray(y).ravel()
    if p.shape != y_arr.shape:
        raise ValueError(f"{p.size} predictions for {y_arr.size} labels")
    if np.isnan(p).any():
        raise ValueError("predictions contain NaN")
    if probabilities and p.size and (p.min() < 0.0 or p.max() > 1.0):
        raise ValueError("probabilities must lie in [0, 1]")
    if y_arr.dtype == np.bool_:
        return p, y_arr
    labels = y_arr.astype(np.float64, copy=False)
    positive = labels == 1
    if not (positive | (labels == 0)).all():
        raise ValueError("labels must be 0 (free) or 1 (occupied)")
    return p, positive


def _tie_groups(sorted_scores: np.ndarray) -> np.ndarray:
    """End index (exclusive) of each run of equal values in a sorted array."""
    change = np.flatnonzero(sorted_scores[1:] != sorted_scores[:-1]) + 1
    return np.append(change, sorted_scores.size)


def _minority(p: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, bool]:
    """Sorted scores of the smaller class, and whether that class is the occupied one.

    Searching the smaller class in the sorted scores of all points avoids an argsort, which is
    several times slower than a plain sort at 10^7 points.
    """
    use_positive = np.count_nonzero(pos) <= pos.size // 2
    scores = p[pos] if use_positive else p[~pos]
    scores.sort()
    return scores, bool(use_positive)


def roc_auc(p: np.ndarray, y: np.ndarray) -> float:
    """Area under the ROC curve, ties averaged (Mann-Whitney rank form); NaN if a class is absent."""
    p, pos = _prepare(p, y, probabilities=False)
    n1 = int(np.count_nonzero(pos))
    n0 = p.size - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    everything = np.sort(p)
    query, is_positive = _minority(p, pos)
    # Tie-averaged 1-based rank of v: (#below + #below-or-equal + 1) / 2; kept doubled, in integers.
    below = int(np.searchsorted(everything, query, side="left").sum(dtype=np.int64))
    upto = int(np.searchsorted(everything, query, side="right").sum(dtype=np.int64))
    nq = query.size
    u_statistic = (below + upto + nq) / 2.0 - nq * (nq + 1) / 2.0
    auc = u_statistic / (float(n1) * float(n0))
    return auc if is_positive else 1.0 - auc


def roc_curve(p: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """False and true positive rates at every distinct threshold, highest first.

    Like ``sklearn.metrics.roc_curve(..., drop_intermediate=False)``: the first point is (0, 0)
    at threshold +inf, then one point per distinct score (predicted occupied when p >= threshold).
    A rate whose class is absent is NaN.
    """
    p, pos = _prepare(p, y, probabilities=False)
    n1 = int(np.count_nonzero(pos))
    n0 = p.size - n1
    everything = np.sort(p)
    ends = _tie_groups(everything) if p.size else np.zeros(0, dtype=np.int64)
    thresholds = everything[ends - 1]
    all_below = ends - np.diff(ends, prepend=0)
    query, is_positive = _minority(p, pos)
    # Each class score is one of the thresholds: count them per threshold, then accumulate.
    per_threshold = np.bincount(np.searchsorted(thresholds, query), minlength=thresholds.size)
    class_below = np.cumsum(per_threshold) - per_threshold
    pos_below = class_below if is_positive else all_below - class_below
    tps = (n1 - pos_below)[::-1].astype(np.float64)
    fps = (n0 - (all_below - pos_below))[::-1].astype(np.float64)
    tps = np.concatenate(([0.0], tps))
    fps = np.concatenate(([0.0], fps))
    thresholds = np.concatenate(([np.inf], thresholds[::-1]))
    tpr = tps / n1 if n1 > 0 else np.full(tps.shape, np.nan)
    fpr = fps / n0 if n0 > 0 else np.full(fps.shape, np.nan)
    return fpr, tpr, thresholds


def mnll(p: np.ndarray, y: np.ndarray, eps: float = 1e-6) -> float:
    """Mean negative log-likelihood of the labels, p clipped to [eps, 1 - eps]; NaN when empty."""
    p, pos = _prepare(p, y, probabilities=True)
    if p.size == 0:
        return float("nan")
    clipped = np.clip(p, eps, 1.0 - eps)
    log_lik = np.where(pos, np.log(clipped), np.log1p(-clipped))
    return float(-log_lik.mean())


def reliability(p: np.ndarray, y: np.ndarray, bins: int = 10) -> list[dict]:
    """Per equal-width bin: lo, hi, count, mean_predicted, observed_fraction (NaN when empty)."""
    if bins < 1:
        raise ValueError("bins must be at least 1")
    p, pos = _prepare(p, y, probabilities=True)
    index = np.minimum((p * bins).astype(np.int64), bins - 1)
    count = np.bincount(index, minlength=bins)
    sum_p = np.bincount(index, weights=p, minlength=bins)
    sum_y = np.bincount(index, weights=pos.astype(np.float64), minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_p = sum_p / count
        observed = sum_y / count
    return [
        {
            "lo": b / bins,
            "hi": (b + 1) / bins,
            "count": int(count[b]),
            "mean_predicted": float(mean_p[b]),
            "observed_fraction": float(observed[b]),
        }
        for b in range(bins)
    ]


def expected_calibration_error(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    """Count-weighted mean gap between predicted and observed occupancy over the bins."""
    table = reliability(p, y, bins)
    total = sum(row["count"] for row in table)
    if total == 0:
        return float("nan")
    gap = sum(row["count"] * abs(row["mean_predicted"] - row["observed_fraction"]) for row in table if row["count"])
    return float(gap / total)


def accuracy(p: np.ndarray, y: np.ndarray, threshold: float = 0.5) -> float:
    """Fraction of points whose class (occupied when p >= threshold) matches the label."""
    p, pos = _prepare(p, y, probabilities=False)
    if p.size == 0:
        return float("nan")
    return float(np.count_nonzero((p >= threshold) == pos) / p.size)


def brier(p: np.ndarray, y: np.ndarray) -> float:
    """Mean squared difference between probability and label."""
    p, pos = _prepare(p, y, probabilities=True)
    if p.size == 0:
        return float("nan")
    return float(np.mean((p - pos) ** 2))

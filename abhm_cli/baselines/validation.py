"""Choosing the fixed lengthscale of the HM / BHM baselines on a validation split of the training data.

The ABHM paper (Senanayake et al., CoRL 2018, section 4) picked the lengthscales of HM and BHM by
five-fold cross-validation; one split keeps the cost to a few extra fits. The validation points are
whole scans (random blocks of consecutive scans), not random points: points of one beam or scan are
strongly correlated, and the test points of the held-out protocol come from unseen scans too.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from abhm_cli.metrics import mnll

__all__ = ["LengthscaleChoice", "choose_lengthscale", "validation_mask"]

VALIDATION_FRACTION = 0.1
SPACING_MULTIPLES = (0.5, 0.7, 1.0)  # candidate lengthscales, in hinge spacings

Fit = Callable[[float, np.ndarray, np.ndarray], Callable[[np.ndarray], np.ndarray]]


@dataclass
class LengthscaleChoice:
    lengthscale: float
    rule: str
    validation_mnll: dict[str, float] = field(default_factory=dict)  # candidate (as text) -> MNLL
    validation_points: int = 0

    def to_dict(self) -> dict[str, object]:
        return {"lengthscale": self.lengthscale, "lengthscale_rule": self.rule,
                "validation_mnll": self.validation_mnll, "validation_points": self.validation_points}


def validation_mask(scan: np.ndarray, seed: int, fraction: float = VALIDATION_FRACTION) -> np.ndarray:
    """Points of ``fraction`` of the scans, drawn as random aligned blocks of consecutive scans.

    Blocks are 40 scans long (the Intel hold-out's), shorter for short logs (at least 20 blocks).
    With fewer than two distinct scans, a seeded ``fraction`` of the points instead.
    """
    scan = np.asarray(scan)
    unique = np.unique(scan)
    rng = np.random.default_rng(seed)
    if unique.shape[0] < 2:
        return np.asarray(rng.random(scan.shape[0]) < fraction)
    length = max(1, min(40, unique.shape[0] // 20))
    n_blocks = int(np.ceil(unique.shape[0] / length))
    k = min(max(int(round(fraction * n_blocks)), 1), n_blocks - 1)
    chosen = rng.choice(n_blocks, size=k, replace=False)
    held = np.concatenate([unique[b * length : (b + 1) * length] for b in chosen])
    return np.isin(scan, held)


def choose_lengthscale(fit: Fit, xy: np.ndarray, occupied: np.ndarray, validation: np.ndarray,
                       candidates: Sequence[float]) -> LengthscaleChoice:
    """The candidate whose fit on the other points has the lowest MNLL on the validation points
    (ties: the first). ``fit(lengthscale, xy, occupied)`` returns a probability function."""
    validation = np.asarray(validation, dtype=bool)
    if not candidates:
        raise ValueError("no candidate lengthscales")
    if not validation.any() or validation.all():
        raise ValueError("the validation split must hold some points and leave some")
    y = np.asarray(occupied).astype(np.int64)
    scores: dict[str, float] = {}
    best, best_score = float(candidates[0]), np.inf
    for lengthscale in candidates:
        predict = fit(float(lengthscale), xy[~validation], y[~validation])
        score = mnll(np.asarray(predict(xy[validation]), dtype=np.float64), y[validation])
        scores[f"{lengthscale:g}"] = round(float(score), 6)
        if score < best_score:
            best, best_score = float(lengthscale), score
    rule = (f"lowest validation MNLL among {', '.join(f'{c:g}' for c in candidates)} m "
            f"({int(validation.sum())} points of held-out training scans)")
    return LengthscaleChoice(best, rule, scores, int(validation.sum()))

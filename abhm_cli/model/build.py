"""Construct an ABHM from the training data's extent and the model settings."""

from __future__ import annotations

import math

import numpy as np

from abhm_cli.config import ModelSettings
from abhm_cli.model.abhm import ABHM
from abhm_cli.model.hinges import Bounds, place_hinges
from abhm_cli.model.priors import derive_priors


def hinge_bounds(xy: np.ndarray, margin: float) -> Bounds:
    lo = xy.min(axis=0) - margin
    hi = xy.max(axis=0) + margin
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def make_model(bounds: Bounds, settings: ModelSettings, occupied_fraction: float, seed: int) -> ABHM:
    spacing = settings.hinge_spacing
    priors = derive_priors(settings.priors, spacing)
    positions = place_hinges(settings.placement, bounds, spacing, seed)
    fraction = min(max(occupied_fraction, 1e-3), 1 - 1e-3)
    return ABHM(
        positions,
        priors,
        radius=settings.cutoff * max([priors.lengthscale, *settings.aggregation_lengthscales]),
        fixed_lengthscales=settings.aggregation_lengthscales or None,
        learn_positions=settings.learn_positions,
        learn_lengthscales=settings.learn_lengthscales,
        bias=math.log(fraction / (1 - fraction)),
    )

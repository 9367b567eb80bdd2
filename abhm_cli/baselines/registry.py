"""How ``evaluate`` trains the baselines of the paper's Table 3 on the model's own training data
(``BASELINES``: OGM, HM, BHM), checks their options and memory before any work, and describes them
in the report. The methods themselves are the other modules of this package.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from abhm_cli.baselines.bhm import BayesianHilbertMap, BayesianHilbertMapSettings
from abhm_cli.baselines.hm import HilbertMap, HilbertMapSettings
from abhm_cli.baselines.ogm import OccupancyGrid, OccupancyGridSettings
from abhm_cli.baselines.validation import SPACING_MULTIPLES, LengthscaleChoice, choose_lengthscale, validation_mask
from abhm_cli.errors import InputError, UsageError
from abhm_cli.inputs import InputFile, iter_scans, load_samples
from abhm_cli.limits import require_memory
from abhm_cli.model.hinges import grid_shape
from abhm_cli.model_file import LoadedModel
from abhm_cli.samples import SampleStats
from abhm_cli.scan import LabelledPoints, Scan


class BaselineOptions(Protocol):
    """The options of ``evaluate`` the baselines read (evaluate.EvaluateOptions)."""

    seed: int
    baselines: list[str]
    ogm_resolution: float
    baseline_lengthscale: float | None   # None: chosen by validation
    hm_l2: float | None                  # None: 1 / the model's weight prior variance
    hm_iterations: int
    bhm_iterations: int
    bhm_cg_iterations: int


class TrainingData:
    """What the baselines train on: the model's training scans (its held-out scans removed), and the
    labelled points those give under the build's sample settings, drawn once with the evaluation seed."""

    def __init__(self, inputs: list[InputFile], loaded: LoadedModel, held: np.ndarray, seed: int) -> None:
        for item in inputs:
            if not item.path.exists():
                raise InputError(item.path, "training log of this model not found (baselines train on it)")
        self.inputs = inputs
        self.loaded = loaded
        self.held = held
        self.seed = seed
        self.bounds = loaded.meta.bounds
        self._points: LabelledPoints | None = None
        self.points_seconds: float | None = None

    def scans(self) -> Iterator[Scan]:
        held = set(self.held.tolist())
        return (s for s in iter_scans(self.inputs, self.loaded.settings) if s.index not in held)

    def points(self) -> LabelledPoints:
        """The training points, as the build sampled them (same inputs, settings and held-out scans)."""
        if self._points is None:
            started = time.monotonic()
            samples = load_samples(self.inputs, self.loaded.settings, SampleStats())
            self._points = samples.without_scans(self.held).materialise(self.seed)
            self.points_seconds = time.monotonic() - started
        return self._points


Predictor = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Baseline:
    """``fit`` trains on the training data and returns (probability function over points, details)."""

    fit: Callable[[TrainingData, LoadedModel, BaselineOptions], tuple[Predictor, dict[str, Any]]]
    needs_points: bool  # trains on the labelled points (prepared before its build time is measured)
    description: str


def _ogm(data: TrainingData, loaded: LoadedModel, options: BaselineOptions) -> tuple[Predictor, dict[str, Any]]:
    s = loaded.settings.samples
    settings = OccupancyGridSettings(resolution=options.ogm_resolution, max_range=s.max_range,
                                     no_return_free_cap=s.no_return_free_cap)
    grid = OccupancyGrid(settings, data.bounds)
    grid.integrate(data.scans())
    return grid.probability, {"resolution": settings.resolution, "cells": grid.width * grid.height,
                              "scans_used": grid.scans_used, "beams_used": grid.beams_used}


def check_options(options: BaselineOptions) -> None:
    """Fail before any work on settings the HM / BHM baselines would refuse."""
    if "hm" in options.baselines or "bhm" in options.baselines:
        fixed = options.baseline_lengthscale
        if fixed is not None and not (math.isfinite(fixed) and fixed > 0):
            raise UsageError(None, "--baseline-lengthscale must be positive and finite")
        HilbertMapSettings(l2=options.hm_l2 if options.hm_l2 is not None else 0.0,
                           iterations=options.hm_iterations).validate()
        BayesianHilbertMapSettings(iterations=options.bhm_iterations,
                                   cg_iterations=options.bhm_cg_iterations).validate()


def _lengthscale(data: TrainingData, loaded: LoadedModel, options: BaselineOptions,
                 fit: Callable[[float, np.ndarray, np.ndarray], Predictor]) -> LengthscaleChoice:
    """``--baseline-lengthscale``, else the candidate (0.5, 0.7, 1 hinge spacings) with the lowest MNLL
    on held-out blocks of the training scans, fitted on the rest (the ABHM paper cross-validated it)."""
    if options.baseline_lengthscale is not None:
        return LengthscaleChoice(float(options.baseline_lengthscale), "--baseline-lengthscale")
    points = data.points()
    spacing = loaded.settings.model.hinge_spacing
    candidates = [round(k * spacing, 6) for k in SPACING_MULTIPLES]
    mask = validation_mask(points.scan, data.seed)
    if not mask.any() or mask.all():
        return LengthscaleChoice(float(spacing), "the hinge spacing (too few training points to validate)")
    return choose_lengthscale(fit, points.xy, points.occupied, mask, candidates)


class _KernelMap(Protocol):
    """A fitted HM or BHM."""

    def probability(self, xy: np.ndarray) -> np.ndarray: ...

    def details(self) -> dict[str, Any]: ...


def _fit_with_lengthscale(data: TrainingData, loaded: LoadedModel, options: BaselineOptions,
                          fit: Callable[[float, np.ndarray, np.ndarray], _KernelMap],
                          ) -> tuple[Predictor, dict[str, Any]]:
    """HM and BHM alike: choose the lengthscale (``_lengthscale``), then fit on all the training points."""
    choice = _lengthscale(data, loaded, options, lambda *a: fit(*a).probability)
    points = data.points()
    fitted = fit(choice.lengthscale, points.xy, points.occupied)
    return fitted.probability, {**fitted.details(), **choice.to_dict()}


def _hm(data: TrainingData, loaded: LoadedModel, options: BaselineOptions) -> tuple[Predictor, dict[str, Any]]:
    model = loaded.settings.model
    l2 = options.hm_l2 if options.hm_l2 is not None else 1.0 / loaded.meta.priors.weight_var

    def fit(lengthscale: float, xy: np.ndarray, occupied: np.ndarray) -> HilbertMap:
        settings = HilbertMapSettings(spacing=model.hinge_spacing, lengthscale=lengthscale, cutoff=model.cutoff,
                                      l2=l2, iterations=options.hm_iterations)
        return HilbertMap(settings, data.bounds).fit(xy, occupied)

    return _fit_with_lengthscale(data, loaded, options, fit)


def _bhm(data: TrainingData, loaded: LoadedModel, options: BaselineOptions) -> tuple[Predictor, dict[str, Any]]:
    model = loaded.settings.model
    priors = loaded.meta.priors

    def fit(lengthscale: float, xy: np.ndarray, occupied: np.ndarray) -> BayesianHilbertMap:
        settings = BayesianHilbertMapSettings(
            spacing=model.hinge_spacing, lengthscale=lengthscale, cutoff=model.cutoff,
            prior_mean=priors.weight_mean, prior_var=priors.weight_var,
            iterations=options.bhm_iterations, cg_iterations=options.bhm_cg_iterations)
        return BayesianHilbertMap(settings, data.bounds).fit(xy, occupied)

    return _fit_with_lengthscale(data, loaded, options, fit)


BASELINES: dict[str, Baseline] = {
    "ogm": Baseline(_ogm, False, "occupancy grid, log-odds inverse sensor model, exact ray traversal"),
    "hm": Baseline(_hm, True, "Hilbert map (Ramos & Ott 2015): fixed RBF hinges, L2 logistic regression, L-BFGS"),
    "bhm": Baseline(_bhm, True, "Bayesian Hilbert map (Senanayake & Ramos 2017): fixed RBF hinges, mean-field "
                                "Gaussian weights, Jaakkola-Jordan EM"),
}


def check_memory(options: BaselineOptions, loaded: LoadedModel) -> None:
    """Refuse, before anything is allocated, baselines that would not fit in memory (the
    grid's cells, the HM / BHM design matrix over the model's bounds and training points)."""
    bounds = loaded.meta.bounds
    if "ogm" in options.baselines:
        cells = OccupancyGrid.cells(options.ogm_resolution, bounds)
        require_memory(cells * OccupancyGrid.BYTES_PER_CELL, f"an occupancy grid of {cells:.3g} cells at "
                       f"--ogm-resolution {options.ogm_resolution:g}", "use a coarser --ogm-resolution",
                       path="--ogm-resolution")
    if "hm" in options.baselines or "bhm" in options.baselines:
        model = loaded.settings.model
        spacing = model.hinge_spacing
        lengthscale = options.baseline_lengthscale or max(SPACING_MULTIPLES) * spacing
        nx, ny = grid_shape(bounds, spacing)
        per_point = (2 * model.cutoff * lengthscale / spacing + 1) ** 2
        points = loaded.meta.training.train_samples or 0
        # Phi and Phi^T (CSR: value + column index), their squares for BHM, the points.
        need = points * per_point * 32 + points * 40 + nx * ny * 64
        require_memory(need, f"the hm / bhm baselines ({points} training points, {nx * ny} hinges, about "
                       f"{per_point:.0f} per point)", "use a smaller --baseline-lengthscale or leave them out",
                       path="--baselines")


def baselines_description(options: BaselineOptions, training: TrainingData) -> dict[str, Any]:
    out: dict[str, Any] = {
        "methods": {name: BASELINES[name].description for name in options.baselines},
        "training_scans": "the model's training inputs without its held-out scans",
        "build_seconds": "ABHM: the model's training time (from the model file); OGM: reading the training "
                         "scans and integrating them; HM, BHM: fitting on the prepared training points",
    }
    if training.points_seconds is not None:
        points = training.points()
        out["training_points"] = {
            "count": len(points), "occupied": int(points.occupied.sum()), "seed": training.seed,
            "seconds": round(training.points_seconds, 3),
            "rule": "the build's sample settings on its training scans; free points drawn once with the seed",
        }
    return out

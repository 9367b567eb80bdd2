"""Score a model (and baselines trained on the same scans) on held-out points: AUC, MNLL, calibration.

Protocols (written into every report):
- ``held-out``: the logs are the model's own training inputs; test points come from the scans the
  build held out (``--holdout``), by the Ramos & Ott rule (samples.evaluation_points).
- ``test-log``: any other log; every scan of it gives test points by the same rule.
- ``ground-truth``: a simulator ground-truth raster; points drawn uniformly in observed cells.

Where the inputs allow, every method is also rasterised at ``map_resolution`` (0.05 m) over the model's
data bounds and scored as a map (``map_evaluation``): wall precision / recall / area ratio against a
counting grid of the model's training scans (held-out scans removed), and with a ground truth the
occupied-cell IoU and the doors left passable.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli import map_evaluation, metrics, render
from abhm_cli.atomic import OutputSet, atomic_open, check_writable
from abhm_cli.baselines.bhm import BayesianHilbertMap, BayesianHilbertMapSettings
from abhm_cli.baselines.counting_grid import CountingGrid, CountingGridSettings
from abhm_cli.baselines.hm import HilbertMap, HilbertMapSettings
from abhm_cli.baselines.ogm import OccupancyGrid, OccupancyGridSettings
from abhm_cli.baselines.validation import SPACING_MULTIPLES, LengthscaleChoice, choose_lengthscale, validation_mask
from abhm_cli.config import MAX_SEED, Settings, changed_settings, resolve_settings
from abhm_cli.read_scope import OWN_LOG_SETTINGS
from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.csv_points import read_points
from abhm_cli.formats.ground_truth import GroundTruth, load_ground_truth
from abhm_cli.limits import require_memory
from abhm_cli.map_metrics import definitions as map_definitions
from abhm_cli.model.hinges import grid_shape
from abhm_cli.pipeline import InputFile, LoadedModel, describe_inputs, iter_scans, load_samples
from abhm_cli.predict import predict_points, published_tiles
from abhm_cli.progress import Progress
from abhm_cli.publish import MapRule
from abhm_cli.raster import RasterGrid
from abhm_cli.samples import SampleStats, evaluation_points
from abhm_cli.scan import LabelledPoints, Scan

TEST_MAX_RANGE = 40.0
TEST_FREE_MARGIN = 0.1


@dataclass
class EvaluateOptions:
    seed: int = 0
    baselines: list[str] = field(default_factory=list)
    ground_truth_points: int = 200_000
    ogm_resolution: float = 0.1
    reliability_bins: int = 10
    # Reading options for the test logs (dotted "ros.*" and "input.*" settings); default: the build's.
    ros_overrides: dict[str, Any] = field(default_factory=dict)
    # HM / BHM: hinges on the model's grid (spacing, bounds, cutoff); one fixed kernel lengthscale (m).
    # None: chosen among 0.5, 0.7, 1 hinge spacings by MNLL on held-out blocks of training scans.
    baseline_lengthscale: float | None = None
    hm_l2: float | None = None          # None: 1 / the model's weight prior variance (MAP under that prior)
    hm_iterations: int = 100            # L-BFGS iterations
    bhm_iterations: int = 40            # EM iterations
    bhm_cg_iterations: int = 5          # conjugate-gradient steps per BHM mean update
    map_resolution: float | None = 0.05  # map metrics on cells of this size; None: no map metrics
    # How the maps are published for the map metrics (thresholds, unknown tests); None: the model's
    # stored map settings, as predict reads them.
    map_rule: MapRule | None = None

    def validate(self) -> None:
        """Every option in range (UsageError naming it); runs before any input is read."""
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise UsageError("--baselines", f"unknown baseline {unknown[0]!r}; choose from {', '.join(BASELINES)}")
        if not 0 <= self.seed <= MAX_SEED:
            raise UsageError("--seed", f"must be in [0, 2**63 - 1], not {self.seed}")
        if not (math.isfinite(self.ogm_resolution) and self.ogm_resolution > 0):
            raise UsageError("--ogm-resolution", f"must be a finite number of metres > 0, not {self.ogm_resolution!r}")
        if self.map_resolution is not None and not (math.isfinite(self.map_resolution) and self.map_resolution > 0):
            raise UsageError("--map-resolution", f"must be a finite number of metres > 0, not {self.map_resolution!r}")
        if self.ground_truth_points < 1 or self.reliability_bins < 1:
            raise UsageError(None, "ground_truth_points and reliability_bins must be at least 1")
        overrides = {k: v for k, v in self.ros_overrides.items() if v is not None}
        if overrides:  # the ROS options' values, checked as every setting is
            resolve_settings(None, overrides, environ={}, labels={k: f"--{k.split('.')[-1].replace('_', '-')}"
                                                                  for k in overrides})
        _check_baseline_options(self)

    def check_memory(self, loaded: LoadedModel) -> None:
        """Refuse, before anything is allocated, baselines that would not fit in memory (the
        grid's cells, the HM / BHM design matrix over the model's bounds and training points)."""
        bounds = tuple(loaded.meta["bounds"])
        if "ogm" in self.baselines:
            cells = OccupancyGrid.cells(self.ogm_resolution, bounds)  # type: ignore[arg-type]
            require_memory(cells * OccupancyGrid.BYTES_PER_CELL, f"an occupancy grid of {cells:.3g} cells at "
                           f"--ogm-resolution {self.ogm_resolution:g}", "use a coarser --ogm-resolution",
                           path="--ogm-resolution")
        if "hm" in self.baselines or "bhm" in self.baselines:
            model = loaded.settings.model
            spacing = model.hinge_spacing
            lengthscale = self.baseline_lengthscale or max(SPACING_MULTIPLES) * spacing
            nx, ny = grid_shape(bounds, spacing)  # type: ignore[arg-type]
            per_point = (2 * model.cutoff * lengthscale / spacing + 1) ** 2
            points = int(loaded.meta["training"].get("train_samples") or 0)
            # Phi and Phi^T (CSR: value + column index), their squares for BHM, the points.
            need = points * per_point * 32 + points * 40 + nx * ny * 64
            require_memory(need, f"the hm / bhm baselines ({points} training points, {nx * ny} hinges, about "
                           f"{per_point:.0f} per point)", "use a smaller --baseline-lengthscale or leave them out",
                           path="--baselines")


def reading_settings(loaded: LoadedModel, options: EvaluateOptions, *, same_logs: bool = True) -> Settings:
    """The build's settings, with the evaluation's reading options on top. For other logs than the
    build's (``same_logs`` False) the build's time window and trajectory, which belong to its own
    logs, are left out (``read_scope.OWN_LOG_SETTINGS``)."""
    base = loaded.settings
    overrides = {k: v for k, v in options.ros_overrides.items() if v is not None}
    if same_logs:
        return resolve_settings(None, overrides, environ={}, base=base.to_dict()) if overrides else base
    data = base.to_dict()
    for dotted in OWN_LOG_SETTINGS:
        section, key = dotted.split(".")
        data[section][key] = None
    return resolve_settings(None, overrides, environ={}, base=data)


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
        self.bounds: tuple[float, float, float, float] = tuple(loaded.meta["bounds"])  # type: ignore[assignment]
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

    fit: Callable[[TrainingData, LoadedModel, "EvaluateOptions"], tuple[Predictor, dict[str, Any]]]
    needs_points: bool  # trains on the labelled points (prepared before its build time is measured)
    description: str


def _ogm(data: TrainingData, loaded: LoadedModel, options: EvaluateOptions) -> tuple[Predictor, dict[str, Any]]:
    s = loaded.settings.samples
    settings = OccupancyGridSettings(resolution=options.ogm_resolution, max_range=s.max_range,
                                     no_return_free_cap=s.no_return_free_cap)
    grid = OccupancyGrid(settings, data.bounds)
    grid.integrate(data.scans())
    return grid.probability, {"resolution": settings.resolution, "cells": grid.width * grid.height,
                              "scans_used": grid.scans_used, "beams_used": grid.beams_used}


def _check_baseline_options(options: EvaluateOptions) -> None:
    """Fail before any work on settings the HM / BHM baselines would refuse."""
    if "hm" in options.baselines or "bhm" in options.baselines:
        fixed = options.baseline_lengthscale
        if fixed is not None and not (math.isfinite(fixed) and fixed > 0):
            raise UsageError(None, "--baseline-lengthscale must be positive and finite")
        HilbertMapSettings(l2=options.hm_l2 if options.hm_l2 is not None else 0.0,
                           iterations=options.hm_iterations).validate()
        BayesianHilbertMapSettings(iterations=options.bhm_iterations,
                                   cg_iterations=options.bhm_cg_iterations).validate()


def _lengthscale(data: TrainingData, loaded: LoadedModel, options: EvaluateOptions,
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


def _hm(data: TrainingData, loaded: LoadedModel, options: EvaluateOptions) -> tuple[Predictor, dict[str, Any]]:
    model = loaded.settings.model
    l2 = options.hm_l2 if options.hm_l2 is not None else 1.0 / float(loaded.meta["priors"]["weight_var"])

    def fit(lengthscale: float, xy: np.ndarray, occupied: np.ndarray) -> HilbertMap:
        settings = HilbertMapSettings(spacing=model.hinge_spacing, lengthscale=lengthscale, cutoff=model.cutoff,
                                      l2=l2, iterations=options.hm_iterations)
        return HilbertMap(settings, data.bounds).fit(xy, occupied)

    choice = _lengthscale(data, loaded, options, lambda *a: fit(*a).probability)
    points = data.points()
    hm = fit(choice.lengthscale, points.xy, points.occupied)
    return hm.probability, {**hm.details(), **choice.to_dict()}


def _bhm(data: TrainingData, loaded: LoadedModel, options: EvaluateOptions) -> tuple[Predictor, dict[str, Any]]:
    model = loaded.settings.model
    priors = loaded.meta["priors"]

    def fit(lengthscale: float, xy: np.ndarray, occupied: np.ndarray) -> BayesianHilbertMap:
        settings = BayesianHilbertMapSettings(
            spacing=model.hinge_spacing, lengthscale=lengthscale, cutoff=model.cutoff,
            prior_mean=float(priors["weight_mean"]), prior_var=float(priors["weight_var"]),
            iterations=options.bhm_iterations, cg_iterations=options.bhm_cg_iterations)
        return BayesianHilbertMap(settings, data.bounds).fit(xy, occupied)

    choice = _lengthscale(data, loaded, options, lambda *a: fit(*a).probability)
    points = data.points()
    bhm = fit(choice.lengthscale, points.xy, points.occupied)
    return bhm.probability, {**bhm.details(), **choice.to_dict()}


BASELINES: dict[str, Baseline] = {
    "ogm": Baseline(_ogm, False, "occupancy grid, log-odds inverse sensor model, exact ray traversal"),
    "hm": Baseline(_hm, True, "Hilbert map (Ramos & Ott 2015): fixed RBF hinges, L2 logistic regression, L-BFGS"),
    "bhm": Baseline(_bhm, True, "Bayesian Hilbert map (Senanayake & Ramos 2017): fixed RBF hinges, mean-field "
                                "Gaussian weights, Jaakkola-Jordan EM"),
}


@dataclass
class TestSet:
    protocol: str
    points: LabelledPoints
    training: list[InputFile]   # the model's training inputs (baselines and the counting grid use them)
    held: np.ndarray            # the model's held-out scan indices
    truth: GroundTruth | None = None


def _test_set(loaded: LoadedModel, logs: list[Path], ground_truth: Path | None, options: EvaluateOptions) -> TestSet:
    training = [InputFile(Path(i["path"]), i["format"], i["sha256"]) for i in loaded.meta["inputs"]]
    held = loaded.held_out_scans
    if ground_truth is not None:
        truth = load_ground_truth(ground_truth)
        try:
            xy, labels = truth.sample_points(options.ground_truth_points, options.seed, observed_only=True)
        except ValueError as exc:
            raise InputError(ground_truth, f"cannot draw test points: {exc}") from None
        points = LabelledPoints(np.zeros(len(labels)), xy[:, 0], xy[:, 1], labels)
        return TestSet("ground-truth", points, training, held, truth)
    if not logs:
        raise UsageError(None, "give the logs to evaluate on, or --ground-truth FILE")
    inputs = describe_inputs(logs)
    settings = reading_settings(loaded, options)
    if [i.sha256 for i in inputs] == [i.sha256 for i in training]:
        if held.size == 0:
            raise UsageError(loaded.path, "the model held no scans out (build with --holdout), so its own logs "
                             "cannot test it; give a separate test log or --ground-truth")
        changed = [c for c in changed_settings(loaded.settings, settings) if c[0].startswith(("input.", "ros."))]
        if changed:  # another window, topic or pose source numbers the scans differently
            raise UsageError(loaded.path, f"the held-out scans are numbered as the build read its logs; "
                                          f"{changed[0][0]} would change from {changed[0][1]!r} to {changed[0][2]!r}: "
                                          "drop the option (or evaluate on another log)")
        held_set = set(held.tolist())
        scans = (s for s in iter_scans(inputs, settings) if s.index in held_set)
        points = evaluation_points(scans, options.seed, TEST_MAX_RANGE, TEST_FREE_MARGIN)
        points = _with_point_inputs(points, inputs, held_set)
        return TestSet("held-out", points, inputs, held)
    settings = reading_settings(loaded, options, same_logs=False)
    points = evaluation_points(iter_scans(inputs, settings), options.seed, TEST_MAX_RANGE, TEST_FREE_MARGIN)
    points = _with_point_inputs(points, inputs, None)
    return TestSet("test-log", points, training, held)


def _with_point_inputs(points: LabelledPoints, inputs: list[InputFile], held: set[int] | None) -> LabelledPoints:
    """Labelled-point files are test points as they are (held-out protocol: their held-out groups)."""
    parts = [points]
    for item in inputs:
        if item.format == "csv-points":
            extra = read_points(item.path)
            if held is not None:
                extra = extra.select(np.isin(extra.scan, list(held)))
            parts.append(extra)
    return LabelledPoints.concatenate(parts)


def score(name: str, p: np.ndarray, y: np.ndarray, seconds: float | None, bins: int,
          details: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "method": name,
        "auc": metrics.roc_auc(p, y),
        "mnll": metrics.mnll(p, y),
        "accuracy": metrics.accuracy(p, y),
        "brier": metrics.brier(p, y),
        "ece": metrics.expected_calibration_error(p, y, bins),
        "reliability": metrics.reliability(p, y, bins),
        "build_seconds": seconds,
        "details": details or {},
    }


@dataclass
class Report:
    data: dict[str, Any]
    files: list[Path]


def evaluate(loaded: LoadedModel, logs: list[Path], out_dir: Path, *, ground_truth: Path | None = None,
             options: EvaluateOptions | None = None, force: bool = False, progress: Progress | None = None) -> Report:
    options = options or EvaluateOptions()
    ticker = progress.ticker("evaluate") if progress is not None else None
    stages = ["test points", "ABHM", *options.baselines, *(["map metrics"] if options.map_resolution else [])]

    def stage(name: str) -> None:
        if ticker is not None:
            ticker.update(stages.index(name), len(stages), note=name, force=True)

    try:
        return _evaluate(loaded, logs, out_dir, ground_truth, options, force, stage)
    finally:
        if ticker is not None:
            ticker.close()


def _evaluate(loaded: LoadedModel, logs: list[Path], out_dir: Path, ground_truth: Path | None,
              options: EvaluateOptions, force: bool, stage: Callable[[str], None]) -> Report:
    options.validate()
    options.check_memory(loaded)
    files = [out_dir / "report.json", out_dir / "report.md", out_dir / "roc.png"]
    for path in files:
        check_writable(path, force)
    stage("test points")
    test_set = _test_set(loaded, logs, ground_truth, options)
    protocol, test, training, held = test_set.protocol, test_set.points, test_set.training, test_set.held
    if len(test) == 0:
        raise InputError(logs[0] if logs else ground_truth, "no test points (no valid beams shorter than 40 m)")
    y = test.occupied.astype(np.int64)
    stage("ABHM")
    p, _ = predict_points(loaded.model, test.xy)
    info = loaded.meta.get("model", {})
    abhm_details = {"hinges": info.get("hinges"), "kernels_per_hinge": info.get("kernels_per_hinge"),
                    "learn_positions": info.get("learn_positions"), "learn_lengthscales": info.get("learn_lengthscales"),
                    "steps": loaded.meta["training"].get("steps"),
                    "training_points": loaded.meta["training"].get("train_samples")}
    results = [score("ABHM", p, y, loaded.meta["training"].get("seconds"), options.reliability_bins, abhm_details)]
    curves = {"ABHM": (*metrics.roc_curve(p, y)[:2], results[0]["auc"])}
    rule = options.map_rule or MapRule.from_settings(loaded.settings.map)
    rasterisers: dict[str, Callable[[RasterGrid], np.ndarray]] = {
        "ABHM": lambda grid: _model_raster(loaded, grid, rule)}
    data_for_baselines: TrainingData | None = None
    if options.baselines:
        data_for_baselines = TrainingData(training, loaded, held, options.seed)
        for name in options.baselines:
            stage(name)
            baseline = BASELINES[name]
            if baseline.needs_points:
                data_for_baselines.points()  # shared by the baselines, outside their build times
            started = time.monotonic()
            predictor, details = baseline.fit(data_for_baselines, loaded, options)
            seconds = time.monotonic() - started
            q = np.asarray(predictor(test.xy), dtype=np.float64)
            results.append(score(name.upper(), q, y, seconds, options.reliability_bins, details))
            curves[name.upper()] = (*metrics.roc_curve(q, y)[:2], results[-1]["auc"])
            rasterisers[name.upper()] = functools.partial(_baseline_raster, loaded, predictor, rule)
    data = {
        "model": str(loaded.path),
        "protocol": protocol,
        "test_points": {"count": int(len(y)), "occupied": int(y.sum()), "free": int(len(y) - y.sum())},
        "sampling": _sampling_description(protocol, options, held, logs, ground_truth),
        "metrics_definition": {
            "auc": "ROC area under curve, ties averaged (Mann-Whitney)",
            "mnll": "mean over test points of -[y log p + (1-y) log(1-p)], p clipped to [1e-6, 1-1e-6]",
            "ece": f"expected calibration error over {options.reliability_bins} equal-width bins of p",
            "brier": "mean of (p - y)^2",
            "accuracy": "fraction with (p >= 0.5) == y",
        },
        "results": results,
    }
    if data_for_baselines is not None:
        data["baselines"] = _baselines_description(options, data_for_baselines)
    if options.map_resolution is not None:
        stage("map metrics")
        data["map"] = _map_geometry(loaded, test_set, options, rasterisers, results, rule)
    with OutputSet():  # report.json, report.md and roc.png appear together
        with atomic_open(files[0]) as handle:
            json.dump(data, handle, indent=2, default=_json_default)
        with atomic_open(files[1]) as handle:
            handle.write(markdown_report(data))
        render.save_image(render.roc_image(curves), files[2])
    return Report(data, files)


def _model_raster(loaded: LoadedModel, grid: RasterGrid, rule: MapRule) -> np.ndarray:
    """The model's map on ``grid`` as predict publishes it (NaN unknown)."""
    out = np.empty(grid.shape, dtype=np.float32)
    for rows, p, _ in published_tiles(loaded.model, grid, rule, loaded.coverage):
        out[rows] = p
    return out


def _baseline_raster(loaded: LoadedModel, predictor: Predictor, rule: MapRule, grid: RasterGrid) -> np.ndarray:
    """A baseline's map on ``grid``, published through the model's observation record (the baselines
    train on the same scans; they have no variance test)."""
    p = map_evaluation.raster_from_points(predictor, grid)
    return rule.publish(p, None, loaded.coverage.fractions(grid))


def _reference_grid(loaded: LoadedModel, test_set: TestSet, raster: RasterGrid) -> tuple[CountingGrid | None, str]:
    """The counting grid of the model's training scans (its held-out scans removed), or why there is none."""
    missing = [i.path for i in test_set.training if not i.path.exists()]
    if missing:
        return None, f"training log {missing[0]} not found"
    if all(i.format == "csv-points" for i in test_set.training):
        return None, "the model's training inputs are labelled points, not scans"
    samples = loaded.settings.samples
    grid = CountingGrid(raster, CountingGridSettings(samples.max_range, samples.no_return_free_cap))
    held = set(test_set.held.tolist())
    grid.integrate(s for s in iter_scans(test_set.training, loaded.settings) if s.index not in held)
    if grid.scans_used == 0:
        return None, "no usable training scans"
    return grid, ""


def _map_geometry(loaded: LoadedModel, test_set: TestSet, options: EvaluateOptions,
                  rasterisers: dict[str, Callable[[RasterGrid], np.ndarray]], results: list[dict[str, Any]],
                  rule: MapRule) -> dict[str, Any]:
    """The ``map`` section of the report; each method's figures go to its ``results`` entry as ``map``."""
    assert options.map_resolution is not None
    raster = map_evaluation.map_raster(loaded.meta.get("data_bounds", loaded.meta["bounds"]), options.map_resolution,
                                       test_set.truth)
    section: dict[str, Any] = {
        "resolution": raster.resolution, "bounds": list(raster.bounds), "shape": list(raster.shape),
        "raster": "the model's data bounds" + (", cells aligned to the ground truth's" if test_set.truth else ""),
        "definitions": map_definitions(rule.occupied_thresh, rule.free_thresh),
        "publish": rule.describe(loaded.coverage),
    }
    too_big = map_evaluation.fits_in_memory(raster)
    if too_big:
        section["skipped"] = too_big
        return section
    grid, why = _reference_grid(loaded, test_set, raster)
    if grid is None:
        section["reference"] = {"skipped": why}
    else:
        section["reference"] = {**grid.summary(), "scans": "the model's training scans, its held-out scans removed"}
    if grid is None and test_set.truth is None:
        return section
    scorer = map_evaluation.MapScorer(raster, grid, test_set.truth, rule)
    if test_set.truth is not None:
        section["truth"] = scorer.truth_summary()
        if grid is not None:
            section["reference"].update({k: v for k, v in scorer.score(grid.probability()).items()
                                         if k in ("iou", "doors_passable", "doors")})
    for row in results:
        row["map"] = scorer.score(rasterisers[row["method"]](raster))
    return section


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value))


def _sampling_description(protocol: str, options: EvaluateOptions, held: np.ndarray, logs: list[Path],
                          ground_truth: Path | None) -> dict[str, Any]:
    if protocol == "ground-truth":
        return {"ground_truth": str(ground_truth), "points": options.ground_truth_points, "seed": options.seed,
                "where": "uniform within observed cells of the raster, natural class proportion"}
    return {
        "logs": [str(p) for p in logs],
        "held_out_scans": int(held.shape[0]) if protocol == "held-out" else None,
        "rule": f"every valid beam shorter than {TEST_MAX_RANGE:g} m and than the scan's max range (no return) "
                f"gives its endpoint (label 1) and "
                f"max(1, int(d/2)) free points uniform on [0, d - {TEST_FREE_MARGIN:g}] (label 0)",
        "seed": options.seed,
    }


def _baselines_description(options: EvaluateOptions, training: TrainingData) -> dict[str, Any]:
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


def markdown_report(data: dict[str, Any]) -> str:
    lines = [
        "# abhm evaluation report", "",
        f"- model: `{data['model']}`",
        f"- protocol: **{data['protocol']}**",
        f"- test points: {data['test_points']['count']} ({data['test_points']['occupied']} occupied, "
        f"{data['test_points']['free']} free)",
        f"- sampling: {json.dumps(data['sampling'])}", "",
        "| method | AUC | MNLL | ECE | build s | accuracy | Brier |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in data["results"]:
        secs = "" if r["build_seconds"] is None else f"{r['build_seconds']:.1f}"
        lines.append(f"| {r['method']} | {r['auc']:.4f} | {r['mnll']:.4f} | {r['ece']:.4f} | {secs} | "
                     f"{r['accuracy']:.4f} | {r['brier']:.4f} |")
    lines += ["", "## Methods", ""]
    for r in data["results"]:
        settings = ", ".join(f"{k} {_brief(v)}" for k, v in r.get("details", {}).items())
        lines.append(f"- {r['method']}: {settings}" if settings else f"- {r['method']}")
    baselines = data.get("baselines")
    if baselines:
        lines.append("")
        lines += [f"- {name.upper()}: {text}" for name, text in baselines["methods"].items()]
        lines.append(f"- build s: {baselines['build_seconds']}")
        if "training_points" in baselines:
            tp = baselines["training_points"]
            lines.append(f"- HM / BHM training points: {tp['count']} ({tp['occupied']} occupied), seed {tp['seed']}, "
                         f"prepared in {tp['seconds']:.1f} s")
    lines += _map_markdown(data)
    lines += ["", "## Reliability (predicted vs observed occupancy)", ""]
    for r in data["results"]:
        lines += [f"### {r['method']} (ECE {r['ece']:.4f})", "", "| bin | count | mean predicted | observed |",
                  "|---|---|---|---|"]
        for b in r["reliability"]:
            if b["count"]:
                lines.append(f"| {b['lo']:.1f}-{b['hi']:.1f} | {b['count']} | {b['mean_predicted']:.3f} | "
                             f"{b['observed_fraction']:.3f} |")
        lines.append("")
    lines += ["## Definitions", ""] + [f"- {k}: {v}" for k, v in data["metrics_definition"].items()] + [""]
    return "\n".join(lines)


def _map_markdown(data: dict[str, Any]) -> list[str]:
    section = data.get("map")
    if section is None:
        return []
    h, w = section["shape"]
    lines = ["", f"## Map geometry ({section['resolution']:g} m cells)", "",
             f"- raster: {w} x {h} cells over {section['raster']}, bounds "
             f"[{', '.join(f'{v:.3f}' for v in section['bounds'])}]"]
    if "skipped" in section:
        return lines + [f"- skipped: {section['skipped']}"]
    reference = section["reference"]
    if "skipped" in reference:
        lines.append(f"- no wall precision / recall: {reference['skipped']}")
    else:
        lines.append(f"- reference: counting grid of {reference['scans_used']} scans ({reference['scans']}), "
                     f"{reference['occupied_cells']} occupied cells; {reference['rule']}")
    truth = section.get("truth")
    if truth is not None:
        doors = (f"{truth['doors']} doors, {truth['doors_passable']} passable in the truth, "
                 f"{truth['doors_passable_observed']} on its observed cells (unobserved ones unknown)"
                 if truth["doors"] is not None else truth["doors_note"])
        lines.append(f"- ground truth: {truth['observed_cells']} observed cells "
                     f"({truth['occupied_observed_cells']} occupied); {doors}")
    columns = [("occupied_cells", "occupied cells"), ("wall_precision", "wall precision"),
               ("wall_recall", "wall recall"), ("area_ratio", "area ratio"), ("iou", "IoU"),
               ("doors_passable", "doors passable")]
    rows = [(r["method"], r["map"]) for r in data["results"] if "map" in r]
    if "skipped" not in reference and truth is not None:
        rows.append(("counting grid (reference)", {**reference, "wall_precision": None, "wall_recall": None,
                                                   "area_ratio": None}))
    shown = [(key, title) for key, title in columns if any(key in m for _, m in rows)]
    if not rows:
        return lines
    lines += ["", "| method | " + " | ".join(t for _, t in shown) + " |", "|---" * (len(shown) + 1) + "|"]
    for name, figures in rows:
        cells = []
        for key, _ in shown:
            value = figures.get(key)
            if value is None:
                cells.append("")
            elif key == "doors_passable":
                cells.append(f"{value} of {figures['doors']}")
            elif key == "occupied_cells":
                cells.append(str(value))
            elif key == "area_ratio":
                cells.append(f"{value:.2f}x")
            else:
                cells.append(f"{value:.4f}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += [""] + [f"- {k}: {v}" for k, v in section["definitions"].items()]
    return lines


def _brief(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list) and len(value) > 8:
        return f"[{', '.join(_brief(v) for v in value[:8])}, ...]"
    return str(value)

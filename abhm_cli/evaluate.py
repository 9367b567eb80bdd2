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

The baselines (``--baselines``) are trained by ``baselines/registry.py`` on the model's training
scans; the report is written by ``reports.py``.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli import map_evaluation, metrics, reports
from abhm_cli.atomic import claimed
from abhm_cli.baselines.registry import (BASELINES, TrainingData, baselines_description, check_memory,
                                         check_options)
from abhm_cli.config import MAX_SEED, Settings, changed_settings, resolve_settings
from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.csv_points import read_points
from abhm_cli.formats.ground_truth import GroundTruth, load_ground_truth
from abhm_cli.inputs import OWN_LOG_SETTINGS, POINTS, InputFile, describe_inputs, iter_scans
from abhm_cli.model_file import LoadedModel
from abhm_cli.predict import predict_points
from abhm_cli.progress import Progress
from abhm_cli.publish import MapRule
from abhm_cli.raster import RasterGrid
from abhm_cli.samples import evaluation_points
from abhm_cli.scan import LabelledPoints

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
        check_options(self)


def reading_settings(loaded: LoadedModel, options: EvaluateOptions, *, same_logs: bool = True) -> Settings:
    """The build's settings, with the evaluation's reading options on top. For other logs than the
    build's (``same_logs`` False) the build's time window and trajectory, which belong to its own
    logs, are left out (``inputs.OWN_LOG_SETTINGS``)."""
    base = loaded.settings
    overrides = {k: v for k, v in options.ros_overrides.items() if v is not None}
    if same_logs:
        return resolve_settings(None, overrides, environ={}, base=base.to_dict()) if overrides else base
    data = base.to_dict()
    for dotted in OWN_LOG_SETTINGS:
        section, key = dotted.split(".")
        data[section][key] = None
    return resolve_settings(None, overrides, environ={}, base=data)


@dataclass
class TestSet:
    protocol: str
    points: LabelledPoints
    training: list[InputFile]   # the model's training inputs (baselines and the counting grid use them)
    held: np.ndarray            # the model's held-out scan indices
    truth: GroundTruth | None = None


def _test_set(loaded: LoadedModel, logs: list[Path], ground_truth: Path | None, options: EvaluateOptions) -> TestSet:
    training = [InputFile(Path(i.path), i.format, i.sha256) for i in loaded.meta.inputs]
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
        if item.format == POINTS:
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
    check_memory(options, loaded)
    files = reports.report_paths(out_dir)
    with claimed(files, force, "evaluate", label=out_dir):
        return _scored(loaded, logs, files, ground_truth, options, stage)


def _scored(loaded: LoadedModel, logs: list[Path], files: list[Path], ground_truth: Path | None,
            options: EvaluateOptions, stage: Callable[[str], None]) -> Report:
    stage("test points")
    test_set = _test_set(loaded, logs, ground_truth, options)
    protocol, test, training, held = test_set.protocol, test_set.points, test_set.training, test_set.held
    if len(test) == 0:
        raise InputError(logs[0] if logs else ground_truth, "no test points (no valid beams shorter than 40 m)")
    y = test.occupied.astype(np.int64)
    stage("ABHM")
    p, _ = predict_points(loaded.model, test.xy)
    info, run = loaded.meta.model, loaded.meta.training
    abhm_details = {"hinges": info.hinges, "kernels_per_hinge": info.kernels_per_hinge,
                    "learn_positions": info.learn_positions, "learn_lengthscales": info.learn_lengthscales,
                    "steps": run.steps, "training_points": run.train_samples}
    results = [score("ABHM", p, y, run.seconds, options.reliability_bins, abhm_details)]
    curves = {"ABHM": (*metrics.roc_curve(p, y)[:2], results[0]["auc"])}
    rule = options.map_rule or MapRule.from_settings(loaded.settings.map)
    rasterisers: dict[str, Callable[[RasterGrid], np.ndarray]] = {
        "ABHM": lambda grid: map_evaluation.model_raster(loaded, grid, rule)}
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
            rasterisers[name.upper()] = functools.partial(map_evaluation.baseline_raster, loaded, predictor, rule)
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
        data["baselines"] = baselines_description(options, data_for_baselines)
    if options.map_resolution is not None:
        stage("map metrics")
        data["map"] = map_evaluation.map_geometry(loaded, training, held, test_set.truth, options.map_resolution,
                                                  rasterisers, results, rule)
    reports.write_report(files, data, curves)
    return Report(data, files)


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

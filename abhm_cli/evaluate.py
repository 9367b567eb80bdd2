"""Score a model (and baselines trained on the same scans) on held-out points: AUC, MNLL, calibration.

Protocols (written into every report):
- ``held-out``: the logs are the model's own training inputs; test points come from the scans the
  build held out (``--holdout``), by the Ramos & Ott rule (samples.evaluation_points).
- ``test-log``: any other log; every scan of it gives test points by the same rule.
- ``ground-truth``: a simulator ground-truth raster; points drawn uniformly in observed cells.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from abhm_cli import metrics, render
from abhm_cli.atomic import atomic_open, check_writable
from abhm_cli.baselines.ogm import OccupancyGrid, OccupancyGridSettings
from abhm_cli.config import Settings, resolve_settings
from abhm_cli.errors import InputError, UsageError
from abhm_cli.formats.csv_points import read_points
from abhm_cli.formats.ground_truth import load_ground_truth
from abhm_cli.pipeline import InputFile, LoadedModel, describe_inputs, iter_scans
from abhm_cli.predict import predict_points
from abhm_cli.samples import evaluation_points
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
    # ROS reading options for the test logs (dotted "ros.*" settings); default: the build's.
    ros_overrides: dict[str, Any] = field(default_factory=dict)


def reading_settings(loaded: LoadedModel, options: EvaluateOptions) -> Settings:
    """The build's settings, with the evaluation's ROS options on top."""
    base = loaded.settings
    overrides = {k: v for k, v in options.ros_overrides.items() if v is not None}
    return resolve_settings(None, overrides, environ={}, base=base.to_dict()) if overrides else base


@dataclass
class MethodResult:
    name: str
    probabilities: np.ndarray
    build_seconds: float | None
    details: dict[str, Any] = field(default_factory=dict)


# A baseline is trained on the training scans and returns a probability function over points.
Baseline = Callable[[Callable[[], Iterator[Scan]], tuple[float, float, float, float], LoadedModel, EvaluateOptions],
                    Callable[[np.ndarray], np.ndarray]]


def _ogm(train_scans: Callable[[], Iterator[Scan]], bounds: tuple[float, float, float, float], loaded: LoadedModel,
         options: EvaluateOptions) -> Callable[[np.ndarray], np.ndarray]:
    s = loaded.settings.samples
    grid = OccupancyGrid(OccupancyGridSettings(resolution=options.ogm_resolution, max_range=s.max_range,
                                               no_return_free_cap=s.no_return_free_cap), bounds)
    grid.integrate(train_scans())
    return grid.probability


BASELINES: dict[str, Baseline] = {"ogm": _ogm}


def _test_set(loaded: LoadedModel, logs: list[Path], ground_truth: Path | None,
              options: EvaluateOptions) -> tuple[str, LabelledPoints, list[InputFile], np.ndarray]:
    """(protocol, test points, training inputs for baselines, held-out scan indices)."""
    training = [InputFile(Path(i["path"]), i["format"], i["sha256"]) for i in loaded.meta["inputs"]]
    held = loaded.held_out_scans
    if ground_truth is not None:
        truth = load_ground_truth(ground_truth)
        try:
            xy, labels = truth.sample_points(options.ground_truth_points, options.seed, observed_only=True)
        except ValueError as exc:
            raise InputError(ground_truth, f"cannot draw test points: {exc}") from None
        return "ground-truth", LabelledPoints(np.zeros(len(labels)), xy[:, 0], xy[:, 1], labels), training, held
    if not logs:
        raise UsageError(None, "give the logs to evaluate on, or --ground-truth FILE")
    inputs = describe_inputs(logs)
    settings = reading_settings(loaded, options)
    if [i.sha256 for i in inputs] == [i.sha256 for i in training]:
        if held.size == 0:
            raise UsageError(loaded.path, "the model held no scans out (build with --holdout), so its own logs "
                             "cannot test it; give a separate test log or --ground-truth")
        held_set = set(held.tolist())
        scans = (s for s in iter_scans(inputs, settings) if s.index in held_set)
        points = evaluation_points(scans, options.seed, TEST_MAX_RANGE, TEST_FREE_MARGIN)
        points = _with_point_inputs(points, inputs, held_set)
        return "held-out", points, inputs, held
    points = evaluation_points(iter_scans(inputs, settings), options.seed, TEST_MAX_RANGE, TEST_FREE_MARGIN)
    points = _with_point_inputs(points, inputs, None)
    return "test-log", points, training, held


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


def _training_scans(inputs: list[InputFile], loaded: LoadedModel, held: np.ndarray) -> Callable[[], Iterator[Scan]]:
    for item in inputs:
        if not item.path.exists():
            raise InputError(item.path, "training log of this model not found (baselines train on it)")
    held_set = set(held.tolist())
    settings = loaded.settings
    return lambda: (s for s in iter_scans(inputs, settings) if s.index not in held_set)


def score(name: str, p: np.ndarray, y: np.ndarray, seconds: float | None, bins: int) -> dict[str, Any]:
    return {
        "method": name,
        "auc": metrics.roc_auc(p, y),
        "mnll": metrics.mnll(p, y),
        "accuracy": metrics.accuracy(p, y),
        "brier": metrics.brier(p, y),
        "ece": metrics.expected_calibration_error(p, y, bins),
        "reliability": metrics.reliability(p, y, bins),
        "build_seconds": seconds,
    }


@dataclass
class Report:
    data: dict[str, Any]
    files: list[Path]


def evaluate(loaded: LoadedModel, logs: list[Path], out_dir: Path, *, ground_truth: Path | None = None,
             options: EvaluateOptions | None = None, force: bool = False) -> Report:
    options = options or EvaluateOptions()
    unknown = [b for b in options.baselines if b not in BASELINES]
    if unknown:
        raise UsageError(None, f"unknown baseline {unknown[0]!r}; choose from {', '.join(BASELINES)}")
    files = [out_dir / "report.json", out_dir / "report.md", out_dir / "roc.png"]
    for path in files:
        check_writable(path, force)
    protocol, test, training, held = _test_set(loaded, logs, ground_truth, options)
    if len(test) == 0:
        raise InputError(logs[0] if logs else ground_truth, "no test points (no valid beams shorter than 40 m)")
    y = test.occupied.astype(np.int64)
    p, _ = predict_points(loaded.model, test.xy)
    results = [score("ABHM", p, y, loaded.meta["training"].get("seconds"), options.reliability_bins)]
    curves = {"ABHM": (*metrics.roc_curve(p, y)[:2], results[0]["auc"])}
    if options.baselines:
        train_scans = _training_scans(training, loaded, held)
        bounds = tuple(loaded.meta["bounds"])
        for name in options.baselines:
            started = time.monotonic()
            predictor = BASELINES[name](train_scans, bounds, loaded, options)  # type: ignore[arg-type]
            seconds = time.monotonic() - started
            q = np.asarray(predictor(test.xy), dtype=np.float64)
            results.append(score(name.upper(), q, y, seconds, options.reliability_bins))
            curves[name.upper()] = (*metrics.roc_curve(q, y)[:2], results[-1]["auc"])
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
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_open(files[0]) as handle:
        json.dump(data, handle, indent=2, default=_json_default)
    with atomic_open(files[1]) as handle:
        handle.write(markdown_report(data))
    render.save_image(render.roc_image(curves), files[2])
    return Report(data, files)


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
        "rule": f"every valid beam shorter than {TEST_MAX_RANGE:g} m gives its endpoint (label 1) and "
                f"max(1, int(d/2)) free points uniform on [0, d - {TEST_FREE_MARGIN:g}] (label 0)",
        "seed": options.seed,
    }


def markdown_report(data: dict[str, Any]) -> str:
    lines = [
        "# abhm evaluation report", "",
        f"- model: `{data['model']}`",
        f"- protocol: **{data['protocol']}**",
        f"- test points: {data['test_points']['count']} ({data['test_points']['occupied']} occupied, "
        f"{data['test_points']['free']} free)",
        f"- sampling: {json.dumps(data['sampling'])}", "",
        "| method | AUC | MNLL | accuracy | Brier | ECE | build s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in data["results"]:
        secs = "" if r["build_seconds"] is None else f"{r['build_seconds']:.1f}"
        lines.append(f"| {r['method']} | {r['auc']:.4f} | {r['mnll']:.4f} | {r['accuracy']:.4f} | "
                     f"{r['brier']:.4f} | {r['ece']:.4f} | {secs} |")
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

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.config import resolve_settings
from abhm_cli.errors import UsageError
from abhm_cli.evaluate import EvaluateOptions, evaluate
from abhm_cli.reports import markdown_report
from abhm_cli.model_file import open_model
from abhm_cli.pipeline import build, simulate_log
from abhm_cli.simulate import SimulationSettings


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("eval")
    train = root / "train.csv"
    other = root / "other.log"
    simulate_log(train, SimulationSettings(width=10, height=7, scans=50, seed=2))
    simulate_log(other, SimulationSettings(width=10, height=7, scans=20, seed=2, range_noise=0.02))
    return train, other


def make(logs: tuple[Path, Path], out: Path, holdout: str, **flags: object) -> Path:
    settings = resolve_settings(None, {"train.iterations": 30, "train.batch_size": 512, "model.hinge_spacing": 0.8,
                                       "holdout.spec": holdout, **flags}, environ={})
    return build([logs[0]], out, settings).model_path


def test_protocols_follow_the_arguments(logs, tmp_path) -> None:
    model = open_model(make(logs, tmp_path / "m", "blocks:0.2:10"))
    held = evaluate(model, [logs[0]], tmp_path / "r1", options=EvaluateOptions(baselines=["ogm"]))
    assert held.data["protocol"] == "held-out" and held.data["sampling"]["held_out_scans"] == 10
    other = evaluate(model, [logs[1]], tmp_path / "r2")
    assert other.data["protocol"] == "test-log" and other.data["sampling"]["held_out_scans"] is None
    truth = logs[0].with_name("train_truth.npz")
    gt = evaluate(model, [], tmp_path / "r3", ground_truth=truth, options=EvaluateOptions(ground_truth_points=5000))
    assert gt.data["protocol"] == "ground-truth" and gt.data["test_points"]["count"] == 5000
    report = json.loads((tmp_path / "r1" / "report.json").read_text())
    assert [r["method"] for r in report["results"]] == ["ABHM", "OGM"]
    bins = report["results"][0]["reliability"]
    assert sum(b["count"] for b in bins) == report["test_points"]["count"]
    assert "MNLL" in markdown_report(report) and "Reliability" in markdown_report(report)


def test_held_out_points_come_from_held_out_scans_only(logs, tmp_path) -> None:
    model = open_model(make(logs, tmp_path / "m", "blocks:0.2:10"))
    a = evaluate(model, [logs[0]], tmp_path / "a", options=EvaluateOptions(seed=5))
    b = evaluate(model, [logs[0]], tmp_path / "b", options=EvaluateOptions(seed=5))
    assert a.data["results"][0]["auc"] == b.data["results"][0]["auc"]  # seeded
    # 10 held-out scans of 181 beams: at most 10 * 181 endpoints
    assert 0 < a.data["test_points"]["occupied"] <= 10 * 181


def test_own_log_without_holdout_is_a_usage_error(logs, tmp_path) -> None:
    model = open_model(make(logs, tmp_path / "m", "none"))
    with pytest.raises(UsageError, match="held no scans out"):
        evaluate(model, [logs[0]], tmp_path / "r")
    with pytest.raises(UsageError, match="unknown baseline"):
        evaluate(model, [logs[1]], tmp_path / "r", options=EvaluateOptions(baselines=["gp"]))
    assert not (tmp_path / "r").exists()


def test_multiple_logs_are_read_in_order(logs, tmp_path) -> None:
    settings = resolve_settings(None, {"train.iterations": 5, "train.batch_size": 256, "model.hinge_spacing": 1.0},
                                environ={})
    result = build([logs[0], logs[1]], tmp_path / "m", settings)
    assert result.sample_stats.scans_read == 70
    meta = open_model(result.model_path).meta
    assert [i.name for i in meta.inputs] == ["train.csv", "other.log"]
    assert [i.format for i in meta.inputs] == ["csv-scans", "carmen"]
    assert meta.training.final_elbo_per_point is not None and np.isfinite(meta.training.final_elbo_per_point)


# ------------------------------------------------------------------------------ map geometry


def test_held_out_report_has_wall_figures_against_the_training_scans(logs, tmp_path) -> None:
    from abhm_cli.baselines.counting_grid import CountingGrid
    from abhm_cli.map_metrics import wall_scores
    from abhm_cli.inputs import describe_inputs, iter_scans
    from abhm_cli.predict import raster_tiles
    from abhm_cli.raster import RasterGrid

    # a 30-step model's walls stay below the default occupied_thresh (0.95): a lower one gives the map walls
    model = open_model(make(logs, tmp_path / "m", "blocks:0.2:10", **{"map.occupied_thresh": 0.7}))
    report = evaluate(model, [logs[0]], tmp_path / "r", options=EvaluateOptions(baselines=["ogm"])).data
    section = report["map"]
    assert section["resolution"] == 0.05 and section["bounds"] == list(model.meta.raster_bounds)
    assert section["reference"]["scans_used"] == 40 and section["reference"]["occupied_cells"] > 100
    for row in report["results"]:
        figures = row["map"]
        assert set(figures) == {"occupied_cells", "free_cells", "unknown_cells", "wall_precision", "wall_recall",
                                "area_ratio"}
        assert 0 <= figures["wall_precision"] <= 1 and 0 <= figures["wall_recall"] <= 1
        assert figures["area_ratio"] == figures["occupied_cells"] / section["reference"]["occupied_cells"]
    # the same figures from the parts: the model's raster and the counting grid of its training scans
    raster = RasterGrid(model.meta.raster_bounds, 0.05)
    from abhm_cli.predict import published_tiles
    from abhm_cli.publish import MapRule

    rule = MapRule.from_settings(model.settings.map)
    published = np.vstack([tile for _, tile, _ in published_tiles(model.model, raster, rule, model.coverage)])
    held = set(model.held_out_scans.tolist())
    grid = CountingGrid(raster).integrate(s for s in iter_scans(describe_inputs([logs[0]]), model.settings)
                                          if s.index not in held)
    scores = wall_scores(rule.classes(published)[1], grid.occupied())   # the map as published
    assert (scores.precision, scores.recall, scores.map_cells) == tuple(
        report["results"][0]["map"][k] for k in ("wall_precision", "wall_recall", "occupied_cells"))
    text = (tmp_path / "r" / "report.md").read_text()
    assert "## Map geometry (0.05 m cells)" in text and "| ABHM | " in text and "wall precision" in text


def test_ground_truth_report_has_iou_and_doors(logs, tmp_path) -> None:
    from abhm_cli.formats.ground_truth import load_ground_truth

    model = open_model(make(logs, tmp_path / "m", "blocks:0.2:10", **{"map.occupied_thresh": 0.7}))  # as above
    truth_path = logs[0].with_name("train_truth.npz")
    truth = load_ground_truth(truth_path)
    report = evaluate(model, [], tmp_path / "r", ground_truth=truth_path,
                      options=EvaluateOptions(ground_truth_points=5000, baselines=["ogm"])).data
    section = report["map"]
    x0, y0 = section["bounds"][:2]
    assert abs(x0 / 0.05 - round(x0 / 0.05)) < 1e-6 and abs(y0 / 0.05 - round(y0 / 0.05)) < 1e-6   # truth's cells
    assert section["truth"]["doors"] == len(truth.doors) > 0
    assert section["truth"]["doors_passable"] == len(truth.doors)
    assert 0 < section["truth"]["doors_passable_observed"] <= len(truth.doors)
    assert {"iou", "doors"} <= set(section["reference"])
    for row in report["results"]:
        figures = row["map"]
        assert 0 < figures["iou"] <= 1 and figures["doors"] == len(truth.doors)
        assert 0 <= figures["doors_passable"] <= len(truth.doors)
        assert "wall_precision" in figures
    text = (tmp_path / "r" / "report.md").read_text()
    assert "IoU" in text and "doors passable" in text and "counting grid (reference)" in text


def test_map_figures_where_the_inputs_allow(logs, tmp_path, monkeypatch) -> None:
    import shutil

    copy = tmp_path / "copy.csv"
    shutil.copy(logs[0], copy)
    settings = resolve_settings(None, {"train.iterations": 20, "train.batch_size": 512, "model.hinge_spacing": 0.8},
                                environ={})
    model = open_model(build([copy], tmp_path / "m", settings).model_path)
    copy.unlink()                                  # the training log is gone: no counting grid
    report = evaluate(model, [logs[1]], tmp_path / "r").data
    assert report["map"]["reference"] == {"skipped": f"training log {copy} not found"}
    assert "map" not in report["results"][0]
    assert "no wall precision / recall" in (tmp_path / "r" / "report.md").read_text()
    off = evaluate(model, [logs[1]], tmp_path / "r2", options=EvaluateOptions(map_resolution=None)).data
    assert "map" not in off
    monkeypatch.setenv("ABHM_MEMORY_LIMIT", "1M")
    small = evaluate(model, [logs[1]], tmp_path / "r3").data
    assert "would need" in small["map"]["skipped"]
    with pytest.raises(UsageError, match="map-resolution"):
        evaluate(model, [logs[1]], tmp_path / "r4", options=EvaluateOptions(map_resolution=-1.0))

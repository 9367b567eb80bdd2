from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.config import resolve_settings
from abhm_cli.errors import UsageError
from abhm_cli.evaluate import EvaluateOptions, evaluate, markdown_report
from abhm_cli.pipeline import build, open_model, simulate_log
from abhm_cli.simulate import SimulationSettings


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("eval")
    train = root / "train.csv"
    other = root / "other.log"
    simulate_log(train, SimulationSettings(width=10, height=7, scans=50, seed=2))
    simulate_log(other, SimulationSettings(width=10, height=7, scans=20, seed=2, range_noise=0.02))
    return train, other


def make(logs: tuple[Path, Path], out: Path, holdout: str) -> Path:
    settings = resolve_settings(None, {"train.iterations": 30, "train.batch_size": 512, "model.hinge_spacing": 0.8,
                                       "holdout.spec": holdout}, environ={})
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
    assert [i["name"] for i in meta["inputs"]] == ["train.csv", "other.log"]
    assert [i["format"] for i in meta["inputs"]] == ["csv-scans", "carmen"]
    assert np.isfinite(meta["training"]["final_elbo_per_point"])

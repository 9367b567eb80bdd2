from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from abhm_cli.cli import main

FAST = ["--iterations", "40", "--hinge-spacing", "0.8", "--batch-size", "512"]


def invoke(*args: str, env: dict[str, str] | None = None):
    return CliRunner().invoke(main, [str(a) for a in args], env=env, catch_exceptions=False)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world") / "world.log"
    result = invoke("simulate", "-o", out, "--width", "12", "--height", "8", "--scans", "60", "--seed", "1")
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def built(world: Path, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("built") / "map"
    result = invoke("build", world, "-o", out, *FAST, "--holdout", "blocks:0.2:10", "--seed", "3")
    assert result.exit_code == 0, result.output
    return out


def test_simulate_writes_log_and_ground_truth(world: Path) -> None:
    assert world.exists() and world.with_name("world_truth.npz").exists()
    assert sum(line.startswith("ROBOTLASER1 ") for line in world.read_text().splitlines()) == 60


def test_build_writes_model_config_and_elbo(built: Path, world: Path) -> None:
    for name in ("model.npz", "config.yaml", "elbo.csv", "checkpoint.npz"):
        assert (built / name).exists(), name
    with np.load(built / "model.npz", allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
        assert data["held_out_scans"].size == 10  # round(0.2 * 60 / 10) = 1 block of 10
        assert data["position_mean"].shape[1] == 2
    assert meta["schema_version"] == 2 and meta["seed"] == 3 and meta["frame_id"] == "map"
    assert meta["inputs"][0]["name"] == "world.log" and len(meta["inputs"][0]["sha256"]) == 64
    assert meta["training"]["steps"] == 40 and meta["holdout"]["spec"] == "blocks:0.2:10"
    assert meta["settings"]["model"]["hinge_spacing"] == 0.8
    assert (built / "elbo.csv").read_text().startswith("step,elbo_per_point")


def test_settings_precedence_defaults_yaml_environment_flags(world: Path, tmp_path: Path) -> None:
    config = tmp_path / "c.yaml"
    config.write_text("train:\n  iterations: 7\n  batch_size: 128\nmodel:\n  hinge_spacing: 0.9\n  cutoff: 2.5\n")
    env = {"ABHM_TRAIN_ITERATIONS": "5", "ABHM_MODEL_HINGE_SPACING": "1.1"}
    result = invoke("build", world, "-o", tmp_path / "m", "--config", config, "--iterations", "3", env=env)
    assert result.exit_code == 0, result.output
    effective = yaml.safe_load((tmp_path / "m" / "config.yaml").read_text())
    assert effective["train"]["iterations"] == 3          # flag beats environment
    assert effective["model"]["hinge_spacing"] == 1.1     # environment beats YAML
    assert effective["train"]["batch_size"] == 128        # YAML beats default
    assert effective["model"]["cutoff"] == 2.5
    assert effective["samples"]["max_range"] == 40.0      # default


def test_resume_continues_from_the_checkpoint(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "m"
    assert invoke("build", world, "-o", out, "--iterations", "10", "--hinge-spacing", "0.8", "--batch-size", "512").exit_code == 0
    result = invoke("build", world, "-o", out, "--iterations", "20", "--resume")
    assert result.exit_code == 0, result.output
    assert "resumed from step 10" in result.output
    with np.load(out / "model.npz", allow_pickle=False) as data:
        meta = json.loads(str(data["meta"]))
    assert meta["training"]["steps"] == 20 and meta["training"]["resumed_from"] == 10
    assert meta["settings"]["model"]["hinge_spacing"] == 0.8  # the stored settings carry over


def test_predict_raster_outputs(built: Path, tmp_path: Path) -> None:
    prefix = tmp_path / "out" / "map"
    result = invoke("predict", built / "model.npz", "-o", prefix, "--resolution", "0.25", "--bounds", "0,0,5,4")
    assert result.exit_code == 0, result.output
    occupancy = np.load(tmp_path / "out" / "map_occupancy.npy")
    variance = np.load(tmp_path / "out" / "map_variance.npy")
    assert occupancy.shape == variance.shape == (16, 20) and occupancy.dtype == np.float32
    known = ~np.isnan(occupancy)            # NaN: unknown (no training beam observed the cell)
    assert known.any() and np.all((occupancy[known] >= 0) & (occupancy[known] <= 1)) and np.all(variance >= 0)
    nav2 = yaml.safe_load((tmp_path / "out" / "map_nav2.yaml").read_text())
    assert nav2["resolution"] == 0.25 and nav2["origin"][:2] == [0.0, 0.0] and nav2["free_thresh"] <= 0.196
    for name in ("map.png", "map_colour.png", "map_variance.png", "map_hinges.png", "map_nav2.pgm"):
        assert (tmp_path / "out" / name).stat().st_size > 0, name
    again = invoke("predict", built / "model.npz", "-o", prefix, "--resolution", "0.25")
    assert again.exit_code == 2 and "already exists" in again.output


def test_predict_points_keeps_order(built: Path, tmp_path: Path) -> None:
    query = tmp_path / "q.csv"
    query.write_text("x,y\n1.0,1.0\n-50,-50\n2.5,3.0\n")
    out = tmp_path / "p.csv"
    assert invoke("predict", built / "model.npz", "--points", query, "-o", out).exit_code == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "x,y,occupancy,variance,known" and len(lines) == 4
    assert [[float(v) for v in ln.split(",")[:2]] for ln in lines[1:]] == [[1, 1], [-50, -50], [2.5, 3]]
    assert lines[2].split(",")[2] == "nan" and lines[2].endswith(",0")   # nobody looked at (-50, -50)


def test_evaluate_held_out_and_ground_truth(built: Path, world: Path, tmp_path: Path) -> None:
    result = invoke("evaluate", built / "model.npz", world, "-o", tmp_path / "held", "--baselines", "ogm")
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "held" / "report.json").read_text())
    assert report["protocol"] == "held-out" and [r["method"] for r in report["results"]] == ["ABHM", "OGM"]
    assert 0.5 < report["results"][0]["auc"] <= 1.0
    assert (tmp_path / "held" / "roc.png").exists() and "| ABHM |" in (tmp_path / "held" / "report.md").read_text()
    truth = world.with_name("world_truth.npz")
    result = invoke("evaluate", built / "model.npz", "--ground-truth", truth, "-o", tmp_path / "gt")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "gt" / "report.json").read_text())["protocol"] == "ground-truth"
    assert "ABHM map at 0.05 m: " in result.output and "IoU" in result.output and "doors passable" in result.output


def test_evaluate_map_options(built: Path, world: Path, tmp_path: Path) -> None:
    result = invoke("evaluate", built / "model.npz", world, "-o", tmp_path / "a", "--map-resolution", "0.1")
    assert result.exit_code == 0, result.output
    assert "ABHM map at 0.1 m: " in result.output and "wall precision" in result.output
    assert json.loads((tmp_path / "a" / "report.json").read_text())["map"]["resolution"] == 0.1
    result = invoke("evaluate", built / "model.npz", world, "-o", tmp_path / "b", "--no-map-metrics")
    assert result.exit_code == 0 and " map at " not in result.output
    assert "map" not in json.loads((tmp_path / "b" / "report.json").read_text())
    bad = invoke("evaluate", built / "model.npz", world, "-o", tmp_path / "c", "--map-resolution", "0")
    assert bad.exit_code == 2 and "Error: --map-resolution: must be a finite number of metres > 0" in bad.output


def test_evaluate_with_every_baseline(built: Path, world: Path, tmp_path: Path) -> None:
    result = invoke("evaluate", built / "model.npz", world, "-o", tmp_path / "all", "--baselines", "ogm,hm,bhm")
    assert result.exit_code == 0, result.output
    report = json.loads((tmp_path / "all" / "report.json").read_text())
    assert [r["method"] for r in report["results"]] == ["ABHM", "OGM", "HM", "BHM"]
    for r in report["results"]:
        assert 0.5 < r["auc"] <= 1.0 and np.isfinite(r["mnll"]) and r["build_seconds"] is not None
    hm, bhm = report["results"][2]["details"], report["results"][3]["details"]
    assert hm["spacing"] == bhm["spacing"] == 0.8 and hm["hinges"] == bhm["hinges"]
    assert hm["lengthscale"] in (0.4, 0.56, 0.8) and set(bhm["validation_mnll"]) == {"0.4", "0.56", "0.8"}
    assert hm["training_points"] == report["baselines"]["training_points"]["count"]
    text = (tmp_path / "all" / "report.md").read_text()
    assert "| HM |" in text and "| BHM |" in text and "| method | AUC | MNLL | ECE | build s |" in text
    fixed = invoke("evaluate", built / "model.npz", world, "-o", tmp_path / "fixed", "--baselines", "bhm",
                   "--baseline-lengthscale", "0.6")
    assert fixed.exit_code == 0, fixed.output
    details = json.loads((tmp_path / "fixed" / "report.json").read_text())["results"][1]["details"]
    assert details["lengthscale"] == 0.6 and details["lengthscale_rule"] == "--baseline-lengthscale"
    bad = invoke("evaluate", built / "model.npz", world, "-o", tmp_path / "bad", "--baselines", "hm",
                 "--baseline-lengthscale", "-1")
    assert bad.exit_code == 2 and "lengthscale" in bad.output and not (tmp_path / "bad").exists()


def test_samples_command(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "s.csv"
    result = invoke("samples", world, "-o", out, "--free-per-metre", "0.5")
    assert result.exit_code == 0, result.output
    assert out.read_text().splitlines()[0] == "t,x,y,occupied"
    assert "scans read 60" in result.output


def test_labelled_points_csv_is_an_input(world: Path, tmp_path: Path) -> None:
    points = tmp_path / "s.csv"
    assert invoke("samples", world, "-o", points).exit_code == 0
    result = invoke("build", points, "-o", tmp_path / "m", *FAST)
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize(
    "content,message",
    [
        (None, "no such file"),
        ("hello world\n", "unknown format"),
        ("FLASER 3 1.0 2.0\n", "line 1"),
        ("ROBOTLASER1 0 -1.5 3.1 1.57 80 0.1 0 3 nan nan nan 0 0 0 0 0 0 0 0 0 0 0 0 1.0 h 1.0\n", "no usable scans"),
    ],
)
def test_bad_input_is_one_line_exit_3_and_leaves_nothing(tmp_path: Path, content: str | None, message: str) -> None:
    log = tmp_path / "bad.log"
    if content is not None:
        log.write_text(content)
    out = tmp_path / "out"
    result = invoke("build", log, "-o", out, *FAST)
    assert result.exit_code == 3, result.output
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert lines[-1].startswith(f"Error: {log}: ") and message in lines[-1]
    assert "Traceback" not in result.output
    assert not out.exists()


def test_corrupt_model_is_bad_input(tmp_path: Path) -> None:
    model = tmp_path / "model.npz"
    model.write_bytes(b"not a zip")
    result = invoke("predict", model, "-o", tmp_path / "m")
    assert result.exit_code == 3 and result.output.startswith(f"Error: {model}: ")


def test_usage_errors_exit_2(world: Path, tmp_path: Path, built: Path) -> None:
    assert invoke("build", world, "-o", tmp_path / "m", "--holdout", "bogus").exit_code == 2
    assert invoke("build", world).exit_code == 2  # -o missing
    result = invoke("build", world, "-o", built, *FAST)
    assert result.exit_code == 2 and "not empty" in result.output


def test_real_subprocess_console_entry(world: Path, tmp_path: Path) -> None:
    version = subprocess.run([sys.executable, "-m", "abhm_cli", "--version"], capture_output=True, text=True)
    assert version.returncode == 0 and "abhm" in version.stdout
    missing = tmp_path / "missing.log"
    failed = subprocess.run([sys.executable, "-m", "abhm_cli", "build", str(missing), "-o", str(tmp_path / "o")],
                            capture_output=True, text=True)
    assert failed.returncode == 3
    assert failed.stderr.strip() == f"Error: {missing}: no such file"

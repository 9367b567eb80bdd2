from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial import cKDTree

from abhm_cli.cli import main
from abhm_cli.formats.csv_points import read_points

CONTAINERS = {"ros1": "ros1.bag", "ros2-sqlite3": "ros2_db3", "ros2-mcap": "ros2_mcap", "mcap": "bare.mcap",
              "mcap-ros1": "bare_ros1.mcap"}


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("ros")
    out = {}
    for container, name in CONTAINERS.items():
        path = root / name
        result = invoke("simulate", "-o", path, "--format", container, "--scans", "30", "--width", "10",
                        "--height", "7", "--seed", "4")
        assert result.exit_code == 0, result.output
        out[container] = path
    result = invoke("simulate", "-o", root / "reference.csv", "--scans", "30", "--width", "10", "--height", "7",
                    "--seed", "4")
    assert result.exit_code == 0, result.output
    out["csv"] = root / "reference.csv"
    return out


def hits(path: Path, tmp_path: Path, *extra) -> np.ndarray:
    out = tmp_path / f"{path.name}.samples.csv"
    result = invoke("samples", path, "-o", out, *extra)
    assert result.exit_code == 0, result.output
    points = read_points(out)
    return points.select(points.occupied == 1).xy


def test_every_container_gives_the_same_samples_as_the_csv(logs, tmp_path) -> None:
    reference = hits(logs["csv"], tmp_path)
    assert reference.shape[0] > 1000
    for container in CONTAINERS:
        # the laser sits 0.2 m ahead of base_link in the ROS logs: poses come through tf
        other = hits(logs[container], tmp_path)
        assert other.shape == reference.shape, container
        distance, twin = cKDTree(other).query(reference)
        assert distance.max() < 1e-4 and np.unique(twin).size == reference.shape[0], container


def test_build_and_evaluate_a_bag(logs, tmp_path) -> None:
    out = tmp_path / "m"
    result = invoke("build", logs["ros1"], "-o", out, "--iterations", "20", "--batch-size", "256",
                    "--hinge-spacing", "1.0", "--holdout", "blocks:0.2:6")
    assert result.exit_code == 0, result.output
    assert "read: /scan: 30 scan messages, 30 used" in result.output
    meta = json.loads(str(np.load(out / "model.npz", allow_pickle=False)["meta"]))
    assert meta["inputs"][0]["format"] == "ros" and meta["settings"]["ros"]["typestore"] == "ros2_humble"
    result = invoke("evaluate", out / "model.npz", logs["ros1"], "-o", tmp_path / "r", "--baselines", "ogm")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "r" / "report.json").read_text())["protocol"] == "held-out"


def test_pointcloud2_slice(tmp_path) -> None:
    log = tmp_path / "cloud.mcap"
    assert invoke("simulate", "-o", log, "--message", "pointcloud2", "--scans", "10", "--width", "8",
                  "--height", "6").exit_code == 0
    out = tmp_path / "s.csv"
    result = invoke("samples", log, "-o", out)
    assert result.exit_code == 0, result.output
    assert read_points(out).occupied.sum() > 100


def test_inspect_text_and_json(logs, tmp_path) -> None:
    result = invoke("inspect", logs["ros2-mcap"])
    assert result.exit_code == 0, result.output
    assert "/scan" in result.output and "odom" in result.output
    result = invoke("inspect", logs["mcap"], logs["csv"], "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["ros"]["scan_topic"] == "/scan"
    assert report["files"][0]["scans"] == 30 and report["files"][0]["format"] == "csv-scans"


def test_bad_ros_inputs_exit_3(tmp_path) -> None:
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    result = invoke("build", empty, "-o", tmp_path / "m")
    assert result.exit_code == 3 and result.output.strip().splitlines()[-1].startswith(f"Error: {empty}")
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 10)
    result = invoke("samples", garbage, "-o", tmp_path / "s.csv")
    assert result.exit_code == 3, result.output
    assert not (tmp_path / "m").exists() and not (tmp_path / "s.csv").exists()


def test_wrong_scan_topic_lists_candidates(logs, tmp_path) -> None:
    result = invoke("samples", logs["ros1"], "-o", tmp_path / "s.csv", "--scan-topic", "/odom")
    assert result.exit_code == 3
    assert "/scan" in result.output


def test_ros_flags_are_the_ros_settings() -> None:
    """Every RosSettings field is a flag of the ROS commands, with its help text and its choices."""
    import dataclasses

    from abhm_cli.config import RosSettings

    fields = dataclasses.fields(RosSettings)
    for command in ("build", "samples", "evaluate", "inspect"):
        params = {p.name: p for p in main.commands[command].params}
        for f in fields:
            assert params[f.name].opts == ["--" + f.name.replace("_", "-")] and params[f.name].help == f.metadata["help"]
        assert list(params["pose_source"].type.choices) == ["auto", "tf", "odom", "pose"]
        assert params["deskew"].is_flag and params["cloud_z_min"].type.name == "float"
    result = invoke("build", "x.bag", "-o", "out", "--pose-source", "gps")
    assert result.exit_code == 2 and "'gps' is not one of" in result.output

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
            assert params[f.name].opts == ["--" + f.name.replace("_", "-")]
            assert params[f.name].help.startswith(f.metadata["help"]) and f"setting: ros.{f.name}" in params[f.name].help
        assert list(params["pose_source"].type.choices) == ["auto", "tf", "odom", "pose"]
        assert params["deskew"].is_flag and params["cloud_z_min"].type.name == "float"
    result = invoke("build", "x.bag", "-o", "out", "--pose-source", "gps")
    assert result.exit_code == 2 and "'gps' is not one of" in result.output


# -- time windows, several scan topics, external trajectories, poses.tum, old bags --------------


def evo_rows(path: Path) -> np.ndarray:
    """A TUM file as evo's read_tum_trajectory_file parses it (tests/test_formats_tum.py)."""
    from tests.test_formats_tum import evo_read

    return evo_read(path.read_text())


@pytest.fixture(scope="module")
def scan_only(tmp_path_factory) -> dict[str, Path]:
    """Like the Mumble bag: /scan and /imu_data, no tf, no odometry (a simulated world), with the
    simulator's laser poses as a TUM trajectory, and the same scans as a CSV for reference."""
    from abhm_cli.formats.csv_scans import write_csv_scans
    from abhm_cli.simulate import SimulationSettings, simulate
    from tests.ros.helpers import LS, Msgs, tum_text, write_custom

    root = tmp_path_factory.mktemp("scan_only")
    sim = simulate(SimulationSettings(width=10, height=7, scans=30, seed=4))
    m = Msgs(False)
    items = []
    for s in sim.scans:
        inc = float(s.angles[1] - s.angles[0])
        items.append(("/scan", LS, s.t, m.laserscan(s.t, "laser_frame", float(s.angles[0]), inc, s.ranges,
                                                    range_max=s.max_range)))
        items.append(("/imu_data", "sensor_msgs/msg/Imu", s.t + 0.01, m.imu(s.t + 0.01, "imu")))
    bag = write_custom(root / "scan_only", items)
    tum = root / "laser.tum"
    tum.write_text(tum_text([(s.t, s.x, s.y, s.theta) for s in sim.scans]))
    csv = root / "same.csv"
    write_csv_scans(csv, sim.scans)
    return {"bag": bag, "tum": tum, "csv": csv}


def test_a_log_without_poses_builds_with_a_trajectory(scan_only, tmp_path) -> None:
    result = invoke("inspect", scan_only["bag"])
    assert result.exit_code == 0 and "build would fail: no poses for the scans on /scan" in result.output
    result = invoke("inspect", scan_only["bag"], "--poses", scan_only["tum"], "--json")
    report = json.loads(result.output)["ros"]
    assert report["build"]["ok"] and report["coverage"]["with_pose"] == 30 and report["poses"]["source"] == "trajectory"
    # the trajectory's poses are the simulator's: the samples are those of the CSV export
    reference = hits(scan_only["csv"], tmp_path)
    other = hits(scan_only["bag"], tmp_path, "--poses", scan_only["tum"])
    assert other.shape == reference.shape
    distance, _ = cKDTree(other).query(reference)
    assert distance.max() < 1e-4
    out = tmp_path / "m"
    built = invoke("build", scan_only["bag"], "-o", out, "--poses", scan_only["tum"], "--iterations", "5",
                   "--hinge-spacing", "1.0", "--batch-size", "256", "--holdout", "blocks:0.2:6")
    assert built.exit_code == 0, built.output
    assert "poses from trajectory" in built.output and "in map" in built.output
    # evaluate reads the log again with the build's trajectory; another window would renumber the scans
    result = invoke("evaluate", out / "model.npz", scan_only["bag"], "-o", tmp_path / "r", "--no-map-metrics")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "r" / "report.json").read_text())["protocol"] == "held-out"
    result = invoke("evaluate", out / "model.npz", scan_only["bag"], "-o", tmp_path / "r2", "--start", "+1")
    assert result.exit_code == 2 and "input.start would change from None to '+1'" in result.output
    # another log is read without the build's trajectory (it belongs to the build's log), with its own
    from abhm_cli.evaluate import EvaluateOptions, reading_settings
    from abhm_cli.model_file import open_model

    loaded = open_model(out / "model.npz")
    assert reading_settings(loaded, EvaluateOptions()).input.poses == str(scan_only["tum"])
    assert reading_settings(loaded, EvaluateOptions(), same_logs=False).input.poses is None
    given = EvaluateOptions(ros_overrides={"input.poses": "other.tum", "ros.scan_topic": None})
    assert reading_settings(loaded, given, same_logs=False).input.poses == "other.tum"
    result = invoke("evaluate", out / "model.npz", scan_only["csv"], "-o", tmp_path / "r3", "--no-map-metrics")
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "r3" / "report.json").read_text())["protocol"] == "test-log"
    rows = evo_rows(out / "poses.tum")
    sim = np.loadtxt(scan_only["tum"])
    np.testing.assert_allclose(rows[:, 0], sim[:, 0], atol=1e-9)
    np.testing.assert_allclose(rows[:, 1:3], sim[:, 1:3], atol=1e-9)
    state = json.loads((out / "build.json").read_text())
    assert state["poses"]["path"] == str(scan_only["tum"]) and len(state["poses"]["sha256"]) == 64
    meta = json.loads(str(np.load(out / "model.npz", allow_pickle=False)["meta"]))
    assert meta["settings"]["input"]["poses"] == str(scan_only["tum"])


def test_resume_refuses_another_trajectory(scan_only, tmp_path) -> None:
    tum = tmp_path / "t.tum"
    tum.write_bytes(scan_only["tum"].read_bytes())
    out = tmp_path / "m"
    fast = ("--hinge-spacing", "1.0", "--batch-size", "256")
    assert invoke("build", scan_only["bag"], "-o", out, "--poses", tum, "--iterations", "4", *fast).exit_code == 0
    with open(tum, "a") as f:
        f.write("1000 0 0 0 0 0 0 1\n")
    result = invoke("build", scan_only["bag"], "-o", out, "--poses", tum, "--iterations", "8", "--resume")
    assert result.exit_code == 2 and "different --poses trajectory" in result.output


def test_two_lidars_and_a_trajectory_of_base_link(tmp_path) -> None:
    from tests.ros.helpers import tum_text, two_lidar_bag

    bag = two_lidar_bag(tmp_path / "two.bag", ros1=True, tf=False)
    tum = tmp_path / "base.tum"
    tum.write_text(tum_text([(0.0, 0.0, 0.0, 0.0), (2.0, 1.0, 0.0, 0.0)]))
    out = tmp_path / "m"
    result = invoke("build", bag, "-o", out, "--scan-topic", "/front", "--scan-topic", "/rear", "--poses", tum,
                    "--poses-frame", "base_link", "--fixed-frame", "world", "--iterations", "3",
                    "--hinge-spacing", "1.0", "--batch-size", "64")
    assert result.exit_code == 0, result.output
    assert "read: /front, /rear: 20 scan messages, 20 used (/front 10, /rear 10)" in result.output
    text = (out / "poses.tum").read_text()
    assert "frame front_laser in world" in text and "not written here: rear_laser" in text
    rows = evo_rows(out / "poses.tum")
    np.testing.assert_allclose(rows[:, 0], 0.2 * np.arange(10), atol=1e-9)
    np.testing.assert_allclose(rows[:, 1], 0.5 * rows[:, 0] + 0.3, atol=1e-9)  # base_link x + the mount
    result = invoke("inspect", bag, "--scan-topic", "/front,/rear")
    assert result.exit_code == 0 and "build would fail: no poses" in result.output


def test_time_window_on_text_logs(logs, tmp_path) -> None:
    out = tmp_path / "s.csv"
    result = invoke("samples", logs["csv"], "-o", out, "--start", "+1", "--end", "+2")
    assert result.exit_code == 0, result.output
    window = [s for s in read_points(out).t.tolist()]
    assert window and min(window) >= 1.0 - 1e-9 and max(window) <= 2.0 + 1e-9
    used = int(result.output.split("scans read ")[1].split(",")[0])
    assert f"skipped before sampling: window {30 - used}" in result.output
    carmen = tmp_path / "run.log"
    assert invoke("simulate", "-o", carmen, "--scans", "30", "--width", "10", "--height", "7", "--seed", "4").exit_code == 0
    result = invoke("inspect", carmen, "--end", "+0.5", "--json")
    entry = json.loads(result.output)["files"][0]
    assert entry["scans"] + entry["skipped"]["window"] == 30 and entry["time_span"][1] <= 0.5 + 1e-9
    result = invoke("samples", carmen, "-o", tmp_path / "none.csv", "--start", "5000")
    assert result.exit_code == 3 and "no usable scans" in result.output and "window 30" in result.output
    assert "--start 5000" not in result.output


def test_a_trajectory_for_text_logs_gives_the_laser_pose(logs, tmp_path) -> None:
    from abhm_cli.formats.csv_scans import read_csv_scans
    from tests.ros.helpers import tum_text

    scans = list(read_csv_scans(logs["csv"]))
    tum = tmp_path / "shifted.tum"
    tum.write_text(tum_text([(s.t, s.x + 5.0, s.y, s.theta) for s in scans[:20]]))
    out = tmp_path / "s.csv"
    result = invoke("samples", logs["csv"], "-o", out, "--poses", tum)
    assert result.exit_code == 0, result.output
    assert "skipped before sampling: extrapolation 10" in result.output
    reference = hits(logs["csv"], tmp_path, "--end", str(scans[19].t))
    points = read_points(out)
    moved = points.select(points.occupied == 1).xy - [5.0, 0.0]
    distance, _ = cKDTree(moved).query(reference)
    assert moved.shape == reference.shape and distance.max() < 1e-9
    result = invoke("samples", logs["csv"], "-o", tmp_path / "x.csv", "--poses", tum, "--poses-frame", "base_link")
    assert result.exit_code == 2 and "CARMEN and CSV scans have no tf" in result.output
    result = invoke("samples", out, "-o", tmp_path / "y.csv", "--start", "+1")
    assert result.exit_code == 2 and "labelled points (t,x,y,occupied) are samples in the map frame" in result.output
    bad = tmp_path / "bad.tum"
    bad.write_text("1 2 3\n")
    result = invoke("samples", logs["csv"], "-o", tmp_path / "z.csv", "--poses", bad)
    assert result.exit_code == 3 and f"Error: {bad}: line 1: 3 fields" in result.output
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "z.csv").exists()


def test_old_bag_formats_are_named_exit_3(tmp_path) -> None:
    old = tmp_path / "old.bag"
    old.write_bytes(b"#ROSRECORD V1.2\n" + bytes(4096))
    for command in (("inspect", old), ("build", old, "-o", tmp_path / "m")):
        result = invoke(*command)
        assert result.exit_code == 3, result.output
        line = result.output.strip().splitlines()[-1]
        assert line.startswith(f"Error: {old}: ROS bag format 1.2 (#ROSRECORD V1.2)") and "rosbag reindex" in line
    assert not (tmp_path / "m").exists()
    renamed = tmp_path / "old.rec"
    renamed.write_bytes(old.read_bytes())
    result = invoke("inspect", renamed)
    assert result.exit_code == 3 and "looks like a ROS1 bag of format 1.x" in result.output


def test_mumble_builds_with_a_trajectory(shared_data, tmp_path) -> None:
    from tests.ros.helpers import tum_text

    tum = tmp_path / "straight.tum"
    t0 = 1741395031.9  # a made-up straight drive at 0.2 m/s over the bag's 19.6 s
    tum.write_text(tum_text([(t0 + 0.5 * k, 0.1 * k, 0.0, 0.0) for k in range(42)]))
    out = tmp_path / "m"
    result = invoke("build", shared_data / "mumble" / "straight", "-o", out, "--poses", tum, "--iterations", "5",
                    "--hinge-spacing", "1.0", "--batch-size", "256")
    assert result.exit_code == 0, result.output
    assert "147 scan messages, 147 used" in result.output
    assert evo_rows(out / "poses.tum").shape == (147, 8)

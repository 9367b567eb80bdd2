"""Fault injection: inputs that are not regular files, reads that would not end, and inputs whose
content asks for unbounded work.

abhm reads its inputs from regular files only: a FIFO (with or without a writer), a pipe
(``<(cat log)``) or a device (``/dev/zero``) given as a log, a trajectory, a settings file, query
points, a ground truth or a model's recorded training input is exit 3 naming it, before anything
opens it (an open FIFO without a writer blocks forever; a pipe read twice reads empty the second
time; a device never ends). Those runs are child processes with a timeout and a 4 GiB address-space
limit, so a regression fails instead of hanging or eating the machine's memory. Every other read is
bounded: YAML (alias bombs, recursive aliases), text lines, query points on stdin. A beam asks for
work in proportion to its length: ``samples.max_range`` and ``samples.no_return_free_cap`` are at
most 200 m (exit 2 naming the setting). tf samples tf2 would refuse (NaN, zero or huge quaternions)
are ignored and counted, never read as the identity. Labelled points whose timestamps repeat are
what a hold-out cannot split: exit 3 naming the file.
"""

from __future__ import annotations

import json
import math
import os
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import write_ros_log
from abhm_cli.ros.tf import quat_from_yaw
from tests.conftest import FAULT_FAST
from tests.faults import ABHM, error_line, invoke, listing
from tests.ros.helpers import LS, TF, Msgs, make_scans, read, static_tf, write_custom

TIMEOUT = 120  # seconds a child may take to refuse its inputs: a guard against hangs, not a timing
NOT_REGULAR = "not a regular file: abhm reads its inputs from regular files only; save it to a file first"

# Runs abhm commands one after the other in one child process (one start-up for all of them).
_CHILD = """
import json, sys
from click.testing import CliRunner
from abhm_cli.cli import main
for args, env in json.loads(sys.argv[1]):
    result = CliRunner().invoke(main, args, env=env)
    print(json.dumps([result.exit_code, result.output]), flush=True)
"""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


def _child(command: list[str]) -> str:
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_limit_memory)
    try:
        out, err = proc.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"abhm did not return within {TIMEOUT} s (it hangs on its input); finished: {out}")
    assert proc.returncode == 0, err
    return out


def run(*commands: list[Any], env: dict[str, str] | None = None) -> list[subprocess.CompletedProcess]:
    """Each command (abhm's arguments) run in one child with a timeout and a 4 GiB address-space limit."""
    todo = [[[str(a) for a in c], env or {}] for c in commands]
    out = _child([sys.executable, "-c", _CHILD, json.dumps(todo)])
    done = [json.loads(line) for line in out.splitlines() if line.strip()]
    return [subprocess.CompletedProcess(c, code, "", text) for c, (code, text) in zip(commands, done)]


def refused(result: subprocess.CompletedProcess, line: str, code: int = 3) -> None:
    assert result.returncode == code, result.stderr
    assert error_line(result) == line


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    path = tmp_path / "fifo.log"
    os.mkfifo(path)
    return path


@pytest.fixture
def writer(fault_world: Path, tmp_path: Path) -> Any:
    """A FIFO with a process writing the fault world's log into it (blocked until someone reads)."""
    path = tmp_path / "written.log"
    os.mkfifo(path)
    proc = subprocess.Popen(["sh", "-c", f"cat '{fault_world}' > '{path}'"])
    yield path
    proc.kill()
    proc.wait()


# -- logs that are not regular files -------------------------------------------------------------

def test_fifos_with_or_without_a_writer_are_refused_not_waited_on(fifo: Path, writer: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    bag = fifo.with_name("fifo.bag")  # a ROS suffix: the ROS reader's own check
    os.mkfifo(bag)
    rosbag2 = tmp_path / "bag"  # a rosbag2 directory whose storage file is a FIFO
    write_ros_log(rosbag2, make_scans(5), container="ros2-mcap")
    storage = rosbag2 / "bag.mcap"
    storage.unlink()
    os.mkfifo(storage)
    results = run(["build", fifo, "-o", out, *FAULT_FAST], ["inspect", fifo], ["build", bag, "-o", out, *FAULT_FAST],
                  ["build", writer, "-o", out, *FAULT_FAST], ["inspect", rosbag2])
    for result, path in zip(results, [fifo, fifo, bag, writer, storage]):
        refused(result, f"Error: {path}: is a pipe (FIFO), {NOT_REGULAR}")
    assert listing(out) == []


def test_a_pipe_is_refused_not_read_as_no_usable_scans(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = json.dumps([[["build", "/dev/fd/3", "-o", str(out), *FAULT_FAST], {}]])
    text = _child(["bash", "-c", f"exec 3< <(cat \"$1\"); exec \"$2\" -c \"$3\" \"$4\"", "bash", str(fault_world),
                   sys.executable, _CHILD, args])
    code, output = json.loads(text)
    refused(subprocess.CompletedProcess([], code, "", output), f"Error: /dev/fd/3: is a pipe (FIFO), {NOT_REGULAR}")
    assert listing(out) == []


# -- other inputs that are not regular files -----------------------------------------------------

@pytest.mark.parametrize("special", ["fifo", "/dev/zero"])
def test_logs_settings_trajectories_points_and_truths_that_are_not_files(fault_world: Path, fault_model: Path,
                                                                         fifo: Path, tmp_path: Path,
                                                                         special: str) -> None:
    path = fifo if special == "fifo" else Path(special)
    kind = "a pipe (FIFO)" if special == "fifo" else "a character device"
    line = f"Error: {path}: is {kind}, {NOT_REGULAR}"
    out, report, predictions = tmp_path / "out", tmp_path / "report", tmp_path / "p.csv"
    results = run(["build", path, "-o", out, *FAULT_FAST],
                  ["build", fault_world, "-o", out, "--config", path, *FAULT_FAST],
                  ["build", fault_world, "-o", out, "--poses", path, *FAULT_FAST],
                  ["config", "--config", path],
                  ["predict", fault_model, "--points", path, "-o", predictions],
                  ["evaluate", fault_model, "--ground-truth", path, "-o", report])
    for result in results:
        refused(result, line)
    assert listing(out) == [] and listing(report) == [] and not predictions.exists()


def test_a_models_recorded_input_that_is_a_device_is_refused(fault_model: Path, fault_world: Path,
                                                             tmp_path: Path) -> None:
    # the baselines and the counting grid read the model's own training inputs, by their recorded path
    from tests.test_faults_models import arrays_and_meta, tampered

    _, meta = arrays_and_meta(fault_model)
    meta["inputs"][0]["path"] = "/dev/zero"
    model = tampered(fault_model, tmp_path / "model.npz", meta=meta)
    truth = fault_world.with_name(f"{fault_world.stem}_truth.npz")
    report = tmp_path / "report"
    (evaluated,) = run(["evaluate", model, "--ground-truth", truth, "-o", report, "--baselines", "ogm"])
    refused(evaluated, f"Error: /dev/zero: is a character device, {NOT_REGULAR}")
    assert listing(report) == []


# -- YAML -----------------------------------------------------------------------------------------

BOMB = "".join([
    'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n',
    *(f"{k}: &{k} [{','.join([f'*{p}'] * 9)}]\n" for p, k in zip("abcdefgh", "bcdefghi")),
])


def test_yaml_alias_bombs_are_refused(fault_world: Path, tmp_path: Path) -> None:
    # 9^9 strings once expanded: under a list setting that would walk them all, and in a rosbag2
    # metadata.yaml (which rosbags would read after abhm)
    config = tmp_path / "bomb.yaml"
    config.write_text(BOMB.replace("i: &i", "ros:\n  scan_topic: &i"))
    assert len(config.read_bytes()) < 400
    bag = tmp_path / "bag"
    write_ros_log(bag, make_scans(5), container="ros2-sqlite3")
    meta = bag / "metadata.yaml"
    meta.write_text(BOMB + meta.read_text())
    out = tmp_path / "out"
    results = run(["build", fault_world, "-o", out, "--config", config, *FAULT_FAST], ["inspect", bag])
    for result, path in zip(results, [config, meta]):
        refused(result, f"Error: {path}: the YAML stands for more than 1,000,000 values once its aliases are "
                        "expanded (an alias bomb?)")
    assert listing(out) == []


def test_recursive_deep_and_large_yaml_settings_are_refused(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    cases = {
        "recursive.yaml": ("ros:\n  scan_topic: &a [*a]\n", "the YAML holds a recursive alias (a node that contains "
                                                            "itself)"),
        "deep.yaml": ("a: " + "[" * 70 + "]" * 70 + "\n", "the YAML nests more than 64 levels deep"),
        "large.yaml": ("# " + "x" * (4 << 20) + "\n", "4.0 MB is more than the 4.0 MB a settings file may hold"),
    }
    for name, (text, problem) in cases.items():
        config = tmp_path / name
        config.write_text(text)
        result = invoke("build", fault_world, "-o", out, "--config", config, *FAULT_FAST)
        assert result.exit_code == 3, result.output
        assert error_line(result) == f"Error: {config}: {problem}"
        assert listing(out) == []


# -- bounded reads of text -------------------------------------------------------------------------

def test_a_line_longer_than_the_limit_is_refused_by_every_text_reader(fault_world: Path, tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import abhm_cli.input_files as input_files

    monkeypatch.setattr(input_files, "MAX_LINE", 4096)
    out = tmp_path / "out"
    carmen = tmp_path / "long.log"
    carmen.write_text(fault_world.read_text() + "FLASER 2 " + "1.0 " * 2000 + "\n")
    lineno = len(fault_world.read_text().splitlines()) + 1
    csv = tmp_path / "long.csv"
    csv.write_text("t,x,y,theta,angle_min,angle_increment,range_max,ranges...\n0,0,0,0,0,0.1,10," + "1," * 3000 + "1\n")
    points = tmp_path / "points.csv"
    points.write_text("t,x,y,occupied\n0,0,0,1\n" + "0" * 5000 + ",0,0,1\n")
    tum = tmp_path / "poses.tum"
    tum.write_text("0 0 0 0 0 0 0 1\n" + " " * 5000 + "1 0 0 0 0 0 0 1\n")
    for log, line in ((carmen, lineno), (csv, 2), (points, 3)):
        result = invoke("build", log, "-o", out, *FAULT_FAST)
        assert result.exit_code == 3, result.output
        assert error_line(result) == (f"Error: {log}: line {line} is longer than 4,096 characters (a binary file, "
                                      "or a line that never ends?)")
        assert listing(out) == []
    result = invoke("build", fault_world, "-o", out, "--poses", tum, *FAULT_FAST)
    assert result.exit_code == 3
    assert error_line(result) == (f"Error: {tum}: line 2 is longer than 4,096 characters (a binary file, or a line "
                                  "that never ends?)")


def test_query_points_on_stdin_are_bounded_by_the_memory_budget(fault_model: Path, tmp_path: Path) -> None:
    text = "x,y\n" + "0.5,0.5\n" * 200_000  # 1.6 MB of text under a 1 MB budget
    result = subprocess.run([*ABHM, "predict", str(fault_model), "--points", "-", "-o", "-"], input=text,
                            capture_output=True, text=True, timeout=TIMEOUT, env={**os.environ,
                                                                                   "ABHM_MEMORY_LIMIT": "1M"})
    assert result.returncode == 3, result.stderr
    assert error_line(result) == ("Error: <stdin>: more than 204.8 kB of text: reading it would exceed the memory "
                                  "budget (ABHM_MEMORY_LIMIT or free RAM)")
    assert result.stdout == ""


# -- the work a beam asks for -----------------------------------------------------------------------

def _far_beams(path: Path) -> Path:
    """A CSV of 40 scans whose 31 beams all end 90 km away (the sensor's range_max field: 100 km)."""
    rows = ["t,x,y,theta,angle_min,angle_increment,range_max,ranges..."]
    rows += [",".join(map(repr, [float(i), 0.1 * i, 0.0, 0.0, -1.5, 0.1, 1e5] + [9e4] * 31)) for i in range(40)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_beams_longer_than_the_bound_are_refused_as_settings(tmp_path: Path) -> None:
    log = _far_beams(tmp_path / "far.csv")
    out = tmp_path / "out"
    config = tmp_path / "cap.yaml"
    config.write_text("samples:\n  no_return_free_cap: 90000\n")
    flag, yaml_file = run(["build", log, "-o", out, "--max-range", "1e5", *FAULT_FAST],
                          ["build", log, "-o", out, "--config", config, *FAULT_FAST])
    refused(flag, "Error: --max-range (samples.max_range) must be > 0 and <= 200 m, the longest beam abhm follows, "
                  "not 100000.0", code=2)
    refused(yaml_file, f"Error: {config}: samples.no_return_free_cap must be >= 0 and <= 200 m, not 90000.0", code=2)
    (environment,) = run(["build", log, "-o", out, *FAULT_FAST], env={"ABHM_SAMPLES_MAX_RANGE": "90000"})
    refused(environment, "Error: samples.max_range must be > 0 and <= 200 m, the longest beam abhm follows, "
                         "not 90000.0", code=2)
    assert listing(out) == []


def test_beams_past_the_max_range_are_no_returns_and_cheap(tmp_path: Path) -> None:
    # the same log under the defaults: every beam is a no-return (free space up to 10 m)
    log = _far_beams(tmp_path / "far.csv")
    out = tmp_path / "out"
    (built,) = run(["build", log, "-o", out, *FAULT_FAST])
    assert built.returncode == 0, built.stderr
    assert "model.npz" in listing(out)


# -- tf that tf2 would refuse ------------------------------------------------------------------------

BAD_QUATERNIONS = [np.array([math.nan, 0, 0, 1.0]), np.zeros(4), np.array([1e200, 0, 0, 1e200]),
                   np.array([0, 0, 3.0, 4.0])]


def tf_log(path: Path, ros1: bool, bad: list[np.ndarray], static_bad: bool = False) -> Path:
    """Scans between /tf samples of a robot driving along x and turning (yaw 0.2 t); ``bad``
    rotations are given at stamps between the good ones, where they would bend the poses."""
    m = Msgs(ros1)
    items = [("/scan", LS, float(t), m.laserscan(float(t), "laser", -1.0, 0.5, np.full(5, 3.0)))
             for t in np.arange(0.5, 9.5, 0.25)]
    items += [("/tf", TF, float(s), m.tf(float(s), "odom", "base_link", (float(s), 0.0, 0.0), quat_from_yaw(0.2 * s)))
              for s in np.arange(0.0, 10.01, 0.5)]
    for k, q in enumerate(bad * 3):
        s = 0.6 + 0.5 * k
        items.append(("/tf", TF, s, m.tf(s, "odom", "base_link", (s, 0.0, 0.0), q)))
    items.append(static_tf(m, "base_link", "laser", (0.0, 0.0, 0.0), BAD_QUATERNIONS[1] if static_bad
                           else np.array([0, 0, 0, 1.0])))
    return write_custom(path, items, ros1=ros1)


@pytest.mark.parametrize("ros1", [True, False])
def test_bad_tf_quaternions_are_ignored_and_counted(tmp_path: Path, ros1: bool) -> None:
    suffix = ".bag" if ros1 else ""
    clean, _ = read(tf_log(tmp_path / f"clean{suffix}", ros1, []))
    bad = tf_log(tmp_path / f"bad{suffix}", ros1, BAD_QUATERNIONS)
    got, stats = read(bad)
    assert len(got) == len(clean) == 36
    for a, b in zip(got, clean):  # the poses of the clean log: the bad samples were never used
        assert (a.x, a.y) == pytest.approx((b.x, b.y), abs=1e-9)
        assert abs(math.remainder(a.theta - b.theta, math.tau)) < 1e-9
    warning = ("transform odom -> base_link: ignored 12 of 33 sample(s) with a NaN or infinite value or a rotation "
               "that is not a unit quaternion (zero, huge, or |q|^2 off 1 by more than 0.01), as tf2 does")
    assert warning in stats.warnings
    out = tmp_path / "out"
    result = invoke("build", bad, "-o", out, *FAULT_FAST)
    assert result.exit_code == 0, result.output
    assert f"Warning: {warning}" in result.output


@pytest.mark.parametrize("ros1", [True, False])
def test_a_static_transform_with_a_bad_rotation_leaves_the_scans_without_poses(tmp_path: Path, ros1: bool) -> None:
    bad = tf_log(tmp_path / ("bad.bag" if ros1 else "bad"), ros1, [], static_bad=True)
    with pytest.raises(InputError) as caught:
        read(bad)
    assert caught.value.message == (
        "no poses for the scans on /scan (frame 'laser'): no tf links it to a moving frame, and there is no "
        "nav_msgs/Odometry or PoseStamped/PoseWithCovarianceStamped topic; transform base_link -> laser: ignored 1 of "
        "1 sample(s) with a NaN or infinite value or a rotation that is not a unit quaternion (zero, huge, or |q|^2 "
        "off 1 by more than 0.01), as tf2 does")


# -- duplicated timestamps -------------------------------------------------------------------------

def test_labelled_points_whose_timestamps_repeat_are_bad_input_for_a_holdout(fault_world: Path,
                                                                             tmp_path: Path) -> None:
    points = tmp_path / "points.csv"
    result = invoke("samples", fault_world, "-o", points)
    assert result.exit_code == 0, result.output
    lines = points.read_text().splitlines()
    same = tmp_path / "same_t.csv"
    same.write_text("\n".join([lines[0], *("5.0," + line.split(",", 1)[1] for line in lines[1:])]) + "\n")
    out = tmp_path / "out"
    result = invoke("build", same, "-o", out, "--holdout", "blocks:0.2:5", *FAULT_FAST)
    assert result.exit_code == 3, result.output
    assert error_line(result) == (
        f"Error: {same}: the read has 1 scan(s): labelled points sharing a timestamp t form one scan, too few for "
        "hold-out blocks of 5 scans ('blocks:0.2:5'); give each scan of the points its own t, or use a shorter LEN")
    assert listing(out) == []
    result = invoke("build", fault_world, "-o", out, "--holdout", "blocks:0.2:40", *FAULT_FAST)  # a short log: exit 2
    assert result.exit_code == 2
    assert error_line(result) == ("Error: holdout.spec: 'blocks:0.2:40': blocks of 40 scans hold out the whole log "
                                  "(20 scans); use a shorter LEN")
    assert listing(out) == []

"""Writers and the files abhm writes through: two commands writing one output at once (the second is
refused, exit 2, naming the first), lock files that are symbolic links, FIFOs or hard links (never
written through), and special files given as outputs with --force (never replaced)."""

from __future__ import annotations

import json
import os
import random
import socket
import stat
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests.faults import child, error_line, invoke, listing
from tests.test_faults_kills import PREDICT_FILES

pytestmark = pytest.mark.slow
HOST = socket.gethostname()
REPORT_FILES = ["report.json", "report.md", "roc.png"]


def locks(directory: Path) -> list[str]:
    return [name for name in listing(directory) if name.endswith(".abhm.lock")]


def wait_for_lock(directory: Path, proc) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + 60
    while not locks(directory):
        assert time.monotonic() < deadline and proc.poll() is None, "the first writer never took its lock"
        time.sleep(0.01)


def busy(label: Path, command: str, pid: int) -> str:
    return (f"Error: {label}: another abhm {command} is writing this output (pid {pid} on {HOST}); wait for it to "
            "finish or choose another -o")


# -- two writers of one output ------------------------------------------------------------------------
# command: (the first, slow writer's arguments; the second's; the label refusals name; the outputs)
WRITERS: dict[str, tuple[Callable[[Path, Path, Path], list[object]], Callable[[Path, Path, Path], list[object]],
                         Callable[[Path], Path], list[str]]] = {
    "predict": (lambda m, w, out: ["predict", m, "-o", out / "map", "--resolution", "0.004"],
                lambda m, w, out: ["predict", m, "-o", out / "map", "--resolution", "0.05"],
                lambda out: out / "map", PREDICT_FILES),
    "evaluate": (lambda m, w, out: ["evaluate", m, w, "-o", out, "--map-resolution", "0.01"],
                 lambda m, w, out: ["evaluate", m, w, "-o", out, "--no-map-metrics", "--seed", "3"],
                 lambda out: out, REPORT_FILES),
    # Two logs of one name, so one ground truth: a second simulate must not mix its truth in.
    "simulate": (lambda m, w, out: ["simulate", "-o", out / "w.log", "--scans", "1200"],
                 lambda m, w, out: ["simulate", "-o", out / "w.csv", "--scans", "20", "--seed", "5"],
                 lambda out: out / "w.csv", ["w.log", "w_truth.npz", "w_truth.png"]),
}


@pytest.mark.parametrize("command, force", [("predict", False), ("predict", True), ("evaluate", True),
                                            ("simulate", False)])
def test_a_second_writer_of_an_output_is_refused_naming_the_first(fault_model: Path, fault_world: Path,
                                                                  tmp_path: Path, command: str, force: bool) -> None:
    first_args, second_args, label, files = WRITERS[command]
    out = tmp_path / "out"
    first = child(*first_args(fault_model, fault_world, out))
    wait_for_lock(out, first)
    second = invoke(*second_args(fault_model, fault_world, out), *(["--force"] if force else []))
    assert second.exit_code == 2, second.output
    assert error_line(second) == busy(label(out), command, first.pid)
    _, stderr = first.communicate(timeout=120)
    assert first.returncode == 0, stderr
    assert listing(out) == files  # the first's outputs, and no lock file left
    if command == "predict":
        assert json.loads((out / "map_raster.json").read_text())["resolution"] == 0.004
    if command == "evaluate":
        assert "map" in json.loads((out / "report.json").read_text())


@pytest.mark.parametrize("round_", range(3))
def test_two_predicts_to_one_prefix_at_seeded_moments_leave_one_whole_set(fault_model: Path, tmp_path: Path,
                                                                          round_: int) -> None:
    rng = random.Random(2480 + round_)
    out = tmp_path / "out"
    resolutions = ["0.01", "0.007"]
    first = child("predict", fault_model, "-o", out / "map", "--resolution", resolutions[0])
    time.sleep(rng.uniform(0.0, 0.5))
    second = child("predict", fault_model, "-o", out / "map", "--resolution", resolutions[1])
    results = [proc.communicate(timeout=120) + (proc.returncode,) for proc in (first, second)]
    codes = sorted(code for _, _, code in results)
    assert codes == [0, 2], results  # never both
    winner = next(i for i, (_, _, code) in enumerate(results) if code == 0)
    loser_line = results[1 - winner][1].strip().splitlines()[-1]
    assert loser_line == busy(out / "map", "predict", (first, second)[winner].pid) or \
        loser_line.endswith("already exists (use --force to overwrite)"), loser_line
    assert listing(out) == PREDICT_FILES
    raster = json.loads((out / "map_raster.json").read_text())
    assert raster["resolution"] == float(resolutions[winner])
    assert list(np.load(out / "map_occupancy.npy").shape) == raster["shape"] == \
        list(np.load(out / "map_variance.npy").shape)


def test_points_and_samples_hold_their_csv(fault_model: Path, fault_world: Path, tmp_path: Path) -> None:
    """The CSV of ``predict --points`` and of ``samples`` held by another writer (this process)."""
    from abhm_cli.locking import output_lock

    points = tmp_path / "points.csv"
    points.write_text("x,y\n1,1\n2,2\n")
    out = tmp_path / "out.csv"
    with output_lock(out, "samples"):
        result = invoke("predict", fault_model, "--points", points, "-o", out, "--force")
        assert result.exit_code == 2
        assert error_line(result) == busy(out, "samples", os.getpid())
        result = invoke("samples", fault_world, "-o", out)
        assert error_line(result) == busy(out, "samples", os.getpid())
    assert listing(tmp_path) == ["points.csv"]
    assert invoke("samples", fault_world, "-o", out).exit_code == 0
    assert invoke("predict", fault_model, "--points", points, "-o", out, "--force").exit_code == 0
    assert listing(tmp_path) == ["out.csv", "points.csv"]


def test_the_locks_of_a_killed_writer_are_taken_over(fault_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = child("predict", fault_model, "-o", out / "map", "--resolution", "0.004")
    wait_for_lock(out, first)
    first.kill()
    first.communicate(timeout=60)
    assert locks(out)  # the kernel dropped the flocks; the files stay
    result = invoke("predict", fault_model, "-o", out / "map", "--resolution", "0.1")
    assert result.exit_code == 0, result.output
    assert listing(out) == PREDICT_FILES  # and the killed run's lock files and temporaries are gone


def test_the_output_locks_go_with_a_failed_run(fault_model: Path, tmp_path: Path) -> None:
    out = tmp_path / "new" / "report"
    result = invoke("evaluate", fault_model, tmp_path / "missing.log", "-o", out)
    assert result.exit_code == 3, result.output
    assert not (tmp_path / "new").exists()  # nor the directories made for the locks


# -- lock files that are not abhm's -------------------------------------------------------------------
def _make(kind: str, path: Path, victim: Path) -> None:
    if kind == "symlink":
        path.symlink_to(victim)
    elif kind == "dangling symlink":
        path.symlink_to(victim.with_name("nowhere.txt"))
    elif kind == "FIFO":
        os.mkfifo(path)
    elif kind == "hard link":
        os.link(victim, path)
    elif kind == "socket":
        server = socket.socket(socket.AF_UNIX)
        server.bind(str(path))
        server.close()


LOCK_KINDS = {"symlink": "a symbolic link", "dangling symlink": "a symbolic link", "FIFO": "not a regular file",
              "hard link": "a file with other hard links"}


@pytest.mark.parametrize("kind", list(LOCK_KINDS))
def test_a_build_lock_that_is_not_a_lock_file_is_refused_never_written_through(fault_world: Path, tmp_path: Path,
                                                                               kind: str) -> None:
    victim = tmp_path / "v.txt"
    victim.write_text("precious\n")
    out = tmp_path / "d"
    out.mkdir()
    _make(kind, out / ".abhm.lock", victim)
    result = invoke("build", fault_world, "-o", out, "--iterations", "5")
    assert result.exit_code == 2, result.output
    assert error_line(result) == (f"Error: {out}/.abhm.lock: is {LOCK_KINDS[kind]}, not abhm's lock file; abhm does "
                                  "not write through it (remove it)")
    assert victim.read_text() == "precious\n"
    assert listing(out) == [".abhm.lock"] and listing(tmp_path) == ["d", "d/.abhm.lock", "v.txt"]


@pytest.mark.parametrize("kind", list(LOCK_KINDS))
def test_an_output_lock_that_is_not_a_lock_file_is_refused(fault_model: Path, tmp_path: Path, kind: str) -> None:
    victim = tmp_path / "v.txt"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    lock = out / ".map_occupancy.npy.abhm.lock"
    _make(kind, lock, victim)
    result = invoke("predict", fault_model, "-o", out / "map", "--resolution", "0.1", "--force")
    assert result.exit_code == 2, result.output
    assert error_line(result) == (f"Error: {lock}: is {LOCK_KINDS[kind]}, not abhm's lock file; abhm does not "
                                  "write through it (remove it)")
    assert victim.read_text() == "precious\n"
    assert listing(out) == [lock.name]


# -- special files as outputs ---------------------------------------------------------------------------
SPECIAL_KINDS = {"symlink": "a symbolic link", "dangling symlink": "a symbolic link", "FIFO": "a FIFO",
                 "socket": "a socket"}
# command: (arguments given the output directory, the special file's name in it)
SPECIAL_OUTPUTS: dict[str, tuple[Callable[[Path, Path, Path], list[object]], str]] = {
    "predict": (lambda m, w, out: ["predict", m, "-o", out / "map", "--resolution", "0.1"], "map_nav2.yaml"),
    "predict --points": (lambda m, w, out: ["predict", m, "--points", w.with_name("points.csv"), "-o",
                                            out / "p.csv"], "p.csv"),
    "evaluate": (lambda m, w, out: ["evaluate", m, w, "-o", out, "--no-map-metrics"], "report.md"),
    "simulate": (lambda m, w, out: ["simulate", "-o", out / "w.log", "--scans", "5"], "w_truth.png"),
    "samples": (lambda m, w, out: ["samples", w, "-o", out / "s.csv"], "s.csv"),
    "build": (lambda m, w, out: ["build", w, "-o", out, "--iterations", "5"], "model.npz"),
}


@pytest.mark.parametrize("kind", list(SPECIAL_KINDS))
@pytest.mark.parametrize("command", list(SPECIAL_OUTPUTS))
def test_a_special_file_as_an_output_is_never_replaced_even_with_force(fault_model: Path, fault_world: Path,
                                                                        tmp_path: Path, command: str,
                                                                        kind: str) -> None:
    arguments, name = SPECIAL_OUTPUTS[command]
    fault_world.with_name("points.csv").write_text("x,y\n1,1\n")
    victim = tmp_path / "v.txt"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    target = out / name
    _make(kind, target, victim)
    before = os.lstat(target)
    result = invoke(*arguments(fault_model, fault_world, out), "--force")
    assert result.exit_code == 2, result.output
    assert error_line(result) == (f"Error: {target}: is {SPECIAL_KINDS[kind]}, not a regular file; abhm never writes "
                                  "over one, even with --force (choose another -o)")
    after = os.lstat(target)
    assert (after.st_ino, stat.S_IFMT(after.st_mode)) == (before.st_ino, stat.S_IFMT(before.st_mode))
    assert victim.read_text() == "precious\n"
    assert listing(out) == [name]


def test_a_symlink_named_like_a_stale_temporary_is_left_alone(fault_model: Path, tmp_path: Path) -> None:
    victim = tmp_path / "v.txt"
    victim.write_text("precious\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / ".map.png.abcdefgh.tmp").symlink_to(victim)
    result = invoke("predict", fault_model, "-o", out / "map", "--resolution", "0.1")
    assert result.exit_code == 0, result.output
    assert (out / ".map.png.abcdefgh.tmp").is_symlink() and victim.read_text() == "precious\n"
    assert listing(out) == sorted([".map.png.abcdefgh.tmp", *PREDICT_FILES])

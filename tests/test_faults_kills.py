"""Fault injection with real processes: kills (SIGKILL, one and two SIGINTs) at seeded random
moments during build and predict, two builds into one directory at once, a file size limit.

After any of them the directory holds either nothing of abhm's, a whole set of outputs, or an
unfinished build that ``--resume`` completes with exactly the model an uninterrupted build makes."""

from __future__ import annotations

import random
import resource
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.atomic import is_temporary
from abhm_cli.formats.model_npz import load_model
from abhm_cli.locking import is_lock_file
from tests.faults import child, error_line, invoke, listing

pytestmark = pytest.mark.slow
LONG = ["--iterations", "400", "--hinge-spacing", "1.0", "--batch-size", "256", "--threads", "1"]
BUILD_FILES = ["build.json", "checkpoint.npz", "config.yaml", "elbo.csv", "elbo.png", "model.npz",
               "poses.tum"]
PREDICT_FILES = ["map.png", "map_colour.png", "map_hinges.png", "map_nav2.pgm", "map_nav2.yaml",
                 "map_occupancy.npy", "map_raster.json", "map_variance.npy", "map_variance.png"]


def ours(directory: Path) -> list[str]:
    """What abhm left that is not a temporary or a lock file (those a later run clears)."""
    return [name for name in listing(directory) if not is_temporary(name) and not is_lock_file(name)]


def posterior(path: Path) -> dict[str, np.ndarray]:
    arrays, _ = load_model(path)
    return {k: v for k, v in arrays.items() if k not in ("elbo",)}


@pytest.fixture(scope="module")
def reference(fault_world: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, np.ndarray]:
    out = tmp_path_factory.mktemp("reference") / "m"
    result = invoke("build", fault_world, "-o", out, *LONG, "--holdout", "blocks:0.2:5")
    assert result.exit_code == 0, result.output
    return posterior(out / "model.npz")


@pytest.mark.parametrize("round_", [0, 1, 2])
def test_a_build_killed_at_a_random_moment_is_completed_by_the_obvious_next_command(
        fault_world: Path, tmp_path: Path, reference: dict[str, np.ndarray], round_: int) -> None:
    rng = random.Random(1000 + round_)
    out = tmp_path / "out"
    args = ["build", fault_world, "-o", out, *LONG, "--holdout", "blocks:0.2:5"]
    proc = child(*args)
    time.sleep(rng.uniform(0.5, 5.0))
    if round_ == 1:  # two quick Ctrl-Cs: exit 130, never death by the signal
        proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
    else:
        proc.send_signal(signal.SIGKILL if round_ == 0 else signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    if round_ == 0:
        assert proc.returncode in (-signal.SIGKILL, 0), stderr
    else:
        assert proc.returncode in (130, 0), stderr  # 0: the signal came after the work was done
        if proc.returncode == 130:
            assert "Traceback" not in stderr and ("Interrupted" in stderr or "interrupted" in stderr), stderr
    left = ours(out)
    if "model.npz" in left:  # finished before the signal: a whole model
        assert left == BUILD_FILES
        result = None
    elif "config.yaml" in left:  # an unfinished build: --resume completes it, bit-exact
        assert set(left) <= set(BUILD_FILES) and {"build.json", "config.yaml"} <= set(left), left
        again = invoke("build", fault_world, "-o", out, *LONG, "--holdout", "blocks:0.2:5")
        assert again.exit_code == 2 and "--resume" in error_line(again)
        result = invoke("build", fault_world, "-o", out, "--resume")
    else:  # killed before anything was written: the same command works
        assert left == [], left
        result = invoke(*args)
    if result is not None:
        assert result.exit_code == 0, result.output
    assert ours(out) == BUILD_FILES and listing(out) == BUILD_FILES  # temporaries cleared
    for name, value in reference.items():
        np.testing.assert_array_equal(posterior(out / "model.npz")[name], value, err_msg=name)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_predict_killed_at_a_random_moment_leaves_all_outputs_or_none(fault_model: Path, tmp_path: Path,
                                                                      sig: signal.Signals) -> None:
    rng = random.Random(int(sig))
    out = tmp_path / "out"
    proc = child("predict", fault_model, "-o", out / "map", "--resolution", "0.004")
    time.sleep(rng.uniform(0.8, 3.0))
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=120)
    left = ours(out)
    assert left in ([], PREDICT_FILES), left
    if sig == signal.SIGINT:
        assert proc.returncode in (130, 0), stderr
        if proc.returncode == 130:
            assert stderr.strip().splitlines()[-1] == "Error: interrupted", stderr
    else:
        assert proc.returncode in (-signal.SIGKILL, 0)
    result = invoke("predict", fault_model, "-o", out / "map", "--resolution", "0.05", "--force")
    assert result.exit_code == 0, result.output
    assert listing(out) == PREDICT_FILES  # and no temporary of the killed run is left


def test_two_concurrent_builds_the_second_is_refused_naming_the_first(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = child("build", fault_world, "-o", out, *LONG)
    deadline = time.monotonic() + 60
    while not (out / ".abhm.lock").exists():
        assert time.monotonic() < deadline and first.poll() is None, "the first build never took the lock"
        time.sleep(0.02)
    second = invoke("build", fault_world, "-o", out, *LONG, "--force")
    assert second.exit_code == 2, second.output
    assert error_line(second).startswith(f"Error: {out}: another abhm build is writing into this directory "
                                         f"(pid {first.pid} on ")
    _, stderr = first.communicate(timeout=120)
    assert first.returncode == 0, stderr
    assert listing(out) == BUILD_FILES
    _, meta = load_model(out / "model.npz")
    import yaml

    assert yaml.safe_load((out / "config.yaml").read_text()) == meta.settings


def test_a_file_size_limit_names_the_file_and_leaves_nothing(fault_model: Path, tmp_path: Path) -> None:
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))

    out = tmp_path / "out"
    proc = child("predict", fault_model, "-o", out / "map", "--resolution", "0.01", preexec_fn=limit)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1, stderr
    line = stderr.strip().splitlines()[-1]
    assert line.startswith(f"Error: {out}/map_") and line.endswith("cannot write: file too large (file system or "
                                                                   "`ulimit -f` limit)"), line
    assert listing(out) == []

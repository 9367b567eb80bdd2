"""Fault injection: outputs are all or nothing and only abhm's own, whatever fails.

Writers that fail half-way (a full disk, an exception in one output), commits that fail part-way,
temporaries left by killed runs, a held directory lock, ``--force`` over directories holding other
files, ``--resume`` with changed or missing settings, and text logs cut mid-line."""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from abhm_cli import atomic, render
from abhm_cli.atomic import OutputSet, atomic_open, remove_stale_temporaries
from abhm_cli.errors import OutputError
from abhm_cli.formats.carmen import CarmenReader
from abhm_cli.locking import directory_lock
from tests.conftest import FAULT_FAST
from tests.faults import FullDisk, error_line, invoke, listing

SETTINGS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
PREDICT_FILES = ["map.png", "map_colour.png", "map_hinges.png", "map_nav2.pgm", "map_nav2.yaml",
                 "map_occupancy.npy", "map_raster.json", "map_variance.npy", "map_variance.png"]


# -- the mechanism ------------------------------------------------------------------------------
def test_an_output_set_commits_all_or_rolls_back(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in "abc":
        (tmp_path / name).write_text(f"old {name}")
    real_replace = os.replace
    calls = []

    def failing_replace(src: str, dst: str) -> None:
        calls.append(dst)
        if Path(dst).name == "c":
            raise OSError(errno.EIO, "Input/output error")
        real_replace(src, dst)

    monkeypatch.setattr(atomic.os, "replace", failing_replace)
    with pytest.raises(OutputError, match="cannot write"):
        with OutputSet():
            for name in "abc":
                with atomic_open(tmp_path / name) as handle:
                    handle.write(f"new {name}")
    assert [(tmp_path / n).read_text() for n in "abc"] == ["old a", "old b", "old c"]  # a and b were undone
    assert listing(tmp_path) == ["a", "b", "c"]  # no temporary, no backup left
    monkeypatch.setattr(atomic.os, "replace", real_replace)
    with OutputSet():
        for name in "abc":
            with atomic_open(tmp_path / name) as handle:
                handle.write(f"new {name}")
    assert [(tmp_path / n).read_text() for n in "abc"] == ["new a", "new b", "new c"]


def test_stale_temporaries_are_removed_and_live_ones_kept(tmp_path: Path) -> None:
    target = tmp_path / "model.npz"
    stale = tmp_path / ".model.npz.abcd1234.tmp"
    stale.write_bytes(b"")
    live = tmp_path / ".model.npz.live5678.tmp"
    live.write_bytes(b"")
    other = tmp_path / ".model.npz.notours.bak"
    other.write_bytes(b"")
    with open(live, "rb") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)  # a writer that is still running holds its temporary
        assert remove_stale_temporaries(target) == 1
        assert listing(tmp_path) == [".model.npz.live5678.tmp", ".model.npz.notours.bak"]


def test_a_failed_write_removes_its_temporary_and_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(ZeroDivisionError):
        with atomic_open(target) as handle:
            handle.write("half")
            _ = 1 / 0
    assert target.read_text() == "old" and listing(tmp_path) == ["out.txt"]


# -- predict --------------------------------------------------------------------------------------
def test_predict_failing_on_one_output_leaves_none(fault_model: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("variance colouring failed")

    monkeypatch.setattr(render, "variance_pixels", broken)
    result = invoke("predict", fault_model, "-o", tmp_path / "out" / "map", "--resolution", "0.1")
    assert result.exit_code == 1 and "variance colouring failed" in error_line(result)
    assert not (tmp_path / "out").exists()  # not even the directory it made


def test_predict_with_force_keeps_the_old_set_when_it_fails(fault_model: Path, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    prefix = tmp_path / "map"
    assert invoke("predict", fault_model, "-o", prefix, "--resolution", "0.2").exit_code == 0
    before = {name: (tmp_path / name).read_bytes() for name in PREDICT_FILES}
    FullDisk.install(monkeypatch, lambda name: name.startswith(".map_variance.npy."), after=1000)
    result = invoke("predict", fault_model, "-o", prefix, "--resolution", "0.1", "--force")
    assert result.exit_code == 1
    assert error_line(result) == f"Error: {tmp_path / 'map_variance.npy'}: cannot write: the disk is full (no space left on device)"
    assert listing(tmp_path) == PREDICT_FILES
    assert {name: (tmp_path / name).read_bytes() for name in PREDICT_FILES} == before


@pytest.mark.parametrize("tile_cells", [1000, 30_000, 100_000])
def test_predict_streams_the_same_rasters_as_a_whole_array(fault_model: Path, tmp_path: Path, tile_cells: int,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Bit for bit whatever the tile size: users hash maps to compare them."""
    from PIL import Image

    from abhm_cli import predict
    from abhm_cli.model_file import open_model

    loaded = open_model(fault_model)
    grid = predict.RasterGrid((0.0, 0.0, 5.0, 4.0), 0.015)  # 334 x 267 cells: uneven blocks both ways
    whole = list(predict.raster_tiles(loaded.model, grid))
    assert len(whole) == 1
    p = whole[0][1]
    with monkeypatch.context() as patch:
        patch.setattr(predict, "TILE_CELLS", tile_cells)  # many tiles, an uneven last one
        assert len(list(predict.raster_tiles(loaded.model, grid))) > 1
        predict.predict_raster(loaded.model, tmp_path / "m", grid)
    occupancy = np.load(tmp_path / "m_occupancy.npy")
    variance = np.load(tmp_path / "m_variance.npy")
    assert np.array_equal(occupancy, p)
    assert np.array_equal(variance, whole[0][2])
    assert np.array_equal(np.asarray(Image.open(tmp_path / "m.png")), np.asarray(render.grey_image(p)))
    assert np.array_equal(np.asarray(Image.open(tmp_path / "m_colour.png")), np.asarray(render.colour_image(p)))
    vmax = float(np.nanpercentile(variance, 99))
    assert np.array_equal(np.asarray(Image.open(tmp_path / "m_variance.png")),
                          np.asarray(render.variance_image(variance, vmax=vmax)))


# -- build ----------------------------------------------------------------------------------------
def test_disk_full_during_a_build_names_the_file_and_keeps_what_resume_needs(
        fault_world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    with monkeypatch.context() as patch:
        FullDisk.install(patch, lambda name: name.startswith(".model.npz."))
        result = invoke("build", fault_world, "-o", out, *FAULT_FAST)
    assert result.exit_code == 1
    assert error_line(result) == (f"Error: {out / 'model.npz'}: cannot write: the disk is full (no space left on "
                                  "device); the training state is kept: make room and continue with --resume")
    assert listing(out) == ["build.json", "checkpoint.npz", "config.yaml"]  # no elbo.csv without its model
    result = invoke("build", fault_world, "-o", out, "--resume")
    assert result.exit_code == 0 and "resumed from step 20" in result.output
    assert listing(out) == ["build.json", "checkpoint.npz", "config.yaml", "elbo.csv", "elbo.png", "model.npz",
                            "poses.tum"]


def test_disk_full_before_any_checkpoint_leaves_nothing(fault_world: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    FullDisk.install(monkeypatch, lambda name: name.startswith(".checkpoint.npz."))
    out = tmp_path / "out"
    result = invoke("build", fault_world, "-o", out, *FAULT_FAST)
    assert result.exit_code == 1
    assert error_line(result) == f"Error: {out / 'checkpoint.npz'}: cannot write: the disk is full (no space left on device)"
    assert not out.exists()


def test_a_held_directory_lock_refuses_a_second_build(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    with directory_lock(out):
        result = invoke("build", fault_world, "-o", out, *FAULT_FAST)
    assert result.exit_code == 2
    assert error_line(result).startswith(f"Error: {out}: another abhm build is writing into this directory (pid {os.getpid()} on ")
    assert listing(out) == []  # the lock file goes with its holder


def test_stale_temporaries_do_not_make_a_directory_not_empty(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    for name in (".model.npz.k1ll3d00.tmp", ".checkpoint.npz.k1ll3d00.tmp"):
        (out / name).write_bytes(b"")
    result = invoke("build", fault_world, "-o", out, *FAULT_FAST)
    assert result.exit_code == 0, result.output
    assert listing(out) == ["build.json", "checkpoint.npz", "config.yaml", "elbo.csv", "elbo.png", "model.npz",
                            "poses.tum"]


def test_force_replaces_only_abhms_files_and_a_failure_leaves_the_rest(fault_world: Path, tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    assert invoke("build", fault_world, "-o", out, *FAULT_FAST).exit_code == 0
    (out / "notes.txt").write_text("mine")
    from tests.test_faults_settings import diverging_at

    with monkeypatch.context() as patch:
        diverging_at(patch, 7)
        result = invoke("build", fault_world, "-o", out, *FAULT_FAST, "--force")
    assert result.exit_code == 1 and "diverged" in error_line(result)
    assert listing(out) == ["notes.txt"]
    assert invoke("build", fault_world, "-o", out, *FAULT_FAST, "--force").exit_code == 0


def test_resume_uses_the_stored_settings_and_refuses_changes(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert invoke("build", fault_world, "-o", out, *FAULT_FAST, "--seed", "2").exit_code == 0
    (out / "model.npz").unlink()  # an interrupted build
    again = invoke("build", fault_world, "-o", out, *FAULT_FAST, "--seed", "2")
    assert again.exit_code == 2 and "unfinished build" in error_line(again) and "--resume" in error_line(again)
    for flags, name in ((["--seed", "5"], "train.seed"), (["--hinge-spacing", "0.7"], "model.hinge_spacing"),
                        (["--max-range", "9"], "samples.max_range")):
        result = invoke("build", fault_world, "-o", out, "--resume", *flags)
        assert result.exit_code == 2, result.output
        line = error_line(result)
        assert line.startswith(f"Error: {out}: --resume keeps the build's settings, but {name} would change")
    result = invoke("build", fault_world, "-o", out, "--resume", "--iterations", "30", "--threads", "1")
    assert result.exit_code == 0, result.output
    assert "resumed from step 20" in result.output
    (out / "model.npz").unlink()
    (out / "build.json").rename(out / "build.json.bak")
    result = invoke("build", fault_world, "-o", out, "--resume")
    assert result.exit_code == 2 and error_line(result).startswith(f"Error: {out / 'build.json'}: missing")
    (out / "build.json.bak").rename(out / "build.json")
    (out / "config.yaml").unlink()
    result = invoke("build", fault_world, "-o", out, "--resume")
    assert result.exit_code == 2 and error_line(result).startswith(f"Error: {out / 'config.yaml'}: missing")


def test_resume_without_a_checkpoint_starts_from_the_stored_settings(fault_world: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert invoke("build", fault_world, "-o", out, *FAULT_FAST).exit_code == 0
    reference = np.load(out / "model.npz")["weight_mean"]
    for name in ("model.npz", "checkpoint.npz", "elbo.csv", "elbo.png", "poses.tum"):
        (out / name).unlink()  # what a kill right after the settings were written leaves
    result = invoke("build", fault_world, "-o", out, "--resume")
    assert result.exit_code == 0, result.output
    assert np.array_equal(np.load(out / "model.npz")["weight_mean"], reference)


# -- simulate --force -------------------------------------------------------------------------------
def test_simulate_force_replaces_only_the_bag_files(tmp_path: Path) -> None:
    bag = tmp_path / "run"
    args = ["simulate", "-o", bag, "--width", "4", "--height", "4", "--scans", "5", "--beams", "11"]
    assert invoke(*args).exit_code == 0
    (bag / "README.txt").write_text("my notes")
    (bag / "extra.mcap").write_text("not in the metadata")
    assert invoke(*args).exit_code == 2
    result = invoke(*args, "--force", "--seed", "3")
    assert result.exit_code == 0, result.output
    assert listing(bag) == ["README.txt", "extra.mcap", "metadata.yaml", "run.mcap"]
    assert (bag / "README.txt").read_text() == "my notes"
    (tmp_path / "run.log").mkdir()
    result = invoke("simulate", "-o", tmp_path / "run.log", "--force")
    assert result.exit_code == 2 and "is a directory" in error_line(result)
    assert listing(tmp_path / "run.log") == []
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


# -- text logs cut mid-line ---------------------------------------------------------------------------
@SETTINGS
@given(st.data())
def test_a_carmen_log_cut_anywhere_reads_to_the_cut(fault_world: Path, tmp_path: Path, data: st.DataObject) -> None:
    raw = fault_world.read_bytes()
    lines = raw.splitlines(keepends=True)
    keep = data.draw(st.integers(1, len(lines) - 1))
    complete = b"".join(lines[:keep])
    fragment = lines[keep][: data.draw(st.integers(1, len(lines[keep]) - 2))]
    cut = complete + fragment
    path = tmp_path / "cut.log"
    path.write_bytes(cut)
    reader = CarmenReader(path)
    scans = list(reader)
    whole = sum(1 for line in lines[:keep] if line.startswith(b"ROBOTLASER1"))
    assert len(scans) in (whole, whole + 1)  # the cut line itself may still parse (cut in its trailer)
    if len(scans) == whole and fragment.split()[0] == b"ROBOTLASER1":  # a cut keyword is no message at all
        assert len(reader.warnings) == 1 and f"ends in the middle of line {keep + 1}" in reader.warnings[0]


def test_build_of_a_cut_log_warns_and_trains(fault_world: Path, tmp_path: Path) -> None:
    raw = fault_world.read_bytes()
    cut = tmp_path / "cut.log"
    cut.write_bytes(raw[: raw.rindex(b"ROBOTLASER1") + 40])
    result = invoke("build", cut, "-o", tmp_path / "out", *FAULT_FAST)
    assert result.exit_code == 0, result.output
    assert any(line.startswith(f"Warning: {cut}: ends in the middle of line") for line in result.output.splitlines())
    damaged = tmp_path / "damaged.log"  # the same line, complete with its newline, is malformed: refused
    damaged.write_bytes(raw[: raw.rindex(b"ROBOTLASER1") + 40] + b"\n")
    result = invoke("build", damaged, "-o", tmp_path / "out2", *FAULT_FAST)
    assert result.exit_code == 3 and "line" in error_line(result)
    _ = shutil

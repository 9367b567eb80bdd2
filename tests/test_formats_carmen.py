from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.config import InputSettings
from abhm_cli.errors import InputError
from abhm_cli.formats.carmen import CarmenReader, fit_angle_grid, flaser_angles, read_carmen, write_carmen
from abhm_cli.scan import Scan


def same_scan(a: Scan, b: Scan) -> bool:
    return (
        (a.t, a.x, a.y, a.theta) == (b.t, b.x, b.y, b.theta)
        and np.array_equal(a.angles, b.angles)
        and np.array_equal(a.ranges, b.ranges, equal_nan=True)
        and (a.max_range == b.max_range)
    )


def write_lines(tmp_path: Path, *lines: str, name: str = "run.log") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


# --- FLASER -----------------------------------------------------------------------------------------

def test_flaser_golden_scans_and_counts(golden: Path) -> None:
    reader = CarmenReader(golden / "carmen_flaser.log", InputSettings())
    scans = list(reader)
    assert [s.index for s in scans] == [0, 1, 2]
    assert [s.ranges.size for s in scans] == [8, 8, 5]
    first = scans[0]
    assert (first.t, first.x, first.y, first.theta) == (0.204947, 0.5, -0.25, 0.1)
    assert first.ranges[2] == 81.83 and first.max_range == math.inf
    assert first.source == "carmen_flaser.log"
    # 8 beams (even): ramos-ott; 5 beams (odd): inclusive
    np.testing.assert_allclose(scans[0].angles, -np.pi / 2 + np.arange(8) * np.pi / 8, atol=1e-15)
    np.testing.assert_allclose(scans[2].angles, np.linspace(-np.pi / 2, np.pi / 2, 5), atol=1e-15)
    assert dict(reader.lines_ignored) == {"comment": 4, "PARAM": 1, "ODOM": 2, "NEFF": 1, "blank": 1}
    assert reader.scans_read == 3


@pytest.mark.parametrize(
    "convention, n, first, last",
    [
        ("ramos-ott", 180, -math.pi / 2, math.pi / 2 - math.pi / 180),
        ("inclusive", 180, -math.pi / 2, math.pi / 2),
        ("auto", 180, -math.pi / 2, math.pi / 2 - math.pi / 180),
        ("auto", 181, -math.pi / 2, math.pi / 2),
        ("auto", 361, -math.pi / 2, math.pi / 2),
        ("ramos-ott", 5, -math.pi / 2, math.pi / 2 - math.pi / 5),
    ],
)
def test_flaser_angle_conventions(convention: str, n: int, first: float, last: float) -> None:
    angles = flaser_angles(n, convention, 180.0)
    assert angles.shape == (n,)
    assert angles[0] == pytest.approx(first, abs=1e-12)
    assert angles[-1] == pytest.approx(last, abs=1e-12)
    assert np.allclose(np.diff(angles), np.diff(angles)[0])


def test_flaser_fov_setting_and_explicit_convention(golden: Path) -> None:
    settings = InputSettings(flaser_angles="ramos-ott", flaser_fov_deg=360.0)
    scans = list(read_carmen(golden / "carmen_flaser.log", settings))
    np.testing.assert_allclose(scans[2].angles, -np.pi + np.arange(5) * 2 * np.pi / 5, atol=1e-15)
    with pytest.raises(ValueError):
        flaser_angles(4, "clockwise")


def test_intel_log_reads_910_scans_of_180_beams(shared_data: Path) -> None:
    reader = CarmenReader(shared_data / "intel" / "intel.gfs.log", InputSettings())
    scans = list(reader)
    assert len(scans) == 910
    assert {s.ranges.size for s in scans} == {180}
    assert reader.lines_ignored["ODOM"] == 14541 and reader.lines_ignored["NEFF"] == 910
    np.testing.assert_allclose(scans[0].angles, -np.pi / 2 + np.arange(180) * np.pi / 180, atol=1e-12)
    assert scans[0].ranges[0] == 1.09
    assert [s.index for s in scans] == list(range(910))
    # the pose after the ranges, and the ipc timestamp
    assert (scans[0].x, scans[0].y, scans[0].theta, scans[0].t) == (0.600266, -0.0320327, -0.354665, 32.9068)


# --- ROBOTLASER1 ------------------------------------------------------------------------------------

def test_robotlaser1_golden(golden: Path) -> None:
    reader = CarmenReader(golden / "carmen_robotlaser1.log")
    scans = list(reader)
    assert len(scans) == 2
    a, b = scans
    # laser pose, not the robot pose (1.9 / 2.0); t is the ipc timestamp, not the logger's
    assert (a.t, a.x, a.y, a.theta) == (10.0, 2.0, 3.0, 0.1)
    assert (b.t, b.x, b.y, b.theta) == (10.5, 2.1, 3.1, 0.2)
    assert np.array_equal(a.angles, -1.5707963267948966 + np.arange(5) * 0.7853981633974483)
    assert np.array_equal(b.angles, [-1.0, -0.5, 0.0, 0.5, 1.0])
    assert a.max_range == 30.0 and b.max_range == 20.0
    assert np.isnan(a.ranges[4]) and a.ranges[3] == 30.0
    assert np.array_equal(b.ranges, [1.1, 1.2, 1.3, 1.4, 1.5])
    assert dict(reader.lines_ignored) == {"comment": 2, "PARAM": 1, "ODOM": 1}


# --- errors -----------------------------------------------------------------------------------------

@pytest.mark.parametrize(
    "sample, expected",
    [
        ("carmen_bad_fieldcount.log", "line 4: FLASER with 3 ranges needs 14 fields, found 13"),
        ("carmen_bad_number.log", "line 2: range (field 12) is not a number: 'abc'"),
    ],
)
def test_malformed_golden_samples(golden: Path, sample: str, expected: str) -> None:
    with pytest.raises(InputError) as err:
        list(read_carmen(golden / sample, InputSettings()))
    assert err.value.message == expected
    assert err.value.path == str(golden / sample)


RL1_OK = "ROBOTLASER1 0 -1.0 2.0 0.5 20.0 0.01 0 5 1 2 3 4 5 0 2 3 0.2 2 3 0.2 0 0 0 0 0 1.5 h 1.5"


@pytest.mark.parametrize(
    "line, fragment",
    [
        ("FLASER", "FLASER needs at least 11 fields, found 1"),
        ("FLASER -1 0 0 0 0 0 0 1.0 h 1.0 x", "beam count is negative"),
        ("FLASER 2.0 1 2 0 0 0 0 0 0 1.0 h 1.0", "beam count must be an integer, found '2.0'"),
        ("FLASER 2 1 2 0 0 0 0 0 0 1.0 h 1.0 extra", "FLASER with 2 ranges needs 13 fields, found 14"),
        ("FLASER 2 1 2 nan 0 0 0 0 0 1.0 h 1.0", "laser pose is not finite"),
        ("FLASER 2 1 2 0 0 0 0 0 0 inf h 1.0", "ipc_timestamp is not finite"),
        ("ROBOTLASER1 0 -1.0 2.0 0.5", "ROBOTLASER1 needs at least 24 fields, found 5"),
        (RL1_OK.replace(" 0 5 1 2 3 4 5 0 ", " 0 5 1 2 3 4 5 2 "), "with 5 ranges and 2 remissions needs 31 fields, found 29"),
        (RL1_OK.replace(" 0 5 1 2", " 0 x 1 2"), "beam count must be an integer, found 'x'"),
        (RL1_OK.replace("-1.0 2.0 0.5", "-1.0 2.0 nan"), "start_angle and resolution must be finite"),
        (RL1_OK.replace("0 0 0 0 0 1.5 h", "0 0 0 0 0 t h"), "ipc_timestamp (field 27) is not a number: 't'"),
    ],
)
def test_malformed_lines_name_line_and_problem(tmp_path: Path, line: str, fragment: str) -> None:
    path = write_lines(tmp_path, "# header", "ODOM 0 0 0 0 0 0 1 h 1", line)
    with pytest.raises(InputError) as err:
        list(read_carmen(path, InputSettings()))
    assert err.value.message.startswith("line 3: ")
    assert fragment in err.value.message


def test_valid_robotlaser1_template_reads(tmp_path: Path) -> None:
    (scan,) = read_carmen(write_lines(tmp_path, RL1_OK), InputSettings())
    assert scan.t == 1.5 and scan.ranges.size == 5


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read_carmen(tmp_path / "absent.log", InputSettings())
    with pytest.raises(InputError, match="is a directory"):
        read_carmen(tmp_path, InputSettings())


def test_reader_streams_scans_before_a_later_bad_line(tmp_path: Path) -> None:
    path = write_lines(tmp_path, "FLASER 2 1 2 0 0 0 0 0 0 1.0 h 1.0", "FLASER 2 1 2 0 0 0 0 0 0 1.0 h")
    scans = read_carmen(path, InputSettings())
    assert next(scans).ranges.tolist() == [1.0, 2.0]
    with pytest.raises(InputError, match="line 2"):
        next(scans)


# --- writing ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("sample", ["carmen_flaser.log", "carmen_robotlaser1.log"])
def test_robotlaser1_round_trip_is_exact(golden: Path, tmp_path: Path, sample: str) -> None:
    scans = list(read_carmen(golden / sample, InputSettings()))
    out = tmp_path / "out.log"
    assert write_carmen(out, iter(scans)) == len(scans)
    back = list(read_carmen(out, InputSettings()))
    assert len(back) == len(scans)
    assert all(same_scan(a, b) for a, b in zip(scans, back))
    assert [s.source for s in back] == ["out.log"] * len(scans)


def test_flaser_round_trip_keeps_ranges_pose_time(golden: Path, tmp_path: Path) -> None:
    scans = list(read_carmen(golden / "carmen_flaser.log", InputSettings()))
    out = tmp_path / "out.log"
    assert write_carmen(out, scans, kind="FLASER") == 3
    back = list(read_carmen(out, InputSettings()))
    assert all(same_scan(a, b) for a, b in zip(scans, back))


def test_flaser_writer_loses_angles(golden: Path, tmp_path: Path) -> None:
    (scan, _) = read_carmen(golden / "carmen_robotlaser1.log")
    out = tmp_path / "out.log"
    write_carmen(out, [scan], kind="flaser")
    (back,) = read_carmen(out, InputSettings(flaser_angles="inclusive"))
    assert np.array_equal(back.ranges, scan.ranges, equal_nan=True)
    np.testing.assert_allclose(back.angles, np.linspace(-np.pi / 2, np.pi / 2, 5))
    assert back.max_range == math.inf


def test_robotlaser1_keeps_arbitrary_grids_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    scans = [
        Scan(i, 100.0 + i / 3, *rng.normal(size=3), rng.uniform(-3, 0) + np.arange(n) * rng.uniform(-0.1, 0.1), rng.uniform(0.1, 30, n), 29.5)
        for i, n in enumerate([1, 2, 7, 1081])
    ]
    # linspace is not bit-for-bit start + i*step: the fit is then within ulps, and exact from then on
    scans.append(Scan(4, 1.0, 0.0, 0.0, 0.0, np.linspace(-2.35619449, 2.35619449, 1081), np.ones(1081)))
    out = tmp_path / "grid.log"
    write_carmen(out, scans)
    back = list(read_carmen(out))
    assert all(same_scan(a, b) for a, b in zip(scans[:4], back[:4]))
    np.testing.assert_allclose(back[4].angles, scans[4].angles, rtol=0, atol=1e-13)
    write_carmen(out, back)
    assert all(same_scan(a, b) for a, b in zip(back, read_carmen(out)))


def test_fit_angle_grid_rejects_uneven_beams() -> None:
    assert fit_angle_grid(np.array([0.5])) == (0.5, 0.0)
    start, step = fit_angle_grid(-1.0 + np.arange(10) * 0.1)
    assert (start, step) == (-1.0, 0.1)
    with pytest.raises(ValueError, match="not evenly spaced"):
        fit_angle_grid(np.array([0.0, 0.1, 0.3]))


def test_write_is_atomic_and_checks_kind(tmp_path: Path) -> None:
    out = tmp_path / "out.log"
    good = Scan(0, 0.0, 0.0, 0.0, 0.0, [0.0, 0.1], [1.0, 2.0])
    bad = Scan(1, 0.0, 0.0, 0.0, 0.0, [0.0, 0.1, 0.3], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="scan 1: beam angles are not evenly spaced"):
        write_carmen(out, [good, bad])
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="kind"):
        write_carmen(out, [good], kind="RAWLASER1")
    assert list(tmp_path.iterdir()) == []

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.formats.csv_points import (
    read_points,
    read_predictions,
    read_query_points,
    write_points,
    write_predictions,
    write_query_points,
)
from abhm_cli.formats.csv_scans import HEADER, CsvScansReader, read_csv_scans, write_csv_scans
from abhm_cli.scan import LabelledPoints, Scan


def same_scan(a: Scan, b: Scan) -> bool:
    return (
        (a.t, a.x, a.y, a.theta, a.max_range) == (b.t, b.x, b.y, b.theta, b.max_range)
        and np.array_equal(a.angles, b.angles)
        and np.array_equal(a.ranges, b.ranges, equal_nan=True)
    )


def same_points(a: LabelledPoints, b: LabelledPoints) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("t", "x", "y", "occupied", "scan"))


# --- CSV scans --------------------------------------------------------------------------------------

def test_scans_golden(golden: Path) -> None:
    reader = CsvScansReader(golden / "scans.csv")
    a, b, c = list(reader)
    assert (a.index, a.t, a.x, a.y, a.theta, a.max_range) == (0, 0.0, 0.0, 0.0, 0.0, 30.0)
    assert np.array_equal(a.angles, -1.5707963267948966 + np.arange(5) * 0.7853981633974483)
    assert a.ranges[:3].tolist() == [1.0, 2.0, 3.0] and np.isnan(a.ranges[3]) and a.ranges[4] == math.inf
    assert b.ranges.tolist() == [4.0, math.inf, 4.5]  # the empty field is no return
    assert b.angles.tolist() == [-0.5, -0.25, 0.0] and b.theta == 1.5707963267948966
    assert c.ranges.tolist() == [7.25] and c.angles.tolist() == [0.0] and c.max_range == math.inf
    assert c.index == 2 and c.source == "scans.csv"
    assert dict(reader.lines_ignored) == {"comment": 2, "blank": 1}


def test_scans_round_trip(golden: Path, tmp_path: Path) -> None:
    scans = list(read_csv_scans(golden / "scans.csv"))
    out = tmp_path / "out.csv"
    assert write_csv_scans(out, iter(scans)) == 3
    assert out.read_text().splitlines()[0] == HEADER
    back = list(read_csv_scans(out))
    assert len(back) == 3 and all(same_scan(s, r) for s, r in zip(scans, back))


def test_scans_round_trip_of_random_grids(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    scans = [
        Scan(i, 1.7e9 + i * 0.025, *rng.normal(size=3), rng.uniform(-3, 0) + np.arange(n) * rng.uniform(-0.05, 0.05),
             rng.uniform(0.05, 12, n), rng.uniform(5, 80))
        for i, n in enumerate([1, 360, 1081])
    ]
    out = tmp_path / "out.csv"
    write_csv_scans(out, scans)
    assert all(same_scan(s, r) for s, r in zip(scans, read_csv_scans(out)))


@pytest.mark.parametrize(
    "sample, expected",
    [
        ("scans_bad_header.csv", f"line 1: header must be {HEADER!r}, found 't,x,y,yaw,angle_min,angle_increment,range_max,ranges...'"),
        ("scans_bad_number.csv", "line 3: y is not a number: 'north'"),
        ("scans_too_few.csv", "line 3: 7 fields; a scan needs the 7 fixed fields and at least 1 range"),
    ],
)
def test_scans_malformed_golden(golden: Path, sample: str, expected: str) -> None:
    with pytest.raises(InputError) as err:
        list(read_csv_scans(golden / sample))
    assert err.value.message == expected and err.value.path == str(golden / sample)


@pytest.mark.parametrize(
    "row, fragment",
    [
        ("0,0,0,0,-1,0.5,30,1,x,3", "line 3: range 2 (field 9) is not a number: 'x'"),
        ("0,nan,0,0,-1,0.5,30,1,2", "line 3: t, x, y, theta, angle_min and angle_increment must be finite"),
        ("0,0,0,0,-1,inf,30,1,2", "must be finite"),
        ("0,0,0,0,-1,0.5,0,1,2", "line 3: range_max must be positive"),
        ("0,0,0,0,-1,0.5,nan,1,2", "range_max must be positive"),
        ("0;0;0;0;-1;0.5;30;1;2", "line 3: 1 fields"),
    ],
)
def test_scans_malformed_rows(tmp_path: Path, row: str, fragment: str) -> None:
    path = tmp_path / "s.csv"
    path.write_text(f"{HEADER}\n0,0,0,0,-1,0.5,30,1,2\n{row}\n")
    with pytest.raises(InputError) as err:
        list(read_csv_scans(path))
    assert fragment in err.value.message


def test_scans_bom_crlf_and_spaces(tmp_path: Path) -> None:
    path = tmp_path / "s.csv"
    path.write_bytes(f"\ufeff# c\r\n{HEADER}\r\n 1.5, 2 ,3,0,-1,0.5,inf, 4 ,,nan\r\n".encode())
    (scan,) = read_csv_scans(path)
    assert (scan.t, scan.x, scan.y) == (1.5, 2.0, 3.0)
    assert scan.ranges[:2].tolist() == [4.0, math.inf] and np.isnan(scan.ranges[2])


def test_scans_without_header_or_file(tmp_path: Path) -> None:
    path = tmp_path / "s.csv"
    path.write_text("# only a comment\n\n")
    with pytest.raises(InputError, match="no header line"):
        list(read_csv_scans(path))
    with pytest.raises(InputError, match="no such file"):
        read_csv_scans(tmp_path / "absent.csv")


def test_scans_writer_refuses_uneven_or_empty_scans_atomically(tmp_path: Path) -> None:
    out = tmp_path / "s.csv"
    good = Scan(0, 0.0, 0.0, 0.0, 0.0, [0.0, 0.1], [1.0, 2.0])
    with pytest.raises(ValueError, match="scan 1: beam angles are not evenly spaced"):
        write_csv_scans(out, [good, Scan(1, 0.0, 0.0, 0.0, 0.0, [0.0, 0.2, 0.3], [1.0, 2.0, 3.0])])
    with pytest.raises(ValueError, match="no beams"):
        write_csv_scans(out, [good, Scan(2, 0.0, 0.0, 0.0, 0.0, [], [])])
    assert list(tmp_path.iterdir()) == []


# --- labelled points --------------------------------------------------------------------------------

def test_points_golden(golden: Path) -> None:
    points = read_points(golden / "points.csv")
    assert points.t.tolist() == [0.0, 0.0, 0.0, 0.5, 0.5]
    assert points.x.tolist() == [0.5, 1.0, 1.5, 2.0, 2.0]
    assert points.y.tolist() == [0.0, 0.0, 0.0, -1.0, -2.5]
    assert points.occupied.tolist() == [0, 0, 1, 0, 1] and points.occupied.dtype == np.uint8
    assert points.scan.tolist() == [0, 0, 0, 1, 1]


def test_points_round_trip(golden: Path, tmp_path: Path) -> None:
    points = read_points(golden / "points.csv")
    out = tmp_path / "p.csv"
    write_points(out, points)
    assert out.read_text().splitlines()[:2] == ["t,x,y,occupied", "0.0,0.5,0.0,0"]
    assert same_points(points, read_points(out))


@pytest.mark.parametrize(
    "sample, expected",
    [
        ("points_bad_label.csv", "line 3: occupied must be 0 or 1, found '0.5'"),
        ("points_bad_fields.csv", "line 3: 3 fields, expected 4 (t,x,y,occupied)"),
        ("scans.csv", "line 2: header must be 't,x,y,occupied', found 't,x,y,theta,angle_min,angle_increment,range_max,ranges...'"),
    ],
)
def test_points_malformed_golden(golden: Path, sample: str, expected: str) -> None:
    with pytest.raises(InputError) as err:
        read_points(golden / sample)
    assert err.value.message == expected


@pytest.mark.parametrize(
    "row, expected",
    [
        ("1,2,3,2", "line 4: occupied must be 0 or 1, found '2'"),
        ("1,2,3,-1", "line 4: occupied must be 0 or 1, found '-1'"),
        ("1,2,3,yes", "line 4: occupied is not a number: 'yes'"),
        ("1,abc,3,1", "line 4: x is not a number: 'abc'"),
        ("1,2,nan,1", "line 4: y must be finite, found 'nan'"),
        ("inf,2,3,1", "line 4: t must be finite, found 'inf'"),
        ("1,2,3,1,5", "line 4: 5 fields, expected 4 (t,x,y,occupied)"),
        ("1,,3,1", "line 4: x is not a number: ''"),
    ],
)
def test_points_malformed_rows(tmp_path: Path, row: str, expected: str) -> None:
    path = tmp_path / "p.csv"
    path.write_text(f"# c\nt,x,y,occupied\n0,0,0,1\n{row}\n0,1,1,0\n")
    with pytest.raises(InputError) as err:
        read_points(path)
    assert err.value.message == expected


def test_points_tolerate_blank_lines_crlf_and_header_only(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_bytes(b"\xef\xbb\xbft, x, y, occupied\r\n0,1,2,1\r\n   \r\n# mid\r\n0.5,3,4,0.0\r\n")
    points = read_points(path)
    assert points.x.tolist() == [1.0, 3.0] and points.occupied.tolist() == [1, 0]
    path.write_text("t,x,y,occupied\n")
    assert len(read_points(path)) == 0
    path.write_text("")
    with pytest.raises(InputError, match="no header line"):
        read_points(path)


def test_points_bulk_read_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 200_000
    points = LabelledPoints(np.repeat(1.7e9 + np.arange(n // 200) * 0.1, 200), rng.normal(size=n) * 20,
                            rng.normal(size=n) * 20, rng.integers(0, 2, n))
    path = tmp_path / "big.csv"
    write_points(path, points)
    back = read_points(path)
    assert same_points(points, back)


# --- query points and predictions -------------------------------------------------------------------

def test_query_golden_keeps_order_and_duplicates(golden: Path) -> None:
    xy = read_query_points(golden / "query.csv")
    assert xy.dtype == np.float64 and xy.shape == (4, 2)
    assert xy.tolist() == [[1.5, 0.0], [-2.25, 3.0], [0.0, 0.0], [1.5, 0.0]]


def test_query_malformed(golden: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError) as err:
        read_query_points(golden / "query_bad.csv")
    assert err.value.message == "line 3: y must be finite, found 'nan'"
    path = tmp_path / "q.csv"
    path.write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InputError, match="line 1: header must be 'x,y'"):
        read_query_points(path)
    path.write_text("x,y\n1,2\n1,2,3\n")
    with pytest.raises(InputError, match="line 3: 3 fields, expected 2"):
        read_query_points(path)


def test_predictions_follow_query_order(golden: Path, tmp_path: Path) -> None:
    xy = read_query_points(golden / "query.csv")
    occupancy = np.array([0.93, np.nan, 0.02, 0.93])      # NaN: the second point is unknown
    variance = np.array([0.01, 0.25, 0.005, 0.01])
    out = tmp_path / "pred.csv"
    write_predictions(out, xy, occupancy, variance)
    assert out.read_text() == (golden / "predictions.csv").read_text()
    got_xy, got_occ, got_var = read_predictions(out)
    assert np.array_equal(got_xy, xy) and np.array_equal(got_occ, occupancy, equal_nan=True)
    assert np.array_equal(got_var, variance)
    # the files of abhm 0.1 (no known column) still read
    old_xy, old_occ, _ = read_predictions(golden / "predictions_v0.1.csv")
    assert np.array_equal(old_xy, xy) and old_occ.tolist() == [0.93, 0.5, 0.02, 0.93]


def test_predictions_and_query_round_trip_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    xy = rng.normal(size=(1000, 2)) * 1e3
    occupancy, variance = rng.uniform(size=1000), rng.uniform(size=1000) / 4
    write_query_points(tmp_path / "q.csv", xy)
    assert np.array_equal(read_query_points(tmp_path / "q.csv"), xy)
    write_predictions(tmp_path / "p.csv", xy, occupancy.astype(np.float32), variance)
    got_xy, got_occ, got_var = read_predictions(tmp_path / "p.csv")
    assert np.array_equal(got_xy, xy) and np.array_equal(got_occ, occupancy.astype(np.float32))
    assert np.array_equal(got_var, variance)


def test_predictions_shape_checks(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="3 points, 2 occupancies"):
        write_predictions(tmp_path / "p.csv", np.zeros((3, 2)), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        write_predictions(tmp_path / "p.csv", np.zeros(3), np.zeros(3), np.zeros(3))
    assert list(tmp_path.iterdir()) == []

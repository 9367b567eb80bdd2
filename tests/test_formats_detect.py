from __future__ import annotations

from pathlib import Path

import pytest

from abhm_cli.errors import InputError
from abhm_cli.formats.detect import EXPECTED, FORMATS, SNIFF_BYTES, detect_format


def write(tmp_path: Path, name: str, content: str | bytes) -> Path:
    path = tmp_path / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


@pytest.mark.parametrize(
    "sample, expected",
    [
        ("carmen_flaser.log", "carmen"),
        ("carmen_robotlaser1.log", "carmen"),
        ("carmen_bad_fieldcount.log", "carmen"),
        ("scans.csv", "csv-scans"),
        ("scans_bad_number.csv", "csv-scans"),
        ("points.csv", "csv-points"),
        ("points_bad_label.csv", "csv-points"),
    ],
)
def test_golden_samples(golden: Path, sample: str, expected: str) -> None:
    assert detect_format(golden / sample) == expected
    assert expected in FORMATS


def test_real_intel_log(shared_data: Path) -> None:
    assert detect_format(shared_data / "intel" / "intel.gfs.log") == "carmen"


@pytest.mark.parametrize(
    "name, content, expected",
    [
        # content wins over the extension
        ("run.csv", "ODOM 0 0 0 0 0 0 1 h 1\n", "carmen"),
        ("run.txt", "# c\n\nPARAM robot_width 0.5 h 0\n", "carmen"),
        ("pts.log", "t,x,y,occupied\n0,1,2,1\n", "csv-points"),
        ("scans.dat", "t,x,y,theta,angle_min,angle_increment,range_max,ranges...\n", "csv-scans"),
        ("scans.csv", " T, X, Y, Theta,angle_min\n", "csv-scans"),  # the reader then names the header problem
        ("bom.csv", "\ufeff# c\nt,x,y,occupied\n", "csv-points"),
        # unknown message types: a known one later in the sample, or the extension, decides
        ("odd.txt", "FOOBAR 1 2 3\nFLASER 2 1 2 0 0 0 0 0 0 1 h 1\n", "carmen"),
        ("odd.log", "FOOBAR 1 2 3\nBAZ 4\n", "carmen"),
        ("odd.clf", "FOOBAR 1 2 3\n", "carmen"),
        ("only_comments.log", "# CARMEN Logfile\n# nothing yet\n", "carmen"),
    ],
)
def test_content_then_extension(tmp_path: Path, name: str, content: str, expected: str) -> None:
    assert detect_format(write(tmp_path, name, content)) == expected


@pytest.mark.parametrize(
    "name, content, why",
    [
        ("odd.txt", "FOOBAR 1 2 3\nBAZ 4\n", "first line starts with 'FOOBAR'"),
        ("q.csv", "x,y\n1,2\n", "CSV header 'x,y' is neither"),
        ("notes.txt", "hello world\n", "first line 'hello world' is not a CARMEN message or a CSV header"),
        ("only_comments.csv", "# nothing\n", "only comments or blank lines"),
        ("b.bin", b"\x00\x01\x02binary", "binary content"),
        ("run.bag", b"#ROSBAG V2.0\n\x00\x00", "binary content (looks like a ROS1 bag)"),
        ("run.mcap", b"\x89MCAP0\r\n", "looks like an MCAP file"),
        ("run.db3", b"SQLite format 3\x00", "looks like an SQLite database"),
        ("latin.txt", b"\xff\xfe\xfa garbage", "not UTF-8 text"),
    ],
)
def test_unknown_content(tmp_path: Path, name: str, content: str | bytes, why: str) -> None:
    with pytest.raises(InputError) as err:
        detect_format(write(tmp_path, name, content))
    assert err.value.message.startswith("unknown format: ")
    assert why in err.value.message
    assert err.value.message.endswith(f"; {EXPECTED}")


def test_missing_empty_and_directory(tmp_path: Path) -> None:
    with pytest.raises(InputError) as err:
        detect_format(tmp_path / "absent.log")
    assert err.value.message == "no such file"
    for content in ("", "  \n\n"):
        with pytest.raises(InputError) as err:
            detect_format(write(tmp_path, "empty.log", content))
        assert err.value.message == "empty file"
    with pytest.raises(InputError) as err:
        detect_format(tmp_path)
    assert err.value.message == f"unknown format: a directory; {EXPECTED}"


def test_reads_only_the_first_bytes(tmp_path: Path) -> None:
    long_header = "# padding\n" * (SNIFF_BYTES // 10 + 10)
    path = write(tmp_path, "late.txt", long_header + "t,x,y,occupied\n")
    with pytest.raises(InputError, match="no data in the first"):
        detect_format(path)
    # a multi-byte character cut at the end of the sample is not "binary"
    path = write(tmp_path, "cut.csv", "t,x,y,occupied\n# " + "é" * SNIFF_BYTES + "\n")
    assert detect_format(path) == "csv-points"

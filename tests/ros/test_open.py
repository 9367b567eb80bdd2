"""Which container a path is, and the errors for what is none."""

from __future__ import annotations

from pathlib import Path

import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import is_ros_log, write_ros_log
from tests.ros.helpers import make_scans, read


def test_is_ros_log(tmp_path: Path) -> None:
    write_ros_log(tmp_path / "b", make_scans(3), container="ros2-sqlite3")
    assert is_ros_log(tmp_path / "b")
    for name in ("a.bag", "a.db3", "a.MCAP"):
        (tmp_path / name).write_bytes(b"x")
        assert is_ros_log(tmp_path / name)
    (tmp_path / "c.log").write_text("FLASER 0")
    (tmp_path / "d").mkdir()
    assert not is_ros_log(tmp_path / "c.log") and not is_ros_log(tmp_path / "d")
    (tmp_path / "d" / "run_0.mcap").write_bytes(b"x")  # a recording that was never closed
    assert is_ros_log(tmp_path / "d")


@pytest.mark.parametrize("name,content,message", [
    ("e.bag", b"", "empty file"),
    ("e.mcap", b"", "empty file"),
    ("e.db3", b"", "empty file"),
    ("old.bag", b"#ROSRECORD V1.2\n" + bytes(64), r"ROS bag format 1.2 \(#ROSRECORD V1.2\), which abhm does not "
     r"read; convert it to format 2.0 with ROS 1's `rosbag reindex FILE`"),
    ("older.bag", b"#ROSRECORD V1.1\n" + bytes(64), r"format 1.1 \(#ROSRECORD V1.1\), which abhm does not read and "
     r"ROS 1's rosbag does not convert either"),
    ("oldest.bag", b"#ROSLOG V1.0\n" + bytes(64), r"format 1.0 \(#ROSLOG V1.0\)"),
    ("future.bag", b"#ROSBAG V3.0\n" + bytes(64), r"format 3.0 \(#ROSBAG V3.0\) is newer than 2.0"),
    ("old_named.db3", b"#ROSRECORD V1.2\n" + bytes(64), r"ROS bag format 1.2"),  # the content decides
    ("j.bag", b"not a bag at all", "not a ROS bag"),
    ("j.mcap", b"not an mcap file", "not an MCAP file"),
    ("j.db3", b"not sqlite either", "not an SQLite database"),
])
def test_bad_files_raise_input_error(tmp_path: Path, name: str, content: bytes, message: str) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(InputError, match=message) as info:
        read(path)
    assert info.value.path == str(path)


def test_missing_and_non_bag_directory(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        read(tmp_path / "nope.bag")
    (tmp_path / "dir").mkdir()
    with pytest.raises(InputError, match="without metadata.yaml is not a rosbag2 bag"):
        read(tmp_path / "dir")
    with pytest.raises(InputError, match="no ROS log given"):
        read([])

"""rosbag2 directories and .db3 files through rosbags."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
import yaml

from abhm_cli.errors import InputError
from abhm_cli.ros import is_ros_log, open_ros_log, write_ros_log
from tests.ros.helpers import assert_poses, make_scans, read


@pytest.mark.parametrize("container", ["ros2-mcap", "ros2-sqlite3"])
def test_rosbag2_directory_without_metadata(tmp_path: Path, container: str) -> None:
    scans = make_scans(8)
    path = tmp_path / "unclosed"
    write_ros_log(path, scans, container=container)
    (path / "metadata.yaml").unlink()
    assert is_ros_log(path)
    got, stats = read(path)
    assert_poses(got, scans)
    assert any("no metadata.yaml" in w for w in stats.warnings)


def test_sqlite_bag_without_definitions_uses_the_typestore(tmp_path: Path) -> None:
    scans = make_scans(6)
    path = tmp_path / "humble"
    write_ros_log(path, scans, container="ros2-sqlite3")
    with sqlite3.connect(path / "humble.db3") as db:  # as a Humble recorder leaves it: no definitions,
        db.execute("DELETE FROM message_definitions")
    meta = path / "metadata.yaml"  # and no type hashes
    info = yaml.safe_load(meta.read_text())
    for topic in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
        del topic["topic_metadata"]["type_description_hash"]
    meta.write_text(yaml.safe_dump(info))
    log = open_ros_log(path)
    try:
        assert log.topics["/scan"].msgtype == "sensor_msgs/msg/LaserScan"
    finally:
        log.close()
    got, _ = read(path, typestore="ros2_humble")
    assert_poses(got, scans)
    with pytest.raises(InputError):  # the definitions really are gone: an empty store cannot decode
        read(path, typestore="empty")

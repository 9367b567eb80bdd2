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


def test_rosbag2_mcap_chunk_crc_mismatch_ends_the_read_with_a_warning(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    scans = make_scans(800, beams=720)  # rosbags closes a chunk at 1 MiB: three chunks
    path = tmp_path / "crc"
    write_ros_log(path, scans, container="ros2-mcap")
    file = path / "crc.mcap"
    with open(file, "rb") as stream:
        chunk = make_reader(stream).get_summary().chunk_indexes[-1]  # type: ignore[union-attr]
    raw = bytearray(file.read_bytes())
    crc_at = chunk.chunk_start_offset + 1 + 8 + 3 * 8  # opcode, record length, start, end, uncompressed size
    assert raw[crc_at:crc_at + 4] == bytes(4)  # rosbags records no CRC: give the last chunk a wrong one
    raw[crc_at:crc_at + 4] = (12345).to_bytes(4, "little")
    file.write_bytes(bytes(raw))
    got, stats = read(path)
    assert 0 < len(got) < len(scans)
    assert_poses(got, scans[: len(got)])
    assert any("stopped reading" in w and "checksum mismatch" in w for w in stats.warnings)

"""MCAP files: chunks, cut files, files without a summary."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import open_ros_log, write_ros_log
from tests.ros.helpers import NAMES, assert_poses, big_scans, make_scans, read


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_mcap_chunks_read_ahead_give_every_message_in_order(tmp_path: Path, compression: str) -> None:
    # many small chunks (decompressed ahead in a thread), checked against the mcap library's reader
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    rng = np.random.default_rng(7)
    path = tmp_path / "many_chunks.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=4096, compression=getattr(CompressionType, compression.upper()))
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("pkg/msg/Blob", "ros2msg", b"uint8[] data")
        channels = [writer.register_channel(topic, "cdr", schema) for topic in ("/a", "/b")]
        for i in range(600):
            payload = rng.integers(0, 255, int(rng.integers(10, 900)), dtype=np.uint8).tobytes()
            writer.add_message(channels[i % 3 == 0], log_time=1000 + i, data=payload, publish_time=1000 + i)
        writer.finish()
    with open(path, "rb") as stream:
        want = [(c.topic, m.log_time, bytes(m.data)) for _, c, m in make_reader(stream).iter_messages(log_time_order=False)]
    def messages(path: Path, topics: list[str]) -> tuple[list[tuple[str, int, bytes]], list[str]]:
        with open_ros_log(path) as log:
            return [(m.topic, m.log_time, bytes(m.data)) for m in log.messages(topics)], log.warnings

    got, warnings = messages(path, ["/a", "/b"])
    assert got == want and len(got) == 600 and warnings == []
    assert messages(path, ["/b"])[0] == [w for w in want if w[0] == "/b"]
    raw = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(raw[: len(raw) // 2])
    prefix, warnings = messages(tmp_path / "cut.mcap", ["/a", "/b"])
    assert any("truncated" in w and "before the cut" in w for w in warnings)
    assert 100 < len(prefix) < 600 and prefix == want[: len(prefix)]


@pytest.mark.parametrize("container", ["mcap", "mcap-ros1", "ros2-mcap"])
def test_truncated_mcap_reads_up_to_the_cut(tmp_path: Path, container: str) -> None:
    scans = big_scans()
    path = tmp_path / NAMES[container]
    write_ros_log(path, scans, container=container)
    file = path / f"{path.name}.mcap" if path.is_dir() else path
    raw = file.read_bytes()
    file.write_bytes(raw[: int(len(raw) * 0.6)])
    got, stats = read(path)
    assert 40 < len(got) < 150
    assert_poses(got, scans[: len(got)])
    assert any("truncated" in w and "before the cut" in w for w in stats.warnings)
    file.write_bytes(raw[:60])
    with pytest.raises(InputError, match="no complete message"):
        read(path)


def test_unindexed_mcap_is_scanned(tmp_path: Path) -> None:
    scans = make_scans(10)
    path = tmp_path / "a.mcap"
    write_ros_log(path, scans, container="mcap")
    raw = bytearray(path.read_bytes())
    footer = len(raw) - 37
    raw[footer + 9:footer + 17] = bytes(8)  # summary_start = 0: no summary section
    path.write_bytes(bytes(raw))
    got, stats = read(path)
    assert_poses(got, scans)
    assert any("unindexed" in w for w in stats.warnings)


@pytest.mark.parametrize("indexed", [True, False])
def test_a_chunk_crc_mismatch_ends_the_read_with_a_warning(tmp_path: Path, indexed: bool) -> None:
    from mcap.writer import CompressionType, IndexType, Writer

    path = tmp_path / "crc.mcap"
    unindexed = {"index_types": IndexType.NONE, "repeat_channels": False, "repeat_schemas": False,
                 "use_statistics": False, "use_summary_offsets": False}
    with open(path, "wb") as stream:
        writer = Writer(stream, chunk_size=2048, compression=CompressionType.NONE, **({} if indexed else unindexed))
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema("pkg/msg/Blob", "ros2msg", b"uint8[] data")
        channel = writer.register_channel("/a", "cdr", schema)
        for i in range(100):
            writer.add_message(channel, log_time=i, data=bytes([i]) * 200 + b"MARK%03d" % i, publish_time=i)
        writer.finish()
    raw = bytearray(path.read_bytes())
    raw[raw.index(b"MARK050")] ^= 0xFF  # one bit of message 50 changes: its chunk no longer checks out
    path.write_bytes(bytes(raw))
    with open_ros_log(path) as log:
        got = [m.log_time for m in log.messages(["/a"])]
        warnings = log.warnings
    assert 30 < len(got) <= 50 and got == list(range(len(got)))
    assert len(warnings) == 1 and "crc validation failed" in warnings[0]
    assert ("stopped reading" if indexed else "before the damage") in warnings[0]


def test_a_chunk_index_pointing_elsewhere_ends_the_read_with_a_warning(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap.records import ChunkIndex

    path = tmp_path / "a.mcap"
    write_ros_log(path, make_scans(10), container="mcap")
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    (index,) = summary.chunk_indexes
    raw = bytearray(path.read_bytes())
    # the chunk index record names its chunk's offset first: point it at the header record instead
    record = raw.rindex(int(index.chunk_start_offset).to_bytes(8, "little"))
    raw[record:record + 8] = (8).to_bytes(8, "little")
    (tmp_path / "crc.mcap").write_bytes(bytes(raw))
    got, stats = read(tmp_path / "crc.mcap")  # the footer's summary CRC shows it: the data section is streamed
    assert len(got) == 10 and any("without a readable summary" in w for w in stats.warnings)
    raw[len(raw) - 12:len(raw) - 8] = bytes(4)  # a summary without its CRC: the index is believed
    path.write_bytes(bytes(raw))
    with open(path, "rb") as stream:
        assert [isinstance(c, ChunkIndex) and c.chunk_start_offset for c in make_reader(stream).get_summary().chunk_indexes] == [8]
    with open_ros_log(path) as log:
        assert list(log.messages(["/scan"])) == []
        assert any("stopped reading" in w and "points at no chunk" in w for w in log.warnings)
    with pytest.raises(InputError, match="no message on /scan could be decoded"):
        read(path)

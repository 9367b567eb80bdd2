"""Damaged MCAP files (bare ROS 2, ROS 1 profile, a rosbag2 directory's storage): bytes flipped
inside chunks and files cut past their middle, at generated offsets. The rule is the one of cut and
damaged ROS 1 bags: what comes before the damage is read, with a warning naming where the read
stopped; a file with nothing readable before it is bad input (exit 3), naming the file and where.
Never an internal error."""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from abhm_cli.errors import InputError
from abhm_cli.ros import write_ros_log
from abhm_cli.ros.write import ROS2_TYPESTORE
from abhm_cli.scan import Scan
from tests.faults import error_line, invoke, listing
from tests.ros.helpers import assert_poses, make_scans, read

SEED = 24
BARE = {"mcap": "bare.mcap", "mcap-ros1": "ros1.mcap"}


def chunks_of(file: Path) -> list[tuple[int, int, int]]:
    """(chunk offset, where its compressed records start, their end) of every chunk, from the summary."""
    from mcap.reader import make_reader

    with open(file, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    out = []
    for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        # opcode, length; start, end, uncompressed size, crc; compression string; records length
        data = index.chunk_start_offset + 9 + 28 + 4 + len(index.compression) + 8
        out.append((index.chunk_start_offset, data, data + index.compressed_size))
    return out


def bare_mcap(tmp_path: Path, container: str) -> tuple[Path, list[Scan]]:
    scans = make_scans(120, beams=361, seed=3)
    path = tmp_path / "source" / BARE[container]
    path.parent.mkdir()
    write_ros_log(path, scans, container=container, mcap_chunk_size=16384)
    return path, scans


def rosbag2_mcap(tmp_path: Path) -> tuple[Path, list[Scan]]:
    """A rosbag2 directory, MCAP storage with zstd chunks (rosbags closes a chunk past 1 MiB of records)."""
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from abhm_cli.ros import typestore
    from abhm_cli.ros.write import _Builder

    scans = make_scans(700, beams=720, seed=3)
    store = typestore(ROS2_TYPESTORE)
    build = _Builder(store, False, "laserscan", (0.2, 0.0, 0.0))
    path = tmp_path / "source" / "bag"
    path.parent.mkdir()
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    topics = [("/scan", "sensor_msgs/msg/LaserScan"), ("/odom", "nav_msgs/msg/Odometry"),
              ("/tf", "tf2_msgs/msg/TFMessage"), ("/tf_static", "tf2_msgs/msg/TFMessage")]
    with writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype in topics}
        for topic, stamp, data in build.records(scans):
            writer.write(conns[topic], stamp, data)
    return path, scans


def damaged_copy(source: Path, tmp_path: Path, name: str, change: Any) -> Path:
    """A copy of the log ``source`` (a file or a rosbag2 directory) whose MCAP file ``change`` rewrites."""
    target = tmp_path / name
    if source.is_dir():
        shutil.copytree(source, target)
        file = target / f"{source.name}.mcap"
    else:
        shutil.copy(source, target)
        file = target
    file.write_bytes(change(file.read_bytes()))
    return target


def flipped(at: int) -> Any:
    def change(raw: bytes) -> bytes:
        out = bytearray(raw)
        out[at] ^= 0xFF
        out[at + 1] ^= 0x5A
        return bytes(out)
    return change


def check_read(path: Path, scans: list[Scan], chunk: int | None, first: bool) -> str:
    """Read ``path``: a prefix of ``scans`` with a warning naming the chunk at byte ``chunk`` (any
    stop when None), or, when the damage is in the ``first`` chunk, exit 3 naming the file and where."""
    try:
        got, stats = read(path)
    except InputError as exc:
        assert first, f"{path}: {exc}"
        assert exc.path == str(path)
        assert "the read stopped at damage" in exc.message
        if chunk is not None:
            assert f"the chunk at byte {chunk}:" in exc.message
        return exc.message
    assert 0 < len(got) <= len(scans)
    assert_poses(got, scans[: len(got)])
    stops = [w for w in stats.warnings if "stopped reading" in w]
    if chunk is not None:
        assert len(got) < len(scans)
        assert stops and all(f"the chunk at byte {chunk}:" in w for w in stops), stats.warnings
    return "; ".join(stats.warnings)


@pytest.mark.parametrize("container", ["mcap", "mcap-ros1"])
def test_bytes_flipped_inside_any_chunk_read_up_to_it(tmp_path: Path, container: str) -> None:
    # every chunk has a CRC: a flip anywhere in its compressed records is found, in that chunk
    source, scans = bare_mcap(tmp_path, container)
    chunks = chunks_of(source)
    assert len(chunks) >= 8
    rng = np.random.default_rng(SEED)
    cases = [(k, int(rng.integers(start, end - 1))) for k in rng.permutation(len(chunks))[:10]
             for start, end in [chunks[k][1:]]]
    cases += [(k, chunks[k][1]) for k in (0, len(chunks) // 2)]  # the zstd frame's magic number
    for i, (k, at) in enumerate(cases):
        path = damaged_copy(source, tmp_path, f"flip{i}.mcap", flipped(at))
        check_read(path, scans, chunks[k][0], first=k == 0)


@pytest.mark.parametrize("container", ["mcap", "mcap-ros1"])
def test_files_cut_past_the_middle_read_up_to_the_cut(tmp_path: Path, container: str) -> None:
    source, scans = bare_mcap(tmp_path, container)
    size = source.stat().st_size
    rng = np.random.default_rng(SEED)
    for i, cut in enumerate(sorted(int(c) for c in rng.integers(size // 2, size, 12))):
        path = damaged_copy(source, tmp_path, f"cut{i}.mcap", lambda raw, cut=cut: raw[:cut])
        got, stats = read(path)
        assert len(scans) // 3 < len(got) <= len(scans)
        assert_poses(got, scans[: len(got)])
        assert any("truncated" in w and "before the cut" in w for w in stats.warnings), stats.warnings


def test_rosbag2_mcap_storage_damaged_reads_up_to_it(tmp_path: Path) -> None:
    source, scans = rosbag2_mcap(tmp_path)
    file = source / f"{source.name}.mcap"
    chunks = chunks_of(file)
    assert len(chunks) >= 3
    for k, (_, data, _) in enumerate(chunks):  # the zstd magic of each chunk: it cannot decompress
        path = damaged_copy(source, tmp_path, f"magic{k}", flipped(data))
        text = check_read(path, scans, None, first=k == 0)
        assert ("before the first message" if k == 0 else "after the message logged at") in text
    rng = np.random.default_rng(SEED)
    for i, at in enumerate(int(a) for a in rng.integers(chunks[0][1], chunks[-1][2], 6)):
        # rosbags writes no chunk CRC: a flip may go unseen (a garbled scan is skipped), never an internal error
        path = damaged_copy(source, tmp_path, f"flip{i}", flipped(at))
        try:
            read(path)
        except InputError as exc:
            assert exc.path == str(path) and "the read stopped at damage" in exc.message
    size = file.stat().st_size
    for i, cut in enumerate(int(c) for c in rng.integers(size // 2, size, 4)):
        path = damaged_copy(source, tmp_path, f"cut{i}", lambda raw, cut=cut: raw[:cut])
        got, stats = read(path)
        assert len(scans) // 3 < len(got) < len(scans)
        assert_poses(got, scans[: len(got)])
        assert any("truncated" in w and "before the cut" in w for w in stats.warnings), stats.warnings


@pytest.mark.parametrize("container", ["mcap", "mcap-ros1"])
def test_cli_damaged_first_chunk_is_bad_input_naming_the_chunk(tmp_path: Path, container: str) -> None:
    source, _ = bare_mcap(tmp_path, container)
    offset, data, _ = chunks_of(source)[0]
    path = damaged_copy(source, tmp_path, "damaged.mcap", flipped(data))
    out = tmp_path / "out"
    result = invoke("build", path, "-o", out, "--iterations", 5)
    assert result.exit_code == 3
    assert error_line(result) == (
        f"Error: {path}: no message on /scan could be decoded; the read stopped at damage: the chunk at byte "
        f"{offset}: its zstd data does not start with a zstd frame")
    assert listing(out) == []
    result = invoke("inspect", "--strict", path)  # reports it, and fails as build would
    assert result.exit_code == 3
    assert error_line(result) == (f"Error: {path}: build would fail: no message on /scan could be decoded; the read "
                                  f"stopped at damage: the chunk at byte {offset}: its zstd data does not start with "
                                  "a zstd frame")


@pytest.mark.parametrize("container", ["mcap", "mcap-ros1"])
def test_cli_damage_later_builds_with_a_warning_naming_the_chunk(tmp_path: Path, container: str) -> None:
    source, _ = bare_mcap(tmp_path, container)
    offset, data, _ = chunks_of(source)[5]
    path = damaged_copy(source, tmp_path, "damaged.mcap", flipped(data))
    out = tmp_path / "out"
    result = invoke("build", path, "-o", out, "--iterations", 5)
    assert result.exit_code == 0, result.output
    assert (f"Warning: {path}: stopped reading after" in result.output
            and f"of /scan: the chunk at byte {offset}: its zstd data does not start with a zstd frame" in result.output)
    assert "model.npz" in listing(out)


def test_a_chunk_claiming_a_huge_size_is_damage_not_an_allocation(tmp_path: Path) -> None:
    # a flipped uncompressed-size field (and a record length): refused before anything is allocated
    source, scans = bare_mcap(tmp_path, "mcap")
    chunks = chunks_of(source)
    offset = chunks[3][0]

    def huge_size(raw: bytes) -> bytes:
        out = bytearray(raw)
        out[offset + 9 + 16:offset + 9 + 24] = (1 << 62).to_bytes(8, "little")
        return bytes(out)

    path = damaged_copy(source, tmp_path, "huge.mcap", huge_size)
    got, stats = read(path)
    assert_poses(got, scans[: len(got)])
    assert any(f"the chunk at byte {offset}: it claims 4194304.0 TB uncompressed" in w for w in stats.warnings)

    def huge_length(raw: bytes) -> bytes:
        out = bytearray(raw)
        out[offset + 1:offset + 9] = (1 << 61).to_bytes(8, "little")
        return bytes(out)

    path = damaged_copy(source, tmp_path, "long.mcap", huge_length)
    got, stats = read(path)
    assert_poses(got, scans[: len(got)])
    assert any(f"the chunk at byte {offset} cannot be read" in w for w in stats.warnings), stats.warnings


def test_a_damaged_bag_chunk_is_named_as_an_mcap_chunk_is(tmp_path: Path) -> None:
    # the same mechanism for ROS 1 bags: the read stops at the chunk, and says which
    from tests.ros.helpers import minute_bag

    full = minute_bag(tmp_path / "full.bag", "bz2")
    raw = bytearray(full.read_bytes())
    data = [i for i in range(len(raw)) if raw.startswith(b"BZh9", i)][-1]
    raw[data:data + 4] = b"XXXX"
    (tmp_path / "damaged.bag").write_bytes(bytes(raw))
    got, stats = read(tmp_path / "damaged.bag")
    assert_poses(got, read(full)[0][: len(got)])
    stops = [w for w in stats.warnings if "stopped reading" in w]
    assert stops and all(re.search(r"the chunk at byte \d+: its bz2 data does not decompress", w) for w in stops)


@pytest.mark.parametrize("container", ["mcap", "ros2-mcap"])
def test_a_damaged_summary_is_read_past_by_scanning_the_file(tmp_path: Path, container: str) -> None:
    # flips in the summary section (schemas, channels, statistics, chunk indexes at the end of the
    # file), and a summary record whose length field claims 2^62 bytes: the footer's summary CRC
    # shows the damage and the data section is streamed, every message read. rosbags writes no
    # summary CRC: there a flip in a channel record can go unseen (never an internal error)
    scans = make_scans(60, beams=361, seed=3)
    source = tmp_path / "source" / ("bare.mcap" if container == "mcap" else "bag")
    source.parent.mkdir()
    write_ros_log(source, scans, container=container, mcap_chunk_size=16384)
    file = source / "bag.mcap" if source.is_dir() else source
    raw = file.read_bytes()
    footer = len(raw) - 8 - 29  # the footer record: opcode, length, summary start, summary offset start, crc
    summary = int.from_bytes(raw[footer + 9:footer + 17], "little")
    assert 0 < summary < footer

    def huge_record(raw: bytes) -> bytes:
        out = bytearray(raw)
        out[summary + 1:summary + 9] = (1 << 62).to_bytes(8, "little")
        return bytes(out)

    rng = np.random.default_rng(SEED)
    changes = [huge_record, *(flipped(int(at)) for at in rng.integers(summary, footer, 10))]
    for i, change in enumerate(changes):
        path = damaged_copy(source, tmp_path, f"summary{i}{source.suffix}", change)
        try:
            got, stats = read(path)
        except InputError as exc:
            assert container == "ros2-mcap" and exc.path == str(path), exc
            continue
        if container == "mcap" or change is huge_record:
            assert_poses(got, scans)
            assert any("without a readable summary" in w for w in stats.warnings), stats.warnings


def test_a_damaged_bag_index_is_read_past_record_by_record(tmp_path: Path) -> None:
    # a connection record of the index section without its conn field: the index is not believed,
    # the bag is read record by record (it was "cannot read the log: b'conn'")
    scans = make_scans(60, beams=361, seed=3)
    full = tmp_path / "full.bag"
    write_ros_log(full, scans, container="ros1")
    raw = bytearray(full.read_bytes())
    at = raw.rindex(b"conn=")
    raw[at:at + 5] = b"conx="
    damaged = tmp_path / "damaged.bag"
    damaged.write_bytes(bytes(raw))
    got, stats = read(damaged)
    assert_poses(got, scans)
    assert any("the bag has a damaged index (a truncated file?): read record by record" in w for w in stats.warnings)


def test_a_bag_cut_before_its_first_scan_says_where_the_read_stopped(tmp_path: Path) -> None:
    from tests.ros.helpers import LS, Msgs, moving_tf, write_custom

    m = Msgs(True)
    items = moving_tf(m, np.arange(0.0, 20.0, 0.05), np.arange(0.0, 20.0, 0.05))  # 400 tf messages first
    items += [("/scan", LS, 30.0 + i, m.laserscan(30.0 + i, "laser", -1.0, 0.5, np.full(5, 3.0))) for i in range(5)]
    full = write_custom(tmp_path / "full.bag", items, ros1=True)
    cut = tmp_path / "cut.bag"
    cut.write_bytes(full.read_bytes()[:20000])
    with pytest.raises(InputError) as caught:
        read(cut)
    assert caught.value.path == str(cut)
    assert caught.value.message.startswith("no scans: no sensor_msgs/LaserScan or PointCloud2 messages; topics: ")
    assert caught.value.message.endswith("; the read stopped at damage: the file ends inside a chunk (the chunk at "
                                         "byte 4109)")

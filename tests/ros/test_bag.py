"""ROS 1 bags: the index, and bags without a sound one read record by record."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from abhm_cli.ros import open_ros_log, write_ros_log
from abhm_cli.ros.bag import IndexedBag, RecordOp, UnindexedBag
from tests.ros.helpers import LS, OD, PS, Msgs, assert_poses, make_scans, minute_bag, moving_tf, read, write_custom


def test_bag_without_index_reads_record_by_record(tmp_path: Path) -> None:
    scans = make_scans(10)
    write_ros_log(tmp_path / "a.bag", scans, container="ros1")
    raw = (tmp_path / "a.bag").read_bytes()
    at = raw.index(b"index_pos=") + len(b"index_pos=")
    (tmp_path / "b.bag").write_bytes(raw[:at] + bytes(8) + raw[at + 8:])  # as left by a killed recorder
    got, stats = read(tmp_path / "b.bag")
    assert_poses(got, scans)
    assert any("no index" in w and "record by record" in w for w in stats.warnings)


def bag_messages(path: Path, topics: set[str] | None, use_index: bool) -> tuple[list[tuple[str, int, bytes]], Any]:
    """(topic, log time, data) of the bag's messages on ``topics`` (all if None), read through its
    index or record by record."""
    with IndexedBag(path) if use_index else UnindexedBag(path, "is read record by record here") as log:
        got = [(m.topic, m.log_time, bytes(m.data)) for m in log.messages(topics or set(log.topics))]
    return got, log


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_bag_index_finds_the_same_messages_as_a_walk(tmp_path: Path, compression: str | None) -> None:
    m = Msgs(True)
    poses = [("/pose", PS, s + 0.05, m.pose_stamped(s + 0.05, "map", (s, 0.0, 0.0), np.array([0, 0, 0, 1.0])))
             for s in np.arange(0.0, 60.0, 0.3).tolist()]
    path = minute_bag(tmp_path / "many.bag", compression, extra=poses)
    for topics in ({"/scan"}, {"/tf", "/tf_static", "/pose"}, None):
        walked, _ = bag_messages(path, topics, use_index=False)
        indexed, log = bag_messages(path, topics, use_index=True)
        assert log.records.known_connections and log.warnings == []
        assert indexed == walked and len(walked) > 0


@pytest.mark.parametrize("compression", [None, "lz4"])
def test_bag_index_section_agrees_with_rosbags(tmp_path: Path, compression: str | None) -> None:
    from rosbags.highlevel import AnyReader

    m = Msgs(True)
    stamps = np.arange(0.0, 30.0, 0.1)
    items = [("/scan", LS, float(s), m.laserscan(float(s), "laser", 0, 0.01, np.full(90, 3.0))) for s in stamps]
    items += moving_tf(m, stamps, stamps)
    items += [("/odom", OD, float(s), m.odometry(float(s), "odom", "base_link", (float(s), 0.0, 0.0),
                                                 np.array([0, 0, 0, 1.0]))) for s in stamps[::2]]
    path = write_custom(tmp_path / "topics.bag", items, ros1=True, compression=compression)
    log = open_ros_log(path)
    with AnyReader([path]) as reader:
        want = {name: (info.msgtype, info.msgcount) for name, info in reader.topics.items()}
        assert (log.start_ns, log.end_ns) == (reader.start_time, reader.end_time - 1)
        assert log.digests == {c.msgtype: c.digest for c in reader.connections}
    log.close()
    assert {t.name: (t.msgtype, t.count) for t in log.topics.values()} == want
    assert log.container == "ros1 bag" and log.warnings == []


def test_bag_chunk_with_a_wrong_index_is_walked(tmp_path: Path) -> None:
    scans = make_scans(40)
    write_ros_log(tmp_path / "a.bag", scans, container="ros1")
    raw = bytearray((tmp_path / "a.bag").read_bytes())
    pos = raw.index(b"\n") + 1  # top-level records: [header length][header][data length][data]
    while True:
        hlen = int.from_bytes(raw[pos:pos + 4], "little")
        header = bytes(raw[pos + 4:pos + 4 + hlen])
        data_at = pos + 8 + hlen
        if b"op=" + bytes([RecordOp.INDEX_DATA]) in header:  # (sec, nsec, offset) triples
            offset = int.from_bytes(raw[data_at + 8:data_at + 12], "little")
            raw[data_at + 8:data_at + 12] = (offset + 1).to_bytes(4, "little")
            break
        pos = data_at + int.from_bytes(raw[data_at - 4:data_at], "little")
    (tmp_path / "b.bag").write_bytes(bytes(raw))
    indexed, _ = bag_messages(tmp_path / "b.bag", None, use_index=True)
    assert indexed == bag_messages(tmp_path / "a.bag", None, use_index=False)[0]
    got, stats = read(tmp_path / "b.bag")
    assert_poses(got, scans)


def test_bag_with_a_damaged_chunk_reads_up_to_it(tmp_path: Path) -> None:
    # the index is sound but the last bz2 chunk is not: the scans before it, and a warning
    full = minute_bag(tmp_path / "full.bag", "bz2")
    raw = bytearray(full.read_bytes())
    starts = [i for i in range(len(raw)) if raw.startswith(b"BZh9", i)]
    assert len(starts) >= 2
    at = starts[-1] + 100
    raw[at:at + 64] = bytes(64)
    (tmp_path / "damaged.bag").write_bytes(bytes(raw))
    got, stats = read(tmp_path / "damaged.bag")
    assert 0 < len(got) < 600
    assert_poses(got, read(full)[0][: len(got)])
    assert any("stopped reading" in w for w in stats.warnings)


@pytest.mark.parametrize("compression", [None, "bz2", "lz4"])
def test_truncated_bag_reads_up_to_the_cut(tmp_path: Path, compression: str | None) -> None:
    full = minute_bag(tmp_path / "full.bag", compression)
    assert len(read(full)[0]) == 600
    raw = full.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(raw[: int(len(raw) * 0.7)])
    got, stats = read(cut)
    # complete records of the cut chunk count too (bz2 cannot be decoded part-way: whole chunks only)
    assert (300 if compression == "bz2" else 400) < len(got) < 600
    assert_poses(got, read(full)[0][: len(got)])
    assert any("damaged index" in w and "the file ends inside a chunk" in w for w in stats.warnings)

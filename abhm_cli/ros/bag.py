"""ROS 1 bags (format 2.0), read by our own record reader.

A bag without an index (a recording that was not closed) or with a damaged one is read record by
record, including the complete records of a cut-off last chunk. Damage met while streaming (a chunk
that does not decompress, a record that does not fit) is raised naming its byte offset, and ends the
read there with a warning (``RosLog.messages``), as in an MCAP file. The file is read through a
``ClampedReader``: a damaged length field cannot make a read allocate past the end of the file.
Of an indexed bag only the index section's connection and chunk-info records are loaded (memory
does not grow with the bag), and each chunk's IndexData (right after it) locates the messages a
pass wants.

Over 400 lines: one reader of one file format (record headers, chunks, the index section and its
per-chunk IndexData), which only makes sense read together.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterator
from enum import IntEnum
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from abhm_cli.errors import InputError
from abhm_cli.input_files import ClampedReader
from abhm_cli.ros.compression import decompress, decompress_partial
from abhm_cli.ros.errors import Malformed, NoIndex, Truncated, damage_errors, describe
from abhm_cli.ros.log import RosLog, TopicInfo
from abhm_cli.ros.messages import Definition, RawMessage, normalize_msgtype, store_from

_unpack = struct.unpack_from
MAGIC = b"#ROSBAG V"


class RecordOp(IntEnum):
    """The ``op`` header field of a bag record."""

    MESSAGE_DATA = 0x02
    BAG_HEADER = 0x03
    INDEX_DATA = 0x04
    CHUNK = 0x05
    CHUNK_INFO = 0x06
    CONNECTION = 0x07


class _Template(NamedTuple):
    """The byte layout of the last message-data header parsed: everything but ``conn`` and ``time``."""

    length: int
    conn_at: int
    time_at: int
    before_conn: bytes
    between: bytes
    after_time: bytes


def _op(fields: dict[bytes, bytes]) -> int:
    return fields.get(b"op", b"\0")[0]


def _fields(buf: Any, pos: int, end: int) -> tuple[dict[bytes, bytes], dict[bytes, int]]:
    """A record header: field values, and where each value starts (relative to ``pos``)."""
    fields, offsets = {}, {}
    start = pos
    while pos < end:
        (n,) = _unpack("<I", buf, pos)
        item = bytes(buf[pos + 4:pos + 4 + n])
        name, _, value = item.partition(b"=")
        fields[name] = value
        offsets[name] = pos + 4 + len(name) + 1 - start
        pos += 4 + n
    return fields, offsets


def _time(raw: Any) -> int:
    sec, nsec = _unpack("<II", raw, 0)
    return sec * 10**9 + nsec


def _inflate(compression: str, data: bytes, partial: bool, size: int | None) -> bytes:
    """A chunk's records; ``size``: what its header says they take, uncompressed."""
    if compression not in ("none", "bz2", "lz4"):
        raise Malformed(f"unsupported chunk compression {compression!r}")
    if partial:
        return decompress_partial(data, compression, size)
    return decompress(data, compression, None if compression == "none" else size)


class BagRecords:
    """The records of a bag in file order: connections and messages, chunked or not.

    Message-data headers almost always repeat byte for byte except for their ``conn`` and ``time``
    values: once one has been parsed, the next ones are read by fixed-offset unpacks.

    ``use_index`` (after ``read_index``): each chunk's messages on the wanted topics are located by
    the IndexData records that follow it instead of walking every record of the chunk (a chunk whose
    index does not check out is walked). Other topics, e.g. tf beside the scans or camera images,
    are then never parsed in the pass that does not want them.
    """

    def __init__(self, stream: ClampedReader, use_index: bool = False) -> None:
        self.stream = stream
        self.conns: dict[int, tuple[str, str]] = {}  # id -> topic, msgtype
        self.definitions: dict[str, str] = {}
        self.digests: dict[str, str] = {}
        self.template: _Template | None = None
        self.use_index = use_index
        self.known_connections = False  # all connections read from the index section (read_index)

    def _rewind(self) -> None:
        self.stream.seek(0)
        if not self.stream.read(len(MAGIC) + 4).startswith(MAGIC + b"2.0\n"):
            raise Malformed("not a ROS bag 2.0")

    def _next_header(self) -> tuple[int, dict[bytes, bytes], int] | None:
        """(op, header fields, data length) of the record at the stream's position; None at the end
        of the file. Raises Truncated when the file ends inside the record's header."""
        f = self.stream
        head = f.read(4)
        if not head:
            return None
        (hlen,) = _unpack("<I", head.ljust(4, b"\0"), 0)
        header, size_raw = f.read(hlen), f.read(4)
        if len(head) < 4 or len(header) < hlen or len(size_raw) < 4:
            raise Truncated("the file ends inside a record")
        fields, _ = _fields(header, 0, hlen)
        return _op(fields), fields, _unpack("<I", size_raw, 0)[0]

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Messages on ``wanted`` topics (all if None), in file order.

        Raises Truncated where the file ends inside a record, after the complete records before it.
        """
        f = self.stream
        self._rewind()
        while True:
            at = f.tell()
            try:
                record = self._next_header()
            except Truncated:
                raise Truncated(f"the file ends inside the record at byte {at}") from None
            except damage_errors() as exc:
                raise Malformed(f"the record at byte {at}: {describe(exc)}") from None
            if record is None:
                return
            op, fields, dlen = record
            if op not in (RecordOp.MESSAGE_DATA, RecordOp.CHUNK, RecordOp.CONNECTION):
                f.seek(dlen, 1)
                continue
            data = f.read(dlen)
            if op == RecordOp.CHUNK:
                cut = len(data) < dlen  # a recording cut short: its last chunk is incomplete
                index = self._chunk_index() if self.use_index and self.known_connections and not cut else None
                try:
                    yield from self._chunk(fields, data, wanted, partial=cut, index=index)
                except damage_errors() as exc:
                    raise Malformed(f"the chunk at byte {at}: {describe(exc)}") from None
                if cut:
                    raise Truncated(f"the file ends inside a chunk (the chunk at byte {at})")
            elif len(data) < dlen:
                raise Truncated(f"the file ends inside the record at byte {at}")
            else:
                try:
                    if op == RecordOp.CONNECTION:
                        self._connection(fields, data)
                        continue
                    topic = self.conns.get(_unpack("<I", fields[b"conn"], 0)[0], ("",))[0]
                    stamp = _time(fields[b"time"])
                except damage_errors() as exc:
                    raise Malformed(f"the record at byte {at}: {describe(exc)}") from None
                if wanted is None or topic in wanted:
                    yield RawMessage(topic, stamp, data)

    def read_index(self) -> tuple[dict[int, int], int | None, int | None]:
        """Connections, messages per connection and the time span (ns) from the index section that
        the bag header's ``index_pos`` points to: its connection and chunk-info records (nothing per
        message is loaded). Raises NoIndex when the bag has none, Malformed when it is damaged.
        """
        self._rewind()
        try:
            return self._read_index()
        except Truncated:
            raise Malformed("the file ends inside a record of the index") from None

    def _read_index(self) -> tuple[dict[int, int], int | None, int | None]:
        f = self.stream
        record = self._next_header()
        if record is None or record[0] != RecordOp.BAG_HEADER:
            raise Malformed("the bag header record is missing")
        fields = record[1]
        try:
            (index_pos,) = _unpack("<Q", fields[b"index_pos"], 0)
            (conn_count,) = _unpack("<I", fields[b"conn_count"], 0)
            (chunk_count,) = _unpack("<I", fields[b"chunk_count"], 0)
        except (KeyError, struct.error):
            raise Malformed("the bag header lacks index_pos, conn_count or chunk_count") from None
        if index_pos == 0:
            raise NoIndex("not indexed")
        f.seek(index_pos)
        counts: dict[int, int] = {}
        start = end = None
        connections = chunks = 0
        while (record := self._next_header()) is not None:
            op, fields, dlen = record
            data = f.read(dlen)
            if len(data) < dlen:
                raise Truncated("the file ends inside a record")
            if op == RecordOp.CONNECTION:
                self._connection(fields, data)
                connections += 1
            elif op == RecordOp.CHUNK_INFO:
                try:
                    t0, t1 = _time(fields[b"start_time"]), _time(fields[b"end_time"])
                    pairs = np.frombuffer(data, "<u4").reshape(-1, 2)
                except (KeyError, struct.error, ValueError):
                    raise Malformed("a chunk info record of the index is malformed") from None
                for cid, n in pairs.tolist():
                    counts[cid] = counts.get(cid, 0) + n
                if pairs.shape[0]:
                    start = t0 if start is None else min(start, t0)
                    end = t1 if end is None else max(end, t1)
                chunks += 1
        if connections != conn_count or chunks != chunk_count:
            raise Malformed(f"the index holds {connections} of {conn_count} connections and "
                            f"{chunks} of {chunk_count} chunk infos")
        self.known_connections = True
        return counts, start, end

    def _chunk_index(self) -> dict[int, bytes] | None:
        """The IndexData records right after a chunk: connection id -> (sec, nsec, offset) triples.

        None when they are missing or malformed (the chunk is then walked record by record).
        """
        f = self.stream
        index: dict[int, bytes] = {}
        while True:
            at = f.tell()
            try:
                record = self._next_header()
            except Truncated:
                record = None
            if record is None or record[0] != RecordOp.INDEX_DATA:
                f.seek(at)
                break
            _, fields, dlen = record
            data = f.read(dlen)
            try:
                (cid,) = _unpack("<I", fields[b"conn"], 0)
                (count,) = _unpack("<I", fields[b"count"], 0)
            except (KeyError, struct.error):
                return None
            if len(data) != dlen or dlen != 12 * count or cid in index:
                return None
            index[cid] = data
        return index or None

    def _quick(self, data: bytes, hs: int, hlen: int) -> tuple[int, int] | None:
        """(conn, time) of a message-data header laid out like the last one parsed, else None."""
        t = self.template
        if t is None or hlen != t[0]:
            return None
        _, conn_at, time_at, before_conn, between, after_time = t
        if (data[hs:hs + conn_at] == before_conn and data[hs + conn_at + 4:hs + time_at] == between
                and data[hs + time_at + 8:hs + hlen] == after_time):
            sec, nsec = _unpack("<II", data, hs + time_at)
            return _unpack("<I", data, hs + conn_at)[0], sec * 10**9 + nsec
        return None

    def _from_index(self, data: bytes, mv: memoryview, index: dict[int, bytes],
                    ids: set[int]) -> list[RawMessage] | None:
        """The wanted messages of a chunk at the offsets its index gives, in file order; None when
        an offset does not hold a message record of its connection (then the chunk is walked)."""
        if any(cid not in self.conns for cid in index):
            return None
        parts = [(np.frombuffer(index[cid], "<u4").reshape(-1, 3)[:, 2], cid) for cid in index if cid in ids]
        if not parts:
            return []
        offsets = np.concatenate([p for p, _ in parts])
        owners = np.concatenate([np.full(p.shape[0], cid, np.int64) for p, cid in parts])
        order = np.argsort(offsets, kind="stable")
        out: list[RawMessage] = []
        end, previous = len(data), 0
        for pos, want in zip(offsets[order].tolist(), owners[order].tolist()):
            if pos < previous or pos + 4 > end:
                return None
            (hlen,) = _unpack("<I", data, pos)
            hs = pos + 4
            if hs + hlen + 4 > end:
                return None
            (dlen,) = _unpack("<I", data, hs + hlen)
            body = hs + hlen + 4
            previous = body + dlen
            if previous > end:
                return None
            quick = self._quick(data, hs, hlen)
            if quick is None:
                rec, offsets_in = _fields(data, hs, hs + hlen)
                if _op(rec) != RecordOp.MESSAGE_DATA or b"conn" not in rec or b"time" not in rec:
                    return None
                self._learn(data[hs:hs + hlen], offsets_in)
                quick = _unpack("<I", rec[b"conn"], 0)[0], _time(rec[b"time"])
            if quick[0] != want:
                return None
            out.append(RawMessage(self.conns[want][0], quick[1], mv[body:previous]))
        return out

    def _chunk(self, fields: dict[bytes, bytes], data: bytes, wanted: set[str] | None,
               partial: bool, index: dict[int, bytes] | None = None) -> Iterator[RawMessage]:
        size = _unpack("<I", fields[b"size"], 0)[0] if len(fields.get(b"size", b"")) == 4 else None
        data = _inflate(fields.get(b"compression", b"none").decode(), data, partial, size)
        conns = self.conns
        ids = {cid for cid, (topic, _) in conns.items() if wanted is None or topic in wanted}
        mv = memoryview(data)
        if index is not None:
            picked = self._from_index(data, mv, index, ids)
            if picked is not None:
                yield from picked
                return
        pos, end = 0, len(data)
        while pos < end:
            at = pos
            if pos + 4 > end:
                break
            (hlen,) = _unpack("<I", data, pos)
            hs = pos + 4
            if hs + hlen + 4 > end:
                break
            (dlen,) = _unpack("<I", data, hs + hlen)
            body = hs + hlen + 4
            pos = body + dlen
            if pos > end:
                break
            quick = self._quick(data, hs, hlen)
            if quick is not None:
                if quick[0] in ids:
                    yield RawMessage(conns[quick[0]][0], quick[1], mv[body:pos])
                continue
            rec, offsets = _fields(data, hs, hs + hlen)
            op = _op(rec)
            if op == RecordOp.CONNECTION:
                self._connection(rec, data[body:pos])
                ids = {cid for cid, (topic, _) in self.conns.items() if wanted is None or topic in wanted}
            elif op == RecordOp.MESSAGE_DATA:
                self._learn(data[hs:hs + hlen], offsets)
                (cid,) = _unpack("<I", rec[b"conn"], 0)
                if cid in ids:
                    yield RawMessage(conns[cid][0], _time(rec[b"time"]), mv[body:pos])
        else:
            return
        if not partial:  # a whole chunk ends with its last record
            raise Malformed(f"the record at byte {at} of its {end} bytes runs past its end")

    def _learn(self, header: bytes, offsets: dict[bytes, int]) -> None:
        conn, time = offsets.get(b"conn"), offsets.get(b"time")
        if conn is None or time is None or time < conn + 4:
            return  # unusual field order: keep parsing every header
        self.template = _Template(len(header), conn, time, header[:conn], header[conn + 4:time], header[time + 8:])

    def _connection(self, fields: dict[bytes, bytes], data: bytes) -> None:
        (cid,) = _unpack("<I", fields[b"conn"], 0)
        info, _ = _fields(data, 0, len(data))
        msgtype = normalize_msgtype(info.get(b"type", b"").decode())
        topic = fields.get(b"topic", b"").decode("utf-8", "replace")
        topic = "/" * topic.startswith("/") + "/".join(x for x in topic.split("/") if x)  # as rosbags does
        self.conns[cid] = (topic, msgtype)
        self.definitions.setdefault(msgtype, info.get(b"message_definition", b"").decode("utf-8", "replace"))
        if info.get(b"md5sum"):
            self.digests.setdefault(msgtype, info[b"md5sum"].decode("ascii", "replace"))


class _Bag(RosLog):
    """What the two bag logs share: the file, its record reader and the connections it found."""

    container = "ros1 bag"
    ros1 = True
    records: BagRecords

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.stream = ClampedReader(open(path, "rb"))

    def _raw(self, topics: set[str]) -> Iterator[RawMessage]:
        try:
            yield from self.records.messages(topics)
        except Truncated as exc:
            self._cut_short(exc)

    def _cut_short(self, exc: Truncated) -> None:
        """The data section ends inside a record while streaming. Behind a sound index that is
        damage: it ends the stream with a warning (see RosLog.messages)."""
        raise Malformed(str(exc)) from None

    def _adopt_connections(self, counts: dict[str, int]) -> None:
        """Digests, a typestore of the stored definitions and the topics with their message counts."""
        self.digests = dict(self.records.digests)
        defs = [Definition(t, "ros1msg", d) for t, d in self.records.definitions.items() if d]
        self.store = store_from(defs, "ros1_noetic", self.warn)
        for topic, msgtype in self.records.conns.values():
            self.topics.setdefault(topic, TopicInfo(topic, msgtype, counts.get(topic, 0)))

    def close(self) -> None:
        self.stream.close()


class IndexedBag(_Bag):
    """A bag with an index: connections, counts and time span come from its index section, nothing
    per message is held (memory does not grow with the bag); messages are read in file order with
    the chunks' IndexData locating the wanted ones (see BagRecords)."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        try:
            self.records = BagRecords(self.stream, use_index=True)
            counts, self.start_ns, self.end_ns = self.records.read_index()
        except BaseException:
            self.stream.close()
            raise
        by_topic: dict[str, int] = {}
        for cid, n in counts.items():
            topic = self.records.conns.get(cid, ("",))[0]
            by_topic[topic] = by_topic.get(topic, 0) + n
        self._adopt_connections(by_topic)


class UnindexedBag(_Bag):
    """A bag whose index is missing or damaged (``why``), read record by record up to the first damage."""

    def __init__(self, path: Path, why: str) -> None:
        super().__init__(path)
        self.records = BagRecords(self.stream)
        counts: dict[str, int] = {}
        start = end = None
        damage = None
        try:
            for topic, stamp, _ in self.records.messages(None):
                counts[topic] = counts.get(topic, 0) + 1
                start = stamp if start is None or stamp < start else start
                end = stamp if end is None or stamp > end else end
        except damage_errors() as exc:
            damage = describe(exc)
        if not counts:
            self.stream.close()
            raise InputError(path, f"the bag {why}, and no message could be read from it"
                                   f"{': ' + damage if damage else ''}")
        self.start_ns, self.end_ns = start, end
        self.warn(f"the bag {why}: read record by record" + (f", up to where {damage}" if damage else ""))
        self.partial = damage is not None
        self.damage = damage
        self._adopt_connections(counts)

    def _cut_short(self, exc: Truncated) -> None:
        """A bag already known to be cut ends quietly where it ends (the opening warned)."""
        if not self.partial:
            raise exc


# The version line of every ROS 1 bag format: #ROSLOG V1.0 / V1.1, #ROSRECORD V1.1 / V1.2, #ROSBAG V2.0
# (ros_comm tools/rosbag/FORMATS).
OLD_MAGICS = (b"#ROSRECORD V", b"#ROSLOG V")
_VERSION_LINE = re.compile(rb"#ROS(BAG|RECORD|LOG) V(\d+)\.(\d+)")


def unsupported_format(head: bytes) -> str | None:
    """Why a bag whose first bytes are ``head`` cannot be read, if it is of a format other than 2.0.

    ROS 1's rosbag reads formats 1.2 and 2.0 and writes 2.0: ``rosbag reindex`` rewrites a 1.2 bag as
    2.0 (its ``reindex_op`` copies a version-102 bag into a new bag; the original is kept as
    ``NAME.orig.bag``). It refuses 1.1 and older itself ("unsupported bag version").
    """
    match = _VERSION_LINE.match(head)
    if match is None:
        return None
    major, minor = int(match.group(2)), int(match.group(3))
    line = match.group(0).decode("ascii")
    if (major, minor) == (2, 0):
        return None
    if (major, minor) == (1, 2):
        return (f"ROS bag format 1.2 ({line}), which abhm does not read; convert it to format 2.0 with ROS 1's "
                "`rosbag reindex FILE` (it rewrites the bag in place as 2.0 and keeps the original as "
                "FILE.orig.bag), or `rosbag filter FILE out.bag True`")
    if major < 2:
        return (f"ROS bag format {major}.{minor} ({line}), which abhm does not read and ROS 1's rosbag does not "
                "convert either (rosbag reads formats 1.2 and 2.0)")
    return f"ROS bag format {major}.{minor} ({line}) is newer than 2.0, the only one abhm reads"


def open_bag(path: Path, head: bytes) -> RosLog:
    """A bag by its first bytes ``head``: through its index, or record by record without a sound one."""
    why = unsupported_format(head)
    if why is not None:
        raise InputError(path, why)
    if not head.startswith(MAGIC):
        raise InputError(path, "not a ROS bag (bad magic line)")
    try:
        return IndexedBag(path)
    except NoIndex:
        return UnindexedBag(path, "has no index (a recording that was not closed?)")
    except damage_errors():
        return UnindexedBag(path, "has a damaged index (a truncated file?)")

"""MCAP files of either profile (bare, or the storage files of a rosbag2 directory): a small
sequential record reader of schemas, channels and messages, chunked or not. Compressed chunks are
decompressed ahead of the parser in a worker thread; unindexed or truncated files are read as far as
they go.
"""

from __future__ import annotations

import collections
import struct
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, BinaryIO

from abhm_cli.errors import InputError
from abhm_cli.ros.compression import decompress, decompress_partial
from abhm_cli.ros.errors import Malformed, Truncated, describe
from abhm_cli.ros.errors import _DAMAGE as _FILE_DAMAGE
from abhm_cli.ros.log import RosLog, TopicInfo
from abhm_cli.ros.messages import Definition, RawMessage, normalize_msgtype, store_from

CHUNK_LOOKAHEAD = 2   # MCAP chunks decompressed ahead of the parser
_unpack = struct.unpack_from


def _text(raw: Any, start: int, end: int) -> str:
    return str(raw[start:end], "utf-8", "replace")


_MCAP_MAGIC = b"\x89MCAP0\r\n"


class McapFile:
    """Sequential MCAP record reader: schemas, channels and messages, chunked or not."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.stream: BinaryIO = open(path, "rb")
        self.size = path.stat().st_size
        self.schemas: dict[int, tuple[str, str, str]] = {}   # id -> name, encoding, text
        self.channels: dict[int, tuple[str, int, str]] = {}  # id -> topic, schema id, message encoding
        self.counts: dict[int, int] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.indexed = False
        self.partial = False  # truncated: read up to the cut
        magic = self.stream.read(8)
        if not magic:
            raise InputError(path, "empty file")
        if magic != _MCAP_MAGIC:
            raise InputError(path, "not an MCAP file (bad magic bytes)")
        op, body = self._record_at(8)
        if op != 0x01:
            raise InputError(path, "not an MCAP file (no header record)")
        (n,) = _unpack("<I", body, 0)
        self.profile = _text(body, 4, 4 + n)
        self.data_start = 8 + 9 + len(body)

    def _record_at(self, offset: int) -> tuple[int, bytes]:
        self.stream.seek(offset)
        head = self.stream.read(9)
        if len(head) < 9:
            raise InputError(self.path, "truncated MCAP file")
        (length,) = _unpack("<Q", head, 1)
        if offset + 9 + length > self.size:
            raise InputError(self.path, "truncated MCAP file")
        return head[0], self.stream.read(length)

    def read_summary(self) -> bool:
        """Schemas, channels and message counts from the summary section; False if there is none."""
        if self.size < self.data_start + 37 + 8:
            return False
        self.stream.seek(self.size - 37)  # footer record (29 bytes) + magic
        tail = self.stream.read(37)
        if tail[-8:] != _MCAP_MAGIC or tail[0] != 0x02:
            return False
        summary_start, _ = _unpack("<QQ", tail, 9)
        footer_at = self.size - 37
        if not summary_start or not self.data_start <= summary_start <= footer_at:
            return False
        self.stream.seek(summary_start)
        buf = self.stream.read(footer_at - summary_start)
        stats = None
        for op, body in _iter_records(buf):
            if op == 0x03:
                self._schema(body)
            elif op == 0x04:
                self._channel(body)
            elif op == 0x0B:
                stats = body
        if stats is None:
            return False
        count, _, _, _, _, _, start, end = _unpack("<QHIIIIQQ", stats, 0)
        (n,) = _unpack("<I", stats, 42)
        for i in range(n // 10):
            cid, c = _unpack("<HQ", stats, 46 + 10 * i)
            self.counts[cid] = c
        if count:
            self.start_ns, self.end_ns = start, end
        self.indexed = True
        return True

    def meta_scan(self) -> str | None:
        """Count messages by reading the whole file (no summary); returns why it stopped early, if it did."""
        counts: dict[int, int] = {}
        start, end = None, None
        damage = None
        try:
            for cid, stamp, _ in self.records(None):
                counts[cid] = counts.get(cid, 0) + 1
                start = stamp if start is None or stamp < start else start
                end = stamp if end is None or stamp > end else end
        except (Truncated, *_FILE_DAMAGE) as exc:
            damage = describe(exc)
            self.partial = True
        self.counts, self.start_ns, self.end_ns = counts, start, end
        return damage

    def _schema(self, body: Any) -> None:
        (sid,) = _unpack("<H", body, 0)
        name, pos = _mcap_string(body, 2)
        encoding, pos = _mcap_string(body, pos)
        (n,) = _unpack("<I", body, pos)
        self.schemas[sid] = (name, encoding, _text(body, pos + 4, pos + 4 + n))

    def _channel(self, body: Any) -> None:
        cid, sid = _unpack("<HH", body, 0)
        topic, pos = _mcap_string(body, 4)
        encoding, _ = _mcap_string(body, pos)
        self.channels[cid] = (topic, sid, encoding)

    def records(self, wanted: set[str] | None) -> Iterator[tuple[int, int, Any]]:
        """(channel id, log time, data) of messages whose topic is ``wanted`` (all if None), in file order.

        Compressed chunks are decompressed CHUNK_LOOKAHEAD chunks ahead in a worker thread (zstd and
        lz4 release the GIL), so decompression overlaps the parsing of the chunk before; uncompressed
        ones are unpacked in place.
        Raises _Truncated where the file ends before its data-end record.
        """
        ids: set[int] = set()
        ahead: collections.deque[tuple[int, Any, bool]] = collections.deque()
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="abhm-mcap-chunks")
        try:
            for op, body, partial in self._top_level():
                if op == 0x06 and not partial and _chunk_compressed(body):
                    body = pool.submit(_chunk_data, body, False)
                ahead.append((op, body, partial))
                if len(ahead) > CHUNK_LOOKAHEAD:
                    yield from self._records_of(*ahead.popleft(), wanted, ids)
            while ahead:
                yield from self._records_of(*ahead.popleft(), wanted, ids)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _top_level(self) -> Iterator[tuple[int, Any, bool]]:
        """(op, body, cut short) of the records after the header, up to the data end; a truncated
        file ends with its cut chunk (if any) and then (-1, Truncated, True)."""
        f = self.stream
        pos = self.data_start
        f.seek(pos)
        while True:
            head = f.read(9)
            if len(head) < 9:
                yield -1, Truncated(f"truncated: the file ends at byte {pos} without an MCAP footer"), True
                return
            op = head[0]
            (length,) = _unpack("<Q", head, 1)
            if op in (0x0F, 0x02):  # data end, footer
                return
            if pos + 9 + length > self.size:
                if op == 0x06:  # the messages of a cut chunk that can still be decoded
                    yield op, f.read(), True
                yield -1, Truncated(f"truncated: the record at byte {pos} runs past the end of the file"), True
                return
            if op in (0x03, 0x04, 0x05, 0x06):
                yield op, f.read(length), False
            else:
                f.seek(length, 1)
            pos += 9 + length

    def _records_of(self, op: int, body: Any, partial: bool, wanted: set[str] | None,
                    ids: set[int]) -> Iterator[tuple[int, int, Any]]:
        if op == -1:
            raise body
        if op == 0x06:
            data = body.result() if isinstance(body, Future) else _chunk_data(body, partial)
            if data is not None:
                yield from self._chunk(data, wanted, ids, partial)
        else:
            yield from self._plain(op, body, wanted, ids)

    def _plain(self, op: int, body: Any, wanted: set[str] | None, ids: set[int]) -> Iterator[tuple[int, int, Any]]:
        if op == 0x05:
            cid, _, stamp = _unpack("<HIQ", body, 0)
            if wanted is None or cid in ids:
                yield cid, stamp, memoryview(body)[22:]
        elif op == 0x04:
            self._channel(body)
            self._want(wanted, ids)
        elif op == 0x03:
            self._schema(body)

    def _want(self, wanted: set[str] | None, ids: set[int]) -> None:
        if wanted is not None:
            ids.update(cid for cid, ch in self.channels.items() if ch[0] in wanted)

    def _chunk(self, data: bytes, wanted: set[str] | None, ids: set[int],
               partial: bool = False) -> Iterator[tuple[int, int, Any]]:
        """Messages of a decompressed chunk; ``partial``: the chunk is cut short, yield its complete records only."""
        self._want(wanted, ids)
        mv = memoryview(data)
        pos, end = 0, len(data)
        while pos < end:
            if partial and pos + 9 > end:
                return
            op = data[pos]
            (length,) = _unpack("<Q", data, pos + 1)
            body_at = pos + 9
            pos = body_at + length
            if pos > end:
                if partial:
                    return
                raise Malformed("MCAP chunk record runs past its chunk")
            if op == 0x05:
                cid, _, stamp = _unpack("<HIQ", data, body_at)
                if wanted is None or cid in ids:
                    yield cid, stamp, mv[body_at + 22:pos]
            elif op == 0x04:
                self._channel(mv[body_at:pos])
                self._want(wanted, ids)
            elif op == 0x03:
                self._schema(mv[body_at:pos])

    def close(self) -> None:
        self.stream.close()


def _chunk_compressed(body: bytes) -> bool:
    """Whether an MCAP chunk record names a compression (uncompressed chunks skip the worker thread)."""
    try:
        (n,) = _unpack("<I", body, 28)
    except struct.error:
        return False
    return n > 0


def _chunk_data(body: bytes, partial: bool) -> bytes | None:
    """The records of an MCAP chunk record, decompressed (None: a cut chunk whose header is cut too)."""
    try:
        _, _, usize, _ = _unpack("<QQQI", body, 0)
        compression, pos = _mcap_string(body, 28)
        (n,) = _unpack("<Q", body, pos)
    except struct.error:
        if partial:
            return None
        raise
    packed = memoryview(body)[pos + 8:pos + 8 + n]
    return decompress_partial(packed, compression) if partial else decompress(packed, compression, usize)


def _mcap_string(buf: Any, pos: int) -> tuple[str, int]:
    (n,) = _unpack("<I", buf, pos)
    return _text(buf, pos + 4, pos + 4 + n), pos + 4 + n


def _iter_records(buf: bytes) -> Iterator[tuple[int, Any]]:
    mv, pos, end = memoryview(buf), 0, len(buf)
    while pos + 9 <= end:
        op = buf[pos]
        (length,) = _unpack("<Q", buf, pos + 1)
        yield op, mv[pos + 9:pos + 9 + length]
        pos += 9 + length


class McapLog(RosLog):
    """Bare MCAP files (ros1 or ros2 profile) and the MCAP files of a rosbag2 directory."""

    def __init__(self, path: Path, files: list[Path], container: str, typestore: str) -> None:
        super().__init__(path)
        self.container = container
        self.files: list[McapFile] = []
        try:
            for file in files:
                self.files.append(self._open_file(file))
        except BaseException:
            self.close()
            raise
        encodings = {ch[2] for f in self.files for ch in f.channels.values()} & {"ros1", "cdr"}
        if len(encodings) > 1:
            raise InputError(path, "MCAP file mixes ROS 1 and CDR (ROS 2) messages")
        self.ros1 = encodings == {"ros1"} or (not encodings and any(f.profile == "ros1" for f in self.files))
        if self.ros1:
            self.container = container.replace("ros2", "ros1")
        definitions = sorted({s for f in self.files for s in f.schemas.values() if s[1]})
        self.store = store_from([Definition(*d) for d in definitions], "ros1_noetic" if self.ros1 else typestore, self.warn)
        self._collect_topics()

    def _open_file(self, file: Path) -> McapFile:
        if not file.exists():
            raise InputError(file, "no such file (listed in metadata.yaml)")
        mcap = McapFile(file)
        if mcap.read_summary():
            return mcap
        name = "" if file == self.path else f"{file.name}: "
        damage = mcap.meta_scan()
        count = sum(mcap.counts.values())
        if damage is None:
            self.warn(f"{name}MCAP without a summary (unindexed): read by scanning the whole file")
        elif count:
            self.warn(f"{name}{damage}: read the {count} complete messages before the cut")
        else:
            mcap.close()
            raise InputError(file, f"{damage}: no complete message before the cut")
        return mcap

    def _collect_topics(self) -> None:
        for f in self.files:
            for cid, (topic, sid, encoding) in f.channels.items():
                name = f.schemas.get(sid, ("", "", ""))[0]
                msgtype = normalize_msgtype(name) if name else ""
                if encoding not in ("ros1", "cdr"):  # e.g. protobuf or JSON channels: listed, never read
                    msgtype = f"{name or 'schemaless'} ({encoding or 'no encoding'})"
                info = self.topics.setdefault(topic, TopicInfo(topic, msgtype, 0))
                info.count += f.counts.get(cid, 0)
            if f.start_ns is not None:
                self.start_ns = f.start_ns if self.start_ns is None else min(self.start_ns, f.start_ns)
                self.end_ns = f.end_ns if self.end_ns is None else max(self.end_ns or 0, f.end_ns or 0)

    def _raw(self, topics: set[str]) -> Iterator[RawMessage]:
        for f in self.files:
            channels = f.channels
            try:
                for cid, stamp, data in f.records(topics):
                    yield RawMessage(channels[cid][0], stamp, data)
            except Truncated:
                if not f.partial:
                    raise
                # already reported when the file was opened

    def close(self) -> None:
        for f in self.files:
            f.close()



"""MCAP files of either profile, through the ``mcap`` library, with our chunk walk on top.

The library reads the file's structure: the header (profile), the summary section (schemas,
channels, statistics, chunk indexes) and every chunk record. A file without a summary (unindexed)
or cut short is streamed with its non-seeking ``StreamReader``, which yields the records before a
cut and checks the data-section CRC of a complete file. Each chunk is decompressed, and its CRC
checked, ``CHUNK_LOOKAHEAD`` chunks ahead in a worker thread (zstd, lz4 and crc32 release the GIL);
its messages are then found by fixed-offset unpacks (the library's ``breakup_chunk`` builds an
object per record: 2-3x the time of the walk here, see benchmarks/results/ingest_ros_containers.md).
What no library does: the complete records of a chunk cut by the end of the file are recovered.

A CRC that does not match (of a chunk, or of a streamed file's data section), a chunk that does not
decompress or whose records do not fit it, is damage like any other: the read of that file stops
there with a warning naming the chunk's offset (``RosLog.messages``), as a damaged chunk of a ROS 1
bag does; what was read before it had checked out. The file is read through a ``ClampedReader``
and a chunk may not claim more than a share of the memory budget uncompressed, so a damaged length
field cannot make the library allocate past the end of the file.
"""

from __future__ import annotations

import collections
import struct
import zlib
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from io import BytesIO
from pathlib import Path
from typing import IO, Any, cast

from mcap.data_stream import ReadDataStream
from mcap.exceptions import InvalidMagic, McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, DataEnd, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.summary import Summary

from abhm_cli.errors import InputError
from abhm_cli.input_files import ClampedReader
from abhm_cli.limits import format_bytes, memory_budget
from abhm_cli.ros.compression import decompress, decompress_partial
from abhm_cli.ros.errors import Malformed, Truncated, damage_errors, describe
from abhm_cli.ros.log import RosLog, TopicInfo
from abhm_cli.ros.messages import Definition, RawMessage, normalize_msgtype, store_from

CHUNK_LOOKAHEAD = 2  # chunks decompressed ahead of the walk
MAGIC = b"\x89MCAP0\r\n"
FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length; summary start, summary offset start, summary CRC
ENCODINGS = ("ros1", "cdr")  # message encodings abhm decodes; other channels are listed, never read

_unpack = struct.unpack_from
_MESSAGE, _CHANNEL, _SCHEMA = Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA


def _chunk_data(chunk: Chunk, limit: int) -> bytes:
    """A chunk's records, decompressed (to at most ``limit`` bytes) and checked against its CRC
    (0: none recorded)."""
    if chunk.uncompressed_size > limit:
        raise Malformed(f"it claims {format_bytes(chunk.uncompressed_size)} uncompressed, more than a chunk may "
                        f"hold here ({format_bytes(limit)}: a share of the memory budget)")
    data = decompress(chunk.data, chunk.compression, chunk.uncompressed_size)
    if len(data) != chunk.uncompressed_size:
        raise Malformed(f"an MCAP chunk holds {len(data)} bytes, not {chunk.uncompressed_size}")
    if chunk.uncompressed_crc:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise CRCValidationError(chunk.uncompressed_crc, crc, chunk)
    return data


def _record(cls: Any, body: Any) -> Any:
    """A Schema or Channel record of a chunk, read by the library."""
    return cls.read(ReadDataStream(BytesIO(bytes(body))))


class McapFile:
    """One MCAP file: its profile, schemas, channels, message counts and messages in file order."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.stream = ClampedReader(open(path, "rb"))
        self.chunk_limit = memory_budget() // (CHUNK_LOOKAHEAD + 2)  # chunks held at once, decompressed
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: dict[int, int] = {}   # per channel id, from the summary
        self.scanned: dict[str, int] = {}  # per topic, by scan() when there is no summary
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.summary: Summary | None = None
        self.partial = False  # cut short: read up to the cut
        try:
            reader = SeekingReader(self._io)
            self.profile = reader.get_header().profile
        except (InvalidMagic, struct.error):
            self.close()
            raise InputError(path, "not an MCAP file (bad magic bytes)") from None
        except (McapError, UnicodeDecodeError):
            self.close()
            raise InputError(path, "not an MCAP file (no header record)") from None
        if not self._ends_with_magic() or not self._summary_checks_out():
            return  # no footer (cut short), or a summary that is damaged: streamed, see messages
        try:
            self.summary = reader.get_summary()
        except damage_errors():
            self.summary = None
        stats = self.summary.statistics if self.summary else None
        if self.summary is None or stats is None or not self.summary.chunk_indexes:
            self.summary = None
            return
        self.schemas, self.channels = dict(self.summary.schemas), dict(self.summary.channels)
        self.counts = dict(stats.channel_message_counts)
        if stats.message_count:
            self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time

    @property
    def _io(self) -> IO[bytes]:
        """The clamped file, for the mcap library (it reads, seeks and tells only)."""
        return cast(IO[bytes], self.stream)

    def _summary_checks_out(self) -> bool:
        """False when the footer's summary CRC (0: none recorded) does not match the summary section
        (all bytes from its start through the footer's summary_offset_start field)."""
        at = self.stream.size - len(MAGIC) - FOOTER_SIZE
        if at < len(MAGIC):
            return False
        self.stream.seek(at)
        footer = self.stream.read(FOOTER_SIZE)
        op, length, start, _, crc = struct.unpack("<BQQQI", footer)
        if op != Opcode.FOOTER or length != FOOTER_SIZE - 9:
            return False
        if not start or not crc:
            return True  # no summary section, or no CRC of it
        end = at + FOOTER_SIZE - 4
        if not len(MAGIC) <= start < end:
            return False
        self.stream.seek(start)
        computed = 0
        while start < end:
            block = self.stream.read(min(1 << 20, end - start))
            if not block:
                return False
            computed = zlib.crc32(block, computed)
            start += len(block)
        return computed == crc

    def _ends_with_magic(self) -> bool:
        self.stream.seek(-len(MAGIC), 2)
        return self.stream.read(len(MAGIC)) == MAGIC

    @property
    def indexed(self) -> bool:
        return self.summary is not None

    def topic_counts(self) -> dict[str, int]:
        """Messages per topic: from the summary's statistics, or counted by ``scan``."""
        if self.summary is None:
            return self.scanned
        counts: dict[str, int] = {}
        for cid, n in self.counts.items():
            if cid in self.channels:
                topic = self.channels[cid].topic
                counts[topic] = counts.get(topic, 0) + n
        return counts

    def scan(self) -> BaseException | None:
        """Counts and time span by reading the whole file (it has no summary); returns what stopped
        the read early, if anything did."""
        counts: dict[str, int] = {}
        start, end = None, None
        damage = None
        try:
            for topic, stamp, _ in self.messages(None):
                counts[topic] = counts.get(topic, 0) + 1
                start = stamp if start is None or stamp < start else start
                end = stamp if end is None or stamp > end else end
        except damage_errors() as exc:
            damage = exc
            self.partial = True
        self.scanned, self.start_ns, self.end_ns = counts, start, end
        return damage

    def messages(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        """Messages on ``wanted`` topics (all if None), in file order. Raises Truncated where the
        file ends early, after the complete records before the cut (those of a cut chunk too)."""
        ids: set[int] = set()
        ahead: collections.deque[tuple[int, Any, Any]] = collections.deque()
        pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="abhm-mcap-chunks")
        records = self._records()
        try:
            while True:
                try:
                    at, record = next(records)
                except StopIteration:
                    break
                except damage_errors() as exc:  # reading stopped: the records read before it come first
                    cut = isinstance(exc, Truncated)
                    while ahead:  # after a cut, the last chunk may be the one the cut went through
                        at, record, item = ahead.popleft()
                        yield from self._messages_of(at, record, item, wanted, ids, cut=cut and not ahead)
                    raise
                item = pool.submit(_chunk_data, record, self.chunk_limit) if isinstance(record, Chunk) else None
                ahead.append((at, record, item))
                if len(ahead) > CHUNK_LOOKAHEAD:
                    yield from self._messages_of(*ahead.popleft(), wanted, ids)
            while ahead:
                yield from self._messages_of(*ahead.popleft(), wanted, ids)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _records(self) -> Iterator[tuple[int, Any]]:
        """(byte offset, record): chunks by the summary's index, or every record of the data section
        when there is none."""
        if self.summary is not None:
            for index in sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                at = index.chunk_start_offset
                self.stream.seek(at)
                try:
                    chunk = next(StreamReader(self._io, skip_magic=True, emit_chunks=True).records, None)
                except damage_errors() as exc:
                    raise Malformed(f"the chunk at byte {at} cannot be read: {describe(exc)}") from None
                if not isinstance(chunk, Chunk):
                    raise Malformed(f"the summary's chunk index points at no chunk (byte {at})")
                yield at, chunk
            return
        self.stream.seek(0)
        records = StreamReader(self._io, emit_chunks=True, validate_crcs=True).records
        while True:
            at = self.stream.tell()  # where the next record starts
            try:
                record = next(records)
            except StopIteration:
                return
            except CRCValidationError:
                raise
            except damage_errors() as exc:
                size = self.stream.size
                if self.stream.tell() < size:
                    raise Malformed(f"the record at byte {at}: {describe(exc)}") from None
                cut = self._cut_chunk(at)
                if cut is not None:
                    yield at, cut
                raise Truncated(f"truncated: the record at byte {at} runs past the end of the file ({size} bytes)"
                                ) from None
            if isinstance(record, DataEnd):
                return  # the summary section follows: what a damaged summary would say, the data has said
            if isinstance(record, (Schema, Channel, Message, Chunk)):
                yield at, record

    def _cut_chunk(self, at: int) -> Chunk | None:
        """The chunk record at ``at`` that the end of the file cuts, with the data there is (the
        library's StreamReader drops it); None when the record is no chunk or its header is cut too."""
        self.stream.seek(at)
        stream = ReadDataStream(self._io)
        try:
            if stream.read1() != Opcode.CHUNK:
                return None
            stream.read8()  # the record's length, which runs past the end
            return Chunk.read(stream)
        except (McapError, struct.error, UnicodeDecodeError):
            return None

    def _messages_of(self, at: int, record: Any, item: Future[bytes] | None, wanted: set[str] | None,
                     ids: set[int], cut: bool = False) -> Iterator[RawMessage]:
        """The messages of the record at byte ``at``; damage in it is raised as Malformed naming it."""
        if isinstance(record, Chunk):
            assert item is not None
            try:
                data = item.result()
            except damage_errors() as exc:  # a cut chunk: recover its complete records (else damage)
                if not cut or isinstance(exc, CRCValidationError):
                    raise Malformed(f"the chunk at byte {at}: {describe(exc)}") from None
                data = decompress_partial(record.data, record.compression,
                                          min(record.uncompressed_size, self.chunk_limit))
            try:
                yield from self._walk(data, wanted, ids, partial=cut)
            except damage_errors() as exc:
                raise Malformed(f"the chunk at byte {at}: {describe(exc)}") from None
        elif isinstance(record, Message):
            if wanted is None or record.channel_id in ids:
                channel = self.channels.get(record.channel_id)
                if channel is None:
                    raise Malformed(f"the message at byte {at} is on channel {record.channel_id}, which no "
                                    "channel record defines")
                yield RawMessage(channel.topic, record.log_time, record.data)
        else:
            self._add(record, wanted, ids)

    def _add(self, record: Schema | Channel, wanted: set[str] | None, ids: set[int]) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
            return
        self.channels[record.id] = record
        if wanted is not None and record.topic in wanted:
            ids.add(record.id)

    def _walk(self, data: bytes, wanted: set[str] | None, ids: set[int], partial: bool) -> Iterator[RawMessage]:
        """Messages of a decompressed chunk; ``partial``: the chunk is cut short, yield its complete records only."""
        if wanted is not None:
            ids.update(cid for cid, ch in self.channels.items() if ch.topic in wanted)
        mv, channels = memoryview(data), self.channels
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
            if op == _MESSAGE:
                cid, _, stamp = _unpack("<HIQ", data, body_at)
                if wanted is None or cid in ids:
                    channel = channels.get(cid)
                    if channel is None:
                        raise Malformed(f"the message at byte {body_at - 9} of its records is on channel {cid}, "
                                        "which no channel record defines")
                    yield RawMessage(channel.topic, stamp, mv[body_at + 22:pos])
            elif op == _CHANNEL or op == _SCHEMA:
                self._add(_record(Channel if op == _CHANNEL else Schema, mv[body_at:pos]), wanted, ids)

    def close(self) -> None:
        self.stream.close()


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
        encodings = {ch.message_encoding for f in self.files for ch in f.channels.values()} & set(ENCODINGS)
        if len(encodings) > 1:
            self.close()
            raise InputError(path, "MCAP file mixes ROS 1 and CDR (ROS 2) messages")
        self.ros1 = encodings == {"ros1"} or (not encodings and any(f.profile == "ros1" for f in self.files))
        if self.ros1:
            self.container = container.replace("ros2", "ros1")
        definitions = sorted({Definition(s.name, s.encoding, s.data.decode("utf-8", "replace"))
                              for f in self.files for s in f.schemas.values() if s.encoding})
        self.store = store_from(definitions, "ros1_noetic" if self.ros1 else typestore, self.warn)
        self._collect_topics()

    def _open_file(self, file: Path) -> McapFile:
        if not file.exists():
            raise InputError(file, "no such file (listed in metadata.yaml)")
        mcap = McapFile(file)
        if mcap.indexed:
            return mcap
        name = "" if file == self.path else f"{file.name}: "
        damage = mcap.scan()
        count = sum(mcap.scanned.values())
        where = "the cut" if isinstance(damage, Truncated) else "the damage"
        if damage is None:
            self.warn(f"{name}MCAP without a readable summary (unindexed, or its summary damaged): read by scanning "
                      "the whole file")
        elif count:
            self.damage = f"{name}{describe(damage)}"
            self.warn(f"{name}{describe(damage)}: read the {count} complete messages before {where}")
        else:
            mcap.close()
            raise InputError(file, f"{describe(damage)}: no complete message before {where}")
        return mcap

    def _collect_topics(self) -> None:
        for f in self.files:
            for ch in f.channels.values():
                schema = f.schemas.get(ch.schema_id)
                name = schema.name if schema else ""
                msgtype = normalize_msgtype(name) if name else ""
                if ch.message_encoding not in ENCODINGS:  # e.g. protobuf or JSON channels
                    msgtype = f"{name or 'schemaless'} ({ch.message_encoding or 'no encoding'})"
                self.topics.setdefault(ch.topic, TopicInfo(ch.topic, msgtype, 0))
            for topic, n in f.topic_counts().items():
                if topic in self.topics:
                    self.topics[topic].count += n
            if f.start_ns is not None:
                self.start_ns = f.start_ns if self.start_ns is None else min(self.start_ns, f.start_ns)
                self.end_ns = f.end_ns if self.end_ns is None else max(self.end_ns or 0, f.end_ns or 0)

    def _raw(self, topics: set[str]) -> Iterator[RawMessage]:
        for f in self.files:
            try:
                yield from f.messages(topics)
            except damage_errors() as exc:
                if not f.partial:
                    name = "" if f.path == self.path else f"{f.path.name}: "
                    raise Malformed(f"{name}{describe(exc)}") from None
                # where the scan at opening stopped, and reported

    def close(self) -> None:
        for f in self.files:
            f.close()

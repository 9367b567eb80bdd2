"""rosbag2 directories (sqlite3 or MCAP storage) and bare ``.db3`` files, through rosbags' AnyReader.

rosbags reads the metadata, the storage files (with ``compression_mode`` file or message too),
the definitions they store and, for MCAP storage, checks every chunk's CRC (a mismatch, or a chunk
that does not decompress, ends the read with a warning naming the stamp of the last message read,
as any damage does). Humble-era sqlite3 bags store no definitions: they decode
with the typestore named in the settings.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from abhm_cli.ros.errors import Malformed, damage_errors, describe
from abhm_cli.ros.log import RosLog, TopicInfo
from abhm_cli.ros.messages import RawMessage, typestore as named_typestore


class RosbagsLog(RosLog):
    """A log rosbags' AnyReader opens; ``container`` names it in reports."""

    def __init__(self, path: Path, container: str, typestore: str) -> None:
        super().__init__(path)
        from rosbags.highlevel import AnyReader, AnyReaderError

        self.container = container
        self.reader = AnyReader([path])
        try:
            self.reader.open()
        except AnyReaderError as exc:
            if "no type definitions" not in str(exc):
                raise
            # e.g. a Humble-era sqlite3 bag: decode with the default typestore
            self.reader = AnyReader([path], default_typestore=named_typestore(typestore))
            self.reader.open()
        self.ros1 = not self.reader.is2
        self.digests = {c.msgtype: c.digest for c in self.reader.connections if c.digest}
        self.store = self.reader.typestore
        for name, info in self.reader.topics.items():
            self.topics[name] = TopicInfo(name, info.msgtype or "", int(info.msgcount))
        if self.reader.message_count:
            self.start_ns, self.end_ns = self.reader.start_time, self.reader.end_time - 1

    def _raw(self, topics: set[str]) -> Iterator[RawMessage]:
        conns = [c for c in self.reader.connections if c.topic in topics]
        last = None
        try:
            for conn, stamp, raw in self.reader.messages(connections=conns):
                yield RawMessage(conn.topic, stamp, raw)
                last = stamp
        except damage_errors() as exc:  # rosbags names no offset: where, by the messages' stamps
            at = "before the first message" if last is None else f"after the message logged at {last / 1e9:.9f} s"
            raise Malformed(f"{describe(exc)} ({at})") from None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.reader.close()

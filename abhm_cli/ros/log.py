"""What every container gives: an opened log with its topics, time span and message stream.

The container modules (bag.py, rosbag2.py, mcap_file.py) implement ``_raw``; open.py picks one.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from abhm_cli.ros.decoders import decoder_for
from abhm_cli.ros.errors import damage_errors, describe
from abhm_cli.ros.messages import RawMessage, digest


@dataclass
class TopicInfo:
    name: str
    msgtype: str
    count: int


class RosLog:
    """One opened log: its topics, time span and raw message stream. Use ``open_ros_log``."""

    container = ""
    ros1 = False

    def __init__(self, path: Path) -> None:
        self.path = path
        self.topics: dict[str, TopicInfo] = {}
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.warnings: list[str] = []
        self.damage: str | None = None  # what ended the last read that met damage
        self.store: Any = None
        self.digests: dict[str, str] = {}  # msgtype -> MD5 / RIHS01 hash, where the log records one

    # -- what a container implements
    def _raw(self, topics: set[str]) -> Iterator[RawMessage]:
        raise NotImplementedError

    def close(self) -> None:
        pass

    # -- shared
    def deserialize(self, raw: Any, msgtype: str) -> Any:
        """A message object of the log's typestore (slow: the standard types have byte decoders)."""
        return self.store.deserialize_ros1(raw, msgtype) if self.ros1 else self.store.deserialize_cdr(raw, msgtype)

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    def warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)

    def messages(self, topics: Iterable[str]) -> Iterator[RawMessage]:
        """The messages on ``topics`` in the container's order; damage ends the stream with a warning
        (and is kept in ``damage``): every container's readers raise one of ``damage_errors()``, with
        where it is (the chunk's or record's byte offset) where they know it."""
        wanted = {t for t in topics if t in self.topics}
        if not wanted:
            return
        count = 0
        try:
            for item in self._raw(wanted):
                count += 1
                yield item
        except damage_errors() as exc:
            self.damage = describe(exc)
            self.warn(f"stopped reading after {count} message(s) of {', '.join(sorted(wanted))}: {self.damage}")

    def digest(self, msgtype: str) -> str | None:
        """The log's MD5 sum (ROS 1) or RIHS01 hash (ROS 2) of ``msgtype``."""
        return self.digests.get(msgtype) or digest(self.store, msgtype, self.ros1)

    def decoder(self, topic: str) -> Callable[[Any], Any]:
        """raw bytes -> LaserRecord / [PoseSample] for the standard types, else the rosbags message."""
        msgtype = self.topics[topic].msgtype
        return decoder_for(msgtype, self.ros1, self.digest(msgtype), self.deserialize)

    def __enter__(self) -> RosLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

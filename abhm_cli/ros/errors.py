"""What damage in a ROS log looks like, in one place.

Users never see these exceptions: a log that cannot be used at all is an ``InputError``
(abhm_cli/errors.py, exit code 3), and damage that leaves data readable ends the read of that log
with a warning (``RosLog.messages``). ``damage_errors()`` is the one list of exceptions that count as
damage, whichever library raised them.
"""

from __future__ import annotations

import functools
import importlib
import sqlite3
import struct


class Malformed(Exception):
    """A message or record that cannot be decoded."""


class Truncated(Exception):
    """The file ends inside a record (a recording cut short)."""


class NoIndex(Exception):
    """A ROS 1 bag whose header says it has no index (a recording that was not closed)."""


_DAMAGE: tuple[type[BaseException], ...] = (
    OSError, EOFError, ValueError, KeyError, IndexError, struct.error, sqlite3.DatabaseError,
    RuntimeError, OverflowError, Malformed, Truncated,
)


def damage_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean "the log is damaged here" (ours, rosbags' and mcap's, and the zstd
    codecs' that rosbags decompresses MCAP chunks with; CRC mismatches are ValueErrors, lz4's
    errors RuntimeErrors, bz2's OSErrors)."""
    return (*_DAMAGE, *_library_damage())


@functools.cache
def _library_damage() -> tuple[type[BaseException], ...]:
    from mcap.exceptions import McapError
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Rosbag1Error
    from rosbags.rosbag2 import ReaderError as Rosbag2Error
    from rosbags.serde import SerdeError

    found: list[type[BaseException]] = [McapError, AnyReaderError, Rosbag1Error, Rosbag2Error, SerdeError]
    for module in ("zstandard", "backports.zstd", "compression.zstd"):
        try:
            found.append(getattr(importlib.import_module(module), "ZstdError"))
        except (ImportError, AttributeError):
            continue
    return tuple(found)


def describe(exc: BaseException) -> str:
    """The first line of an exception's message (its type when it has none)."""
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]

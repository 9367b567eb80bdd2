"""Format detection for text inputs, and the small input-file helpers the text readers share.

``detect_format`` looks at the content first (the first line that is neither blank nor a ``#``
comment) and uses the file extension only to break a tie, e.g. a CARMEN log that starts with
message types abhm does not know. It reads at most ``SNIFF_BYTES`` of the file, a regular one
(``require_file`` and ``open_text`` are abhm_cli/input_files.py's).
"""

from __future__ import annotations

import codecs
import re
from pathlib import Path

from abhm_cli.errors import InputError
from abhm_cli.input_files import open_text, require_file

__all__ = ["FORMATS", "detect_format", "is_ignorable", "open_text", "require_file"]  # the readers' helpers

FORMATS = ("carmen", "csv-scans", "csv-points")

SNIFF_BYTES = 8192
CARMEN_EXTENSIONS = (".log", ".clf", ".carmen")
CSV_EXTENSIONS = (".csv",)
EXPECTED = "expected CARMEN (.log), CSV scans or CSV points"

# Message types written by CARMEN loggers (and the gfs/Radish variants of them).
CARMEN_KEYWORDS = frozenset(
    {
        "FLASER", "RLASER", "LASER3", "LASER4", "LASER5", "ROBOTLASER1", "ROBOTLASER2",
        "RAWLASER1", "RAWLASER2", "RAWLASER3", "RAWLASER4", "RAWLASER5", "OLASER", "ODOM",
        "PARAM", "SYNC", "TRUEPOS", "NEFF", "SONAR", "BUMPER", "SCANMARK", "POSITIONLASER",
        "GPSNMEA", "NMEAGGA", "NMEARMC", "IMU", "VECTORMOVE", "ROBOTVELOCITY",
        "FOLLOW-TRAJECTORY", "BASEVELOCITY", "POSITION", "ARM",
    }
)
# Any upper-case word: how a CARMEN message type looks, known to us or not.
_KEYWORD_RE = re.compile(r"^[A-Z][A-Z0-9_\-]*$")

_MAGIC_HINTS = (
    (b"#ROSBAG", "looks like a ROS1 bag"),
    (b"#ROSRECORD", "looks like a ROS1 bag of format 1.x: named .bag, abhm says how to convert it"),
    (b"#ROSLOG", "looks like a ROS1 bag of format 1.x"),
    (b"\x89MCAP", "looks like an MCAP file"),
    (b"SQLite format 3", "looks like an SQLite database (a ROS2 bag's .db3?)"),
    (b"\x1f\x8b", "looks gzip-compressed: decompress it first"),
    (b"PK\x03\x04", "looks like a zip archive"),
)


def is_ignorable(line: str) -> bool:
    """Blank lines and ``#`` comment lines carry no data in any text format."""
    stripped = line.strip()
    return not stripped or stripped.startswith("#")


def detect_format(path: Path) -> str:
    """Return one of ``FORMATS`` for ``path``, from its content first and its extension second."""
    path = require_file(path, _unknown(path, "a directory").message)
    try:
        with open(path, "rb") as handle:
            head = handle.read(SNIFF_BYTES)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    if not head:
        raise InputError(path, "empty file")
    text = _decode(path, head)
    if not text.strip():
        raise InputError(path, "empty file")
    lines = text.splitlines()
    if len(head) == SNIFF_BYTES and lines:
        lines = lines[:-1] or lines  # the last line may be cut short; keep it if it is the only one
    content = [line.strip() for line in lines if not is_ignorable(line)]
    suffix = path.suffix.lower()
    if not content:
        if suffix in CARMEN_EXTENSIONS:
            return "carmen"
        raise _unknown(path, f"no data in the first {SNIFF_BYTES} bytes, only comments or blank lines")
    return _classify(path, content, suffix)


def _decode(path: Path, head: bytes) -> str:
    for magic, hint in _MAGIC_HINTS:
        if head.startswith(magic):
            raise _unknown(path, f"binary content ({hint})")
    if b"\x00" in head:
        raise _unknown(path, "binary content")
    try:
        # Incremental decoding: a multi-byte character cut at the end of the sample is not an error.
        return codecs.getincrementaldecoder("utf-8-sig")().decode(head, final=False)
    except UnicodeDecodeError:
        raise _unknown(path, "binary content (not UTF-8 text)") from None


def _classify(path: Path, content: list[str], suffix: str) -> str:
    first = content[0]
    if "," in first and not _looks_carmen(first):
        fields = [f.strip().lower() for f in first.split(",")]
        if fields[:4] == ["t", "x", "y", "theta"]:
            return "csv-scans"
        if fields == ["t", "x", "y", "occupied"]:
            return "csv-points"
        raise _unknown(path, f"CSV header {_clip(first)!r} is neither 't,x,y,theta,...' (scans) "
                             f"nor 't,x,y,occupied' (points)")
    if first.split()[0] in CARMEN_KEYWORDS:
        return "carmen"
    if _looks_carmen(first):
        # Unknown message types: CARMEN if a known one follows, or if the extension says so.
        if any(line.split()[0] in CARMEN_KEYWORDS for line in content[1:]) or suffix in CARMEN_EXTENSIONS:
            return "carmen"
        raise _unknown(path, f"first line starts with {first.split()[0]!r}, not a CARMEN message type abhm knows")
    raise _unknown(path, f"first line {_clip(first)!r} is not a CARMEN message or a CSV header")


def _looks_carmen(line: str) -> bool:
    return bool(_KEYWORD_RE.match(line.split()[0]))


def _clip(text: str, limit: int = 60) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _unknown(path: Path, why: str) -> InputError:
    return InputError(path, f"unknown format: {why}; {EXPECTED}")

"""Opening the files a user gives: regular files only, and every read bounded.

abhm reads an input more than once (its format is sniffed, it is hashed, then read; a ROS log's
pose data is read in a pass of its own), and it needs a file's size before reading it. So a pipe,
a FIFO, a socket or a device (``<(cat log)``, ``/dev/zero``, ``/dev/stdin``) is refused by
``require_file`` before anything opens it: opening a FIFO that has no writer blocks forever, a
second read of a pipe finds it empty, and a device has no end. ``predict --points -`` is the one
input read from a stream, once (``read_stream``, bounded by the memory budget).

Regular files are read within bounds: whole-file reads (YAML settings, a rosbag2
``metadata.yaml``) up to a size (``read_small``); YAML documents up to a number of nodes with
aliases expanded (``load_yaml_text``: an "alias bomb" of a few hundred bytes would otherwise
stand for billions of nodes); text logs a line at a time up to ``MAX_LINE`` characters
(``bounded_lines``); binary containers through ``ClampedReader``, whose reads never ask for more
than the file holds, so a damaged length field cannot make a library allocate past its end.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, BinaryIO

import yaml

from abhm_cli.errors import InputError
from abhm_cli.limits import format_bytes, memory_budget

MAX_LINE = 16 << 20         # characters in one line of a text log (a scan of 2 million beams)
MAX_YAML_BYTES = 4 << 20    # a settings file or a rosbag2 metadata.yaml
MAX_YAML_NODES = 1_000_000  # scalars, sequences and mappings, aliases expanded
MAX_YAML_DEPTH = 64         # nested sequences / mappings

_KINDS = ((stat.S_ISFIFO, "a pipe (FIFO)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def require_file(path: Path | str, directory: str = "is a directory, not a file") -> Path:
    """``path`` as a Path if it is an existing regular file (symlinks followed), else InputError
    (``directory``: what it says of a directory). Never opens the file."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    if stat.S_ISDIR(mode):
        raise InputError(path, directory)
    if not stat.S_ISREG(mode):
        raise InputError(path, not_regular(mode))
    return path


def not_regular(mode: int) -> str:
    """Why a file of ``mode`` (not a directory) is refused."""
    kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
    return f"is {kind}, not a regular file: abhm reads its inputs from regular files only; save it to a file first"


def file_size(path: Path) -> int:
    """The size of a regular file (``require_file`` it first)."""
    try:
        return os.stat(path).st_size
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None


def open_text(path: Path) -> IO[str]:
    """Open a regular file for reading as text; undecodable bytes become U+FFFD rather than failing."""
    path = require_file(path)
    try:
        return open(path, encoding="utf-8-sig", errors="replace", newline=None)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None


def bounded_lines(handle: IO[str], path: Path, first: int = 1, limit: int | None = None) -> Iterator[str]:
    """The lines of ``handle`` (with their newlines; ``first``: the number of the next one), each
    read only up to ``limit`` (MAX_LINE) characters: a longer one is refused naming its number,
    before more of it is held in memory. Reads nothing past the line it yields."""
    limit = MAX_LINE if limit is None else limit
    lineno = first - 1
    while True:
        line = handle.readline(limit + 1)
        if not line:
            return
        lineno += 1
        if len(line) > limit:
            raise InputError(path, f"line {lineno} is longer than {limit:,} characters (a binary file, or a "
                                   "line that never ends?)")
        yield line


def read_small(path: Path, what: str, limit: int = MAX_YAML_BYTES) -> bytes:
    """The whole of a small regular file (``what`` it is, for the message), at most ``limit`` bytes."""
    path = require_file(path)
    size = file_size(path)
    too_big = f"{format_bytes(size)} is more than the {format_bytes(limit)} {what} may hold"
    if size > limit:
        raise InputError(path, too_big)
    try:
        with open(path, "rb") as handle:
            data = handle.read(limit + 1)
    except OSError as exc:
        raise InputError.from_os_error(path, exc) from None
    if len(data) > limit:  # it grew since
        raise InputError(path, too_big)
    return data


def read_stream(stream: IO[str], name: str, bytes_per_char: float = 4.0) -> str:
    """All of a text stream read once (stdin), refused (InputError naming ``name``) as soon as what
    it holds would need more than the memory budget (``bytes_per_char``: what the caller makes of
    each character)."""
    limit = max(1, int(memory_budget() / (1 + bytes_per_char)))
    parts: list[str] = []
    held = 0
    while True:
        block = stream.read(1 << 20)
        if not block:
            return "".join(parts)
        held += len(block)
        if held > limit:
            raise InputError(name, f"more than {format_bytes(limit)} of text: reading it would exceed the memory "
                                   "budget (ABHM_MEMORY_LIMIT or free RAM)")
        parts.append(block)


def load_yaml_text(text: str | bytes, path: Path | str) -> Any:
    """A YAML document (safe types only), refused (InputError naming ``path``) when it is not valid
    YAML, nests deeper than MAX_YAML_DEPTH or stands for more than MAX_YAML_NODES nodes once its
    aliases are expanded (what any reader walking the result would meet)."""
    loader_class = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
    loader = loader_class(text)
    try:
        try:
            node = loader.get_single_node()
        except RecursionError:
            raise InputError(path, f"not valid YAML: nested more than {MAX_YAML_DEPTH} levels deep") from None
        if node is None:
            return None
        _check_size(node, path)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise InputError(path, f"not valid YAML: {str(exc).splitlines()[0]}") from None
    finally:
        loader.dispose()


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [item for pair in node.value for item in pair]
    return []


def _check_size(root: yaml.Node, path: Path | str) -> None:
    """Nodes under ``root`` with aliases expanded (each shared node counted once per reference,
    from memoised subtree sizes), without expanding anything."""
    sizes: dict[int, int] = {}
    open_nodes: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            open_nodes.discard(key)
            sizes[key] = 1 + sum(sizes[id(child)] for child in _children(node))
            if sizes[key] > MAX_YAML_NODES:
                raise InputError(path, f"the YAML stands for more than {MAX_YAML_NODES:,} values once its aliases "
                                       "are expanded (an alias bomb?)")
            continue
        if key in sizes:
            continue
        if key in open_nodes:
            raise InputError(path, "the YAML holds a recursive alias (a node that contains itself)")
        if len(open_nodes) >= MAX_YAML_DEPTH:
            raise InputError(path, f"the YAML nests more than {MAX_YAML_DEPTH} levels deep")
        open_nodes.add(key)
        stack.append((node, True))
        stack.extend((child, False) for child in _children(node) if id(child) not in sizes)


class ClampedReader:
    """A binary file whose reads never ask for more than the bytes left before its end, so that a
    damaged length field cannot make a reader allocate past the end of the file (a read there just
    comes back short, as at the end of the file)."""

    def __init__(self, stream: BinaryIO) -> None:
        self.stream = stream
        self.size = os.fstat(stream.fileno()).st_size

    def read(self, n: int | None = -1) -> bytes:
        left = max(0, self.size - self.stream.tell())
        return self.stream.read(left if n is None or n < 0 else min(n, left))

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.stream.seek(offset, whence)

    def tell(self) -> int:
        return self.stream.tell()

    def seekable(self) -> bool:
        return True

    def readable(self) -> bool:
        return True

    def close(self) -> None:
        self.stream.close()

    @property
    def closed(self) -> bool:
        return self.stream.closed

"""Which container a path is, and the reader that opens it (formats/ros.md, "Containers").

A file is recognised by its first bytes or, failing that, its suffix; a directory is a rosbag2 bag
when it holds ``metadata.yaml`` (or, without it, storage files of a recording that was not closed).
Every file of a log (the log, a rosbag2 directory's metadata.yaml and storage files) must be a
regular file: a pipe or a device is refused before any library opens it (abhm_cli/input_files.py).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

from abhm_cli.errors import InputError
from abhm_cli.input_files import load_yaml_text, read_small, require_file
from abhm_cli.ros.bag import MAGIC as BAG_MAGIC
from abhm_cli.ros.bag import OLD_MAGICS, open_bag
from abhm_cli.ros.errors import damage_errors, describe
from abhm_cli.ros.log import RosLog
from abhm_cli.ros.mcap_file import McapFile, McapLog
from abhm_cli.ros.rosbag2 import RosbagsLog

MCAP_MAGIC = b"\x89MCAP0\r\n"
SQLITE_MAGIC = b"SQLite format 3"
DEFAULT_TYPESTORE = "ros2_humble"


def is_ros_log(path: Path) -> bool:
    """A .bag, .db3 or .mcap file, or a rosbag2 directory (holding metadata.yaml, or storage files)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file() or any(path.glob("*.mcap")) or any(path.glob("*.db3"))
    return path.suffix.lower() in (".bag", ".db3", ".mcap")


def open_ros_log(path: Path, typestore: str = DEFAULT_TYPESTORE) -> RosLog:
    """Open one ROS log; unreadable, empty, truncated-beyond-use or too old files raise InputError.

    ``typestore``: the rosbags store for logs that carry no message definitions.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or directory")
    if not path.is_dir():
        require_file(path)
    try:
        return _open_dir(path, typestore) if path.is_dir() else _open_file(path, typestore)
    except InputError:
        raise
    except PermissionError as exc:
        raise InputError(path, f"cannot read: {exc.strerror}") from None
    except damage_errors() as exc:
        raise InputError(path, f"cannot read the log: {describe(exc)}") from None


@contextlib.contextmanager
def open_ros_logs(paths: Sequence[Path], typestore: str = DEFAULT_TYPESTORE) -> Iterator[list[RosLog]]:
    """Open every log (closed again on leaving the block)."""
    logs: list[RosLog] = []
    try:
        for path in paths:
            logs.append(open_ros_log(Path(path), typestore))
        yield logs
    finally:
        for log in logs:
            log.close()


class _FileKind(NamedTuple):
    magic: bytes
    suffix: str
    open: Callable[[Path, bytes, str], RosLog]


def _open_sqlite(path: Path, head: bytes, typestore: str) -> RosLog:
    if not head.startswith(SQLITE_MAGIC):
        raise InputError(path, "not an SQLite database (bad magic bytes)")
    return RosbagsLog(path, "sqlite3 (.db3)", typestore)


FILE_KINDS = (  # the first whose magic the file starts with, else the first whose suffix it has
    _FileKind(BAG_MAGIC, ".bag", lambda path, head, _: open_bag(path, head)),
    *(_FileKind(magic, ".bag", lambda path, head, _: open_bag(path, head)) for magic in OLD_MAGICS),
    _FileKind(MCAP_MAGIC, ".mcap", lambda path, _, typestore: McapLog(path, [path], "mcap (ros2)", typestore)),
    _FileKind(SQLITE_MAGIC, ".db3", _open_sqlite),
)


def _open_file(path: Path, typestore: str) -> RosLog:
    if path.stat().st_size == 0:
        raise InputError(path, "empty file")
    with open(path, "rb") as f:
        head = f.read(16)
    suffix = path.suffix.lower()
    kind = (next((k for k in FILE_KINDS if head.startswith(k.magic)), None)
            or next((k for k in FILE_KINDS if k.suffix == suffix), None))
    if kind is None:
        raise InputError(path, "not a ROS log: expected a .bag, .db3 or .mcap file or a rosbag2 directory")
    return kind.open(path, head, typestore)


def _open_dir(path: Path, typestore: str) -> RosLog:
    meta = path / "metadata.yaml"
    if not meta.exists():
        return _open_unclosed_dir(path, typestore)
    try:
        info = (load_yaml_text(read_small(meta, "a rosbag2 metadata.yaml"), meta) or {})["rosbag2_bagfile_information"]
        storage = info.get("storage_identifier", "")
        compression = info.get("compression_mode", "") or ""
        files = [path / Path(p).name for p in info.get("relative_file_paths", [])]
    except (KeyError, TypeError, AttributeError) as exc:
        raise InputError(meta, f"not a rosbag2 metadata file: {describe(exc)}") from None
    for file in files:  # before rosbags opens them
        if file.exists() or file.is_symlink():
            require_file(file)
    container = f"rosbag2 ({storage or 'unknown storage'})"
    direct = storage == "mcap" and compression.lower() in ("", "none") and bool(files)
    if direct and not all(_summary_reads(file) for file in files):
        # a cut file or a damaged summary: read as a bare MCAP file is, as far as it goes (rosbags
        # would follow the damaged lengths of its summary records)
        log = McapLog(path, files, container, typestore)
        log.warnings.insert(0, "an MCAP file of the bag has no readable summary: its MCAP files are read directly")
        return log
    try:
        return RosbagsLog(path, container, typestore)
    except damage_errors() as exc:
        if not direct:
            raise
        log = McapLog(path, files, container, typestore)
        log.warnings.insert(0, f"rosbags cannot open the bag ({describe(exc)}): its MCAP files are read directly")
        return log


def _summary_reads(file: Path) -> bool:
    """Whether an MCAP file (that exists) ends with a summary our clamped reader reads."""
    if not file.exists():
        return True  # McapLog or rosbags says it is missing
    try:
        mcap = McapFile(file)
    except InputError:
        return False
    indexed = mcap.indexed
    mcap.close()
    return indexed


def _open_unclosed_dir(path: Path, typestore: str) -> RosLog:
    """A rosbag2 directory without metadata.yaml (ROS 2 writes it when a recording stops): its
    storage files are read directly."""
    mcaps, db3s = sorted(path.glob("*.mcap")), sorted(path.glob("*.db3"))
    for file in mcaps + db3s:
        require_file(file)
    if mcaps and not db3s:
        log: RosLog = McapLog(path, mcaps, "rosbag2 (mcap)", typestore)
    elif len(db3s) == 1 and not mcaps:
        log = RosbagsLog(db3s[0], "rosbag2 (sqlite3)", typestore)
        log.path = path
    else:
        found = ", ".join(p.name for p in mcaps + db3s) or "no .mcap or .db3 file"
        raise InputError(path, f"a directory without metadata.yaml is not a rosbag2 bag ({found}); "
                               "give its storage file(s) instead")
    log.warn("no metadata.yaml (a recording that was not closed?): read the storage file(s) directly")
    return log

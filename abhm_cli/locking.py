"""One writer per output directory: an ``flock`` on ``DIR/.abhm.lock`` for as long as a build runs.

The lock file holds ``pid host command`` of its holder, so a second build into the same directory is
refused naming who holds it. The kernel drops an ``flock`` when its process dies (even by SIGKILL),
so a lock file left by a killed run is free and simply taken over. On release the file is removed
while still locked; an acquirer checks after locking that the file it locked is still the one at
the path (else it retries), so a removed lock file can never be held by two processes.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path

from abhm_cli.errors import OutputError, UsageError

LOCK_FILE = ".abhm.lock"


def _holder(path: Path) -> str:
    try:
        text = path.read_text(encoding="utf-8", errors="replace").split()
    except OSError:
        return "another process"
    if len(text) >= 2:
        return f"pid {text[0]} on {text[1]}"
    return "another process"


@contextlib.contextmanager
def directory_lock(directory: Path, what: str = "build") -> Iterator[Path]:
    """Hold the lock of ``directory`` (which must exist) for the block; UsageError if it is held."""
    path = directory / LOCK_FILE
    for _ in range(10):
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise OutputError.from_os_error(path, exc) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise UsageError(directory, f"another abhm {what} is writing into this directory ({_holder(path)}); "
                                        "wait for it to finish or choose another -o") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder removed the file between our open and our lock: try again
    else:
        raise UsageError(directory, "could not take the directory lock (it keeps changing)")
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()} {' '.join(sys.argv[:2])}\n".encode())
        yield path
    finally:
        with contextlib.suppress(OSError):
            path.unlink()
        os.close(fd)

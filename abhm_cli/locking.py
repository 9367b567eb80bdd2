"""One writer per output: an ``flock`` on a lock file for as long as a command writes.

``directory_lock``: a build's ``DIR/.abhm.lock``. ``output_lock``: ``.NAME.abhm.lock`` beside an
output NAME of ``predict``, ``evaluate``, ``simulate`` or ``samples`` (abhm_cli.atomic.claimed),
held from the check that the output may be written until after its commit.

The lock file holds ``pid host command`` of its holder, so a second writer is refused (exit 2)
naming who holds it. The kernel drops an ``flock`` when its process dies (even by SIGKILL), so a
lock file left by a killed run is free and simply taken over. On release the file is removed while
still locked; an acquirer checks after locking that the file it locked is still the one at the path
(else it retries), so a removed lock file can never be held by two processes.

A lock file is opened without following symbolic links and only as a regular file of one name:
a symlink, FIFO, device or hard link at its path is refused, never truncated or written through.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import socket
import stat
from collections.abc import Iterator
from pathlib import Path

from abhm_cli.errors import OutputError, UsageError

LOCK_FILE = ".abhm.lock"
_OPEN_FLAGS = os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC


def output_lock_path(target: Path) -> Path:
    return target.parent / f".{target.name}.abhm.lock"


def is_lock_file(name: str) -> bool:
    """Whether ``name`` is one of abhm's lock files (a build's, or an output's)."""
    return name == LOCK_FILE or re.fullmatch(r"\..+\.abhm\.lock", name) is not None


def _holder(fd: int) -> tuple[str, str | None]:
    """``pid N on HOST`` and the command of the holder, from the lock file's content."""
    try:
        text = os.pread(fd, 4096, 0).decode("utf-8", errors="replace").split()
    except OSError:
        return "another process", None
    if len(text) >= 2:
        command = text[2] if len(text) >= 3 and text[2].isalpha() else None
        return f"pid {text[0]} on {text[1]}", command
    return "another process", None


def _refusal(path: Path, kind: str) -> UsageError:
    return UsageError(path, f"is {kind}, not abhm's lock file; abhm does not write through it (remove it)")


def _not_ours(path: Path, mode: int, links: int = 1) -> UsageError | None:
    """The refusal of a lock path that is not a lock file abhm can own, or None."""
    if stat.S_ISLNK(mode):
        return _refusal(path, "a symbolic link")
    if not stat.S_ISREG(mode):
        return _refusal(path, "not a regular file")
    if links != 1:
        return _refusal(path, "a file with other hard links")
    return None


@contextlib.contextmanager
def _locked(path: Path, refused: Path, busy: str, what: str) -> Iterator[Path]:
    """Hold the lock file ``path`` for the block. Held by another process: UsageError on ``refused``,
    ``busy`` formatted with ``holder`` and ``command``."""
    for _ in range(10):
        with contextlib.suppress(FileNotFoundError):
            refusal = _not_ours(path, os.lstat(path).st_mode)
            if refusal is not None:
                raise refusal  # before opening: a FIFO or a device is never even opened
        try:
            fd = os.open(path, _OPEN_FLAGS, 0o644)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise _refusal(path, "a symbolic link") from None
            raise OutputError.from_os_error(path, exc) from None
        info = os.fstat(fd)
        refusal = _not_ours(path, info.st_mode, info.st_nlink)
        if refusal is not None:
            os.close(fd)
            raise refusal
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder, command = _holder(fd)
            os.close(fd)
            raise UsageError(refused, busy.format(holder=holder, command=command or what)) from None
        try:
            same = os.stat(path, follow_symlinks=False).st_ino == info.st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder removed the file between our open and our lock: try again
    else:
        raise UsageError(refused, "could not take the lock (it keeps changing)")
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {socket.gethostname()} {what}\n".encode())
        yield path
    finally:
        with contextlib.suppress(OSError):
            if os.stat(path, follow_symlinks=False).st_ino == info.st_ino:
                path.unlink()
        os.close(fd)


@contextlib.contextmanager
def directory_lock(directory: Path, what: str = "build") -> Iterator[Path]:
    """Hold the lock of ``directory`` (which must exist) for the block; UsageError if it is held."""
    with _locked(directory / LOCK_FILE, directory, "another abhm {command} is writing into this directory "
                 "({holder}); wait for it to finish or choose another -o", what) as path:
        yield path


@contextlib.contextmanager
def output_lock(target: Path, what: str, label: Path | None = None) -> Iterator[Path]:
    """Hold the lock of the output ``target`` (whose directory must exist) for the block;
    UsageError naming ``label`` (default ``target``) and the holder if it is held."""
    with _locked(output_lock_path(target), label or target, "another abhm {command} is writing this output "
                 "({holder}); wait for it to finish or choose another -o", what) as path:
        yield path

"""Atomic output: write to a temporary beside the target, fsync, then rename over it.

Every output abhm writes goes through ``atomic_path`` / ``atomic_open`` / ``atomic_directory``:

- The temporary is named ``.<target name>.<8 random characters>.tmp`` and holds an ``flock`` while
  its writer lives, so a temporary left by a killed run is recognised (nobody holds its lock) and
  removed by the next command that writes that target (``check_writable`` /
  ``remove_stale_temporaries``), while a live writer's temporary is never touched.
- Data is fsynced before the rename and the directory after it, so a power cut leaves the old file
  or the new one, never an empty one.
- An OSError while writing becomes ``OutputError`` naming the target ("the disk is full").
- Inside ``OutputSet()`` the renames are held back and made together when the block succeeds, with
  Ctrl-C deferred while they run, and undone if one fails; on an exception nothing is renamed and
  every temporary is removed. ``predict``, ``evaluate``, ``simulate`` and the end of ``build`` write
  their files so.
- ``claimed(paths, ...)``: a command's outputs locked against other abhm writers (abhm_cli.locking)
  from the check that they may be written until after their commit.
- Only regular files are ever replaced or removed: a symbolic link, FIFO, device or socket at an
  output's name is refused (exit 2), even with --force, and files are opened without following
  symbolic links.

Over 400 lines: one protocol (locked temporaries, their stale-temporary sweep, backups of replaced
files, the staged renames of an output set and their undo) whose parts only make sense together: the
commit undoes exactly what the staging and the backups set up.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import secrets
import shutil
import stat
import string
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO

from abhm_cli import interrupts
from abhm_cli.errors import OutputError, OutputExistsError, UsageError
from abhm_cli.locking import output_lock

_RANDOM = "[a-z0-9_]{8}"


def temporary_pattern(name: str) -> re.Pattern[str]:
    """The names of the temporaries of an output called ``name``."""
    return re.compile(rf"\.{re.escape(name)}\.{_RANDOM}\.tmp")


def is_temporary(name: str) -> bool:
    return re.fullmatch(rf"\..+\.{_RANDOM}\.tmp", name) is not None


def _random_part() -> str:
    return "".join(secrets.choice(string.ascii_lowercase + string.digits) for _ in range(8))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _mode(path: Path) -> int | None:
    """``lstat``'s mode of ``path`` (the link itself for a symbolic link), None if nothing is there."""
    try:
        return os.lstat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None


def _special(mode: int) -> str | None:
    """What a file of this mode is, if abhm must never replace it (not a regular file or directory)."""
    for test, kind in ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return None if stat.S_ISREG(mode) or stat.S_ISDIR(mode) else "not a regular file"


def _special_error(path: Path, kind: str) -> UsageError:
    return UsageError(path, f"is {kind}, not a regular file; abhm never writes over one, even with --force "
                            "(choose another -o)")


def refuse_special(path: str | Path) -> None:
    """UsageError when ``path`` is a symbolic link, FIFO, device or socket: abhm replaces only files."""
    mode = _mode(Path(path))
    kind = None if mode is None else _special(mode)
    if kind is not None:
        raise _special_error(Path(path), kind)


def no_follow(path: str, flags: int) -> int:
    """An ``opener`` for ``open``: never through a symbolic link."""
    return os.open(path, flags | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)


def remove_regular_file(path: Path) -> None:
    """Unlink ``path`` if it is a regular file; anything else at that name is left alone."""
    mode = _mode(path)
    if mode is not None and stat.S_ISREG(mode):
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def _lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except OSError:
        return False


def fsync_directory(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _fsync_tree(path: Path) -> None:
    if path.is_dir():
        for child in path.rglob("*"):
            if child.is_file():
                _fsync_file(child)
        fsync_directory(path)
    elif path.exists():
        _fsync_file(path)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def remove_stale_temporaries(target: str | Path) -> int:
    """Remove the temporaries of ``target`` that no live writer holds (left by a killed run)."""
    target = Path(target)
    parent = target.parent
    pattern = temporary_pattern(target.name)
    removed = 0
    try:
        names = [n for n in os.listdir(parent) if pattern.fullmatch(n)]
    except OSError:
        return 0
    for name in names:
        path = parent / name
        mode = _mode(path)
        if mode is None or _special(mode) is not None:
            continue  # named like a temporary but not one of ours: left alone
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | (os.O_DIRECTORY if stat.S_ISDIR(mode) else 0))
        except OSError:
            continue
        try:
            if _lock(fd):
                _remove(path)
                removed += 1
        finally:
            os.close(fd)
    return removed


def check_writable(path: str | Path, force: bool) -> None:
    """Refuse to overwrite an existing output unless ``force``, and anything but a regular file or
    directory even then; clear stale temporaries of it."""
    refuse_special(path)
    remove_stale_temporaries(path)
    if _mode(Path(path)) is not None and not force:
        raise OutputExistsError(path)


@contextlib.contextmanager
def claimed(paths: Iterable[str | Path], force: bool, what: str, label: str | Path | None = None) -> Iterator[None]:
    """The outputs ``paths`` of one ``what`` command, claimed for the block: refused if one is not a
    file abhm may replace, each locked against other abhm writers (a second writer of any of them
    is refused, exit 2, naming ``label`` or the output, and the holder), then checked
    (``check_writable``) under the locks, so that the check and the commit inside the block are one
    step. The lock files go with the block; so do directories made for them, if left empty."""
    targets = list(dict.fromkeys(Path(p) for p in paths))
    for target in targets:
        refuse_special(target)
    created: list[Path] = []
    try:
        with contextlib.ExitStack() as locks:
            for target in targets:
                with interrupts.deferred():  # a signal now still removes what this call made
                    created.extend(make_directories(target.parent))
                locks.enter_context(output_lock(target, what, Path(label) if label is not None else None))
            for target in targets:
                check_writable(target, force)
            yield
    finally:
        remove_directories(created)


# -- staged outputs ------------------------------------------------------------------------------
class _Temporary:
    """A locked temporary file or holder directory beside ``target``."""

    def __init__(self, target: Path, directory: bool) -> None:
        self.target = target
        parent = target.parent
        self.created = make_directories(parent)
        try:
            if directory:
                self.path = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=parent))
                self.fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY)
            else:
                self.fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=parent)
                self.path = Path(name)
        except OSError as exc:
            raise OutputError.from_os_error(target, exc) from None
        _lock(self.fd)

    def release(self, failed: bool = False) -> None:
        """Remove the temporary; after a failure also the directories made for it, if empty."""
        _remove(self.path)
        with contextlib.suppress(OSError):
            os.close(self.fd)
        if failed:
            remove_directories(self.created)


def make_directories(path: Path) -> list[Path]:
    """Create ``path`` and its missing parents; the ones this call made, deepest first."""
    missing = []
    probe = path
    while not probe.exists() and probe != probe.parent:
        missing.append(probe)
        probe = probe.parent
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError.from_os_error(path, exc) from None
    return missing


def remove_directories(created: list[Path]) -> None:
    """Undo ``make_directories`` as far as the directories are still empty."""
    for directory in created:
        try:
            directory.rmdir()
        except OSError:
            return


class _Backup:
    """The previous version of a file the commit replaces or removes, to undo the commit; for a
    target that did not exist, undoing removes it."""

    def __init__(self, target: Path) -> None:
        self.target = target
        self.path: Path | None = None
        if target.is_file() and not target.is_symlink():
            self.path = target.parent / f".{target.name}.{_random_part()}.tmp"
            try:
                os.link(target, self.path)  # a second name: the target never goes missing
            except OSError:
                shutil.copy2(target, self.path)

    def restore(self) -> None:
        if self.path is not None:
            os.replace(self.path, self.target)
        else:
            _remove(self.target)

    def discard(self) -> None:
        if self.path is not None:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()


class _Staged:
    """One output waiting for its commit: a file, or a directory merged into its target."""

    def __init__(self, target: Path, temporary: _Temporary, source: Path,
                 owned: Callable[[Path], Iterable[str]] | None = None, directory: bool = False) -> None:
        self.target = target
        self.temporary = temporary
        self.source = source          # what becomes the target (the temporary file, or holder/<name>)
        self.owned = owned
        self.directory = directory
        self.backups: list[_Backup] = []

    def prepare(self) -> None:
        if not self.source.exists():
            raise OutputError(self.target, "was not written")
        os.chmod(self.source, (0o777 if self.directory else 0o666) & ~_umask())
        _fsync_tree(self.source)

    def _replace(self, source: Path | None, target: Path) -> None:
        """``source`` onto ``target`` (None: remove ``target``), undoable; a backup is registered
        only once the change is made, so a failed change never undoes anything. Only a regular
        file (or nothing) is ever replaced."""
        mode = _mode(target)
        if mode is not None and stat.S_ISDIR(mode):
            raise UsageError(target, "is a directory; abhm writes a file here")
        kind = None if mode is None else _special(mode)
        if kind is not None:
            raise _special_error(target, kind)
        backup = _Backup(target)
        try:
            if source is None:
                target.unlink()
            else:
                os.replace(source, target)
        except BaseException:
            backup.discard()
            raise
        self.backups.append(backup)

    def commit(self) -> None:
        if not self.directory:
            self._replace(self.source, self.target)
            return
        mode = _mode(self.target)
        if mode is None:
            self._replace(self.source, self.target)  # undo removes the directory this commit made
            return
        if not stat.S_ISDIR(mode):
            kind = _special(mode)
            if kind is not None:
                raise _special_error(self.target, kind)
            raise UsageError(self.target, "exists and is not a directory; abhm writes a directory here")
        # Replace only what abhm writes: the new files, and the old ones ``owned`` names.
        new = sorted(p.name for p in self.source.iterdir())
        stale = [n for n in (self.owned(self.target) if self.owned else []) if n not in new]
        for name in stale:
            stale_mode = _mode(self.target / name)
            if stale_mode is not None and stat.S_ISREG(stale_mode):
                self._replace(None, self.target / name)
        for name in sorted(new, key=lambda n: n == "metadata.yaml"):  # the index last
            self._replace(self.source / name, self.target / name)
        fsync_directory(self.target)

    def undo(self) -> None:
        for backup in reversed(self.backups):
            with contextlib.suppress(OSError):
                backup.restore()
        self.backups.clear()

    def finish(self) -> None:
        for backup in self.backups:
            backup.discard()
        self.temporary.release()


def _commit(items: list[_Staged]) -> None:
    """Rename every staged output onto its target, or none (undo on failure); Ctrl-C deferred."""
    done: list[_Staged] = []
    with interrupts.deferred():
        try:
            for item in items:
                try:
                    item.prepare()
                except OSError as exc:
                    raise OutputError.from_os_error(item.target, exc) from None
            for item in items:
                done.append(item)
                try:
                    item.commit()
                except OSError as exc:
                    raise OutputError.from_os_error(item.target, exc) from None
            for parent in {item.target.parent for item in items}:
                fsync_directory(parent)
        except BaseException:
            for item in reversed(done):
                item.undo()
            for item in items:
                item.temporary.release(failed=True)
            raise
        for item in items:
            item.finish()


class OutputSet:
    """Outputs written inside the block are committed together when it succeeds (see module doc)."""

    def __init__(self) -> None:
        self.items: list[_Staged] = []
        self._lock = threading.Lock()

    def add(self, item: _Staged) -> None:
        with self._lock:
            self.items.append(item)

    def __enter__(self) -> "OutputSet":
        global _active
        with _active_lock:
            if _active is not None:
                raise RuntimeError("OutputSet blocks do not nest")
            _active = self
        return self

    def __exit__(self, kind: object, exc: object, tb: object) -> None:
        global _active
        with _active_lock:
            _active = None
        if kind is not None:
            for item in self.items:
                item.temporary.release(failed=True)
            return
        _commit(self.items)


_active: OutputSet | None = None
_active_lock = threading.Lock()


def output_set_active() -> bool:
    """Whether outputs written now join an ``OutputSet`` (then a writer must not open another)."""
    with _active_lock:
        return _active is not None


def _stage(item: _Staged) -> None:
    with _active_lock:
        active = _active
    if active is not None:
        active.add(item)
    else:
        _commit([item])


@contextlib.contextmanager
def _writing(target: Path, temporary: _Temporary) -> Iterator[None]:
    try:
        yield
    except OSError as exc:
        temporary.release(failed=True)
        if exc.filename is None or str(exc.filename).startswith(str(temporary.path)):
            raise OutputError.from_os_error(target, exc) from None
        raise
    except BaseException:
        temporary.release(failed=True)
        raise


@contextlib.contextmanager
def atomic_path(path: str | Path, *, create: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block succeeds it becomes ``path``.

    ``create=False``: the path does not exist yet (for writers that refuse an existing file); it
    lies inside a locked hidden holder directory. On any exception the temporary is removed.
    """
    target = Path(path)
    temporary = _Temporary(target, directory=not create)
    source = temporary.path if create else temporary.path / target.name
    with _writing(target, temporary):
        yield source
    _stage(_Staged(target, temporary, source))


@contextlib.contextmanager
def atomic_directory(path: str | Path, owned: Callable[[Path], Iterable[str]] | None = None) -> Iterator[Path]:
    """Yield a path (not created) where the caller writes a directory that becomes ``path``.

    Over an existing directory only abhm's files are replaced: each file of the new directory
    replaces its namesake, and the names ``owned(path)`` lists that the new one lacks are removed;
    nothing else in the directory is touched.
    """
    target = Path(path)
    temporary = _Temporary(target, directory=True)
    source = temporary.path / target.name
    with _writing(target, temporary):
        yield source
    _stage(_Staged(target, temporary, source, owned=owned, directory=True))


class _Named:
    """A file handle whose OSErrors carry its file name, so that with several outputs open at
    once a full disk is reported against the right one."""

    def __init__(self, handle: IO, name: Path) -> None:
        self._handle = handle
        self._name = str(name)

    def _call(self, method: str, *args: object) -> object:
        try:
            return getattr(self._handle, method)(*args)
        except OSError as exc:
            if exc.filename is None:
                exc.filename = self._name
            raise

    def write(self, data: object) -> object:
        return self._call("write", data)

    def flush(self) -> object:
        return self._call("flush")

    def seek(self, *args: object) -> object:
        return self._call("seek", *args)

    def close(self) -> object:
        return self._call("close")

    def __getattr__(self, name: str) -> object:
        return getattr(self._handle, name)

    def __enter__(self) -> "_Named":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def named_handle(handle: IO, name: Path) -> IO:
    """``handle``, with the file name ``name`` on every OSError it raises."""
    return _Named(handle, name)  # type: ignore[return-value]


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs: object) -> Iterator[IO]:
    """Open a temporary file for writing; it replaces ``path`` only when the block succeeds."""
    with atomic_path(path) as tmp:
        with _Named(open(tmp, mode, opener=no_follow, **kwargs), tmp) as handle:  # type: ignore[call-overload]
            yield handle  # type: ignore[misc]

"""Helpers of the fault-injection suite (tests/test_faults_*.py): run abhm in this process or in a
child, and describe what a run left on disk."""

from __future__ import annotations

import builtins
import io
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from click.testing import CliRunner, Result

from abhm_cli.cli import main

ABHM = [sys.executable, "-m", "abhm_cli"]


def invoke(*args: Any, env: dict[str, str] | None = None) -> Result:
    return CliRunner().invoke(main, [str(a) for a in args], env=env, catch_exceptions=False)


def error_line(result: Result | subprocess.CompletedProcess) -> str:
    """The one message of a failed run: its last non-empty stderr line (CliRunner mixes stdout in)."""
    text = result.stderr if isinstance(result, subprocess.CompletedProcess) else result.output
    lines = [line for line in text.splitlines() if line.strip()]
    assert lines, "no message at all"
    assert "Traceback" not in text, text
    return lines[-1]


def listing(directory: Path) -> list[str]:
    """Names in ``directory`` (recursively, relative), [] when it does not exist."""
    if not directory.exists():
        return []
    return sorted(p.relative_to(directory).as_posix() for p in directory.rglob("*"))


def child(*args: Any, env: dict[str, str] | None = None, **kwargs: Any) -> subprocess.Popen:
    """abhm in a child process (its own process group is not needed: it is signalled directly)."""
    full = {**os.environ, **(env or {})}
    return subprocess.Popen([*ABHM, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=full, **kwargs)


def deny_reading(monkeypatch: Any, target: Path) -> None:
    """Make opening ``target`` (or anything under it) raise PermissionError, as mode 000 does for a
    user who is not root (the suite runs as root, for whom chmod 000 changes nothing)."""
    target = Path(target).resolve()
    real_open = builtins.open
    real_os_open = os.open

    def denied(path: Any) -> bool:
        try:
            p = Path(os.fsdecode(path)).resolve()
        except (TypeError, ValueError):
            return False
        return p == target or target in p.parents

    def fake_open(file: Any, *args: Any, **kwargs: Any) -> Any:
        if not isinstance(file, int) and denied(file):
            raise PermissionError(13, "Permission denied", os.fsdecode(file))
        return real_open(file, *args, **kwargs)

    def fake_os_open(path: Any, *args: Any, **kwargs: Any) -> int:
        if denied(path):
            raise PermissionError(13, "Permission denied", os.fsdecode(path))
        return real_os_open(path, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", fake_open)
    monkeypatch.setattr(io, "open", fake_open)
    monkeypatch.setattr(os, "open", fake_os_open)


class FullDisk:
    """Writes to files whose name matches ``when`` raise ENOSPC once ``after`` bytes are written,
    as a full disk does; install with ``FullDisk.install(monkeypatch, when)``."""

    def __init__(self, handle: Any, after: int) -> None:
        self._handle = handle
        self._left = after

    def write(self, data: Any) -> int:
        size = len(memoryview(data).cast("B")) if not isinstance(data, str) else len(data)
        if size > self._left:
            import errno

            raise OSError(errno.ENOSPC, "No space left on device")
        self._left -= size
        return self._handle.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._handle, name)

    def __enter__(self) -> "FullDisk":
        return self

    def __exit__(self, *exc: object) -> None:
        self._handle.close()

    def __iter__(self) -> Any:
        return iter(self._handle)

    @staticmethod
    def install(monkeypatch: Any, when: Callable[[str], bool], after: int = 0) -> None:
        real_open = builtins.open

        def fake_open(file: Any, mode: str = "r", *args: Any, **kwargs: Any) -> Any:
            handle = real_open(file, mode, *args, **kwargs)
            if not isinstance(file, int) and any(c in mode for c in "wax+") and when(Path(os.fsdecode(file)).name):
                return FullDisk(handle, after)
            return handle

        monkeypatch.setattr(builtins, "open", fake_open)
        monkeypatch.setattr(io, "open", fake_open)

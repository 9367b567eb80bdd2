"""Ctrl-C (SIGINT): one policy for the whole process, so that no interrupt ends abhm by the signal.

- By default the first SIGINT raises ``KeyboardInterrupt``: the command removes what it staged and
  exits 130. Later SIGINTs are ignored while it does so, so two quick Ctrl-Cs still exit 130.
- ``deferred()``: a SIGINT inside the block is held until the block ends (committing a set of
  outputs, writing a checkpoint), then handled as above.
- ``soft(callback)``: training. The first SIGINT calls ``callback`` (finish the step, checkpoint,
  exit 130); a second one raises ``KeyboardInterrupt`` at once (the last checkpoint stays).

Signals are delivered to the main thread only; off it these contexts do nothing.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass


@dataclass
class _Soft:
    callback: Callable[[], None]
    fired: bool = False


class _State:
    def __init__(self) -> None:
        self.exiting = False
        self.pending = False
        self.deferred = 0
        self.soft: list[_Soft] = []


_state = _State()


class _Process:
    whole = False


_process = _Process()


def install_for_process() -> None:
    """For the console entry point: the policy from now until the interpreter exits (it is never
    handed back to Python's default, which would end the process by the signal)."""
    if _main_thread():
        _process.whole = True
        signal.signal(signal.SIGINT, _handler)


def _dispatch() -> None:
    if _state.exiting:
        return
    if _state.deferred:
        _state.pending = True
        return
    if _state.soft and not _state.soft[-1].fired:
        _state.soft[-1].fired = True
        _state.soft[-1].callback()
        return
    _state.exiting = True
    raise KeyboardInterrupt


def _handler(signum: int, frame: object) -> None:
    _dispatch()


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _installed() -> Iterator[None]:
    """Our handler for the duration of the block (unless it is installed already)."""
    if not _main_thread() or signal.getsignal(signal.SIGINT) is _handler:
        yield
        return
    previous = signal.signal(signal.SIGINT, _handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """The policy for a whole command (cli.py). In the console process (``install_for_process``)
    it stays after the block, ignoring SIGINT: the process is exiting, and a late Ctrl-C must not
    turn its exit code into death by the signal. Called in-process (tests, other programs), the
    previous handler and a fresh state come back for the next command."""
    global _state
    if not _main_thread():
        yield
        return
    if _process.whole:
        try:
            yield
        finally:
            _state.exiting = True  # the command is over: a late Ctrl-C changes nothing
        return
    try:
        with _installed():
            yield
    finally:
        _state = _State()


def ignore_from_now() -> None:
    """SIG_IGN at the C level: unlike a Python handler it survives interpreter shutdown."""
    _state.exiting = True
    if _main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def exiting() -> None:
    """Ignore further SIGINTs: the process is on its way out."""
    _state.exiting = True


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold SIGINTs until the block ends; then the held one is handled (KeyboardInterrupt)."""
    if not _main_thread():
        yield
        return
    with _installed():
        _state.deferred += 1
        try:
            yield
        finally:
            _state.deferred -= 1
        if not _state.deferred and _state.pending:
            _state.pending = False
            _dispatch()


@contextlib.contextmanager
def soft(callback: Callable[[], None]) -> Iterator[None]:
    """The first SIGINT in the block calls ``callback``; the next raises KeyboardInterrupt."""
    if not _main_thread():
        yield
        return
    with _installed():
        entry = _Soft(callback)
        _state.soft.append(entry)
        try:
            yield
        finally:
            _state.soft.remove(entry)

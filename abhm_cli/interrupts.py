"""Ctrl-C (SIGINT), SIGTERM and SIGHUP: one policy for the whole process, so that no interrupt ends
abhm by the signal. Batch schedulers, containers and service managers stop a job with SIGTERM (Slurm
preemption, ``docker stop``, Kubernetes, systemd) and a closed terminal sends SIGHUP: both are
handled exactly as a Ctrl-C is.

- By default the first signal raises ``KeyboardInterrupt``: the command removes what it staged and
  exits with 128 + the signal's number, as a shell reports a process the signal ended (130 SIGINT,
  143 SIGTERM, 129 SIGHUP; ``exit_code``). Later signals are ignored while it does so, so two quick
  Ctrl-Cs still exit 130.
- ``deferred()``: a signal inside the block is held until the block ends (committing a set of
  outputs, writing a checkpoint), then handled as above.
- ``soft(callback)``: training. The first signal calls ``callback`` (finish the step, checkpoint,
  exit); a second one raises ``KeyboardInterrupt`` at once (the last checkpoint stays).

A signal that is ignored when abhm starts (``nohup``, the background jobs of a script) stays
ignored. Signals are delivered to the main thread only; off it these contexts do nothing. The
entry point installs the policy before its other imports, so this module imports only a few
standard modules.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
EXIT_SIGNAL_BASE = 128


class _Soft:
    def __init__(self, callback: Callable[[], None]) -> None:
        self.callback = callback
        self.fired = False


class _State:
    def __init__(self) -> None:
        self.exiting = False
        self.pending = False
        self.deferred = 0
        self.soft: list[_Soft] = []
        self.received: int | None = None   # the signal that stopped the command (its exit code)


_state = _State()


class _Process:
    whole = False


_process = _Process()


def install_for_process() -> None:
    """For the console entry point: the policy from now until the interpreter exits (it is never
    handed back to Python's default, which would end the process by the signal)."""
    if _main_thread():
        _process.whole = True
        for signum in SIGNALS:
            if signal.getsignal(signum) is not signal.SIG_IGN:
                signal.signal(signum, _handler)


def exit_code() -> int:
    """The exit code of a command the policy stopped: 128 + the signal received (130 when the
    interrupt came some other way, e.g. a KeyboardInterrupt raised in a test)."""
    return EXIT_SIGNAL_BASE + (_state.received or signal.SIGINT)


def _dispatch(signum: int = signal.SIGINT) -> None:
    if _state.exiting:
        return
    if _state.received is None:
        _state.received = signum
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
    _dispatch(signum)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _installed() -> Iterator[None]:
    """Our handler for the duration of the block (unless it is installed already, or the signal
    is ignored)."""
    if not _main_thread():
        yield
        return
    previous = {}
    for signum in SIGNALS:
        current = signal.getsignal(signum)
        if current is not _handler and current is not signal.SIG_IGN:
            previous[signum] = signal.signal(signum, _handler)
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


@contextlib.contextmanager
def installed() -> Iterator[None]:
    """The policy for a whole command (cli.py). In the console process (``install_for_process``)
    it stays after the block, ignoring the signals: the process is exiting, and a late one must not
    turn its exit code into death by the signal. Called in-process (tests, other programs), the
    previous handlers and a fresh state come back for the next command."""
    global _state
    if not _main_thread():
        yield
        return
    if _process.whole:
        try:
            yield
        finally:
            _state.exiting = True  # the command is over: a late signal changes nothing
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
        for signum in SIGNALS:
            signal.signal(signum, signal.SIG_IGN)


def exiting() -> None:
    """Ignore further signals: the process is on its way out."""
    _state.exiting = True


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold signals until the block ends; then the held one is handled (KeyboardInterrupt)."""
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
            _dispatch(_state.received or signal.SIGINT)


@contextlib.contextmanager
def soft(callback: Callable[[], None]) -> Iterator[None]:
    """The first signal in the block calls ``callback``; the next raises KeyboardInterrupt."""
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

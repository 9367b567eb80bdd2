"""Domain errors. The CLI maps them to exit codes in one place (cli.py).

Exit codes (documented in the README):
    0  success
    1  other failure (a bug, an I/O failure on output, a Dask cluster that cannot be reached)
    2  usage error (bad option, an existing output without --force)
    3  bad input (missing or unreadable file, unknown format, malformed content, no usable scans,
       a corrupt model)
    130 interrupted (Ctrl-C); 143 stopped by SIGTERM, 129 by SIGHUP (128 + the signal, as a shell
        reports it; abhm_cli.interrupts): an ``exit_code`` of 130 stands for all three
"""

from __future__ import annotations

import errno
from pathlib import Path

EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_BAD_INPUT = 3


class AbhmError(Exception):
    """Base of every error abhm reports to users as a one-line message."""

    exit_code = EXIT_FAILURE

    def __init__(self, path: str | Path | None, message: str) -> None:
        self.path = None if path is None else str(path)
        self.message = message
        super().__init__(self.line())

    def line(self) -> str:
        return f"{self.path}: {self.message}" if self.path else self.message


class InputError(AbhmError):
    """A file given as input cannot be used: missing, unreadable, unknown format, malformed."""

    exit_code = EXIT_BAD_INPUT

    @classmethod
    def from_os_error(cls, path: str | Path, exc: OSError) -> "InputError":
        """The one wording of an input that cannot be opened or read."""
        if isinstance(exc, FileNotFoundError):
            return cls(path, "no such file")
        if isinstance(exc, PermissionError):
            return cls(path, "permission denied")
        if isinstance(exc, IsADirectoryError):
            return cls(path, "is a directory, not a file")
        return cls(path, f"cannot read: {exc.strerror or exc}")


class OutputError(AbhmError):
    """An output could not be written (disk full, file too large, permission denied on output)."""

    @classmethod
    def from_os_error(cls, path: str | Path, exc: OSError) -> "OutputError":
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return cls(path, "cannot write: the disk is full (no space left on device)")
        if exc.errno == errno.EFBIG:
            return cls(path, "cannot write: file too large (file system or `ulimit -f` limit)")
        if isinstance(exc, PermissionError):
            return cls(path, "cannot write: permission denied")
        if exc.errno == errno.EROFS:
            return cls(path, "cannot write: read-only file system")
        return cls(path, f"cannot write: {exc.strerror or exc}")


class UsageError(AbhmError):
    """Options that do not fit together, or an output that exists and --force was not given."""

    exit_code = EXIT_USAGE


class OutputExistsError(UsageError):
    def __init__(self, path: str | Path) -> None:
        super().__init__(path, "already exists (use --force to overwrite)")


EXIT_INTERRUPTED = 130


class TrainingInterrupted(AbhmError):
    """Ctrl-C, SIGTERM or SIGHUP during training: a checkpoint was written at ``step``; ``--resume``
    continues."""

    exit_code = EXIT_INTERRUPTED

    def __init__(self, step: int | None, checkpoint: Path) -> None:
        self.step = step
        self.checkpoint = checkpoint
        if step is None:  # stopped at once (a second Ctrl-C): the last checkpoint, if any, stays
            text = (f"Interrupted; {checkpoint} holds the last checkpoint" if checkpoint.exists()
                    else "Interrupted before the first checkpoint")
            super().__init__(None, f"{text}. Continue with --resume.")
        else:
            super().__init__(None, f"Interrupted at step {step}; checkpoint {checkpoint}. Continue with --resume.")


class ClusterError(AbhmError):
    """The Dask cluster of a tiled build cannot be reached or lost its work (exit code 1). Hook: tiles (issue 11)."""

    exit_code = EXIT_FAILURE

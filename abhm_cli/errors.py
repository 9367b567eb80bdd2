"""Domain errors. The CLI maps them to exit codes in one place (cli.py).

Exit codes (documented in the README):
    0  success
    1  other failure (a bug, an I/O failure on output, a Dask cluster that cannot be reached)
    2  usage error (bad option, an existing output without --force)
    3  bad input (missing or unreadable file, unknown format, malformed content, no usable scans,
       a corrupt model)
"""

from __future__ import annotations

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


class UsageError(AbhmError):
    """Options that do not fit together, or an output that exists and --force was not given."""

    exit_code = EXIT_USAGE


class OutputExistsError(UsageError):
    def __init__(self, path: str | Path) -> None:
        super().__init__(path, "already exists (use --force to overwrite)")


class ClusterError(AbhmError):
    """The Dask cluster of a tiled build cannot be reached or lost its work (exit code 1). Hook: tiles (issue 11)."""

    exit_code = EXIT_FAILURE

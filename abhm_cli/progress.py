"""A one-line progress bar on stderr, drawn only when stderr is a terminal.

A stream that cannot be written any more (a closed terminal: writes fail with EIO after SIGHUP, a
closed pipe) stops the drawing, never the command: an interrupt must still end with its checkpoint.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO


ESTIMATE_AFTER = 20  # steps timed before the one-line estimate of the whole run (when no bar is drawn)


class _Stream:
    """What every drawer shares: its stream, whether it draws, and a write that cannot fail."""

    stream: TextIO
    enabled: bool

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (OSError, ValueError):
            self.enabled = False


class _Line(_Stream):
    """A count towards ``total`` drawn on one line of ``stream`` (stderr), by default only when it is
    a terminal."""

    def __init__(self, total: int, label: str, stream: TextIO | None, enabled: bool | None) -> None:
        self.total = total
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.start = time.monotonic()


class Progress(_Line):
    """The training bar on a terminal; elsewhere (a log file, CI) one line once the first
    ESTIMATE_AFTER steps are timed, estimating the whole run."""

    def __init__(self, total: int, label: str = "train", stream: TextIO | None = None,
                 enabled: bool | None = None) -> None:
        super().__init__(total, label, stream, enabled)
        self.start_step = 0
        self._last_draw = 0.0
        self._estimated = False

    def begin(self, step: int) -> None:
        self.start = time.monotonic()
        self.start_step = step

    def update(self, step: int, elbo: float, points_per_step: int, force: bool = False) -> None:
        if not self.enabled:
            done = step - self.start_step
            if not self._estimated and done >= ESTIMATE_AFTER and self.total > step:
                self._estimated = True
                each = (time.monotonic() - self.start) / done
                self._write(f"{self.label}: {self.total} steps of {points_per_step} points, about "
                            f"{each * (self.total - self.start_step):.0f} s ({1000 * each:.1f} ms a step, "
                            f"timed over the first {done})\n")
            return
        now = time.monotonic()
        if not force and now - self._last_draw < 0.2:
            return
        self._last_draw = now
        done = step - self.start_step
        elapsed = max(now - self.start, 1e-9)
        rate = done * points_per_step / elapsed
        eta = (self.total - step) * elapsed / done if done else float("nan")
        width = 24
        filled = int(width * step / max(self.total, 1))
        bar = "#" * filled + "-" * (width - filled)
        eta_text = "--:--" if eta != eta else f"{int(eta // 60):02d}:{int(eta % 60):02d}"
        self._write(
            f"\r{self.label} [{bar}] {step}/{self.total} ELBO/pt {elbo:.4f} {rate / 1e3:.0f}k pts/s ETA {eta_text} "
        )

    def close(self) -> None:
        if self.enabled:
            self._write("\n")

    def ticker(self, label: str, unit: str = "") -> "Ticker":
        """A counter for another stage of the same command, on the same stream, drawn when this is."""
        return Ticker(label, unit, self.stream, self.enabled)


class Ticker(_Stream):
    """A one-line counter on stderr for stages other than training (reading the logs, predict's
    tiles, evaluate's methods): ``label done/total unit note`` with a bar when the total is known,
    else ``label done unit (rate/s)``. Drawn at most five times a second, only on a terminal."""

    def __init__(self, label: str, unit: str = "", stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.label, self.unit = label, unit
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.start = time.monotonic()
        self._last_draw = 0.0
        self._drawn = False

    def update(self, done: int, total: int | None = None, note: str = "", force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last_draw < 0.2:
            return
        self._last_draw = now
        unit = f" {self.unit}" if self.unit else ""
        if total:
            width = 24
            filled = int(width * min(done, total) / total)
            text = f"{self.label} [{'#' * filled}{'-' * (width - filled)}] {done:,}/{total:,}{unit}"
        else:
            rate = done / max(now - self.start, 1e-9)
            text = f"{self.label} {done:,}{unit} ({rate:,.0f}/s)"
        self._write(f"\r{text}{' ' + note if note else ''}\033[K")
        self._drawn = True

    def close(self) -> None:
        if self.enabled and self._drawn:
            self._write("\n")
            self._drawn = False


class CountProgress(_Line):
    """Items done of a total with rate and ETA on one line of stderr (only on a terminal); e.g. the
    tiles of a tiled build. Hook: tiles (issue 11)."""

    def __init__(self, total: int, label: str = "tiles", stream: TextIO | None = None,
                 enabled: bool | None = None) -> None:
        super().__init__(total, label, stream, enabled)
        self.done = 0

    def text(self, done: int, now: float | None = None) -> str:
        elapsed = max((now if now is not None else time.monotonic()) - self.start, 1e-9)
        eta = (self.total - done) * elapsed / done if done else float("nan")
        eta_text = "--:--" if eta != eta else f"{int(eta // 3600):d}:{int(eta % 3600 // 60):02d}:{int(eta % 60):02d}"
        width = 24
        filled = int(width * done / max(self.total, 1))
        return f"{self.label} [{'#' * filled}{'-' * (width - filled)}] {done}/{self.total} ETA {eta_text}"

    def update(self, done: int) -> None:
        self.done = done
        if self.enabled:
            self._write("\r" + self.text(done) + " ")

    def close(self) -> None:
        if self.enabled:
            self._write("\n")

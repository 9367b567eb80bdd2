"""A one-line progress bar on stderr, drawn only when stderr is a terminal."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, total: int, label: str = "train", stream: TextIO | None = None,
                 enabled: bool | None = None) -> None:
        self.total = total
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.start = time.monotonic()
        self.start_step = 0
        self._last_draw = 0.0

    def begin(self, step: int) -> None:
        self.start = time.monotonic()
        self.start_step = step

    def update(self, step: int, elbo: float, points_per_step: int, force: bool = False) -> None:
        if not self.enabled:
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
        self.stream.write(
            f"\r{self.label} [{bar}] {step}/{self.total} ELBO/pt {elbo:.4f} {rate / 1e3:.0f}k pts/s ETA {eta_text} "
        )
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

    def ticker(self, label: str, unit: str = "") -> "Ticker":
        """A counter for another stage of the same command, on the same stream, drawn when this is."""
        return Ticker(label, unit, self.stream, self.enabled)


class Ticker:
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
        self.stream.write(f"\r{text}{' ' + note if note else ''}\033[K")
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        if self.enabled and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False

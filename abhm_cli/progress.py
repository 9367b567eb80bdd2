"""A one-line progress bar on stderr, drawn only when stderr is a terminal."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, total: int, label: str = "train", stream: TextIO | None = None, enabled: bool | None = None) -> None:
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


class CountProgress:
    """Items done of a total with rate and ETA on one line of stderr (only on a terminal); e.g. the
    tiles of a tiled build. Hook: tiles (issue 11)."""

    def __init__(self, total: int, label: str = "tiles", stream: TextIO | None = None, enabled: bool | None = None) -> None:
        self.total = total
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.start = time.monotonic()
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
            self.stream.write("\r" + self.text(done) + " ")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()

"""The time window of a read (``--start`` / ``--end``): which scans, by their stamp, are used.

A bound is written ``S`` (an absolute stamp in seconds, on the log's own clock: ROS header stamps,
CARMEN ``ipc_timestamp``, the CSV ``t`` column) or ``+S`` (S seconds after the first scan of the
read). The window is closed: a scan at either bound is inside. Scans outside are skipped and counted
by the reader that meets them. One ``TimeWindow`` serves a whole read, so ``+S`` counts from the
same first scan in every log of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from abhm_cli.errors import UsageError

FORM = "seconds: an absolute stamp such as 1741395031.5, or +S for S seconds after the first scan"


@dataclass(frozen=True)
class TimeBound:
    seconds: float
    relative: bool

    def __str__(self) -> str:
        return f"+{self.seconds:g}" if self.relative else f"{self.seconds:g}"


def parse_time(text: str | None, label: str) -> TimeBound | None:
    """``"12.5"`` -> absolute, ``"+12.5"`` -> relative; UsageError (exit 2) naming ``label`` otherwise."""
    if text is None:
        return None
    raw = str(text).strip()
    relative = raw.startswith("+")
    try:
        seconds = float(raw[1:] if relative else raw)
    except ValueError:
        raise UsageError(None, f"{label} must be a time in {FORM}, not {text!r}") from None
    if not math.isfinite(seconds) or seconds < 0 or (relative and raw[1:2] in ("+", "-")):
        raise UsageError(None, f"{label} must be a finite time >= 0 in {FORM}, not {text!r}")
    return TimeBound(seconds, relative)


def check_window(start: TimeBound | None, end: TimeBound | None, labels: tuple[str, str]) -> None:
    """start < end wherever that can be known before reading (both absolute, or both relative)."""
    if start is not None and end is not None and start.relative == end.relative and not start.seconds < end.seconds:
        raise UsageError(None, f"{labels[0]} ({start}) must be before {labels[1]} ({end})")


@dataclass
class TimeWindow:
    """The window of one read; its relative bounds are fixed by the first stamp ``inside`` sees."""

    start: TimeBound | None = None
    end: TimeBound | None = None
    labels: tuple[str, str] = ("--start", "--end")
    origin: float | None = None   # the first scan's stamp, once seen
    low: float = -math.inf        # the bounds as absolute stamps, once the origin is known
    high: float = math.inf
    warnings: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        check_window(self.start, self.end, self.labels)

    @property
    def active(self) -> bool:
        return self.start is not None or self.end is not None

    def resolve(self, first_stamp: float) -> None:
        """Fix the bounds from the first scan of the read (a no-op after the first call)."""
        if self.origin is not None:
            return
        self.origin = first_stamp
        self.low = self._absolute(self.start, -math.inf)
        self.high = self._absolute(self.end, math.inf)
        if not self.low < self.high:
            raise UsageError(None, f"{self.labels[0]} ({self.start}) is not before {self.labels[1]} ({self.end}) "
                                   f"for the log's first scan at {first_stamp:.9g} s: the window is empty")
        if self.start is not None and not self.start.relative and self.low < first_stamp:
            self.warnings.append(f"{self.labels[0]} {self.start} is before the first scan ({first_stamp:.9g} s) "
                                 f"and skips nothing; {self.labels[0]} +{self.start.seconds:g} would count from it")

    def _absolute(self, bound: TimeBound | None, default: float) -> float:
        if bound is None:
            return default
        assert self.origin is not None
        return self.origin + bound.seconds if bound.relative else bound.seconds

    def inside(self, stamp: float) -> bool:
        """Whether a scan at ``stamp`` is used (the first call fixes the relative bounds)."""
        if self.origin is None:
            self.resolve(stamp)
        return self.low <= stamp <= self.high

    def past_end(self, stamp: float) -> bool:
        """Whether ``stamp`` lies after the window: in a stream sorted by stamp, nothing more follows."""
        return stamp > self.high

    def describe(self) -> str:
        """The window as absolute stamps (once resolved) for messages."""
        low = "-" if math.isinf(self.low) else f"{self.low:.9g}"
        high = "-" if math.isinf(self.high) else f"{self.high:.9g}"
        return f"{low} .. {high} s"

    def to_dict(self) -> dict[str, float | str | None]:
        return {"start": None if self.start is None else str(self.start),
                "end": None if self.end is None else str(self.end),
                "from": None if math.isinf(self.low) else self.low,
                "to": None if math.isinf(self.high) else self.high}

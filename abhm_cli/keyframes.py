"""Keyframes: drop scans taken before the laser moved or turned enough, as SLAM front ends do.

slam_toolbox (``minimum_travel_distance`` / ``minimum_travel_heading``), gmapping (``linearUpdate`` /
``angularUpdate``) and Cartographer's motion filter keep a scan when the sensor translated or rotated
at least a threshold since the last scan they kept. At 40 Hz consecutive scans are nearly the same
view; keeping one per few centimetres or degrees cuts the samples without losing what they saw.
The first scan is always kept. Applied to the scan stream before sampling (``inputs.iter_scans``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator

from abhm_cli.config_tiles import KeyframeSettings
from abhm_cli.scan import Scan

REASON = "keyframe filter (moved < min-travel and turned < min-rotation)"


def keyframes(scans: Iterable[Scan], settings: KeyframeSettings,
              dropped: dict[str, int] | None = None) -> Iterator[Scan]:
    """The scans of ``scans`` that are keyframes; ``dropped[REASON]`` counts the others."""
    if not settings.enabled:
        yield from scans
        return
    travel = settings.min_travel if settings.min_travel > 0 else math.inf
    turn = math.radians(settings.min_rotation_deg) if settings.min_rotation_deg > 0 else math.inf
    last: Scan | None = None
    for scan in scans:
        if last is not None:
            moved = math.hypot(scan.x - last.x, scan.y - last.y)
            turned = abs(math.remainder(scan.theta - last.theta, math.tau))
            if moved < travel and turned < turn:
                if dropped is not None:
                    dropped[REASON] = dropped.get(REASON, 0) + 1
                continue
        last = scan
        yield scan
